"""arl/ContinuousMaze-v0: layout, exact collisions, rewards, starts, config errors, rendering."""

from __future__ import annotations

import math
import struct
import warnings
import zlib
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from common.config import ConfigError
from common.envs import MAZE_ID, starts
from common.envs.factory import EnvConfig, make_env
from common.envs.maze import DEFAULT_LAYOUT, ContinuousMaze
from common.envs.render import encode_png, write_png

M = 0.1  # the default clearance

# An open room with one pillar at (2, 2), for moves that a 1-wide corridor does not allow.
ROOM = (
    "########",
    "#......#",
    "#.#....#",
    "#...S..#",
    "#......#",
    "#.....G#",
    "########",
)


# ---- independent helpers (not the env's code) ------------------------------------------------------


def bfs(rows, moves):
    """Steps to the goal from every free cell of ``rows`` reachable by ``moves``."""
    goal = next((r, c) for r, row in enumerate(rows) for c, ch in enumerate(row) if ch == "G")
    dist = {goal: 0}
    queue = deque([goal])
    while queue:
        r, c = queue.popleft()
        for dr, dc in moves:
            n = (r + dr, c + dc)
            if rows[n[0]][n[1]] != "#" and n not in dist:
                dist[n] = dist[(r, c)] + 1
                queue.append(n)
    return dist


FOUR = [(0, 1), (1, 0), (0, -1), (-1, 0)]
KING = [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if a or b]


def free_cells(rows):
    return [(r, c) for r, row in enumerate(rows) for c, ch in enumerate(row) if ch != "#"]


def wall_boxes(rows, margin):
    """(W, 4) array of wall cells inflated by ``margin``: x0, y0, x1, y1."""
    return np.array(
        [(c - margin, r - margin, c + 1 + margin, r + 1 + margin)
         for r, row in enumerate(rows) for c, ch in enumerate(row) if ch == "#"],
        dtype=np.float64,
    )


def segments_entering(p, q, boxes):
    """For each segment p[i] -> q[i], whether it enters the interior of any box (separating axes)."""
    p = np.asarray(p, dtype=np.float64)[:, None, :]
    q = np.asarray(q, dtype=np.float64)[:, None, :]
    lo, hi = boxes[None, :, :2], boxes[None, :, 2:]
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    mid = (p + q) / 2 - centre
    d = (q - p) / 2
    overlap = np.all(np.abs(mid) < half + np.abs(d), axis=-1)
    cross = np.abs(mid[..., 0] * d[..., 1] - mid[..., 1] * d[..., 0])
    reach = half[..., 0] * np.abs(d[..., 1]) + half[..., 1] * np.abs(d[..., 0])
    degenerate = np.all(d == 0, axis=-1)
    return np.any(overlap & ((cross < reach) | degenerate), axis=1)


def decode_png(data: bytes) -> np.ndarray:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    assert header is not None
    width, height, depth, colour, *_ = header
    assert depth == 8
    channels = {2: 3, 6: 4}[colour]
    raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(height, 1 + width * channels)
    assert np.all(raw[:, 0] == 0)
    return raw[:, 1:].reshape(height, width, channels)


def at(env, x, y):
    env.reset(options={"start": (x, y)})
    return env


# ---- the default layout -------------------------------------------------------------------------------


def test_default_layout_is_a_maze_solvable_within_the_horizon():
    rows = DEFAULT_LAYOUT
    print("\n" + "\n".join(rows))
    env = ContinuousMaze()
    dist4, king = bfs(rows, FOUR), bfs(rows, KING)
    free = free_cells(rows)
    assert 10 <= len(rows) <= 15 and 10 <= len(rows[0]) <= 15
    assert set(dist4) == set(free)  # every free cell reaches the goal
    assert env.layout.path_steps == dist4 and env.layout.min_steps == king
    # From anywhere: at most one step to the cell's centre, then unit moves along the path.
    assert max(dist4.values()) + 1 <= env.horizon == 100
    # The farthest cells need at least half the horizon whatever the policy: a step of at most one cell
    # per axis changes the row and the column by at most one each, so king moves bound it from below.
    assert max(king.values()) >= 50
    assert king[env.layout.farthest_cell] >= 50
    dead_ends = [cell for cell in free
                 if sum(rows[cell[0] + dr][cell[1] + dc] != "#" for dr, dc in FOUR) == 1]
    assert len(dead_ends) >= 5  # a real maze, not a corridor
    assert dist4[env.layout.reset] <= 5  # the reset cell is near the goal


