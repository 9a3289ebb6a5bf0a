"""``arl/Disentangle-v0``: a KUKA iiwa holding an S-shape hooked through a fixed O-shape (paper, IV-A).

World (metres, radians; z up)
    A table whose top is the plane ``z = 0``; the iiwa 14 of ``pybullet_data`` (``kuka_iiwa``) stands on
    it at the origin. The O is a square ring with rounded corners standing upright in the plane
    ``y = 0``, centred at :data:`O_CENTRE` (0.55 m in front of the robot), on a post down to the table:
    its opening is 0.18 m by 0.18 m between the inner surfaces of a tube of radius 8 mm (16 capsules).
    Its *top bar* runs along ``x`` at ``z = 0.448``. Its two faces, ``y < 0`` and ``y > 0``, are
    mirror images for the robot.

    The robot holds the S rigidly in a gripper stand-in (a palm and two fingers, boxes) on its flange.
    The S is a tube of radius 7 mm (24 capsules) along two arcs of opposite curvature (see
    :data:`S_SHAPE`; 0.13 m by 0.09 m): a *lower bowl* of radius 36 mm, which wraps 272 degrees around the
    O's top bar at a start (20 mm from it), and an *upper bowl* of radius 23 mm, whose top the fingers
    hold. The lower bowl opens into the gap under the upper bowl, so the bar can leave the S in a
    straight line only along a corridor 27 degrees wide with at most 9.5 mm of clearance on each side;
    at every start the S sits 15--17.5 mm from the O (from the side bar of a top corner), with that
    corridor leaning 2--10 degrees from straight down into the O's hole, where the O's bottom bar and
    sides stop any straight pull: every straight 0.5 m pull of gripper and S hits the O. The way out is down the
    corridor, sideways out of the hole, then away (37--43 steps at the default action scale).

Observation and action
    The observation is the 7 joint positions (float32), in the box of the joint limits. The action is
    7 joint deltas in ``[-1, 1]^7``; joint ``i`` moves by ``a_i * max_joint_step`` (default 0.02 rad),
    clipped at its limits. Why 0.02 (measured from the training starts): a uniformly random action
    moves the S's centre by ~10 mm (median) and an action of +-1 on every joint by ~18 mm, about the
    clearances above, so a policy can thread the corridor, and the way out still takes well under the
    horizon; random actions collide after ~5 steps. At 0.03 rad those numbers are 13.5 mm, 31 mm and
    ~3 steps, at 0.05 rad 17 mm, 45 mm and 1.6 steps (and the way out 31--34 steps at 0.03). Actions
    outside the box are clipped to it (the penalty below is of the clipped action); NaN raises
    ``ValueError``.

Collisions
    Arm, gripper or S against the O or the table, and the arm against itself, gripper and S included
    (not checked: parent-child links; link 7, gripper and S, which are rigidly joined; the phantom
    pair of links 5 and 7, whose convex hulls overlap when ``|q6| > 1.94``; the robot's base on the
    table, static against static). A step moves the joints along a straight line in joint space,
    checked at evenly spaced configurations so that no point of the robot, gripper or S moves more
    than about ``check_spacing`` (default 5 mm) between two checks (a bound from the distance of those
    points to each joint at the step's start, so a step cannot pass through the O's 16 mm tube). A
    collision is a penetration (contact distance < 0); it ends the episode, and the state reported
    (and kept) is the last configuration checked collision-free.

Reward (eq. (6) of the paper) and episode
    With ``t`` the index of the step in the episode (0 for the first step after a reset, including
    ``reset(start="current")``), ``H = horizon`` and ``d`` the distance between the centres of S and O
    after the step: a collision gives ``-(1 - gamma**(H - t + 1)) / (1 - gamma)`` and terminates;
    otherwise ``d >= success_distance`` (0.5 m) gives ``+1``, terminates and sets ``info["success"]``;
    otherwise the reward is ``-action_cost * ||delta_q||_2``, the norm of the step's commanded joint
    deltas in radians (``max_joint_step`` times the clipped action; ``action_cost`` is 0.1 per radian
    by default, see :class:`DisentangleConfig` for why). A step that
    reaches ``t + 1 == H`` without terminating is truncated. (Stepping on past the horizon without a
    reset keeps working; a collision there costs what it costs at ``t = H``, ``-1``, rather than the
    formula's 0 or positive values.) The centre of S is the centroid of its
    centre line (the origin of the S link); the centre of O is :data:`O_CENTRE`. ``info`` also holds
    ``collision``, ``distance``, ``t`` and ``checks`` (configurations checked in the step).

Starts (see :mod:`common.envs.starts`; data in ``common/envs/data/disentangle_starts.json``, made and
checked by ``python -m common.envs.disentangle_starts``)
    ``"train"``: one of 4 training starts uniformly (the S in one of the two top corners of the O,
    hooked from one of its two faces); ``"eval"``: one of 4 test starts uniformly (slight variations of
    those: 1 cm along the bar, turned by 4 degrees about two axes, the bar up to 4 mm off the bowl's
    centre);
    ``eval_starts()``: the 4 test starts; ``"current"``: keep the configuration, restart the clock; an
    explicit start is 7 joint positions within the limits and collision-free (else ``ValueError``).

Measuring the cost of the simulator
    ``pybullet_seconds`` accumulates the wall time spent inside pybullet calls (timed around each
    block of consecutive calls) and ``collision_checks`` counts the configurations checked;
    :meth:`Disentangle.reset_counters` zeroes both. The env's overhead is the time of ``step`` divided
    by the growth of ``pybullet_seconds`` over the same steps.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import gymnasium as gym
import numpy as np
import pybullet as p
import pybullet_data
from gymnasium import spaces

from common.config import ConfigError, parse
from common.envs.starts import CURRENT, EVAL, NAMED_STARTS, TRAIN, start_from_options

# ---- geometry (fixed: it defines the task; the starts file records a fingerprint of it) --------------

O_CENTRE: Final = (0.55, 0.0, 0.35)
"""Centre of the O ring (its plane is ``y = 0``)."""
O_OPENING: Final = 0.18
"""Side of the O's square opening, between the inner surfaces of its tube."""
O_TUBE_RADIUS: Final = 0.008
O_CORNER_RADIUS: Final = 0.03
"""Radius of the rounded corners, measured on the tube's centre line."""
O_SEGMENTS_PER_CORNER: Final = 3
O_POST_RADIUS: Final = 0.012
O_HALF: Final = O_OPENING / 2 + O_TUBE_RADIUS
"""Half the side of the O's centre line (0.098 m)."""
O_TOP_Z: Final = O_CENTRE[2] + O_HALF
"""Height of the centre line of the O's top bar."""
TABLE_TOP_Z: Final = 0.0
TABLE_HALF_EXTENTS: Final = (0.75, 0.8, 0.02)
TABLE_CENTRE: Final = (0.35, 0.0, TABLE_TOP_Z - 0.02)


