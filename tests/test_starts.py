"""The start API on any gymnasium task (SeededStarts) and the env factory's config checks."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from common.config import ConfigError, parse
from common.envs.factory import EnvConfig, make_env
from common.envs.starts import CURRENT, EVAL, SeededStarts, eval_starts, horizon


def _pendulum() -> gym.Env:
    cfg = parse(EnvConfig, {"id": "Pendulum-v1", "horizon": 7, "train_seeds": [1, 2], "eval_seeds": [10, 11, 12]})
    return make_env(cfg)


def test_train_and_eval_starts_come_from_their_seed_sets():
    env = _pendulum()
    reference = gym.make("Pendulum-v1")
    by_seed = {s: reference.reset(seed=s)[0] for s in (1, 2, 10, 11, 12)}
    env.reset(seed=0)
    trains = [env.reset()[0] for _ in range(20)]
    evals = [env.reset(options={"start": EVAL})[0] for _ in range(30)]
    def seed_of(obs):
        return next(s for s, o in by_seed.items() if np.array_equal(o, obs))
    assert {seed_of(o) for o in trains} == {1, 2}
    assert {seed_of(o) for o in evals} == {10, 11, 12}
    assert eval_starts(env) == [10, 11, 12]
    explicit, _ = env.reset(options={"start": 11})
    np.testing.assert_array_equal(explicit, by_seed[11])
    env.close()
    reference.close()


def test_the_wrapper_owns_the_clock_and_current_restarts_it():
    env = _pendulum()
    assert horizon(env) == 7
    env.reset(seed=3)
    action = np.zeros(1, dtype=np.float32)
    for t in range(7):
        obs, _, terminated, truncated, info = env.step(action)
        assert truncated == (t == 6)
        assert not terminated and info["success"] is False
    kept, _ = env.reset(options={"start": CURRENT})
    np.testing.assert_array_equal(kept, obs)  # state kept
    for t in range(7):
        _, _, _, truncated, _ = env.step(action)
        assert truncated == (t == 6)  # a fresh horizon, though the inner env ran 14 steps
    env.close()


def test_bad_starts_and_bad_tasks_are_refused():
    env = _pendulum()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown start"):
        env.reset(options={"start": "everywhere"})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"begin": "train"})
    env.close()
    with pytest.raises(ValueError, match="box action space"):
        SeededStarts(gym.make("CartPole-v1"), horizon=5, train_seeds=[0], eval_seeds=[1])


def test_env_config_errors_name_their_keys():
    with pytest.raises(ConfigError) as err:
        parse(EnvConfig, {"id": "Pendulum-v1", "horizon": 0, "kwargs": {}, "colour": "red"})
    errors = err.value.errors
    assert any(e.startswith("colour: unknown key") for e in errors), errors
    with pytest.raises(ConfigError) as err:
        parse(EnvConfig, {"id": "Pendulum-v1", "horizon": 0})
    assert {e.split(":")[0] for e in err.value.errors} == {"horizon", "train_seeds", "eval_seeds"}