def _path_actions(rows, cell):
    dist = bfs(rows, FOUR)
    actions = []
    while dist[cell] > 0:
        nxt = next((cell[0] + dr, cell[1] + dc) for dr, dc in FOUR
                   if dist.get((cell[0] + dr, cell[1] + dc)) == dist[cell] - 1)
        actions.append((float(nxt[1] - cell[1]), float(nxt[0] - cell[0])))
        cell = nxt
    return actions


@pytest.mark.parametrize("offset", [(0.5, 0.5), (M, M), (1 - M, M), (M, 1 - M), (1 - M, 1 - M), (0.33, 0.71)])
def test_farthest_cell_reaches_the_goal_at_full_speed(offset):
    env = ContinuousMaze()
    far = env.layout.farthest_cell
    actions = _path_actions(DEFAULT_LAYOUT, far)
    at(env, far[1] + offset[0], far[0] + offset[1])
    for i, action in enumerate(actions):
        _, reward, terminated, truncated, info = env.step(np.array(action, dtype=np.float32))
        assert not truncated
        assert terminated == info["success"] == (i == len(actions) - 1), (i, env.position)
    assert reward == 1.0
    assert len(actions) == env.layout.path_steps[far] <= env.horizon


def test_from_the_edge_of_a_cell_one_step_to_the_centre_then_the_path():
    env = ContinuousMaze()
    far = env.layout.farthest_cell
    assert DEFAULT_LAYOUT[far[0]][far[1] + 1] != "#"
    x, y = far[1] + 0.99, far[0] + 0.5  # near the open side, outside the cell's shrunk square
    at(env, x, y)
    cx, cy = env.cell_centre(far)
    env.step((cx - x, cy - y))
    assert env.position == pytest.approx((cx, cy))
    steps = 1
    for action in _path_actions(DEFAULT_LAYOUT, far):
        _, _, terminated, truncated, _ = env.step(action)
        steps += 1
        assert not truncated
    assert terminated and steps == env.layout.path_steps[far] + 1 <= env.horizon


# ---- exact collisions ---------------------------------------------------------------------------------


def _check_moves(rows, env, before, after, actions):
    """No move enters a wall (even its clearance, up to rounding), and each is the capped action or
    the capped action with the offending components dropped."""
    before, after = np.array(before), np.array(after)
    inside = segments_entering(before, after, wall_boxes(rows, M - 1e-8))
    assert not inside.any(), (before[inside][:3], after[inside][:3])
    cells_before = np.floor(before).astype(int)
    cells_after = np.floor(after).astype(int)
    assert np.all(np.abs(cells_after - cells_before) <= 1)
    for r, c in {(int(row), int(col)) for col, row in cells_after}:
        assert rows[r][c] != "#"
    a = np.clip(np.array(actions, dtype=np.float64), -1, 1)
    norm = np.linalg.norm(a, axis=1, keepdims=True)
    a = np.where(norm > 1, a / np.maximum(norm, 1e-12), a)
    moved = after - before
    ok_x = np.isclose(moved[:, 0], a[:, 0], atol=1e-12) | (moved[:, 0] == 0)
    ok_y = np.isclose(moved[:, 1], a[:, 1], atol=1e-12) | (moved[:, 1] == 0)
    assert np.all(ok_x & ok_y)


