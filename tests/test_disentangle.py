"""arl/Disentangle-v0 on real pybullet: reward and termination, action limits, collision checking along
the motion, the 8 starts (collision-free, entangled, a way out), the start API, config, rendering."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env

from common.config import ConfigError
from common.envs import DISENTANGLE_ID
from common.envs.disentangle import (
    LINK_GRIPPER,
    LINK_S,
    N_JOINTS,
    O_CENTRE,
    S_SHAPE,
    STARTS_FILE,
    Disentangle,
    clear_distance,
    quat_matrix,
)
from common.envs.disentangle_starts import (
    PULL_DIRECTIONS,
    legal_actions,
    main,
    s_state,
    straight_pull_free_directions,
)
from common.envs.starts import CURRENT, EVAL, TRAIN, eval_starts, horizon

HOME = np.zeros(N_JOINTS)  # arm straight up: collision-free, the S 1 m above the O
COST = 0.1 * 0.02  # the reward per unit of ||a||_2: action_cost (0.1 per radian) times max_joint_step (rad)
DATA = json.loads(STARTS_FILE.read_text())
ALL_STARTS = DATA["train"] + DATA["test"]


@pytest.fixture(scope="module")
def env() -> Iterator[Disentangle]:
    e = Disentangle()
    yield e
    e.close()


@pytest.fixture
def never_done() -> Iterator[Disentangle]:
    """An env whose success distance cannot be reached, for tests of plain steps."""
    e = Disentangle(success_distance=100.0)
    yield e
    e.close()


def collision_penalty(gamma: float, horizon: int, t: int) -> float:
    return -(1.0 - gamma ** (horizon - t + 1)) / (1.0 - gamma)


def up_action(e: Disentangle, q: np.ndarray, lift: float) -> np.ndarray:
    """The action (before clipping to the box) that lifts the S by ``lift`` m, orientation held."""
    _, _, jac = s_state(e, q)
    twist = np.array([0.0, 0.0, lift, 0.0, 0.0, 0.0])
    dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), twist)
    return dq / e.config.max_joint_step


# ---- config and spaces --------------------------------------------------------------------------------


def test_defaults_and_spaces(env: Disentangle):
    assert env.config.gamma == 0.99 and env.horizon == 100 and env.config.max_joint_step == 0.02
    assert env.config.success_distance == 0.5 and env.config.check_spacing == 0.005
    np.testing.assert_allclose(env.observation_space.high, [2.96706, 2.0944, 2.96706, 2.0944, 2.96706, 2.0944, 3.05433],
                               atol=1e-5)
    np.testing.assert_array_equal(env.observation_space.low, -env.observation_space.high)
    assert env.action_space.shape == (N_JOINTS,)
    assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)


def test_bad_config_is_rejected_with_every_problem_named():
    with pytest.raises(ConfigError) as err:
        Disentangle(gamma=1.5, horizon=0, max_joint_step=-0.1, check_spacing=0.05, colour="red")
    text = str(err.value)
    for key in ("gamma", "horizon", "max_joint_step", "check_spacing", "colour: unknown key"):
        assert key in text
    with pytest.raises(ConfigError, match="render_mode"):
        Disentangle(render_mode="human")
    with pytest.raises(ConfigError, match="horizon: expected an integer"):
        Disentangle(horizon="100")


def test_a_starts_file_for_another_geometry_is_refused(tmp_path: Path):
    data = json.loads(STARTS_FILE.read_text())
    data["geometry"]["o_opening"] = 0.2
    path = tmp_path / "starts.json"
    path.write_text(json.dumps(data))
    e = Disentangle(starts_file=str(path))
    try:
        with pytest.raises(ValueError, match="another geometry"):
            e.reset()
    finally:
        e.close()


def test_registered_without_a_time_limit():
    e = gym.make(DISENTANGLE_ID)
    try:
        assert not isinstance(e, gym.wrappers.TimeLimit)
        assert horizon(e) == 100
        assert len(eval_starts(e)) == 4
    finally:
        e.close()


def test_gymnasium_env_checker_passes():
    e = gym.make(DISENTANGLE_ID, render_mode="rgb_array", render_width=80, render_height=60)
    try:
        check_env(e.unwrapped)
    finally:
        e.close()


# ---- actions ------------------------------------------------------------------------------------------


def test_actions_are_scaled_and_penalised_by_their_norm(never_done: Disentangle):
    e = never_done
    e.reset(options={"start": HOME})
    a = np.array([0.5, -1.0, 0.25, 0.0, 0.1, -0.3, 1.0])
    obs, reward, terminated, truncated, info = e.step(a)
    np.testing.assert_allclose(e.configuration, HOME + 0.02 * a, atol=1e-12)
    np.testing.assert_allclose(obs, (HOME + 0.02 * a).astype(np.float32))
    assert obs.dtype == np.float32 and obs in e.observation_space
    assert reward == pytest.approx(-COST * np.linalg.norm(a))
    assert not terminated and not truncated and not info["success"] and not info["collision"]
    # Outside the box the action is clipped, and so is its penalty.
    e.reset(options={"start": HOME})
    _, reward, _, _, _ = e.step(np.array([3.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(e.configuration, HOME + 0.02 * np.array([1.0, -1.0, 0, 0, 0, 0, 0]), atol=1e-12)
    assert reward == pytest.approx(-COST * math.sqrt(2.0))
    _, reward, _, _, _ = e.step(np.zeros(N_JOINTS))
    assert reward == 0.0


def test_action_cost_is_per_radian_of_joint_travel():
    a = np.array([0.5, -1.0, 0.25, 0.0, 0.1, -0.3, 1.0])
    for kwargs, per_unit in (({"action_cost": 50.0}, 1.0), ({"action_cost": 1.0, "max_joint_step": 0.05}, 0.05),
                             ({"action_cost": 0.0}, 0.0)):
        e = Disentangle(success_distance=100.0, **kwargs)
        try:
            e.reset(options={"start": HOME})
            _, reward, _, _, _ = e.step(a)
            assert reward == pytest.approx(-per_unit * np.linalg.norm(a)), kwargs
        finally:
            e.close()
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="action_cost"):
            Disentangle(action_cost=bad)


def test_a_way_out_is_worth_more_than_standing_still(env: Disentangle):
    """The point of the default ``action_cost``: every stored way out's discounted return is positive
    (standing still returns 0), and at the old ``[-1, 1]^7`` unit (``action_cost = 50``) every one's is not."""
    gamma = env.config.gamma
    for group in ("train", "test"):
        for record in DATA[group]:
            actions = [np.array(a) for a in record["escape"]["actions"]]
            env.reset(options={"start": np.array(record["q"])})
            ret = 0.0
            for k, a in enumerate(actions):
                _, reward, _, _, info = env.step(a)
                ret += gamma**k * reward
            assert info["success"]
            norms = sum(gamma**k * np.linalg.norm(a) for k, a in enumerate(actions[:-1]))
            assert ret == pytest.approx(gamma ** (len(actions) - 1) - COST * norms)
            assert 0.4 < ret < 1.0, (group, ret)
            assert gamma ** (len(actions) - 1) - 50 * 0.02 * norms < 0.0