@dataclass(frozen=True)
class SShape:
    """The S's centre line: two arcs of opposite curvature, tangent at the waist.

    In the S's own plane (coordinates ``u, v``), the lower bowl is the circle of radius
    ``lower_radius`` around the origin and the upper bowl the circle of radius ``upper_radius`` that
    touches it from outside at the waist, in direction ``waist_angle`` from the origin. From the waist
    the lower arc runs clockwise by ``lower_sweep`` and the upper arc counter-clockwise by
    ``upper_sweep`` (angles in degrees). The gripper holds the upper bowl at its far side, the point
    in direction ``waist_angle`` from the upper centre.
    """

    tube_radius: float = 0.007
    lower_radius: float = 0.036
    upper_radius: float = 0.023
    waist_angle: float = 95.0
    lower_sweep: float = 272.0
    upper_sweep: float = 273.0
    segments_per_arc: int = 12

    def centre_line(self) -> np.ndarray:
        """``(n, 2)`` points of the centre line in the S's plane, from the lower tip to the upper tip."""
        psi = math.radians(self.waist_angle)
        n = self.segments_per_arc
        lower = self.lower_radius * _unit(psi - np.linspace(0.0, math.radians(self.lower_sweep), n + 1))
        upper_centre = (self.lower_radius + self.upper_radius) * _unit(np.array([psi]))[0]
        upper = upper_centre + self.upper_radius * _unit(
            psi + math.pi + np.linspace(0.0, math.radians(self.upper_sweep), n + 1)
        )
        return np.concatenate([lower[::-1], upper[1:]])

    def grip_point(self) -> np.ndarray:
        psi = math.radians(self.waist_angle)
        return (self.lower_radius + 2 * self.upper_radius) * _unit(np.array([psi]))[0]

    def centroid(self) -> np.ndarray:
        """The centroid of the centre line (by length): the S's centre for the success distance."""
        pts = self.centre_line()
        mids = (pts[1:] + pts[:-1]) / 2
        lengths = np.linalg.norm(pts[1:] - pts[:-1], axis=1)
        return (mids * lengths[:, None]).sum(0) / lengths.sum()

    def plane_to_link(self, uv: np.ndarray) -> np.ndarray:
        """Points of the S's plane in the S link's frame (origin at the centroid, ``x`` normal to the
        plane, ``z`` pointing from the S towards the gripper)."""
        psi = math.radians(self.waist_angle)
        up = np.array([math.cos(psi), math.sin(psi)])
        side = np.array([math.sin(psi), -math.cos(psi)])  # z x x, so the frame is right-handed
        rel = np.asarray(uv, dtype=np.float64) - self.centroid()
        return np.stack([np.zeros(len(rel)), rel @ side, rel @ up], axis=1)

    def link_points(self) -> np.ndarray:
        """``(n, 3)`` centre-line points in the S link's frame."""
        return self.plane_to_link(self.centre_line())


S_SHAPE: Final = SShape()