@pytest.mark.parametrize("rows", [DEFAULT_LAYOUT, ROOM], ids=["default", "room"])
def test_full_speed_in_every_direction_from_every_cell_never_enters_a_wall(rows):
    env = ContinuousMaze(layout=list(rows))
    angles = np.deg2rad(np.arange(360))
    directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    offsets = [(0.5, 0.5), (M, M), (1 - M, M), (M, 1 - M), (1 - M, 1 - M)]
    before, after, actions = [], [], []
    for r, c in env.layout.start_cells:
        for k, (u, v) in enumerate(offsets):
            start = (c + u, r + v)
            for a in directions if k == 0 else directions[::4]:
                env.reset(options={"start": start})
                env.step(a)
                before.append(start)
                after.append(env.position)
                actions.append(a)
    _check_moves(rows, env, before, after, actions)
    # In the maze, most of these moves hit something; the check above is not vacuous.
    assert sum(b != a for b, a in zip(before, after, strict=True)) > len(before) // 4


@pytest.mark.parametrize("rows", [DEFAULT_LAYOUT, ROOM], ids=["default", "room"])
def test_random_walks_at_all_speeds_never_enter_a_wall(rows):
    env = ContinuousMaze(layout=list(rows), horizon=10**9)
    rng = np.random.default_rng(0)
    n = 20_000
    angles = rng.uniform(0, 2 * np.pi, n)
    speeds = rng.choice([1.0, 1.0, 0.5, 0.1, 0.02, 1e-9], n) * rng.uniform(0.9, 1.0, n)
    actions = np.stack([np.cos(angles), np.sin(angles)], axis=1) * speeds[:, None]
    actions[::7] = np.round(actions[::7])  # exact axis and diagonal moves, at walls and corners
    actions[::11] *= 3.0  # beyond the box: clipped
    env.reset(seed=1, options={"start": "eval"})
    before, after = [], []
    for a in actions:
        before.append(env.position)
        env.step(a)
        after.append(env.position)
        if len(before) % 2000 == 0:  # hop about the maze: every cell gets visited
            env.reset(options={"start": "eval"})
    _check_moves(rows, env, before, after, actions)


def test_sliding_along_a_wall_drops_only_the_colliding_component():
    env = at(ContinuousMaze(), 5.5, 13.5)  # the bottom corridor, wall below
    env.step((0.6, 0.8))
    assert env.position == pytest.approx((6.1, 13.5))
    env.step((-0.6, -0.8))  # the wall above too: the corridor is one cell wide
    assert env.position == pytest.approx((5.5, 13.5))


def test_a_move_into_a_wall_drops_that_component_entirely():
    env = at(ContinuousMaze(), 5.5, 13.5)
    env.step((0.0, 1.0))  # full speed at the wall below: no move at all along y
    assert env.position == (5.5, 13.5)
    env.step((0.0, 0.45))  # would end 0.05 inside the clearance
    assert env.position == (5.5, 13.5)
    env.step((0.0, 0.3))  # stays clear of the wall: allowed
    assert env.position == pytest.approx((5.5, 13.8))
    env.step((1.0, 0.3))
    assert env.position == pytest.approx((5.5 + 1 / math.hypot(1, 0.3), 13.8))


def test_diagonal_at_a_wall_corner_keeps_the_larger_component():
    env = ContinuousMaze(layout=list(ROOM))  # pillar at cell (2, 2), diagonal to cell (1, 1)
    at(env, 1.5, 1.5).step((0.8, 0.6))
    assert env.position == pytest.approx((2.3, 1.5))
    at(env, 1.5, 1.5).step((0.6, 0.8))
    assert env.position == pytest.approx((1.5, 2.3))
    at(env, 1.5, 1.5).step((0.3, 0.3))  # short of the corner: moves freely
    assert env.position == pytest.approx((1.8, 1.8))