def test_max_joint_step_sets_the_scale():
    e = Disentangle(success_distance=100.0, max_joint_step=0.05)
    try:
        e.reset(options={"start": HOME})
        e.step(np.full(N_JOINTS, -0.5))
        np.testing.assert_allclose(e.configuration, np.full(N_JOINTS, -0.025), atol=1e-12)
    finally:
        e.close()


def test_joints_stop_at_their_limits(never_done: Disentangle):
    e = never_done
    q = HOME.copy()
    q[0] = e.upper[0] - 0.005
    q[6] = e.lower[6] + 0.001
    e.reset(options={"start": q})
    obs, _, _, _, info = e.step(np.array([1.0, 0, 0, 0, 0, 0, -1.0]))
    assert not info["collision"]
    assert e.configuration[0] == e.upper[0] and e.configuration[6] == e.lower[6]
    assert obs in e.observation_space


def test_bad_actions_raise(env: Disentangle):
    env.reset()
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(N_JOINTS, np.nan))
    with pytest.raises(ValueError, match="7 numbers"):
        env.step(np.zeros(6))


# ---- collisions ---------------------------------------------------------------------------------------


def test_collision_penalty_depends_on_the_step_index():
    gamma, h = 0.9, 60
    e = Disentangle(gamma=gamma, horizon=h)
    try:
        q0 = np.array(DATA["train"][0]["q"])
        seen = set()
        for waiting in (0, 7, 30):
            e.reset(options={"start": q0})
            for _ in range(waiting):  # standing still costs nothing and moves nothing
                _, reward, terminated, _, _ = e.step(np.zeros(N_JOINTS))
                assert reward == 0.0 and not terminated
            push = np.clip(up_action(e, q0, 0.05), -1.0, 1.0)  # lift the S: the lower bowl hits the bar
            for _ in range(waiting, h):
                _, reward, terminated, truncated, info = e.step(push)
                if terminated:
                    break
                assert reward == pytest.approx(-COST * np.linalg.norm(push))
            assert info["collision"] and not info["success"] and not truncated
            t = info["t"]
            assert reward == pytest.approx(collision_penalty(gamma, h, t))
            seen.add(t)
            # The state reported is the last collision-free one, and the env stays there.
            assert not e.in_collision(e.configuration)
            assert e.elapsed_steps == t + 1
        assert len(seen) == 3
    finally:
        e.close()


