"""``arl train`` is the serial wiring of the service's cores (services/serial.py), not a second implementation.

The same coordinator, learner and worker cores run in one thread with an in-memory bus in place of
Zenoh; these tests run a small config both ways and check that what the cores decide agrees.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
import yaml

from common.arl.runner import train_from_file
from tests.test_service import SMOKE, arl_run, check_complete_run, learner_counters, metrics

# learning_starts 0: every transition of a role's own phase owes updates_per_step (no ordering matters)
OVERRIDES = ["arl.iterations=2", "arl.adversary_episodes=4", "arl.protagonist_episodes=4",
             "protagonist.learning_starts=0", "adversary.learning_starts=0",
             "protagonist.updates_per_step=2.0", "adversary.updates_per_step=0.5"]
UPS = {"protagonist": 2.0, "adversary": 0.5}


def per_phase(episodes: list[dict[str, Any]]) -> Counter[str]:
    return Counter(f"{e['iteration']}/{e['phase']}" for e in episodes)


def own_phase_transitions(episodes: list[dict[str, Any]], repeat: int) -> dict[str, int]:
    """Transitions each role collected in its own phase, from the episode records: the protagonist's
    steps, and the adversary's decisions (one per ``adversary_action_repeat`` env steps, the last one short)."""
    return {"protagonist": sum(e["protagonist_steps"] for e in episodes if e["phase"] == "protagonist"),
            "adversary": sum(-(-e["adversary_steps"] // repeat) for e in episodes if e["phase"] == "adversary")}


def serial_episodes(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()
            if json.loads(line)["kind"] == "episode"]


def test_a_serial_run_is_a_function_of_its_config_and_seed(tmp_path: Path):
    """Two runs of one config and seed write the same episodes, evaluations and summary (times aside)."""
    def run(out: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Any]]:
        summary = train_from_file(SMOKE, out=out, overrides=OVERRIDES, quiet=True)
        rows = [{k: v for k, v in r.items() if k != "time_s"} for r in serial_episodes(out)]
        evals = json.loads((out / "evaluations.json").read_text())
        evals = [{k: v for k, v in e.items() if k != "time_s"} for e in evals]
        return rows, evals, {k: v for k, v in summary.items() if k != "wall_time_s"}

    assert run(tmp_path / "a") == run(tmp_path / "b")


@pytest.mark.slow
def test_arl_train_and_arl_run_with_one_actor_count_the_same_episodes_and_owe_updates_by_one_rule(tmp_path: Path):
    """The same small config run serially (``arl train``) and as the service with one actor (``arl run``).

    Per-phase episode counts are equal exactly. The updates per role cannot be: in ``arl run`` the actor
    acts with weights a few updates old, so its episodes (hence transitions, hence updates) differ from
    the serial run's, where the actor acts with each update's weights. What is the same is the rule, and
    it is checked exactly in both wirings: each role's updates are ``updates_per_step`` for each
    transition of its own phase (``learning_starts`` 0), rounded down, where the transitions are counted
    from the episodes the coordinator counted, and (``arl run``) equal what the learner says it ingested."""
    serial_out, run_out = tmp_path / "serial", tmp_path / "run"
    summary = train_from_file(SMOKE, out=serial_out, overrides=OVERRIDES, quiet=True)
    proc = arl_run(run_out, "service.actors=1", *OVERRIDES)
    check_complete_run(run_out, proc)
    repeat = yaml.safe_load((serial_out / "config.yaml").read_text())["arl"]["adversary_action_repeat"]

    serial = serial_episodes(serial_out)
    service = [m for m in metrics(run_out) if m["kind"] == "episode" and m["counted"]]
    assert per_phase(serial) == per_phase(service) == Counter(
        {"0/adversary": 4, "0/protagonist": 4, "1/adversary": 4, "1/protagonist": 4})
    assert summary["episodes"] == len(serial) == 16

    serial_own, service_own = own_phase_transitions(serial, repeat), own_phase_transitions(service, repeat)
    for role, ups in UPS.items():
        assert summary[f"updates_{role}"] == int(serial_own[role] * ups), role
        counters = learner_counters(run_out, role)
        assert counters["ingested_own_phase"] == counters["learned_transitions"] == service_own[role], role
        assert counters["updates"] == int(service_own[role] * ups), role
    print(f"own-phase transitions: serial {serial_own}, arl run {service_own}")
