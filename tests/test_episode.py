"""One ARL episode on the real maze: who acts when, what each transition carries, and the edge cases."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from common.arl.episode import (
    ADVERSARY,
    PROTAGONIST,
    adversary_terminal_reward,
    explore,
    random_policy,
    run_episode,
    to_env_action,
)
from common.envs.factory import EnvConfig, make_env

# The goal is two cells left of the reset cell along a corridor; the corridor goes on to the right.
CORRIDOR = ["#######",
            "#G.S..#",
            "#######"]


def _maze(horizon: int = 10) -> gym.Env:
    return make_env(EnvConfig(id="arl/ContinuousMaze-v0", kwargs={"layout": CORRIDOR, "horizon": horizon}))


def _const(action):
    return lambda _obs: np.array(action, dtype=np.float32)


class Recorder:
    def __init__(self):
        self.rows = []

    def __call__(self, role, obs, action, reward, next_obs, terminated, truncated):
        self.rows.append((role, np.array(obs), np.array(action), reward, np.array(next_obs), terminated, truncated))


def test_the_adversary_acts_first_then_the_protagonist_gets_a_fresh_horizon():
    env = _maze(horizon=6)
    sink = Recorder()
    # The adversary walks right, away from the goal, for 3 steps; the protagonist stands still.
    result = run_episode(env, _const([0.0, 0.0]), _const([0.5, 0.0]), adversary_horizon=3,
                         value=lambda obs: float(obs[0]), sink=sink, seed=1)
    roles = [r[0] for r in sink.rows]
    assert roles == [ADVERSARY] * 3 + [PROTAGONIST] * 6  # the full horizon after the hand-over
    adv = sink.rows[:3]
    assert [r[5] for r in adv] == [False, False, False]  # never terminal
    assert [r[6] for r in adv] == [False, False, True]  # its horizon's end is a truncation
    assert [r[3] for r in adv] == [0.0, 0.0, 0.0]  # only c travels; the learner adds -V_P(s')
    # the episode's adversary return is -V_P(s') at collection time
    assert result.adversary_return == pytest.approx(-sum(float(r[4][0]) for r in adv))
    # the protagonist starts where the adversary left the system (no reset)
    np.testing.assert_array_equal(sink.rows[3][1], adv[-1][4])
    assert adv[-1][4][0] == pytest.approx(adv[0][1][0] + 1.5, abs=1e-5)
    prot = sink.rows[3:]
    assert [r[6] for r in prot] == [False] * 5 + [True]
    assert result.adversary_steps == 3 and result.protagonist_steps == 6
    assert result.protagonist_return == pytest.approx(sum(r[3] for r in prot))
    assert not result.success and not result.ended_by_adversary
    env.close()


def test_an_adversary_that_reaches_the_goal_ends_the_episode_and_pays_for_the_steps_it_had_left():
    env = _maze()
    sink = Recorder()
    result = run_episode(env, _const([0.0, 0.0]), _const([-1.0, 0.0]), adversary_horizon=5,
                         value=lambda obs: 0.75, sink=sink, seed=0)
    assert [r[0] for r in sink.rows] == [ADVERSARY, ADVERSARY]  # two cells to the goal
    first, last = sink.rows
    assert first[3] == 0.0 and not first[5]  # an ordinary step: relabelled with -V_P(s') when sampled
    assert last[5] is True and last[6] is False  # terminal for the adversary: no bootstrap from the goal
    assert last[3] == pytest.approx(-1.0 * 4)  # the goal's reward on each of the 4 steps it had left
    assert result.adversary_return == pytest.approx(-0.75 - 4.0)
    assert result.ended_by_adversary and result.protagonist_steps == 0 and not result.success
    env.close()


def test_the_adversary_pays_for_a_failure_it_causes_and_ending_early_never_pays():
    assert adversary_terminal_reward(-12.5, success=False, steps_left=7) == -12.5  # a collision: its penalty
    assert adversary_terminal_reward(1.0, success=True, steps_left=7) == -7.0  # the goal
    # with V_P <= 1 everywhere, going on for 7 steps earns at least -7: never less than ending it here
    assert adversary_terminal_reward(1.0, success=True, steps_left=1) == -1.0


def test_the_protagonist_alone_solves_from_the_start_and_reports_success():
    env = _maze()
    sink = Recorder()
    result = run_episode(env, _const([-1.0, 0.0]), sink=sink, seed=0)
    assert [r[0] for r in sink.rows] == [PROTAGONIST] * 2
    assert sink.rows[-1][5] is True and sink.rows[-1][3] == pytest.approx(1.0)
    assert result.success and result.adversary_steps == 0
    env.close()


def test_explicit_starts_and_the_horizon_check():
    env = _maze(horizon=5)
    sink = Recorder()
    result = run_episode(env, _const([0.0, 0.0]), start=(5.5, 1.5), sink=sink)
    np.testing.assert_allclose(sink.rows[0][1], [5.5, 1.5])
    assert result.protagonist_steps == 5 and not result.success
    result = run_episode(env, _const([-1.0, 0.0]), start=(5.5, 1.5))
    assert result.protagonist_steps == 4 and result.success  # 4 cells from the goal
    with pytest.raises(ValueError, match="exceeds the env's horizon"):
        run_episode(env, _const([0, 0]), _const([0, 0]), adversary_horizon=6)
    with pytest.raises(ValueError, match="needs an adversary policy"):
        run_episode(env, _const([0, 0]), None, adversary_horizon=2)
    env.close()


def test_policy_actions_map_onto_the_env_box():
    space = gym.spaces.Box(low=np.array([0.0, -2.0], np.float32), high=np.array([1.0, 2.0], np.float32))
    np.testing.assert_allclose(to_env_action(np.array([-1.0, 1.0]), space), [0.0, 2.0])
    np.testing.assert_allclose(to_env_action(np.array([0.0, 0.0]), space), [0.5, 0.0])
    np.testing.assert_allclose(to_env_action(np.array([5.0, -7.0]), space), [1.0, -2.0])  # clipped
    policy = random_policy(3, np.random.default_rng(0))
    actions = np.array([policy(None) for _ in range(500)])
    assert actions.shape == (500, 3) and actions.min() >= -1 and actions.max() <= 1
    assert actions.min() < -0.95 and actions.max() > 0.95


def test_relabelling_puts_minus_v_p_on_ordinary_steps_and_keeps_terminal_rewards():
    import torch

    from common.arl.relabel import relabel_adversary
    from common.sac.replay import Batch

    next_obs = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    batch = Batch(obs=torch.zeros(3, 2), actions=torch.zeros(3, 2), rewards=torch.tensor([0.0, -4.0, 0.0]),
                  next_obs=next_obs, terminated=torch.tensor([0.0, 1.0, 0.0]), truncated=torch.tensor([0.0, 0.0, 1.0]))
    out = relabel_adversary(batch, lambda x: x.sum(dim=1))  # V_P(s') = x + y
    torch.testing.assert_close(out.rewards, torch.tensor([-3.0, -4.0, -11.0]))
    torch.testing.assert_close(out.next_obs, next_obs)


def test_a_held_adversary_action_spans_its_env_steps_in_one_transition():
    env = _maze(horizon=10)
    sink = Recorder()
    calls = []

    def adversary(obs):
        calls.append(np.array(obs))
        return np.array([0.2, 0.0], dtype=np.float32)  # right, 0.2 cell a step

    result = run_episode(env, _const([0.0, 0.0]), adversary, adversary_horizon=5, value=lambda o: float(o[0]),
                         sink=sink, seed=3, adversary_repeat=2)
    adv = [r for r in sink.rows if r[0] == ADVERSARY]
    assert len(calls) == 3 and len(adv) == 3  # ceil(5 / 2) decisions, one transition each
    assert result.adversary_steps == 5  # every env step of H_A is taken
    # each transition goes from the state decided in to the state after the held steps
    assert adv[0][4][0] == pytest.approx(adv[0][1][0] + 0.4, abs=1e-5)
    assert adv[2][4][0] == pytest.approx(adv[2][1][0] + 0.2, abs=1e-5)  # the last decision has 1 step left
    np.testing.assert_array_equal(adv[1][1], adv[0][4])
    assert [r[6] for r in adv] == [False, False, True] and not any(r[5] for r in adv)
    assert result.adversary_return == pytest.approx(-sum(float(r[4][0]) for r in adv))
    np.testing.assert_array_equal(result.handover, adv[-1][4])
    assert result.protagonist_steps == 10


def test_a_held_adversary_action_that_reaches_the_goal_pays_per_decision_left():
    env = _maze(horizon=10)
    sink = Recorder()
    result = run_episode(env, _const([0.0, 0.0]), _const([-1.0, 0.0]), adversary_horizon=9, sink=sink, seed=0,
                         adversary_repeat=4)
    adv = [r for r in sink.rows if r[0] == ADVERSARY]
    # two cells to the goal at one cell a step: the first decision's second step ends the task, with
    # ceil(9 / 4) = 3 decisions left (this one included), each worth the success reward +1 to the protagonist
    assert len(adv) == 1 and adv[0][5] and not adv[0][6]
    assert adv[0][3] == pytest.approx(adversary_terminal_reward(1.0, True, 3)) == -3.0
    assert result.ended_by_adversary and result.adversary_steps == 2 and result.protagonist_steps == 0


def test_adversary_repeat_must_be_positive():
    with pytest.raises(ValueError, match="adversary_repeat"):
        run_episode(_maze(), _const([0.0, 0.0]), _const([0.0, 0.0]), adversary_horizon=2, adversary_repeat=0)


def test_explore_replaces_a_fraction_of_decisions_by_uniform_ones_and_still_calls_the_policy():
    calls = []

    def policy(obs):
        calls.append(1)
        return np.array([0.5, 0.5], dtype=np.float32)

    rng = np.random.default_rng(0)
    act = explore(policy, 2, 0.25, rng)
    actions = np.array([act(np.zeros(2)) for _ in range(4000)])
    random = ~np.all(actions == 0.5, axis=1)
    assert len(calls) == 4000  # the policy's own side effects (flow control) happen on every decision
    assert 0.22 < random.mean() < 0.28
    assert actions[random].min() >= -1.0 and actions[random].max() <= 1.0
    assert abs(actions[random].mean()) < 0.05  # uniform over [-1, 1]
    assert explore(policy, 2, 0.0, rng) is policy


def test_the_result_carries_what_the_env_said_even_when_the_goal_is_reached_on_the_last_step():
    env = _maze(horizon=5)
    # from 4 cells right of the goal at 0.8 cells a step: in the goal's cell on step 5, the horizon's last
    result = run_episode(env, _const([-0.8, 0.0]), start=(5.5, 1.5))
    assert result.protagonist_steps == 5 and result.success
    assert result.terminated is True and result.truncated is False
    result = run_episode(env, _const([0.0, 0.0]), start=(5.5, 1.5))  # stands still: the time limit ends it
    assert result.protagonist_steps == 5 and result.terminated is False and result.truncated is True
    result = run_episode(env, _const([-1.0, 0.0]), seed=0)  # reached before the last step
    assert result.protagonist_steps == 2 and result.terminated is True and result.truncated is False
    result = run_episode(env, _const([0.0, 0.0]), _const([-1.0, 0.0]), adversary_horizon=4, seed=0)
    assert result.ended_by_adversary and result.terminated is True and result.truncated is False
    env.close()


def test_relabelling_evaluates_v_p_on_the_value_nets_device_and_returns_on_the_batchs():
    """The adversary learner samples on the CPU while ``V_P`` may sit on a GPU (``device: cuda``). No GPU
    here: the ``meta`` device (shapes, no numbers) stands for it, and shows the batch is moved there."""
    import torch

    from common.arl.relabel import relabel_adversary
    from common.sac.networks import ValueNet
    from common.sac.replay import Batch

    net = ValueNet(2, [8], torch.Generator().manual_seed(0)).to("meta")
    seen: list[torch.device] = []
    net.register_forward_pre_hook(lambda _module, args: seen.append(args[0].device))
    # a meta tensor holds no numbers: V_P's output of the right shape, 2.0 everywhere, on the CPU stands in
    net.register_forward_hook(lambda _module, _args, out: torch.full(out.shape, 2.0))
    batch = Batch(obs=torch.zeros(3, 2), actions=torch.zeros(3, 2), rewards=torch.tensor([0.0, -4.0, 0.0]),
                  next_obs=torch.ones(3, 2), terminated=torch.tensor([0.0, 1.0, 0.0]), truncated=torch.zeros(3))
    out = relabel_adversary(batch, net)
    assert seen == [torch.device("meta")]
    assert all(t.device == torch.device("cpu") for t in out)
    torch.testing.assert_close(out.rewards, torch.tensor([-2.0, -4.0, -2.0]))