def test_a_collision_past_the_horizon_costs_what_it_costs_at_the_horizon():
    e = Disentangle(horizon=2)
    try:
        q0 = np.array(DATA["train"][2]["q"])
        e.reset(options={"start": q0})
        for _ in range(3):
            _, _, _, truncated, _ = e.step(np.zeros(N_JOINTS))
        assert truncated
        push = np.clip(up_action(e, q0, 0.05), -1.0, 1.0)
        for _ in range(20):  # stepping on without a reset
            _, reward, terminated, truncated, info = e.step(push)
            if terminated:
                break
        assert info["collision"] and info["t"] >= 3 and not truncated
        assert reward == pytest.approx(-1.0)  # the formula's value at t = H; beyond it would be >= 0
    finally:
        e.close()


def test_a_big_step_through_the_o_is_a_collision_not_a_tunnel():
    e = Disentangle(max_joint_step=0.2)
    try:
        q0 = np.array(DATA["train"][0]["q"])
        e.reset(options={"start": q0})
        start_s = e.s_centre()
        action = up_action(e, q0, 0.10)
        action /= max(1.0, float(np.abs(action).max()))
        target = q0 + action * 0.2
        # The end of the move is free (the S above the bar): only a check along the way sees the bar.
        assert not e.in_collision(target)
        lifted, _ = e.link_pose(target, LINK_S)
        assert lifted[2] - start_s[2] > 0.07
        _, reward, terminated, _, info = e.step(action)
        assert info["collision"] and terminated and reward == pytest.approx(collision_penalty(0.99, 100, 0))
        assert info["checks"] > 1  # stopped part of the way, at an intermediate check
        assert e.s_centre()[2] - start_s[2] < 0.03  # stopped under the bar
    finally:
        e.close()