# Gripper stand-in, in the frame of the gripper link (origin on the flange face, z along the flange
# axis, x the direction the fingers close in). (centre, half extents) of each box.
FLANGE_OFFSET: Final = 0.045
"""Distance from the frame of the iiwa's link 7 to its flange face."""
GRIP_DEPTH: Final = 0.05
"""Distance from the flange face to the centre line of the S where the fingers hold it."""
_FINGER_X: Final = S_SHAPE.tube_radius + 0.0045
GRIPPER_BOXES: Final = (
    ((0.0, 0.0, 0.01), (0.04, 0.025, 0.01)),  # palm
    ((_FINGER_X, 0.0, 0.041), (0.004, 0.012, 0.021)),  # fingers
    ((-_FINGER_X, 0.0, 0.041), (0.004, 0.012, 0.021)),
)

N_JOINTS: Final = 7
LINK_GRIPPER: Final = 7
LINK_S: Final = 8
# Self-collision pairs never checked, on top of parent-child pairs: the phantom overlap of the convex
# hulls of links 5 and 7 (indices 4 and 6), and link 7, gripper and S, which are rigidly joined.
_IGNORED_SELF_PAIRS: Final = ((4, 6), (6, LINK_GRIPPER), (6, LINK_S), (LINK_GRIPPER, LINK_S))

GEOMETRY_VERSION: Final = 1


def geometry_fingerprint() -> dict[str, Any]:
    """What the starts data depends on; the starts file stores it and the env checks it on load."""
    return {
        "version": GEOMETRY_VERSION,
        "o_centre": list(O_CENTRE),
        "o_opening": O_OPENING,
        "o_tube_radius": O_TUBE_RADIUS,
        "o_corner_radius": O_CORNER_RADIUS,
        "o_segments_per_corner": O_SEGMENTS_PER_CORNER,
        "o_post_radius": O_POST_RADIUS,
        "table": {"centre": list(TABLE_CENTRE), "half_extents": list(TABLE_HALF_EXTENTS)},
        "s_shape": {k: getattr(S_SHAPE, k) for k in S_SHAPE.__dataclass_fields__},
        "gripper_boxes": [[list(c), list(h)] for c, h in GRIPPER_BOXES],
        "flange_offset": FLANGE_OFFSET,
        "grip_depth": GRIP_DEPTH,
    }


STARTS_FILE: Final = Path(__file__).with_name("data") / "disentangle_starts.json"


@dataclass
class DisentangleConfig:
    """Constructor keyword arguments of :class:`Disentangle`.

    ``gamma`` and ``horizon`` (``H``) enter the collision penalty of eq. (6); ``horizon`` is also the
    episode length (the paper does not give it; 100 steps leave room for the way out, which takes
    37--43 steps at the default ``max_joint_step``). ``max_joint_step`` (rad) is the move of a
    joint for an action of 1; ``check_spacing`` (m) the most any point of robot, gripper or S moves
    between two collision checks; ``starts_file`` a starts file other than the packaged one;
    ``render_width`` and ``render_height`` the size of ``render()`` images.

    ``action_cost`` weighs eq. (6)'s action penalty ``-||a||_2``, with ``a`` the paper's action, the joint
    deltas, in radians: the reward is ``-action_cost * max_joint_step * ||a||_2`` for an action ``a`` in
    ``[-1, 1]^7``. The paper gives neither unit nor weight ("a small action penalty ... to encourage
    smaller steps"); its own table bounds them. Its training returns at ~90 % success are positive (SAC
    0.44 at 90.5 %, ASAC100 ``H_A = 1`` 0.70 at 94.9 %), so with failures between -2 and -5 a successful
    episode returns 0.70-1.0 there (SAC's row) and 0.85-1.0 (ASAC100's): its action cost is at most
    0.13-0.27 of the ``+1``. The planner's ways out here cost 1.12 rad of ``sum ||delta_q||_2`` (39-43
    steps), so ``action_cost`` must be at most ~0.12 per radian to fit both rows; the default 0.1 does
    (a way out then returns +0.59 discounted, +0.89 undiscounted). Read literally in radians
    (``action_cost = 1``) a way out returns -0.2, and in ``[-1, 1]^7`` units (``action_cost = 1 /
    max_joint_step = 50``, this env's first default) -44: below standing still's 0 in both, so that
    the optimum of the reward is never to leave (docs/results.md, *Disentangling at CPU scale*).
    """

    gamma: float = 0.99
    horizon: int = 100
    max_joint_step: float = 0.02
    success_distance: float = 0.5
    action_cost: float = 0.1
    check_spacing: float = 0.005
    starts_file: str | None = None
    render_width: int = 320
    render_height: int = 240

    def collision_penalty(self, t: int) -> float:
        """Eq. (6)'s reward for a collision at step ``t`` (0-based; past the horizon, its value at ``t = H``)."""
        return -(1.0 - self.gamma ** max(1, self.horizon - t + 1)) / (1.0 - self.gamma)

    def action_penalty(self, norm: float) -> float:
        """Eq. (6)'s reward for a step that neither collides nor succeeds, ``norm`` being ``||a||_2`` of the
        clipped action in ``[-1, 1]^7``."""
        return -self.action_cost * self.max_joint_step * norm

    def validate(self) -> list[str]:
        errors = []
        if not 0.0 < self.gamma < 1.0:
            errors.append(f"gamma: must be in (0, 1), got {self.gamma}")
        if self.horizon < 1:
            errors.append(f"horizon: must be at least 1, got {self.horizon}")
        if not 0.0 < self.max_joint_step <= 0.2:
            errors.append(f"max_joint_step: must be in (0, 0.2] rad, got {self.max_joint_step}")
        if not self.success_distance > 0.0:
            errors.append(f"success_distance: must be positive, got {self.success_distance}")
        if not (0.0 <= self.action_cost < math.inf):
            errors.append(f"action_cost: must be a finite number >= 0 (per radian), got {self.action_cost}")
        if not 0.0005 <= self.check_spacing <= 0.01:
            errors.append(f"check_spacing: must be in [0.0005, 0.01] m (the clearances are ~1 cm), "
                          f"got {self.check_spacing}")
        if self.render_width < 1 or self.render_height < 1:
            errors.append(f"render_width/render_height: must be positive, got "
                          f"{self.render_width}x{self.render_height}")
        return errors