def test_action_is_clipped_then_capped_at_one_cell_per_step():
    env = ContinuousMaze(layout=list(ROOM))
    at(env, 3.5, 3.5).step((1.0, 1.0))
    assert env.position == pytest.approx((3.5 + 0.5**0.5, 3.5 + 0.5**0.5))
    at(env, 3.5, 3.5).step(np.array([5.0, 0.0], dtype=np.float32))
    assert env.position == pytest.approx((4.5, 3.5))
    at(env, 3.5, 3.5).step([0.3, -0.4])  # below the cap: unchanged
    assert env.position == pytest.approx((3.8, 3.1))
    with pytest.raises(ValueError, match="finite"):
        env.step((np.nan, 0.0))
    with pytest.raises(ValueError, match="2 numbers"):
        env.step((0.1, 0.2, 0.3))
    with pytest.raises(RuntimeError, match="before reset"):
        ContinuousMaze().step((0.0, 0.0))


# ---- reward and episode -------------------------------------------------------------------------------


def test_move_penalty_grows_with_the_action():
    env = ContinuousMaze(layout=list(ROOM))
    rewards = []
    for a in [(0, 0), (0.3, 0), (0, -0.6), (0.6, 0.8), (1, 1)]:
        _, reward, terminated, truncated, info = at(env, 3.5, 3.5).step(a)
        assert not (terminated or truncated or info["success"])
        rewards.append(reward)
    assert rewards[0] == pytest.approx(-0.04)
    assert rewards[3] == pytest.approx(-0.05) == rewards[4]  # both full speed
    assert rewards[0] > rewards[1] > rewards[2] > rewards[3]
    # The penalty is for the commanded move: a blocked move costs what a free one does.
    _, blocked, *_ = at(env, 1.5, 1.5).step((-1, 0))
    assert env.position == (1.5, 1.5) and blocked == pytest.approx(-0.05)


def test_reaching_the_goal_terminates_with_the_goal_reward():
    env = ContinuousMaze(layout=list(ROOM), goal_reward=2.5)
    env.reset(options={"start": (5.5, 5.5)})
    _, reward, terminated, truncated, info = env.step((0.5, 0.0))
    assert env.position == (6.0, 5.5)  # on the goal cell's edge: inside it
    assert (reward, terminated, truncated, info["success"]) == (2.5, True, False, True)


def test_default_goal_reward_and_no_success_elsewhere():
    env = ContinuousMaze()
    at(env, 3.5, 1.5)  # (1, 3), two cells right of the goal (1, 1)
    _, reward, terminated, _, info = env.step((-1, 0))
    assert (reward, terminated, info["success"]) == (pytest.approx(-0.05), False, False)
    _, reward, terminated, _, info = env.step((-1, 0))
    assert (reward, terminated, info["success"]) == (1.0, True, True)


def test_truncation_at_the_horizon_and_current_restarts_the_clock():
    env = ContinuousMaze()
    assert env.horizon == 100
    env.reset(seed=0)
    for t in range(1, 61):
        obs, _, terminated, truncated, _ = env.step((0, 0))
        assert not (terminated or truncated), t
    pos = env.position
    again, _ = env.reset(options={"start": "current"})
    assert env.position == pos and np.array_equal(again, obs)
    for t in range(1, 101):
        _, _, terminated, truncated, _ = env.step((0, 0))
        assert not terminated and truncated == (t == 100), t
    # The env keeps its own clock past the end, without raising.
    assert env.step((0, 0))[3]


def test_horizon_from_config_and_current_needs_a_state():
    env = ContinuousMaze(horizon=70)
    with pytest.raises(RuntimeError, match="current"):
        env.reset(options={"start": "current"})
    env.reset()
    truncations = [env.step((0, 0))[3] for _ in range(70)]
    assert truncations == [False] * 69 + [True]


# ---- starts -------------------------------------------------------------------------------------------