def test_checks_are_never_more_than_the_spacing_apart():
    e = Disentangle(max_joint_step=0.1, success_distance=100.0)
    try:
        rng = np.random.default_rng(3)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        s_points = S_SHAPE.link_points()

        def points(q: np.ndarray) -> np.ndarray:
            pos_s, quat_s = e.link_pose(q, LINK_S)
            pos_g, quat_g = e.link_pose(q, LINK_GRIPPER)
            grip = corners * 0.04 + np.array([0.0, 0.0, 0.03])
            return np.concatenate([s_points @ quat_matrix(quat_s).T + pos_s, grip @ quat_matrix(quat_g).T + pos_g])

        for _ in range(6):
            e.reset(options={"start": HOME})
            a = rng.uniform(-1.0, 1.0, N_JOINTS)
            _, _, _, _, info = e.step(a)
            n = info["checks"]
            q1 = HOME + 0.1 * a
            # Finely sample the joint-space line; no point may move more than the spacing per check interval.
            fine = [points(HOME + (q1 - HOME) * s) for s in np.linspace(0.0, 1.0, 4 * n + 1)]
            for k in range(n):
                moved = np.linalg.norm(fine[4 * (k + 1)] - fine[4 * k], axis=1).max()
                path = sum(np.linalg.norm(fine[4 * k + j + 1] - fine[4 * k + j], axis=1).max() for j in range(4))
                assert moved <= path <= 0.005 * 1.05
    finally:
        e.close()


def test_hitting_the_table_is_a_collision(never_done: Disentangle):
    e = never_done
    q = np.array([math.pi / 2, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # turned away from the O, leaning forward
    e.reset(options={"start": q})
    for _ in range(60):
        _, reward, terminated, _, info = e.step(np.array([0, 1.0, 0, 0, 0, 0, 0]))  # lean down to the table
        if terminated:
            break
    assert info["collision"] and reward == pytest.approx(collision_penalty(0.99, 100, info["t"]))
    # (the robot's base, link -1, stands on the table: static against static is never checked)
    near = [c[8] for c in p.getClosestPoints(e.robot, e.table, 0.05, physicsClientId=e.client) if c[3] >= 0]
    assert near and 0.0 <= min(near) < 0.01  # stopped just above the table
    assert not p.getClosestPoints(e.robot, e.o_body, 0.05, physicsClientId=e.client)  # far from the O


# ---- the starts ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("record", ALL_STARTS, ids=[r["name"].split(" ")[0] for r in ALL_STARTS])
def test_every_start_is_free_entangled_and_has_a_way_out(env: Disentangle, record: dict):
    q = np.array(record["q"])
    # collision-free and within the limits (check_start raises otherwise)
    np.testing.assert_array_equal(env.check_start(q), q)
    assert not env.in_collision(q)
    # entangled: no straight 0.5 m pull of gripper and S misses the O
    assert straight_pull_free_directions(env, q) == []
    # a way out: the stored actions are legal and, replayed through step(), reach success
    actions = record["escape"]["actions"]
    assert legal_actions(actions) and 0 < len(actions) <= env.horizon
    _, info = env.reset(options={"start": q})
    assert info["distance"] < 0.2
    rewards = []
    for k, a in enumerate(actions):
        _, reward, terminated, truncated, info = env.step(np.array(a))
        rewards.append(reward)
        assert not info["collision"]
        assert terminated == (k == len(actions) - 1)
        assert not truncated
    assert info["success"] and info["distance"] >= 0.5 and rewards[-1] == 1.0
    np.testing.assert_allclose(rewards[:-1], [-COST * np.linalg.norm(a) for a in actions[:-1]])
    s = env.s_centre()
    assert np.linalg.norm(s - np.array(O_CENTRE)) == pytest.approx(info["distance"])


def test_the_validation_command_passes(capsys: pytest.CaptureFixture[str]):
    assert main([]) == 0
    assert "8 of 8 starts valid" in capsys.readouterr().out


def test_the_starts_command_writes_where_it_is_told_or_under_the_current_directory(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]):
    """Never next to the package (site-packages once installed): --out, else docs/img/ under the cwd."""
    monkeypatch.chdir(tmp_path)
    assert main(["--picture", "--out", "pictures/start.png"]) == 0
    written = tmp_path / "pictures" / "start.png"
    assert written.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["--picture"]) == 0
    assert (tmp_path / "docs" / "img" / "disentangle-start.png").read_bytes() == written.read_bytes()
    assert capsys.readouterr().out.split() == ["pictures/start.png", "docs/img/disentangle-start.png"]


