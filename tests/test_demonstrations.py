"""``protagonist.demonstrations`` (an extension, docs/algorithm.md): the planner's escapes of the disentangling
task's *training* starts, kept in a buffer of their own and drawn at a fixed share of every minibatch, by the
one learner both ``arl train`` and ``arl run`` use (:class:`services.learner_core.LearnerCore`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from common.arl.demonstrations import collect
from common.arl.learner import RoleLearner
from common.config import ConfigError
from common.envs.factory import EnvConfig, make_env
from common.messages import DropCounter
from common.service_config import load_service_config
from services.learner_core import LearnerCore

COST = 0.1 * 0.02  # the env's reward per unit of ||a||_2: action_cost (0.1 per radian) x max_joint_step (rad)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SAC = CONFIGS / "disentangle-sac.yaml"
ON = ("protagonist.demonstrations={source: escapes, fraction: 0.25}",)


@pytest.fixture(scope="module")
def env():
    e = make_env(EnvConfig(id="arl/Disentangle-v0"))
    yield e
    e.close()


@pytest.fixture(scope="module")
def demos(env):
    return collect(env, "escapes")


def test_off_by_default_in_every_shipped_config():
    for path in sorted(CONFIGS.glob("*.yaml")):
        cfg = load_service_config(path)
        assert cfg.protagonist.demonstrations is None and cfg.adversary.demonstrations is None, path.name


def test_the_config_names_the_key_of_each_problem():
    cfg = load_service_config(SAC, list(ON))
    assert cfg.protagonist.demonstrations.source == "escapes" and cfg.protagonist.demonstrations.fraction == 0.25
    cases = {
        "protagonist.demonstrations={source: escapes, fraction: 0}": "protagonist.demonstrations.fraction",
        "protagonist.demonstrations={source: escapes, fraction: 1.0}": "protagonist.demonstrations.fraction",
        "protagonist.demonstrations={source: planner}": "protagonist.demonstrations.source",
        "protagonist.demonstrations={fraction: 0.1, sigma: 2}": "protagonist.demonstrations.sigma",
    }
    for override, key in cases.items():
        with pytest.raises(ConfigError) as err:
            load_service_config(SAC, [override])
        assert any(line.startswith(key) for line in err.value.errors), (override, err.value.errors)
    with pytest.raises(ConfigError) as err:  # escapes exist only for the disentangling task
        load_service_config(CONFIGS / "maze-sac.yaml", list(ON))
    assert any(line.startswith("protagonist.demonstrations.source") for line in err.value.errors), err.value.errors
    with pytest.raises(ConfigError) as err:  # the adversary's objective is not the task's
        load_service_config(CONFIGS / "disentangle.yaml", ["adversary.demonstrations={fraction: 0.1}"])
    assert any(line.startswith("adversary.demonstrations") for line in err.value.errors), err.value.errors


def test_the_demonstrations_are_the_training_escapes_and_never_the_test_ones(env, demos):
    base = env.unwrapped
    raw = base.starts.raw
    train = [np.asarray(s["q"], np.float32) for s in raw["train"]]
    test = [np.asarray(s["q"], np.float32) for s in raw["test"]]
    lengths = [len(s["escape"]["actions"]) for s in raw["train"]]
    assert len(demos["rewards"]) == sum(lengths)
    ends = np.cumsum(lengths)
    firsts = np.concatenate([[0], ends[:-1]])
    # each escape starts at its training start, ends in a success (+1, terminated) and has eq. (6)'s rewards
    for k, (lo, hi) in enumerate(zip(firsts, ends, strict=True)):
        np.testing.assert_allclose(demos["obs"][lo], train[k], atol=1e-6)
        np.testing.assert_array_equal(demos["actions"][lo:hi], np.asarray(raw["train"][k]["escape"]["actions"],
                                                                          np.float32))
        assert demos["terminated"][hi - 1] and not demos["terminated"][lo:hi - 1].any()
        assert demos["rewards"][hi - 1] == 1.0
        np.testing.assert_allclose(demos["rewards"][lo:hi - 1],
                                   -COST * np.linalg.norm(demos["actions"][lo:hi - 1], axis=1), rtol=1e-5)
    # no test start, and no test escape action, anywhere in them
    states = np.concatenate([demos["obs"], demos["next_obs"]])
    for q in test:
        assert np.abs(states - q).max(axis=1).min() > 1e-4
    test_actions = np.concatenate([np.asarray(s["escape"]["actions"], np.float32) for s in raw["test"]])
    assert not (np.abs(demos["actions"][:, None] - test_actions[None]).max(axis=2) < 1e-7).any()


def test_the_env_hands_out_the_training_escapes_only(env):
    escapes = env.unwrapped.train_escapes()
    raw = env.unwrapped.starts.raw
    assert len(escapes) == len(raw["train"]) == 4
    for (q, actions), s in zip(escapes, raw["train"], strict=True):
        np.testing.assert_array_equal(q, s["q"])
        np.testing.assert_array_equal(actions, s["escape"]["actions"])


def test_an_escape_that_does_not_succeed_is_refused():
    env = make_env(EnvConfig(id="arl/Disentangle-v0", kwargs={"max_joint_step": 0.01}))
    try:
        with pytest.raises(ValueError, match="does not succeed"):
            collect(env, "escapes")
    finally:
        env.close()


def test_every_minibatch_holds_the_fraction_of_demonstrations(demos):
    cfg = load_service_config(SAC, [*ON, "protagonist.batch_size=16", "protagonist.learning_starts=1"]).protagonist
    learner = RoleLearner(7, 7, cfg, seed=3, demonstrations=demos)
    assert learner.demo_rows == 4 and len(learner.demonstrations) == len(demos["rewards"])
    rng = np.random.default_rng(0)
    n = 300  # replay rows: rewards 5.0, which no demonstration has (theirs are <= 0 or 1)
    learner.store(rng.uniform(-1, 1, (n, 7)).astype(np.float32), rng.uniform(-1, 1, (n, 7)).astype(np.float32),
                  np.full(n, 5.0, np.float32), rng.uniform(-1, 1, (n, 7)).astype(np.float32),
                  np.zeros(n, bool), np.zeros(n, bool), learn=False)
    batch = learner.sample(steps=6)
    assert batch.obs.shape == (96, 7) and batch.rewards.shape == (96,)
    from_demos = (batch.rewards != 5.0).reshape(6, 16)
    assert from_demos[:, -4:].all() and not from_demos[:, :-4].any()  # 4 of each step's 16 rows
    # the demonstration rows are real demonstration transitions, whole (obs, action, reward, next_obs agree)
    rows = torch.cat([batch.obs, batch.actions, batch.next_obs, batch.rewards[:, None]], 1)[batch.rewards != 5.0]
    table = np.concatenate([demos["obs"], demos["actions"], demos["next_obs"], demos["rewards"][:, None]], 1)
    for row in rows.numpy():
        assert np.abs(table - row).max(axis=1).min() < 1e-6
    # the replay buffer is not changed by them, nor counted for the owed-update rule
    assert len(learner.buffer) == n
    # and the updates take them: a gradient step runs on the mixed minibatches
    learner.owed = 2.0
    assert learner.pay() == 2 and learner.updates == 2


def test_without_the_option_nothing_changes(demos):
    cfg = load_service_config(SAC, ["protagonist.batch_size=8"]).protagonist
    plain, same = RoleLearner(7, 7, cfg, seed=1), RoleLearner(7, 7, cfg, seed=1)
    rng = np.random.default_rng(1)
    rows = [rng.uniform(-1, 1, (50, 7)).astype(np.float32) for _ in range(3)]
    for learner in (plain, same):
        learner.store(rows[0], rows[1], np.arange(50, dtype=np.float32), rows[2], np.zeros(50, bool),
                      np.zeros(50, bool), learn=False)
    a, b = plain.sample(3), same.buffer.sample(24)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y)
    with pytest.raises(ValueError):
        RoleLearner(7, 7, cfg, seed=1, demonstrations=demos)  # demonstrations the config did not ask for


def test_the_learner_core_builds_them_for_the_protagonist_only():
    cfg = load_service_config(CONFIGS / "disentangle.yaml", list(ON))
    protagonist = LearnerCore(cfg, "protagonist", 7, 7, DropCounter(), incarnation="p")
    adversary = LearnerCore(cfg, "adversary", 7, 7, DropCounter(), incarnation="a")
    assert protagonist.learner.demonstrations is not None and len(protagonist.learner.demonstrations) == 164
    assert adversary.learner.demonstrations is None
    assert len(protagonist.learner.buffer) == 0  # the replay starts empty: demonstrations are apart


def test_arl_train_runs_with_demonstrations(tmp_path):
    from common.arl.runner import train_from_file

    overrides = [*ON, "arl.iterations=1", "arl.protagonist_episodes=2", "protagonist.learning_starts=2",
                 "protagonist.batch_size=8"]
    summary = train_from_file(SAC, out=tmp_path, overrides=overrides, quiet=True)
    assert summary["episodes"] == 2 and summary["updates_protagonist"] > 0
    assert "demonstrations" in (tmp_path / "config.yaml").read_text()
