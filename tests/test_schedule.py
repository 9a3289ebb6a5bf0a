"""The phase clock of Algorithm 1 and the ARL hyperparameter checks."""

from __future__ import annotations

import pytest

from common.arl.config import ARLConfig
from common.arl.schedule import ADVERSARY, DONE, PROTAGONIST, PhaseClock
from common.config import ConfigError, parse


def test_phases_alternate_with_exact_quotas():
    clock = PhaseClock(adversary_episodes=2, protagonist_episodes=3, iterations=2)
    seen = []
    while not clock.done:
        seen.append((clock.iteration, clock.phase))
        clock.record(clock.iteration, clock.phase)
    assert seen == [(0, ADVERSARY)] * 2 + [(0, PROTAGONIST)] * 3 + [(1, ADVERSARY)] * 2 + [(1, PROTAGONIST)] * 3
    assert clock.phase == DONE and clock.quota == 0


def test_an_episode_counts_in_the_phase_it_started_in():
    clock = PhaseClock(adversary_episodes=2, protagonist_episodes=2, iterations=1)
    assert not clock.record(0, ADVERSARY)
    assert clock.record(0, ADVERSARY)  # quota reached: protagonist phase
    # a straggler that started in the adversary phase finishes late: it is not counted again
    assert not clock.record(0, ADVERSARY)
    assert clock.episodes_in_phase == 0 and clock.phase == PROTAGONIST
    assert not clock.record(0, PROTAGONIST)
    assert clock.record(0, PROTAGONIST)
    assert clock.done
    assert not clock.record(0, PROTAGONIST)


def test_zero_adversary_episodes_skip_the_adversary_phase():
    clock = PhaseClock(adversary_episodes=0, protagonist_episodes=1, iterations=3)
    phases = []
    while not clock.done:
        phases.append(clock.phase)
        clock.record(clock.iteration, clock.phase)
    assert phases == [PROTAGONIST] * 3


def test_arl_config_rejects_inconsistent_baselines():
    assert parse(ARLConfig, {"adversary": "none", "adversary_horizon": 0, "adversary_episodes": 0})
    assert parse(ARLConfig, {"adversary": "random", "adversary_horizon": 5, "adversary_episodes": 0})
    with pytest.raises(ConfigError) as err:
        parse(ARLConfig, {"adversary": "none", "adversary_horizon": 3, "adversary_episodes": 4,
                          "iterations": 0})
    keys = sorted(e.split(":")[0] for e in err.value.errors)
    assert keys == ["adversary_episodes", "adversary_horizon", "iterations"], err.value.errors
    with pytest.raises(ConfigError, match="adversary_horizon: a 'sac' adversary needs at least 1 step"):
        parse(ARLConfig, {"adversary": "sac", "adversary_horizon": 0})
    with pytest.raises(ConfigError, match="must be one of"):
        parse(ARLConfig, {"adversary": "greedy"})


def test_the_adversary_horizon_is_fixed_unless_a_minimum_makes_it_a_uniform_draw():
    import numpy as np

    from common.arl.config import ARLConfig

    rng = np.random.default_rng(0)
    assert ARLConfig(adversary_horizon=100).draw_adversary_horizon(rng) == 100
    drawn = [ARLConfig(adversary_horizon=10, adversary_horizon_min=3).draw_adversary_horizon(rng) for _ in range(2000)]
    assert set(drawn) == set(range(3, 11))  # both ends included, nothing outside
    assert abs(np.mean(drawn) - 6.5) < 0.15


def test_the_adversary_extensions_are_checked_and_each_error_names_its_key():
    from common.arl.config import ARLConfig

    errors = ARLConfig(adversary_horizon=10, adversary_horizon_min=11, adversary_action_repeat=0,
                       adversary_epsilon=1.5).validate()
    assert any(e.startswith("adversary_horizon_min:") for e in errors)
    assert any(e.startswith("adversary_action_repeat:") for e in errors)
    assert any(e.startswith("adversary_epsilon:") for e in errors)
    assert any(e.startswith("adversary_epsilon:") and "'sac'" in e
               for e in ARLConfig(adversary="random", adversary_episodes=0, adversary_epsilon=0.1).validate())


def test_a_share_of_protagonist_episodes_gets_the_random_adversary_and_no_draw_is_made_without_it():
    import numpy as np

    from common.arl.config import ARLConfig

    rng = np.random.default_rng(1)
    mixed = ARLConfig(adversary_random_share=0.3)
    picks = [mixed.random_adversary_episode("protagonist", rng) for _ in range(4000)]
    assert 0.27 < np.mean(picks) < 0.33
    assert not any(mixed.random_adversary_episode("adversary", rng) for _ in range(100))  # it learns on-policy
    state = rng.bit_generator.state
    assert not ARLConfig().random_adversary_episode("protagonist", rng)
    assert rng.bit_generator.state == state