@dataclass(frozen=True)
class Starts:
    """The start configurations of a starts file (each a tuple of 7 joint positions)."""

    train: tuple[tuple[float, ...], ...]
    test: tuple[tuple[float, ...], ...]
    raw: dict[str, Any]


def load_starts(path: str | os.PathLike[str] | None = None) -> Starts:
    """Read a starts file (plain JSON, see ``common/envs/disentangle_starts.py``)."""
    source = Path(path) if path is not None else STARTS_FILE
    data = json.loads(source.read_text())
    if data.get("geometry") != geometry_fingerprint():
        raise ValueError(f"{source} was made for another geometry; regenerate it with "
                         "python -m common.envs.disentangle_starts --regenerate")

    def joints(group: str) -> tuple[tuple[float, ...], ...]:
        out = tuple(tuple(float(v) for v in s["q"]) for s in data[group])
        if not out or any(len(q) != N_JOINTS for q in out):
            raise ValueError(f"{source}: '{group}' must list starts of {N_JOINTS} joint positions")
        return out
    return Starts(train=joints("train"), test=joints("test"), raw=data)


# ---- the environment -------------------------------------------------------------------------------


class Disentangle(gym.Env):
    """The object-disentangling task of the paper; see the module docstring for its definition.

    ``Disentangle(render_mode=None, **kwargs)`` with the fields of :class:`DisentangleConfig` as
    keyword arguments; an unknown key or a bad value raises :class:`common.config.ConfigError`.
    Each instance owns its own pybullet physics client (DIRECT, headless); :meth:`close` ends it.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012
    observation_space: spaces.Box
    action_space: spaces.Box

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        self.config = parse(DisentangleConfig, kwargs, source="Disentangle kwargs")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError([f"render_mode: must be one of {self.metadata['render_modes']} or None, "
                               f"got {render_mode!r}"], "Disentangle kwargs")
        self.render_mode = render_mode
        self.horizon = int(self.config.horizon)
        self._starts: Starts | None = None
        self._client = -1
        self._client = p.connect(p.DIRECT)
        try:
            self._build_world()
        except BaseException:
            self.close()
            raise
        self.observation_space = spaces.Box(
            low=self.lower.astype(np.float32), high=self.upper.astype(np.float32), dtype=np.float32
        )
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(N_JOINTS,), dtype=np.float32)
        self._step_scale = float(self.config.max_joint_step)
        self._spacing = float(self.config.check_spacing)
        self._success_distance = float(self.config.success_distance)
        self._o_centre = np.array(O_CENTRE)
        self._q = np.zeros(N_JOINTS)
        self._t = 0
        self._placed = False
        self.pybullet_seconds = 0.0
        self.collision_checks = 0

    # ---- building the world ---------------------------------------------------------------------------

    def _build_world(self) -> None:
        cid = self._client
        with tempfile.TemporaryDirectory(prefix="arl-disentangle-") as tmp:
            robot_urdf = Path(tmp) / "robot.urdf"
            robot_urdf.write_text(robot_urdf_text())
            world_urdf = Path(tmp) / "o_ring.urdf"
            world_urdf.write_text(o_ring_urdf_text())
            table_urdf = Path(tmp) / "table.urdf"
            table_urdf.write_text(table_urdf_text())
            flags = p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
            self.robot = p.loadURDF(str(robot_urdf), (0, 0, 0), useFixedBase=True, flags=flags,
                                    physicsClientId=cid)
            self.o_body = p.loadURDF(str(world_urdf), useFixedBase=True, physicsClientId=cid)
            self.table = p.loadURDF(str(table_urdf), useFixedBase=True, physicsClientId=cid)
        for a, b in _IGNORED_SELF_PAIRS:
            p.setCollisionFilterPair(self.robot, self.robot, a, b, 0, physicsClientId=cid)
        infos = [p.getJointInfo(self.robot, j, physicsClientId=cid) for j in range(N_JOINTS)]
        self.lower = np.array([i[8] for i in infos])
        self.upper = np.array([i[9] for i in infos])
        self._joint_indices = list(range(N_JOINTS))
        self._arm_links = list(range(N_JOINTS))
        # Gripper and S are rigid on link 7 (index 6): keep, in its frame, the S's centre and the points
        # whose motion bounds the check spacing (the S's centre line, radius 7 mm; the corners of the
        # gripper's bounding box). The joint origins 2..7 stand in for the arm's links (radius 0.08 m).
        turn = np.diag([1.0, -1.0, -1.0])  # the S frame is the gripper frame turned by pi about x
        s_origin = np.asarray(s_in_gripper()[0]) + np.array([0.0, 0.0, FLANGE_OFFSET])
        self._s_centre_local = s_origin
        lo = np.min([np.subtract(c, h) for c, h in GRIPPER_BOXES], axis=0)
        hi = np.max([np.add(c, h) for c, h in GRIPPER_BOXES], axis=0)
        box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self._hand_points = np.concatenate([S_SHAPE.link_points() @ turn.T + s_origin,
                                            box + np.array([0.0, 0.0, FLANGE_OFFSET])])
        n_hand = len(self._hand_points)
        self._point_radii = np.concatenate([np.full(len(S_SHAPE.link_points()), S_SHAPE.tube_radius),
                                            np.zeros(len(box)), np.full(N_JOINTS - 1, 0.08)])
        # lever of joint i: over the hand points and the origins of the joints after i
        self._lever_mask = np.ones((N_JOINTS, n_hand + N_JOINTS - 1))
        for i in range(N_JOINTS):
            self._lever_mask[i, n_hand:n_hand + i] = 0.0
        self._levers: list[float] = [1.0] * N_JOINTS
        self._s_centre = np.zeros(3)

    # ---- the start API (common/envs/starts.py) ----------------------------------------------------------

    @property
    def starts(self) -> Starts:
        """The train and test starts (read from the starts file when first needed)."""
        if self._starts is None:
            self._starts = load_starts(self.config.starts_file)
        return self._starts

    def eval_starts(self) -> list[np.ndarray]:
        """The 4 test starts (joint positions)."""
        return [np.array(q) for q in self.starts.test]

    def train_starts(self) -> list[np.ndarray]:
        """The 4 training starts (joint positions)."""
        return [np.array(q) for q in self.starts.train]

    def train_escapes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The planner's escape of each training start, as (start joint positions, actions ``(n, 7)``): the
        demonstrations of ``protagonist.demonstrations: {source: escapes}``. Only the training starts': the
        test starts' escapes are never handed out (demonstrations from them would leak the test set)."""
        return [(np.array(s["q"], dtype=np.float64), np.asarray(s["escape"]["actions"], dtype=np.float64))
                for s in self.starts.raw["train"]]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        start = start_from_options(options)
        info: dict[str, Any] = {}
        if isinstance(start, str):
            if start == TRAIN:
                k = int(self.np_random.integers(len(self.starts.train)))
                q = np.array(self.starts.train[k])
                info["start"] = f"train/{k}"
            elif start == EVAL:
                k = int(self.np_random.integers(len(self.starts.test)))
                q = np.array(self.starts.test[k])
                info["start"] = f"test/{k}"
            elif start == CURRENT:
                if not self._placed:
                    raise RuntimeError("reset(options={'start': 'current'}) before any other reset")
                q = self._q
                info["start"] = CURRENT
            else:
                raise ValueError(f"unknown start {start!r}: expected one of {NAMED_STARTS} or 7 joint positions")
        else:
            q = self.check_start(start)
            info["start"] = "explicit"
        if q is not self._q:
            self._set_configuration(q)
        self._t = 0
        self._placed = True
        info["distance"] = self._distance()
        return self._q.astype(np.float32), info

    def check_start(self, start: Any) -> np.ndarray:
        """``start`` as 7 joint positions the robot may start at, or ValueError saying why not."""
        try:
            q = np.asarray(start, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"unknown start {start!r}: expected one of {NAMED_STARTS} or 7 joint positions") from exc
        if q.shape != (N_JOINTS,):
            raise ValueError(f"unknown start {start!r}: expected one of {NAMED_STARTS} or 7 joint positions")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"start {q.tolist()} is not finite")
        outside = np.flatnonzero((q < self.lower) | (q > self.upper))
        if outside.size:
            raise ValueError(f"start {q.tolist()} is outside the limits of joint(s) {(outside + 1).tolist()}")
        if self.in_collision(q):
            raise ValueError(f"start {q.tolist()} is in collision")
        return q.copy()

    # ---- dynamics -------------------------------------------------------------------------------------

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._placed:
            raise RuntimeError("step() before reset()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (N_JOINTS,):
            raise ValueError(f"action must be {N_JOINTS} numbers, got {action!r}")
        a = np.minimum(np.maximum(a, -1.0), 1.0)  # (minimum/maximum are faster than clip; NaN stays NaN)
        norm2 = float(a @ a)
        if norm2 != norm2:
            raise ValueError(f"action must not be NaN, got {action!r}")
        q0 = self._q
        q1 = np.minimum(np.maximum(q0 + a * self._step_scale, self.lower), self.upper)
        collided, q, checks = self._move(q0, q1)
        self._q = q
        t = self._t
        self._t = t + 1
        distance = self._distance()
        success = False
        if collided:
            # (past the horizon, stepping on without a reset, the exponent would reach 0 and the
            # penalty vanish: it stays at its value for t = H instead)
            reward = self.config.collision_penalty(t)
        elif distance >= self._success_distance:
            reward = 1.0
            success = True
        else:
            reward = self.config.action_penalty(math.sqrt(norm2))
        terminated = collided or success
        truncated = (not terminated) and self._t >= self.horizon
        info = {"success": success, "collision": collided, "distance": distance, "t": t, "checks": checks}
        return q.astype(np.float32), float(reward), terminated, truncated, info

    def _move(self, q0: np.ndarray, q1: np.ndarray) -> tuple[bool, np.ndarray, int]:
        """Move from ``q0`` (collision-free, the current configuration) towards ``q1`` along a straight
        line in joint space; returns (collided, configuration reached, number of checks)."""
        start = q0.tolist()
        end = q1.tolist()
        delta = [b - a for a, b in zip(start, end, strict=True)]
        travel = sum(abs(d) * lever for d, lever in zip(delta, self._levers, strict=True))
        n = max(1, math.ceil(travel / self._spacing))
        for k in range(1, n + 1):
            if k == n:
                qk = end
            else:
                s = k / n
                qk = [a + s * d for a, d in zip(start, delta, strict=True)]
            if self._collides(qk):
                s = (k - 1) / n
                free = q0 if k == 1 else np.array([a + s * d for a, d in zip(start, delta, strict=True)])
                self._set_configuration(free)
                return True, free, k
        self._update_kinematics()
        return False, q1.copy(), n

    def _collides(self, q: list[float]) -> bool:
        """Put the robot at ``q`` and tell whether anything penetrates (distance < 0)."""
        cid = self._client
        t0 = time.perf_counter()
        p.resetJointStatesMultiDof(self.robot, self._joint_indices, [[v] for v in q], physicsClientId=cid)
        p.performCollisionDetection(physicsClientId=cid)
        contacts = p.getContactPoints(bodyA=self.robot, physicsClientId=cid)
        self.pybullet_seconds += time.perf_counter() - t0
        self.collision_checks += 1
        return any(c[8] < 0.0 for c in contacts)

    def _set_configuration(self, q: np.ndarray) -> None:
        t0 = time.perf_counter()
        p.resetJointStatesMultiDof(self.robot, self._joint_indices, [[v] for v in q.tolist()],
                                   physicsClientId=self._client)
        self.pybullet_seconds += time.perf_counter() - t0
        self._q = np.array(q, dtype=np.float64)
        self._update_kinematics()

    def _update_kinematics(self) -> None:
        """Cache, for the robot's current joints, the S's centre and each joint's lever arm: the largest
        distance from the joint's origin to a point of gripper or S or of a later link, which bounds how
        far any point moves per radian of that joint."""
        t0 = time.perf_counter()
        states = p.getLinkStates(self.robot, self._arm_links, computeForwardKinematics=1,
                                 physicsClientId=self._client)
        rot = np.array(p.getMatrixFromQuaternion(states[6][5])).reshape(3, 3)
        self.pybullet_seconds += time.perf_counter() - t0
        origins = np.array([s[4] for s in states])
        points = np.concatenate([self._hand_points @ rot.T + origins[6], origins[1:]])
        gaps = np.sqrt(((points[None, :, :] - origins[:, None, :]) ** 2).sum(axis=2)) + self._point_radii
        self._levers = (gaps * self._lever_mask).max(axis=1).tolist()
        self._s_centre = rot @ self._s_centre_local + origins[6]

    def _distance(self) -> float:
        d = self._s_centre - self._o_centre
        return math.sqrt(float(d @ d))

    # ---- queries (used by the starts script, tests and benchmarks) ------------------------------------

    @property
    def configuration(self) -> np.ndarray:
        """The current joint positions (float64)."""
        return self._q.copy()

    @property
    def elapsed_steps(self) -> int:
        """Steps since the last reset (the ``t`` of the next step)."""
        return self._t

    def in_collision(self, q: Sequence[float] | np.ndarray) -> bool:
        """Whether configuration ``q`` collides (the env's state does not change)."""
        collided = self._collides([float(v) for v in q])
        self._restore_joints()
        return collided

    def link_pose(self, q: Sequence[float] | np.ndarray, link: int) -> tuple[np.ndarray, np.ndarray]:
        """World position and quaternion (x, y, z, w) of a link's frame at ``q`` (the env's state does
        not change)."""
        cid = self._client
        p.resetJointStatesMultiDof(self.robot, self._joint_indices, [[float(v)] for v in q], physicsClientId=cid)
        state = p.getLinkState(self.robot, link, computeForwardKinematics=1, physicsClientId=cid)
        self._restore_joints()
        return np.array(state[4]), np.array(state[5])

    def _restore_joints(self) -> None:
        if self._placed:
            p.resetJointStatesMultiDof(self.robot, self._joint_indices, [[v] for v in self._q.tolist()],
                                       physicsClientId=self._client)

    def s_centre(self) -> np.ndarray:
        """The S's centre in the world at the current configuration."""
        return self._s_centre.copy()

    def reset_counters(self) -> None:
        self.pybullet_seconds = 0.0
        self.collision_checks = 0

    @property
    def client(self) -> int:
        """The pybullet physics client of this env (for tools that inspect the scene)."""
        return self._client

    # ---- rendering and closing ------------------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self.camera_image()

    def camera_image(self, width: int | None = None, height: int | None = None,
                     eye: Sequence[float] = (1.25, -0.75, 0.85),
                     target: Sequence[float] = (0.45, 0.0, 0.4)) -> np.ndarray:
        """An RGB image of the scene from ``eye`` towards ``target`` (pybullet's tiny renderer)."""
        w = int(width or self.config.render_width)
        h = int(height or self.config.render_height)
        cid = self._client
        view = p.computeViewMatrix(list(eye), list(target), [0, 0, 1], physicsClientId=cid)
        proj = p.computeProjectionMatrixFOV(45.0, w / h, 0.05, 5.0, physicsClientId=cid)
        _, _, rgba, _, _ = p.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER,
                                            shadow=1, lightDirection=[0.4, -0.8, 1.5], physicsClientId=cid)
        return np.reshape(np.asarray(rgba, dtype=np.uint8), (h, w, 4))[:, :, :3].copy()

    def close(self) -> None:
        if self._client >= 0:
            with contextlib.suppress(p.error):  # already gone
                p.disconnect(physicsClientId=self._client)
            self._client = -1
        super().close()