def test_the_pull_check_finds_ways_out_of_a_start_that_is_not_entangled(env: Disentangle):
    q = np.array(DATA["train"][0]["q"])
    lifted = q + np.clip(up_action(env, q, 0.15), -8, 8) * env.config.max_joint_step  # S above the O
    assert not env.in_collision(lifted)
    free = straight_pull_free_directions(env, lifted)
    assert len(free) > PULL_DIRECTIONS // 4


def test_train_and_eval_starts_are_drawn_uniformly_from_their_sets(env: Disentangle):
    train = {tuple(np.float32(r["q"])) for r in DATA["train"]}
    test = {tuple(np.float32(r["q"])) for r in DATA["test"]}
    assert len(train) == 4 and len(test) == 4 and not train & test
    env.reset(seed=5)
    drawn = [tuple(env.reset(options={"start": TRAIN})[0]) for _ in range(80)]
    assert set(drawn) == train and min(drawn.count(s) for s in train) >= 8
    drawn = [tuple(env.reset(options={"start": EVAL})[0]) for _ in range(80)]
    assert set(drawn) == test and min(drawn.count(s) for s in test) >= 8
    assert {tuple(env.reset()[0]) for _ in range(40)} == train  # "train" is the default
    listed = env.eval_starts()
    assert [q.tolist() for q in listed] == [r["q"] for r in DATA["test"]]
    # the same seed gives the same starts
    first = [env.reset(seed=11)[0]] + [env.reset()[0] for _ in range(5)]
    again = [env.reset(seed=11)[0]] + [env.reset()[0] for _ in range(5)]
    np.testing.assert_array_equal(first, again)


def test_current_keeps_the_state_and_restarts_the_clock():
    e = Disentangle(horizon=5, success_distance=100.0)
    try:
        with pytest.raises(RuntimeError):
            e.reset(options={"start": CURRENT})
        e.reset(options={"start": HOME})
        for _ in range(3):
            obs, _, _, truncated, info = e.step(np.full(N_JOINTS, 0.3))
        assert info["t"] == 2 and not truncated
        q = e.configuration
        again, info = e.reset(options={"start": CURRENT})
        np.testing.assert_array_equal(again, obs)
        np.testing.assert_array_equal(e.configuration, q)
        assert info["start"] == CURRENT and e.elapsed_steps == 0
        for k in range(5):
            _, _, _, truncated, info = e.step(np.zeros(N_JOINTS))
            assert info["t"] == k and truncated == (k == 4)
        # the collision penalty after the hand-over counts t from the hand-over
    finally:
        e.close()


def test_collision_penalty_after_current_counts_from_the_hand_over():
    e = Disentangle(horizon=20)
    try:
        q0 = np.array(DATA["train"][1]["q"])
        e.reset(options={"start": q0})
        for _ in range(4):
            e.step(np.zeros(N_JOINTS))
        e.reset(options={"start": CURRENT})
        push = np.clip(up_action(e, q0, 0.05), -1.0, 1.0)
        for _ in range(20):
            _, reward, terminated, _, info = e.step(push)
            if terminated:
                break
        assert info["collision"]
        assert reward == pytest.approx(collision_penalty(0.99, 20, info["t"]))
        assert info["t"] < 4 + 3  # the clock restarted: t counts only the steps after the hand-over
    finally:
        e.close()


