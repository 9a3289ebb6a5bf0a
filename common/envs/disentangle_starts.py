"""Make and check the start states of ``arl/Disentangle-v0`` (``common/envs/data/disentangle_starts.json``).

::

    python -m common.envs.disentangle_starts                 # --validate: check the file, exit 1 on a failure
    python -m common.envs.disentangle_starts --regenerate    # search new starts and ways out, write the file
    python -m common.envs.disentangle_starts --picture       # render a start to docs/img/disentangle-start.png

Whatever it writes goes where its arguments say, relative to the current directory (run it from the
repository's root to remake the repository's files), never next to the installed package:
``--regenerate`` writes ``--file`` (default :data:`REGENERATE_FILE`), ``--picture`` writes ``--out``
(default :data:`PICTURE_FILE`). ``--validate`` reads ``--file`` (default: the package's starts file).

How the starts are made (``--regenerate``)
    Each start is first a pose of the S relative to the O (:class:`StartSpec`): the S's lower bowl
    around the O's top bar, its plane across the bar at ``inset`` from the centre line of a side bar
    (so in a top corner), hooked from the face ``face`` of the O, turned in its plane so that the one
    corridor along which the bar can leave the lower bowl in a straight line (:func:`corridor`) leans
    ``tilt`` degrees from straight down into the O's hole (-6 for training starts, -2 or -10 for test
    starts; see :class:`StartSpec` for why negative). Training starts: the two top corners, each hooked from both
    faces. Test starts: each training start moved 1 cm along the bar, turned by a few degrees in its
    plane and about the vertical, with the bar off the bowl's centre by a few millimetres.
    ``calculateInverseKinematics`` from many random seeds (the test starts also from their training
    start, so they are near it in joint space) gives arm configurations that hold the S there; the
    collision-free one with the highest elbow and every joint at least 0.25 rad from its limits (for a
    test start: the one nearest its training start) whose way out is found is kept.

    The way out is searched (:func:`plan_escape`): a best-first search in joint space whose moves are
    the env's own ``step`` (so the same action limits and collision checks), expanding the most
    promising configurations with a Jacobian step towards the next waypoint of the S (down the
    corridor, sideways out of the hole, then away) and random variations of it, until a step reports
    success. The actions are stored; they are a legal action sequence (every action in ``[-1, 1]^7``)
    that takes the env from the start to success, valid for the default ``max_joint_step`` and
    ``check_spacing`` (the file records them).

What ``--validate`` (and ``tests/test_disentangle.py``) checks, for each of the 8 starts
    collision-free; *entangled*: moving the gripper and S rigidly in a straight line for 0.5 m
    (checked every 2.5 mm) hits the O (its post included; the table is left out, so that pulling into
    the table does not count) in every one of 200 directions spread evenly on the sphere
    (:func:`straight_pull_free_directions`); and a way out: the stored actions, replayed through
    ``step`` from the start, reach success within the horizon without a collision.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import math
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p

from common.envs.disentangle import (
    LINK_GRIPPER,
    LINK_S,
    N_JOINTS,
    O_CENTRE,
    O_HALF,
    O_TOP_Z,
    O_TUBE_RADIUS,
    S_SHAPE,
    STARTS_FILE,
    Disentangle,
    geometry_fingerprint,
    held_object_urdf_text,
    o_ring_urdf_text,
    quat_matrix,
)

PICTURE_FILE = Path("docs") / "img" / "disentangle-start.png"
"""Where ``--picture`` writes by default, relative to the current directory."""
REGENERATE_FILE = Path("common") / "envs" / "data" / "disentangle_starts.json"
"""Where ``--regenerate`` writes by default, relative to the current directory (the repository's root:
its starts file; the package reads the one it was installed with, :data:`STARTS_FILE`)."""
PULL_DISTANCE = 0.5
PULL_SPACING = 0.0025
PULL_DIRECTIONS = 200


@dataclass(frozen=True)
class StartSpec:
    """Where the S sits on the O at a start (lengths in m, angles in degrees).

    ``corner``: -1 the top corner nearer the robot (``x`` below the O's centre), +1 the far one.
    ``face``: +1 hooked from the ``y > 0`` face of the O (the S's upper bowl and the gripper on that
    side), -1 from the ``y < 0`` face. ``inset``: distance of the S's plane from the centre line of
    the side bar of that corner. ``tilt``: turn of the S in its plane, so that its corridor leans
    ``tilt`` degrees from straight down; negative leans the corridor's lower end under the O, towards
    its other face, where a straight pull meets the O. (Measured: every straight pull is blocked for
    tilts from -16 to -1 degrees; at +2 the S can drop diagonally out of the far corner.) ``yaw``:
    turn about the vertical through the bar. ``bar_u, bar_v``: the bar's position in the S's plane,
    relative to the centre of the lower bowl.
    """

    name: str
    split: str
    corner: int
    face: int
    inset: float = 0.030
    tilt: float = -6.0
    yaw: float = 0.0
    bar_u: float = 0.0
    bar_v: float = 0.0


def default_specs() -> list[StartSpec]:
    """The 4 training starts and, for each, its test variation."""
    specs = []
    for k, (corner, face) in enumerate(((-1, 1), (-1, -1), (1, 1), (1, -1))):
        where = f"{'near' if corner < 0 else 'far'} corner, {'+y' if face > 0 else '-y'} face"
        specs.append(StartSpec(f"train/{k} ({where})", "train", corner, face))
    turns = ((-2.0, 4.0), (-10.0, -4.0), (-10.0, 4.0), (-2.0, -4.0))
    offsets = ((0.003, -0.002), (-0.002, 0.003), (0.002, 0.002), (-0.003, -0.002))
    for k, train in enumerate(list(specs)):
        where = train.name.split(" ", 1)[1]
        (tilt, yaw), (bu, bv) = turns[k], offsets[k]
        specs.append(StartSpec(f"test/{k} {where}", "test", train.corner, train.face,
                               inset=0.040, tilt=tilt, yaw=yaw, bar_u=bu, bar_v=bv))
    return specs


# ---- the corridor out of the lower bowl -------------------------------------------------------------


@dataclass(frozen=True)
class Corridor:
    """Straight lines along which the bar (a disk of the O's tube radius, from the lower bowl's
    centre) leaves the S's plane shape without touching it: their directions (degrees, in the S's
    plane) span ``[low, high]``; ``best`` has the largest clearance, ``clearance`` (m)."""

    low: float
    high: float
    best: float
    clearance: float

    @property
    def middle(self) -> float:
        return (self.low + self.high) / 2


def corridor(step_deg: float = 0.5) -> Corridor:
    pts = S_SHAPE.centre_line()
    a, b = pts[:-1], pts[1:]
    angles = np.radians(np.arange(0.0, 360.0, step_deg))
    s = np.arange(0.0, 0.25, 0.001)
    lines = s[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)[:, None, :]
    x = lines.reshape(-1, 2)
    ab = b - a
    t = np.clip(np.einsum("pkd,kd->pk", x[:, None, :] - a[None], ab) / (ab * ab).sum(1), 0.0, 1.0)
    dist = np.linalg.norm(x[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2).min(1)
    clearance = (dist.reshape(len(angles), len(s)) - S_SHAPE.tube_radius - O_TUBE_RADIUS).min(1)
    free = np.degrees(angles[clearance > 0])
    if free.size == 0:
        raise RuntimeError("the S's lower bowl has no straight way out: the design assumes one")
    # The free directions form one interval (the bowl's opening); this shape's does not wrap past 0.
    best = int(np.argmax(clearance))
    return Corridor(float(free.min()), float(free.max()), float(np.degrees(angles[best])), float(clearance[best]))


# ---- the S's pose at a start --------------------------------------------------------------------------


def _plane_map(spec: StartSpec, cor: Corridor) -> np.ndarray:
    """2x2 map from the S's plane (u, v) to the world (y, z) (before ``yaw``): mirror for the face,
    then turn so that the corridor's middle points down when the bar leaves upwards, plus ``tilt``."""
    beta = math.radians((90.0 - cor.middle + spec.tilt) if spec.face > 0 else (cor.middle - 90.0 - spec.tilt))
    turn = np.array([[math.cos(beta), -math.sin(beta)], [math.sin(beta), math.cos(beta)]])
    return turn @ np.diag([float(spec.face), 1.0])