def test_train_starts_are_uniform_inside_the_reset_cell():
    env = ContinuousMaze()
    r, c = env.layout.reset
    assert DEFAULT_LAYOUT[r][c] == "S"
    env.reset(seed=0)
    xs = np.array([env.reset()[0] for _ in range(2000)], dtype=np.float64)
    u, v = xs[:, 0] - c, xs[:, 1] - r
    assert np.all((u >= M) & (u <= 1 - M) & (v >= M) & (v <= 1 - M))
    assert u.min() < M + 0.01 and u.max() > 1 - M - 0.01 and v.min() < M + 0.01 and v.max() > 1 - M - 0.01
    assert abs(u.mean() - 0.5) < 0.02 and abs(v.mean() - 0.5) < 0.02
    # The default start is "train".
    assert ContinuousMaze.cell_of(env.reset(options={"start": "train"})[0]) == (r, c)


def test_eval_starts_cover_every_free_cell_uniformly():
    env = ContinuousMaze()
    env.reset(seed=0)
    n = 6000
    counts: dict[tuple[int, int], int] = {}
    for _ in range(n):
        obs, _ = env.reset(options={"start": "eval"})
        x, y = env.position
        cell = (math.floor(y), math.floor(x))
        assert M <= x - cell[1] <= 1 - M and M <= y - cell[0] <= 1 - M
        assert env.observation_space.contains(obs)
        counts[cell] = counts.get(cell, 0) + 1
    cells = set(free_cells(DEFAULT_LAYOUT)) - {env.layout.goal}
    assert set(counts) == cells
    expected = n / len(cells)
    assert all(0.5 * expected < k < 1.6 * expected for k in counts.values())


def test_seeded_resets_are_reproducible():
    env = ContinuousMaze()
    for start in ("train", "eval"):
        a = env.reset(seed=7, options={"start": start})[0]
        b = env.reset(seed=7, options={"start": start})[0]
        c = env.reset(seed=8, options={"start": start})[0]
        assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_reset_cell_key_overrides_the_map():
    env = ContinuousMaze(reset_cell=[13, 13])
    assert env.layout.reset == (13, 13)
    assert ContinuousMaze.cell_of(env.reset(seed=0)[0]) == (13, 13)


def test_explicit_starts():
    env = ContinuousMaze()
    for start in [(3.25, 7.5), [3.25, 7.5], np.array([3.25, 7.5]), np.array([3.25, 7.5], dtype=np.float32)]:
        obs, _ = env.reset(options={"start": start})
        assert obs.dtype == np.float32 and np.allclose(obs, (3.25, 7.5)) and env.position == (3.25, 7.5)
    env.reset(options={"start": (1 + M, 3.5)})  # exactly at the clearance: allowed
    bad = {
        (0.5, 0.5): "wall",  # the border
        (4.5, 1.5): "wall",
        (1.5, 1.5): "goal",
        (20.0, 3.0): "outside",
        (-1.0, 3.0): "outside",
        (1.05, 3.5): "clearance",  # cell (3, 1), 0.05 from the wall on its left
        (float("nan"), 3.5): "finite",
        (3.0, 7.5, 0.0): "unknown start",
        "nowhere": "unknown start",
    }
    for start, message in bad.items():
        with pytest.raises(ValueError, match=message):
            env.reset(options={"start": start})
    with pytest.raises(ValueError, match="only option"):
        env.reset(options={"begin": "eval"})


def test_eval_starts_are_the_centres_of_every_free_non_goal_cell():
    env = ContinuousMaze()
    centres = env.eval_starts()
    cells = [cell for cell in free_cells(DEFAULT_LAYOUT) if DEFAULT_LAYOUT[cell[0]][cell[1]] != "G"]
    assert centres == [(c + 0.5, r + 0.5) for r, c in cells]
    assert len(centres) == 96 and centres == ContinuousMaze().eval_starts()
    for start in centres:
        obs, _ = env.reset(options={"start": start})
        assert np.array_equal(obs, np.array(start, dtype=np.float32))


