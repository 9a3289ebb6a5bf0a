"""Faults that are not attacks: a learner or the coordinator SIGKILLed mid-phase is restarted by `arl run`
and loses nothing: counts exact, no episode counted twice, every transition in its learner's replay once."""

from __future__ import annotations

import json
import re
import signal
from pathlib import Path
from typing import Any

import numpy as np

from common.checkpoint_set import latest_set
from common.messages import Status
from common.sac.arrays import load_npz
from tests.test_service import check_complete_run, learner_counters, metrics, run_and_kill, transitions_sent


def check_replays_hold_every_transition_once(out: Path) -> None:
    """Every transition any actor sent is in its learner's newest replay, none twice, no seq hole."""
    sent = {"protagonist": 0, "adversary": 0}
    for role in sent:
        counters = learner_counters(out, role)
        found = latest_set(out / "checkpoints" / role)
        assert found is not None
        replay = load_npz(found.file("replay.npz"))
        rows = np.concatenate([replay["obs"], replay["actions"], replay["next_obs"]], axis=1)
        assert len(np.unique(rows, axis=0)) == len(rows), f"{role}: a transition is in the replay twice"
        assert len(rows) == counters["ingested"], role
        assert counters["seq_gaps"] == 0, role
        sent[role] = len(rows)
    assert sum(sent.values()) == transitions_sent(out)


def check_no_episode_counted_twice(out: Path) -> None:
    counted = [(m["actor_id"], m["episode_id"]) for m in metrics(out) if m["kind"] == "episode" and m["counted"]]
    assert len(counted) == len(set(counted)), "an episode is counted twice"


def test_a_learner_killed_mid_phase_is_restarted_and_its_replay_holds_every_transition_once(tmp_path: Path) -> None:
    ckpt = tmp_path / "checkpoints" / "protagonist"

    def ready(st: Status) -> bool:
        """Once a checkpoint set exists and more has been ingested since: that part is what would be lost
        without the actors' retain buffers."""
        found = latest_set(ckpt)
        return (found is not None and st.counters["ingested"] > found.meta.get("ingested", 0) + 40
                and st.counters["ingested"] > 200)

    proc = run_and_kill(tmp_path, ["arl.iterations=4", "arl.adversary_episodes=10", "arl.protagonist_episodes=10",
                                   "service.max_lag_steps=48", "service.checkpoint_every_updates=60"],
                        "learner_protagonist", ready)
    summary = check_complete_run(tmp_path, proc)
    assert summary["episodes"]["duplicates"] == 0
    restarts = [json.loads(line) for line in (tmp_path / "restarts.jsonl").read_text().splitlines()]
    assert [(r["service"], r["exit_code"]) for r in restarts] == [("learner_protagonist", -signal.SIGKILL)]
    left = [m for m in metrics(tmp_path) if m["kind"] == "membership" and m["service"] == "learner_protagonist"]
    events = [m["event"] for m in left]
    assert events[:3] == ["join", "leave", "join"], events  # the restart is in the run's metrics
    resent = 0
    for log in (tmp_path / "logs").glob("actor-*.log"):
        text = log.read_text()
        resent += sum(int(n) for n in re.findall(r"sent (\d+) batches again", text))
    assert resent > 0, "no actor sent anything again: the kill lost nothing to recover"
    check_replays_hold_every_transition_once(tmp_path)  # exactly once


def test_the_coordinator_killed_mid_phase_resumes_its_phase_and_counts_nothing_twice(tmp_path: Path) -> None:
    """SIGKILL in the middle of a phase, with tickets out and episodes counted in it: the supervisor starts
    it again, it resumes its state file (phase, counts, outstanding tickets) where it stood, the actors go on."""
    killed_at: dict[str, Any] = {}

    def ready(st: Status) -> bool:
        if st.counters["iteration"] >= 1 and 0 < st.counters["episodes_in_phase"] < st.counters["quota"] \
                and st.counters["tickets_out"] > 0:
            killed_at.update(iteration=st.counters["iteration"], phase=st.info["phase"],
                             counted=st.counters["episodes_counted"])
            return True
        return False

    proc = run_and_kill(tmp_path, ["arl.iterations=4", "arl.adversary_episodes=10", "arl.protagonist_episodes=10",
                                   "service.max_lag_steps=48"], "coordinator", ready)
    summary = check_complete_run(tmp_path, proc, tickets=False)  # an episode may come in twice (see below)
    assert summary["episodes"]["duplicates"] == 0
    restarts = [json.loads(line) for line in (tmp_path / "restarts.jsonl").read_text().splitlines()]
    assert [(r["service"], r["exit_code"]) for r in restarts] == [("coordinator", -signal.SIGKILL)]
    log = (tmp_path / "logs" / "coordinator.log").read_text()
    assert f"resumed: iteration {killed_at['iteration']}, phase {killed_at['phase']}" in log, log[-2000:]
    check_no_episode_counted_twice(tmp_path)
    check_replays_hold_every_transition_once(tmp_path)


def test_the_coordinator_state_never_counts_a_metrics_line_a_crash_lost(tmp_path: Path) -> None:
    """The state file is written only after the metrics lines it counts are flushed, and records how far
    they went; a resume drops lines written after it (a crash between the two writes)."""
    from types import SimpleNamespace

    from services.coordinator.loop import _persist, _truncate_metrics

    state, path = tmp_path / "coordinator_state.json", tmp_path / "metrics.jsonl"
    core = SimpleNamespace(snapshot=lambda: {"clock": {"phase": "adversary"}})
    with path.open("a") as metrics:
        metrics.write('{"kind": "episode", "counted": true}\n')  # still in the buffer: a SIGKILL would lose it
        _persist(state, core, metrics)  # type: ignore[arg-type]
        assert json.loads(state.read_text())["metrics_bytes"] == path.stat().st_size > 0  # flushed first
        metrics.write('{"kind": "episode", "counted": true, "after": "the state"}\n')
    _truncate_metrics(path, json.loads(state.read_text())["metrics_bytes"])
    assert path.read_text().splitlines() == ['{"kind": "episode", "counted": true}']
