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