def test_start_api_through_gym_make_and_the_factory():
    env = gym.make(MAZE_ID, horizon=80)
    assert starts.horizon(env) == 80
    assert starts.eval_starts(env) == ContinuousMaze().eval_starts()
    obs, _ = env.reset(seed=0, options={"start": starts.eval_starts(env)[5]})
    assert np.allclose(obs, starts.eval_starts(env)[5])
    made = make_env(EnvConfig(kwargs={"layout": list(ROOM)}))
    assert len(starts.eval_starts(made)) == len(free_cells(ROOM)) - 1
    made.reset(seed=0)
    _, _, _, _, info = made.step(made.action_space.sample())
    assert info["success"] is False


# ---- config errors ------------------------------------------------------------------------------------


def _error(**kwargs) -> str:
    with pytest.raises(ConfigError) as info:
        ContinuousMaze(**kwargs)
    return str(info.value)


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({"colour": "red"}, ["colour: unknown key", "layout"]),
        ({"layout": ["#####", "#G#.#", "#S#.#", "#####"]}, ["layout:", "no path to the goal", "(1, 3)"]),
        ({"layout": ["#####", "#.S.#", "#####"]}, ["layout:", "one goal cell 'G', found 0"]),
        ({"layout": ["#####", "#GSG#", "#####"]}, ["layout:", "found 2 at (1, 1), (1, 3)"]),
        ({"layout": ["#####", "#G..#", "#####"]}, ["layout:", "reset cell 'S'", "found 0"]),
        ({"layout": ["#####", "#GSS#", "#####"]}, ["layout:", "reset cell 'S'", "found 2"]),
        ({"layout": ["#####", "#GS.##", "#####"]}, ["layout:", "row 1 has 6 cells", "equally long"]),
        ({"layout": ["#####", "#GSx#", "#####"]}, ["layout:", "row 1, column 3", "'x'"]),
        ({"layout": ["#####", "#GS..", "#####"]}, ["layout:", "border", "(1, 4)"]),
        ({"layout": []}, ["layout:", "non-empty"]),
        ({"layout": ["#G#"]}, ["layout:", "3 x 3"]),
        ({"layout": "#####\n#GS.#"}, ["layout:", "border"]),
        ({"layout": [1, 2]}, ["layout:"]),
        ({"reset_cell": [0, 0]}, ["reset_cell:", "wall"]),
        ({"reset_cell": [1, 1]}, ["reset_cell:", "goal"]),
        ({"reset_cell": [40, 1]}, ["reset_cell:", "outside"]),
        ({"horizon": 50}, ["horizon:", "at least 69"]),
        ({"horizon": 0}, ["horizon: must be at least 1"]),
        ({"horizon": "long"}, ["horizon: expected an integer"]),
        ({"clearance": 0.5}, ["clearance:"]),
        ({"clearance": 0}, ["clearance:"]),
        ({"move_penalty": -0.1}, ["move_penalty:", ">= 0"]),
        ({"goal_reward": float("inf")}, ["goal_reward:", "finite"]),
        ({"render_cell_px": 0}, ["render_cell_px:"]),
        ({"render_mode": "human"}, ["render_mode:", "rgb_array"]),
    ],
)
def test_bad_config_is_rejected_naming_the_key(kwargs, expected):
    message = _error(**kwargs)
    for part in expected:
        assert part in message, message


def test_every_config_error_is_reported_at_once():
    message = _error(colour="red", horizon="long", clearance="wide")
    assert "colour: unknown key" in message and "horizon:" in message and "clearance:" in message
    message = _error(clearance=2.0, horizon=0, move_penalty=-1.0, reset_cell=[0, 0])
    for key in ("clearance:", "horizon:", "move_penalty:", "reset_cell:"):
        assert key in message, message


def test_config_errors_reach_through_gym_make():
    with pytest.raises(ConfigError, match="layout:"):
        gym.make(MAZE_ID, layout=["#####", "#G#S#", "#####"])


def test_layout_as_one_string():
    text = "\n".join(ROOM)
    env = ContinuousMaze(layout="\n  " + text.replace("\n", "\n  ") + "\n")
    assert env.layout.rows == ROOM and env.layout.goal == (5, 6) and env.layout.reset == (3, 4)