def s_target_pose(spec: StartSpec, cor: Corridor) -> tuple[np.ndarray, np.ndarray]:
    """World position and rotation matrix of the S link at ``spec``."""
    m = _plane_map(spec, cor)
    xs = O_CENTRE[0] + spec.corner * (O_HALF - spec.inset)
    bar = np.array([spec.bar_u, spec.bar_v])

    def vec(v: np.ndarray) -> np.ndarray:
        y, z = m @ v
        return np.array([0.0, y, z])

    psi = math.radians(S_SHAPE.waist_angle)
    z_axis = vec(np.array([math.cos(psi), math.sin(psi)]))
    y_axis = vec(np.array([math.sin(psi), -math.cos(psi)]))
    rot = np.stack([np.cross(y_axis, z_axis), y_axis, z_axis], axis=1)
    pivot = np.array([xs, 0.0, O_TOP_Z])
    centre = pivot + vec(S_SHAPE.centroid() - bar)
    c, s = math.cos(math.radians(spec.yaw)), math.sin(math.radians(spec.yaw))
    yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return yaw @ (centre - pivot) + pivot, yaw @ rot


def escape_direction(spec: StartSpec, cor: Corridor) -> np.ndarray:
    """World direction in which the S moves down its corridor (the bar leaves along ``cor.best``)."""
    m = _plane_map(spec, cor)
    y, z = -(m @ np.array([math.cos(math.radians(cor.best)), math.sin(math.radians(cor.best))]))
    c, s = math.cos(math.radians(spec.yaw)), math.sin(math.radians(spec.yaw))
    return np.array([-s * y, c * y, z])