# ---- URDF text ----------------------------------------------------------------------------------------


def _unit(angles: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


def quat_matrix(quat: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def capsule_segments(points: np.ndarray, closed: bool = False) -> list[tuple[np.ndarray, np.ndarray]]:
    """Consecutive point pairs of a polyline (and the closing pair if ``closed``)."""
    pts = np.asarray(points, dtype=np.float64)
    pairs = list(itertools.pairwise(pts))
    if closed:
        pairs.append((pts[-1], pts[0]))
    return pairs


def o_centre_line() -> np.ndarray:
    """``(n, 3)`` world points of the O's centre line (a closed polyline in the plane ``y = 0``)."""
    a, rho = O_HALF, O_CORNER_RADIUS
    cx, cy, cz = O_CENTRE
    pts = []
    for k, (sx, sz) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        corner = np.array([sx * (a - rho), sz * (a - rho)])
        for ang in np.linspace(k * math.pi / 2, (k + 1) * math.pi / 2, O_SEGMENTS_PER_CORNER + 1):
            pts.append(corner + rho * np.array([math.cos(ang), math.sin(ang)]))
    return np.array([[cx + u, cy, cz + v] for u, v in pts])


def clear_distance() -> float:
    """The centre distance (``info["distance"]``, S centroid to O centre) beyond which S and O cannot touch:
    the S's farthest surface point from its centroid plus the O's from its centre (0.202 m). An episode
    whose S got farther than this has disentangled the two, whether or not it went on to the 0.5 m of a
    success."""
    s = S_SHAPE.centre_line()
    o = o_centre_line()
    return float(np.linalg.norm(s - S_SHAPE.centroid(), axis=1).max() + S_SHAPE.tube_radius
                 + np.linalg.norm(o - np.array(O_CENTRE), axis=1).max() + O_TUBE_RADIUS)


def _capsule_xml(a: np.ndarray, b: np.ndarray, radius: float, kind: str, material: str = "") -> str:
    d = b - a
    length = float(np.linalg.norm(d))
    mid = (a + b) / 2
    pitch = math.acos(max(-1.0, min(1.0, d[2] / length)))
    yaw = math.atan2(d[1], d[0])
    origin = f'<origin xyz="{mid[0]:.6f} {mid[1]:.6f} {mid[2]:.6f}" rpy="0 {pitch:.6f} {yaw:.6f}"/>'
    geometry = f'<geometry><capsule radius="{radius}" length="{length:.6f}"/></geometry>'
    return f"<{kind}>{origin}{geometry}{material}</{kind}>"


def _box_xml(centre: Sequence[float], half: Sequence[float], kind: str, material: str = "") -> str:
    size = " ".join(f"{2 * h:.6f}" for h in half)
    origin = '<origin xyz="{:.6f} {:.6f} {:.6f}"/>'.format(*centre)
    return f'<{kind}>{origin}<geometry><box size="{size}"/></geometry>{material}</{kind}>'


def _lines(parts: Sequence[str]) -> str:
    # pybullet's URDF reader fails on very long lines (XML_ERROR_PARSING_ATTRIBUTE): one element a line.
    return "\n".join(parts)


def _material(name: str, rgba: str) -> str:
    return f'<material name="{name}"><color rgba="{rgba}"/></material>'


_INERTIAL = ('<inertial><mass value="{m}"/>'
             '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>')


def s_link_xml(name: str = "s_shape") -> str:
    """The S link: its capsules (collision and visual) in the S link frame."""
    parts = []
    r = S_SHAPE.tube_radius
    mat = _material("s_red", "0.85 0.2 0.15 1")
    for a, b in capsule_segments(S_SHAPE.link_points()):
        parts.append(_capsule_xml(a, b, r, "collision"))
        parts.append(_capsule_xml(a, b, r, "visual", mat))
    return f'<link name="{name}">{_INERTIAL.format(m=0.05)}\n{_lines(parts)}\n</link>\n'


def gripper_link_xml(name: str = "gripper") -> str:
    mat = _material("gripper_grey", "0.3 0.3 0.32 1")
    parts = []
    for c, h in GRIPPER_BOXES:
        parts.append(_box_xml(c, h, "collision"))
        parts.append(_box_xml(c, h, "visual", mat))
    return f'<link name="{name}">{_INERTIAL.format(m=0.3)}\n{_lines(parts)}\n</link>\n'


def s_in_gripper() -> tuple[tuple[float, float, float], str]:
    """Origin (xyz) and rpy of the S link in the gripper frame: the S's grip point sits on the gripper's
    axis at ``GRIP_DEPTH``, the S's plane contains the gripper's axis, the S's ``z`` points back at
    the flange (so the S frame is the gripper frame turned by pi about ``x``)."""
    grip = S_SHAPE.plane_to_link(S_SHAPE.grip_point()[None])[0]
    # Turning by pi about x maps (0, y, z) to (0, -y, -z); the grip point must land on (0, 0, depth).
    origin = (0.0, float(grip[1]), GRIP_DEPTH + float(grip[2]))
    return origin, f"{math.pi:.9f} 0 0"


def held_object_urdf_text() -> str:
    """Gripper and S as one free body (frame: the gripper's), for tests that move them rigidly."""
    s_origin, _ = s_in_gripper()
    turn = np.diag([1.0, -1.0, -1.0])  # pi about x
    points = S_SHAPE.link_points() @ turn.T + np.asarray(s_origin)
    r = S_SHAPE.tube_radius
    parts = [_capsule_xml(a, b, r, "collision") for a, b in capsule_segments(points)]
    parts += [_box_xml(c, h, "collision") for c, h in GRIPPER_BOXES]
    return (f'<?xml version="1.0"?>\n<robot name="held"><link name="held">{_INERTIAL.format(m=0)}\n'
            f'{_lines(parts)}\n</link></robot>\n')


def robot_urdf_text() -> str:
    """The iiwa of ``pybullet_data`` (meshes by absolute path) with the gripper and S fixed to link 7."""
    data = Path(pybullet_data.getDataPath()) / "kuka_iiwa"
    text = (data / "model.urdf").read_text()
    text = text.replace('filename="meshes/', f'filename="{data.as_posix()}/meshes/')
    (sx, sy, sz), s_rpy = s_in_gripper()
    extra = (
        gripper_link_xml()
        + '<joint name="gripper_joint" type="fixed">\n<parent link="lbr_iiwa_link_7"/><child link="gripper"/>'
        f'<origin xyz="0 0 {FLANGE_OFFSET}" rpy="0 0 0"/></joint>\n'
        + s_link_xml()
        + '<joint name="s_joint" type="fixed"><parent link="gripper"/><child link="s_shape"/>'
        f'<origin xyz="{sx:.9f} {sy:.9f} {sz:.9f}" rpy="{s_rpy}"/></joint>\n'
    )
    end = text.rindex("</robot>")
    return text[:end] + extra + text[end:]


def o_ring_urdf_text() -> str:
    """The O (capsules around its centre line) and its post, one static link in world coordinates."""
    mat = _material("o_blue", "0.15 0.35 0.85 1")
    parts = []
    for a, b in capsule_segments(o_centre_line(), closed=True):
        parts.append(_capsule_xml(a, b, O_TUBE_RADIUS, "collision"))
        parts.append(_capsule_xml(a, b, O_TUBE_RADIUS, "visual", mat))
    cx, cy, cz = O_CENTRE
    post = (np.array([cx, cy, TABLE_TOP_Z]), np.array([cx, cy, cz - O_HALF]))
    parts.append(_capsule_xml(*post, O_POST_RADIUS, "collision"))
    parts.append(_capsule_xml(*post, O_POST_RADIUS, "visual", _material("post_grey", "0.5 0.5 0.55 1")))
    return (f'<?xml version="1.0"?>\n<robot name="o_ring"><link name="o_ring">{_INERTIAL.format(m=0)}\n'
            f'{_lines(parts)}\n</link></robot>\n')


def table_urdf_text() -> str:
    mat = _material("table_wood", "0.75 0.65 0.5 1")
    box = _box_xml(TABLE_CENTRE, TABLE_HALF_EXTENTS, "collision") + _box_xml(
        TABLE_CENTRE, TABLE_HALF_EXTENTS, "visual", mat)
    return f'<?xml version="1.0"?><robot name="table"><link name="table">{_INERTIAL.format(m=0)}{box}</link></robot>'
