"""Learning tests: the algorithm learns, on the real maze, with the real SAC, in about a minute.

A small maze with a turn: the reset cell S is 5 cells from the goal G; the corridor on the right leads
away from the goal, to the farthest place in the maze.

    ##############
    #G..##########
    ###.##########
    #...S........#
    ##############
"""

from __future__ import annotations

import numpy as np
import pytest

from common.arl.episode import ADVERSARY, random_policy, run_episode
from common.arl.learner import RoleLearner
from common.arl.relabel import relabel_adversary
from common.arl.runner import RunConfig, TrainResult, train
from common.config import parse
from common.envs.factory import make_env

pytestmark = pytest.mark.slow

SMALL = ["##############", "#G..##########", "###.##########", "#...S........#", "##############"]
ENV = {"id": "arl/ContinuousMaze-v0", "kwargs": {"layout": SMALL, "horizon": 30}}


def _centre(row: int, col: int) -> np.ndarray:
    return np.array([col + 0.5, row + 0.5], dtype=np.float32)


@pytest.fixture(scope="module")
def sac(tmp_path_factory) -> TrainResult:
    cfg = parse(RunConfig, {
        "seed": 0, "env": ENV,
        "arl": {"adversary": "none", "adversary_horizon": 0, "adversary_episodes": 0,
                "protagonist_episodes": 10, "iterations": 15},
        "protagonist": {"learning_starts": 256, "init_alpha": 0.1},
        "eval": {"every_iterations": 0},
    })
    return train(cfg, tmp_path_factory.mktemp("sac"), quiet=True)


def test_sac_reaches_the_goal_from_its_reset_cell(sac):
    env = make_env(parse(RunConfig, {"env": ENV}).env)
    try:
        results = [run_episode(env, lambda o: sac.protagonist.act(o, deterministic=True), seed=s) for s in range(10)]
    finally:
        env.close()
    assert all(r.success for r in results), [r.protagonist_steps for r in results]
    assert max(r.protagonist_steps for r in results) <= 10  # 5 cells: a direct route, no wandering


def test_the_learnt_value_is_higher_near_the_goal_than_far_from_it(sac):
    near = sac.protagonist.value(np.stack([_centre(1, 2), _centre(1, 3)]))
    far = sac.protagonist.value(np.stack([_centre(3, 11), _centre(3, 12)]))
    assert near.min() > far.max(), (near, far)


def test_the_adversary_learns_to_find_states_of_low_protagonist_value(sac):
    """Against the trained protagonist's fixed V_P, the adversary's return (the sum of -V_P(s')) rises
    well above a random adversary's, because it learns to steer down the corridor, away from the goal."""
    env = make_env(parse(RunConfig, {"env": ENV}).env)
    cfg = parse(RunConfig, {"adversary": {"learning_starts": 100, "batch_size": 128, "updates_per_step": 2.0,
                                          "init_alpha": 0.1}}).adversary
    adversary = RoleLearner(2, 2, cfg, seed=3, relabel=lambda b: relabel_adversary(b, sac.protagonist.vf))

    def sink(role, obs, action, reward, next_obs, terminated, truncated):
        if role == ADVERSARY:
            adversary.add(obs, action, reward, next_obs, terminated, truncated, learn=True)

    def episode(policy, seed, learn):
        return run_episode(env, lambda o: sac.protagonist.act(o, deterministic=True), policy, adversary_horizon=10,
                           value=lambda o: float(sac.protagonist.value(o[None])[0]),
                           sink=sink if learn else None, seed=seed).adversary_return

    try:
        rng = np.random.default_rng(0)
        random_returns = [episode(random_policy(2, rng), s, learn=False) for s in range(20)]
        learnt = [episode(lambda o: adversary.agent.act(o, deterministic=False), s, learn=True) for s in range(120)]
    finally:
        env.close()
    assert adversary.updates > 2000
    # The corridor is solvable from everywhere, so V_P is flat-ish (about 0.6 at S, 0.4 at the far end):
    # the best a 10-step adversary can do is about -4.6, a random one gets about -5.3.
    assert np.mean(learnt[-20:]) > np.mean(random_returns) + 0.3, (np.mean(random_returns), learnt[-20:])
    heading = adversary.agent.act(_centre(3, 4), deterministic=True)
    assert heading[0] > 0.5, heading  # from the reset cell it heads right, down the corridor