# ---- kinematics helpers -------------------------------------------------------------------------------


def _matrix_to_quat(r: np.ndarray) -> list[float]:
    """Quaternion (x, y, z, w) of a rotation matrix (Shepperd's method: divide by the largest term)."""
    trace = float(np.trace(r))
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        return [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
    q = [0.0, 0.0, 0.0, (r[k, j] - r[j, k]) / s]
    q[i] = s / 4
    q[j] = (r[j, i] + r[i, j]) / s
    q[k] = (r[k, i] + r[i, k]) / s
    return q


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis times angle of the rotation taking ``current`` to ``target``."""
    r = target @ current.T
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0)))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2.0 * math.sin(angle))
    return axis * angle


def s_state(env: Disentangle, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The S link's position, rotation and 6x7 Jacobian at ``q`` (leaves the robot at ``q``)."""
    cid, robot = env.client, env.robot
    p.resetJointStatesMultiDof(robot, list(range(N_JOINTS)), [[float(v)] for v in q], physicsClientId=cid)
    state = p.getLinkState(robot, LINK_S, computeForwardKinematics=1, physicsClientId=cid)
    zeros = [0.0] * N_JOINTS
    lin, ang = p.calculateJacobian(robot, LINK_S, [0.0, 0.0, 0.0], [float(v) for v in q], zeros, zeros,
                                   physicsClientId=cid)
    return np.array(state[4]), quat_matrix(state[5]), np.vstack([np.array(lin), np.array(ang)])


def solve_ik(env: Disentangle, pos: np.ndarray, rot: np.ndarray, seeds: Sequence[np.ndarray],
             tol_pos: float = 2e-4, tol_rot: float = 2e-3) -> list[np.ndarray]:
    """Collision-free configurations that put the S link at (pos, rot), one per seed that converges."""
    cid, robot = env.client, env.robot
    quat = _matrix_to_quat(rot)
    found = []
    for seed in seeds:
        q = np.clip(np.asarray(seed, dtype=np.float64), env.lower, env.upper)
        for _ in range(30):
            p.resetJointStatesMultiDof(robot, list(range(N_JOINTS)), [[float(v)] for v in q], physicsClientId=cid)
            sol = p.calculateInverseKinematics(robot, LINK_S, pos.tolist(), quat, maxNumIterations=50,
                                               residualThreshold=1e-8, physicsClientId=cid)
            q = np.clip((np.array(sol[:N_JOINTS]) + math.pi) % (2 * math.pi) - math.pi, env.lower, env.upper)
        at, r, _ = s_state(env, q)
        converged = np.linalg.norm(at - pos) < tol_pos and np.linalg.norm(_rotation_error(rot, r)) < tol_rot
        if converged and not env.in_collision(q):
            found.append(q)
    return found


def elbow_height(env: Disentangle, q: np.ndarray) -> float:
    """Height of the elbow (the origin of joint 4)."""
    return float(env.link_pose(q, 3)[0][2])


def limit_margin(env: Disentangle, q: np.ndarray) -> float:
    """The smallest distance (rad) of a joint from its limits."""
    return float(np.min(np.minimum(q - env.lower, env.upper - q)))


# ---- the way out --------------------------------------------------------------------------------------


@dataclass
class _Node:
    q: np.ndarray
    waypoint: int
    steps: int
    parent: _Node | None
    action: np.ndarray | None


def plan_escape(env: Disentangle, q0: np.ndarray, spec: StartSpec, cor: Corridor, rng: np.random.Generator,
                max_expansions: int = 3000, variations: int = 4) -> list[np.ndarray] | None:
    """A sequence of actions that takes the env from ``q0`` to success without collision, or None.

    Best-first search over configurations reached by ``env.step``: a node's priority is (waypoint
    reached, estimated steps to go + steps taken); its successor is the Jacobian step towards the S's
    next waypoint (with the S's orientation held until it is out of the hole) or, where that step
    collides, up to ``variations`` random variations of it; a node whose successors all collide is a
    dead end, and the search goes on from the next best node.
    """
    start_pos, start_rot, _ = s_state(env, q0)
    down = start_pos + 0.06 * escape_direction(spec, cor)
    side = down + np.array([0.0, 0.10 * spec.face, 0.0])
    away = np.array(O_CENTRE) + np.array([-0.2, 0.4 * spec.face, 0.25])
    # (target position, target rotation or None, speed per step in m, reached within m)
    waypoints: list[tuple[np.ndarray, np.ndarray | None, float, float]] = [
        (down, start_rot, 0.006, 0.003), (side, start_rot, 0.012, 0.005), (away, None, 0.03, 0.0)]
    horizon = env.horizon
    scale = float(env.config.max_joint_step)
    counter = itertools.count()

    def priority(node: _Node) -> tuple[int, float]:
        target, _, speed, _ = waypoints[node.waypoint]
        pos, _, _ = s_state(env, node.q)
        return -node.waypoint, float(np.linalg.norm(target - pos)) / speed + node.steps

    root = _Node(np.array(q0, dtype=np.float64), 0, 0, None, None)
    heap = [(priority(root), next(counter), root)]
    for _ in range(max_expansions):
        if not heap:
            return None
        _, _, node = heapq.heappop(heap)
        if node.steps + 1 > horizon:
            continue
        target, target_rot, speed, reach = waypoints[node.waypoint]
        pos, rot, jac = s_state(env, node.q)
        error = target - pos
        dist = float(np.linalg.norm(error))
        if dist > speed:
            error *= speed / dist
        if target_rot is None:
            weights = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
            twist = np.concatenate([error, np.zeros(3)])
        else:
            weights = np.array([1.0, 1.0, 1.0, 0.3, 0.3, 0.3])
            turn = _rotation_error(target_rot, rot)
            twist = np.concatenate([error, turn * min(1.0, 0.05 / max(1e-12, float(np.linalg.norm(turn))))])
        jw = jac * weights[:, None]
        dq = jw.T @ np.linalg.solve(jw @ jw.T + 0.02**2 * np.eye(6), twist * weights)
        base = dq / max(scale, float(np.abs(dq).max()))
        for attempt in range(1 + variations):
            action = base if attempt == 0 else np.clip(base + rng.normal(0.0, 0.3, N_JOINTS), -1.0, 1.0)
            env.reset(options={"start": node.q})
            _, _, _, _, info = env.step(action)
            if info["collision"]:
                continue  # try a variation of the action
            child = _Node(env.configuration, node.waypoint, node.steps + 1, node, np.array(action))
            if info["success"]:
                path = []
                at: _Node | None = child
                while at is not None and at.action is not None:
                    path.append(at.action)
                    at = at.parent
                return path[::-1]
            if reach > 0 and np.linalg.norm(target - env.s_centre()) < reach:
                child.waypoint += 1
            heapq.heappush(heap, (priority(child), next(counter), child))
            if attempt == 0:
                break  # the Jacobian step is free: no variations needed here
    return None


@dataclass
class Replay:
    success: bool
    collided: bool
    steps: int
    distance: float


def replay_escape(env: Disentangle, q0: Sequence[float] | np.ndarray,
                  actions: Sequence[Sequence[float]] | Sequence[np.ndarray]) -> Replay:
    """Replay ``actions`` through ``env.step`` from ``q0``; stops at the first termination."""
    env.reset(options={"start": list(q0)})
    info: dict[str, Any] = {"success": False, "collision": False, "distance": float("nan")}
    steps = 0
    for action in actions:
        _, _, terminated, _, info = env.step(np.asarray(action, dtype=np.float64))
        steps += 1
        if terminated:
            break
    return Replay(bool(info["success"]), bool(info["collision"]), steps, float(info["distance"]))


def legal_actions(actions: Sequence[Sequence[float]] | Sequence[np.ndarray]) -> bool:
    """Whether every action is 7 finite numbers in [-1, 1]."""
    arr = np.asarray(actions, dtype=np.float64)
    return arr.ndim == 2 and arr.shape[1] == N_JOINTS and bool(np.all(np.isfinite(arr))) and bool(
        np.all(np.abs(arr) <= 1.0))


# ---- entanglement: straight pulls ---------------------------------------------------------------------


def sphere_directions(n: int = PULL_DIRECTIONS) -> np.ndarray:
    """``n`` unit vectors spread evenly on the sphere (a Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = math.pi * (1.0 + math.sqrt(5.0)) * i
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)


def straight_pull_free_directions(
    env: Disentangle,
    q: Sequence[float] | np.ndarray,
    directions: np.ndarray | None = None,
    distance: float = PULL_DISTANCE,
    spacing: float = PULL_SPACING,
) -> list[np.ndarray]:
    """The directions in which gripper and S, moved rigidly along a straight line from their pose at
    ``q``, travel ``distance`` without touching the O (checked every ``spacing``). An entangled start
    has none. Runs in a physics client of its own holding only the O and the gripper with the S."""
    dirs = sphere_directions() if directions is None else np.asarray(directions, dtype=np.float64)
    pos, quat = env.link_pose(q, LINK_GRIPPER)
    cid = p.connect(p.DIRECT)
    try:
        with tempfile.TemporaryDirectory(prefix="arl-pull-") as tmp:
            o_file, held_file = Path(tmp) / "o.urdf", Path(tmp) / "held.urdf"
            o_file.write_text(o_ring_urdf_text())
            held_file.write_text(held_object_urdf_text())
            o_body = p.loadURDF(str(o_file), useFixedBase=True, physicsClientId=cid)
            held = p.loadURDF(str(held_file), pos.tolist(), quat.tolist(), useFixedBase=True, physicsClientId=cid)
        if any(c[8] < 0 for c in p.getClosestPoints(held, o_body, 0.0, physicsClientId=cid)):
            raise ValueError("gripper and S touch the O at this configuration")
        offsets = np.arange(spacing, distance + 1e-9, spacing)
        free = []
        for d in dirs:
            for s in offsets:
                p.resetBasePositionAndOrientation(held, (pos + s * d).tolist(), quat.tolist(), physicsClientId=cid)
                if any(c[8] < 0 for c in p.getClosestPoints(held, o_body, 0.0, physicsClientId=cid)):
                    break
            else:
                free.append(np.array(d))
        return free
    finally:
        p.disconnect(physicsClientId=cid)


def clearances(env: Disentangle, q: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """(smallest distance from the S to the O, from robot, gripper or S to the O or the table) at ``q``,
    capped at 0.1 m."""
    env.reset(options={"start": list(q)})
    cid = env.client
    o_points = p.getClosestPoints(env.robot, env.o_body, 0.1, physicsClientId=cid)
    s_to_o = min([c[8] for c in o_points if c[3] == LINK_S] + [0.1])
    table = p.getClosestPoints(env.robot, env.table, 0.1, physicsClientId=cid)
    overall = min([c[8] for c in o_points] + [c[8] for c in table if c[3] >= 0] + [0.1])
    return float(s_to_o), float(overall)


# ---- regenerate, validate, picture --------------------------------------------------------------------


def regenerate(path: Path, seed: int = 0, n_seeds: int = 300, verbose: bool = True) -> dict[str, Any]:
    """Search the starts and their ways out and write them to ``path``."""
    rng = np.random.default_rng(seed)
    cor = corridor()
    env = Disentangle()
    out: dict[str, Any] = {
        "description": "Start states of arl/Disentangle-v0, made by python -m common.envs.disentangle_starts "
                       "--regenerate. q: joint positions (rad). escape.actions: actions in [-1, 1]^7 that take "
                       "the env from q to success through step(), for the max_joint_step and check_spacing below. "
                       "corridor: the straight way out of the S's lower bowl (angles in degrees in the S's plane, "
                       "clearance in m). clearance_m: smallest distance of robot, gripper or S to O or table.",
        "geometry": geometry_fingerprint(),
        "max_joint_step": env.config.max_joint_step,
        "check_spacing": env.config.check_spacing,
        "horizon": env.horizon,
        "corridor": asdict(cor),
        "train": [],
        "test": [],
    }
    chosen: dict[tuple[int, int], np.ndarray] = {}
    try:
        for spec in default_specs():
            pos, rot = s_target_pose(spec, cor)
            seeds: list[np.ndarray] = []
            near = chosen.get((spec.corner, spec.face))
            if near is not None:
                seeds += [near] + [near + rng.normal(0.0, 0.1, N_JOINTS) for _ in range(20)]
            seeds += [rng.uniform(env.lower, env.upper) for _ in range(n_seeds)]
            solutions = solve_ik(env, pos, rot, seeds)
            if near is not None:  # a test start: as close as possible to its training start
                solutions.sort(key=lambda q: float(np.abs(q - near).max()))
            else:  # a natural posture: elbow up, no joint near its limit
                solutions.sort(key=lambda q: (limit_margin(env, q) < 0.25, -elbow_height(env, q)))
            record: dict[str, Any] | None = None
            for q in solutions[:40]:
                if straight_pull_free_directions(env, q):
                    continue
                actions = plan_escape(env, q, spec, cor, rng)
                if actions is None:
                    continue
                replay = replay_escape(env, q, actions)
                if not replay.success:
                    continue
                s_clear, clear = clearances(env, q)
                record = {
                    "name": spec.name,
                    "spec": asdict(spec),
                    "q": [float(v) for v in q],
                    "s_clearance_m": s_clear,
                    "clearance_m": clear,
                    "escape": {"steps": len(actions), "actions": [[float(v) for v in a] for a in actions]},
                }
                if spec.split == "train":
                    chosen[(spec.corner, spec.face)] = q
                break
            if record is None:
                raise RuntimeError(f"no valid start found for {spec.name} ({len(solutions)} IK solutions)")
            out[spec.split].append(record)
            if verbose:
                print(f"{spec.name}: q={np.round(record['q'], 3).tolist()} S-O clearance "
                      f"{record['s_clearance_m'] * 1e3:.1f} mm, escape {record['escape']['steps']} steps", flush=True)
    finally:
        env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    return out


@dataclass
class StartCheck:
    name: str
    collision_free: bool
    free_pull_directions: int
    escape_legal: bool
    escape: Replay
    s_clearance: float

    @property
    def ok(self) -> bool:
        return (self.collision_free and self.free_pull_directions == 0 and self.escape_legal
                and self.escape.success and not self.escape.collided)


def validate(path: Path = STARTS_FILE, verbose: bool = True) -> list[StartCheck]:
    """Check every start of ``path`` (see the module docstring); returns one result per start."""
    env = Disentangle(starts_file=str(path))
    results = []
    try:
        data = env.starts.raw
        for record in data["train"] + data["test"]:
            q = record["q"]
            actions = record["escape"]["actions"]
            try:
                env.check_start(q)
                free = True
            except ValueError:
                free = False
            pulls = len(straight_pull_free_directions(env, q)) if free else -1
            legal = legal_actions(actions) and len(actions) <= env.horizon
            replay = replay_escape(env, q, actions) if free else Replay(False, False, 0, float("nan"))
            s_clear, _ = clearances(env, q) if free else (float("nan"), float("nan"))
            check = StartCheck(record["name"], free, pulls, legal, replay, s_clear)
            results.append(check)
            if verbose:
                print(f"{'ok  ' if check.ok else 'FAIL'} {check.name}: collision-free={free}, "
                      f"S-O clearance {s_clear * 1e3:.1f} mm, free straight pulls {pulls}/{PULL_DIRECTIONS}, "
                      f"escape {replay.steps} steps success={replay.success} collision={replay.collided}",
                      flush=True)
    finally:
        env.close()
    return results


def picture(path: Path, start: int = 0) -> Path:
    """A picture of training start ``start``: the whole scene and a close-up of the hook, side by side."""
    from common.envs.render import write_png

    env = Disentangle()
    try:
        q = env.starts.train[start]
        env.reset(options={"start": list(q)})
        spec = env.starts.raw["train"][start]["spec"]
        xs = O_CENTRE[0] + spec["corner"] * (O_HALF - spec["inset"])
        wide = env.camera_image(480, 480, eye=(1.45, -1.05, 1.0), target=(0.35, 0.0, 0.35))
        close = env.camera_image(480, 480, eye=(xs + 0.22, -0.12 * spec["face"], O_TOP_Z + 0.02),
                                 target=(xs, 0.0, O_TOP_Z - 0.005))
    finally:
        env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_png(path, np.concatenate([wide, close], axis=1))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m common.envs.disentangle_starts",
                                     description=(__doc__ or "").split("\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--validate", action="store_true", help="check the starts file (the default)")
    mode.add_argument("--regenerate", action="store_true", help="search new starts and ways out, write the file")
    mode.add_argument("--picture", action="store_true", help="render training start 0 to --out")
    parser.add_argument("--file", type=Path, default=None,
                        help=f"the starts file (default: --validate reads the package's, --regenerate writes "
                             f"{REGENERATE_FILE} under the current directory)")
    parser.add_argument("--out", type=Path, default=PICTURE_FILE,
                        help=f"where --picture writes (default: {PICTURE_FILE} under the current directory)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of --regenerate")
    args = parser.parse_args(argv)
    if args.regenerate:
        target = args.file or REGENERATE_FILE
        regenerate(target, seed=args.seed)
        return 0 if all(c.ok for c in validate(target)) else 1
    if args.picture:
        print(picture(args.out))
        return 0
    results = validate(args.file or STARTS_FILE)
    failed = [c.name for c in results if not c.ok]
    print(f"{len(results) - len(failed)} of {len(results)} starts valid" + (f"; failed: {failed}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