# ---- gymnasium conformance ----------------------------------------------------------------------------


def test_check_env_passes():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings are failures too
        check_env(gym.make(MAZE_ID).unwrapped, skip_render_check=False)
        check_env(gym.make(MAZE_ID, render_mode="rgb_array").unwrapped, skip_render_check=False)
        check_env(gym.make(MAZE_ID, layout=list(ROOM)).unwrapped)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version.*")
        check_env(gym.make(MAZE_ID))


def test_spaces_and_observation_frame():
    env = ContinuousMaze()
    assert env.action_space.shape == (2,) and env.action_space.low.tolist() == [-1, -1]
    assert env.observation_space.dtype == np.float32
    assert env.observation_space.high.tolist() == [15, 15]
    obs, _ = env.reset(options={"start": (7.5, 13.5)})  # x = column 7, y = row 13
    assert DEFAULT_LAYOUT[13][7] == "." and ContinuousMaze.cell_of(obs) == (13, 7)


# ---- rendering ----------------------------------------------------------------------------------------


def test_render_shows_the_maze_and_the_agent():
    env = ContinuousMaze(render_mode="rgb_array", render_cell_px=8)
    env.reset(options={"start": (7.5, 13.5)})
    image = env.render()
    assert image is not None and image.shape == (15 * 8, 15 * 8, 3) and image.dtype == np.uint8
    assert image[13 * 8 + 4, 7 * 8 + 4].tolist() == [215, 35, 35]  # the agent
    assert image[0, 0].tolist() == [40, 40, 48]  # a wall
    gr, gc = env.layout.goal
    assert image[gr * 8 + 1, gc * 8 + 1].tolist() == [50, 170, 70]
    env.step((1, 0))
    moved = env.render()
    assert moved is not None and not np.array_equal(image, moved)
    with pytest.warns(UserWarning, match="render_mode"):
        assert ContinuousMaze().render() is None  # no render mode


def test_render_values_shades_the_cells():
    env = ContinuousMaze(render_cell_px=4)
    cells = env.layout.start_cells
    blank = env.render_values({})
    assert blank.shape == (60, 60, 3) and blank.dtype == np.uint8
    values = {cell: float(i) for i, cell in enumerate(cells)}
    shaded = env.render_values(values)
    assert not np.array_equal(blank, shaded)
    (r0, c0), (r1, c1) = cells[0], cells[-1]
    assert shaded[r0 * 4 + 2, c0 * 4 + 2].tolist() != shaded[r1 * 4 + 2, c1 * 4 + 2].tolist()
    # The same values as a list aligned with eval_starts(), or as a grid, give the same image.
    assert np.array_equal(env.render_values([values[cell] for cell in cells]), shaded)
    grid = np.full((15, 15), np.nan)
    for (r, c), v in values.items():
        grid[r, c] = v
    assert np.array_equal(env.render_values(grid), shaded)
    # vmin/vmax fix the colour scale: values all below vmin look alike.
    low = env.render_values(values, vmin=1000.0, vmax=2000.0)
    assert low[r0 * 4 + 2, c0 * 4 + 2].tolist() == low[r1 * 4 + 2, c1 * 4 + 2].tolist()
    with pytest.raises(ValueError, match="not a free cell"):
        env.render_values({(0, 0): 1.0})
    with pytest.raises(ValueError, match="expected"):
        env.render_values([1.0, 2.0])


def test_png_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(7, 5, 3), dtype=np.uint8)
    assert np.array_equal(decode_png(encode_png(rgb)), rgb)
    rgba = rng.integers(0, 256, size=(3, 4, 4), dtype=np.uint8)
    assert np.array_equal(decode_png(encode_png(rgba)), rgba)
    env = ContinuousMaze(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame is not None
    path = write_png(tmp_path / "maze.png", frame)
    assert np.array_equal(decode_png(path.read_bytes()), frame)
    with pytest.raises(ValueError, match="uint8"):
        encode_png(rgb.astype(np.float32))