def test_explicit_starts_are_checked(env: Disentangle):
    q = np.array(DATA["test"][2]["q"])
    obs, info = env.reset(options={"start": q.tolist()})
    np.testing.assert_array_equal(obs, q.astype(np.float32))
    assert info["start"] == "explicit"
    outside = q.copy()
    outside[3] = 2.2
    with pytest.raises(ValueError, match="outside the limits of joint"):
        env.reset(options={"start": outside})
    with pytest.raises(ValueError, match="7 joint positions"):
        env.reset(options={"start": q[:6]})
    with pytest.raises(ValueError, match="not finite"):
        env.reset(options={"start": np.full(N_JOINTS, np.inf)})
    with pytest.raises(ValueError, match="unknown start"):
        env.reset(options={"start": "somewhere"})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"begin": "train"})
    hit = q + np.clip(up_action(env, q, 0.03), -3, 3) * env.config.max_joint_step  # the bowl inside the bar
    assert env.in_collision(hit)
    with pytest.raises(ValueError, match="in collision"):
        env.reset(options={"start": hit})
    np.testing.assert_array_equal(env.configuration, q)  # a refused start leaves the env as it was


# ---- rendering, clients, counters ---------------------------------------------------------------------


def test_render_gives_an_rgb_image():
    e = Disentangle(render_mode="rgb_array", render_width=64, render_height=48)
    try:
        e.reset()
        img = e.render()
        assert img is not None and img.shape == (48, 64, 3) and img.dtype == np.uint8
        assert img.std() > 10  # not a blank frame
    finally:
        e.close()


def test_render_without_a_mode_gives_nothing(env: Disentangle):
    assert env.render() is None


def test_two_envs_have_their_own_clients():
    a, b = Disentangle(success_distance=100.0), Disentangle(success_distance=100.0)
    try:
        assert a.client != b.client
        a.reset(options={"start": HOME})
        b.reset(options={"start": DATA["train"][0]["q"]})
        for _ in range(3):
            a.step(np.ones(N_JOINTS))
        np.testing.assert_array_equal(b.configuration, DATA["train"][0]["q"])
        np.testing.assert_allclose(a.configuration, np.full(N_JOINTS, 0.06), atol=1e-12)
        client_a = a.client
        a.close()
        assert not p.getConnectionInfo(physicsClientId=client_a)["isConnected"]
        assert p.getConnectionInfo(physicsClientId=b.client)["isConnected"]
        _, _, _, _, info = b.step(np.zeros(N_JOINTS))
        assert not info["collision"]
    finally:
        a.close()
        b.close()


def test_close_disconnects_and_can_be_called_twice():
    e = Disentangle()
    client = e.client
    e.close()
    assert not p.getConnectionInfo(physicsClientId=client)["isConnected"]
    e.close()


def test_pybullet_time_is_counted(never_done: Disentangle):
    e = never_done
    e.reset(options={"start": HOME})
    e.reset_counters()
    assert e.pybullet_seconds == 0.0 and e.collision_checks == 0
    checks = 0
    for _ in range(5):
        checks += e.step(np.full(N_JOINTS, 0.5))[4]["checks"]
    assert e.collision_checks == checks >= 5
    assert e.pybullet_seconds > 0.0


def test_clear_distance_is_where_s_and_o_can_no_longer_touch(env: Disentangle):
    """Every start is entangled (closer than the clear distance), every stored way out passes it, and at
    every step the S-O surface gap pybullet measures is at least the centre distance minus the clear
    distance (the bound that makes "beyond it they cannot touch" true; a clear distance too small fails it)."""
    clear = clear_distance()
    assert 0.19 < clear < 0.21
    for group in ("train", "test"):
        for record in DATA[group]:
            _, info = env.reset(options={"start": np.array(record["q"])})
            assert info["distance"] < clear
            slack = []
            for a in record["escape"]["actions"]:
                _, _, _, _, info = env.step(np.array(a))
                near = p.getClosestPoints(env.robot, env.o_body, 1.0, linkIndexA=LINK_S, physicsClientId=env._client)
                slack.append(min(c[8] for c in near) - (info["distance"] - clear))
            assert info["distance"] > clear
            assert min(slack) > -1e-3, (group, min(slack))
