"""Faults that are not attacks: a learner or the coordinator SIGKILLed mid-phase is restarted by `arl run`
and loses nothing: counts exact, no episode counted twice, every transition in its learner's replay once."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import pytest

from common.checkpoint_set import latest_set
from common.messages import Status
from tests.test_service import (
    SMOKE,
    Stepping,
    check_complete_run,
    check_replay_exactly_once,
    metrics,
    resent,
    run_and_kill,
    run_with_router_restart,
)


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
    # Exactly once: every transition any actor sent is in its learner's replay, none twice.
    assert resent(tmp_path, "restart") > 0, "no actor sent anything again: the kill lost nothing to recover"
    check_replay_exactly_once(tmp_path)


def test_a_learner_killed_once_the_run_is_done_gets_back_what_its_checkpoint_lacked(tmp_path: Path) -> None:
    """SIGKILL of the protagonist learner after it saw ``done``, before its final checkpoint set (its last set
    is old: a checkpoint every 100,000 updates): the supervisor restarts it from that set, and the actors,
    which stay at ``done`` until their learners confirm they hold every batch sent, send it the rest. The
    replay holds every transition once; before, the actors had left and what the set lacked was lost."""
    proc = run_and_kill(tmp_path, ["service.checkpoint_every_updates=100000"], "learner_protagonist",
                        lambda st: st.info.get("phase") == "done")
    check_complete_run(tmp_path, proc)
    restarts = [json.loads(line) for line in (tmp_path / "restarts.jsonl").read_text().splitlines()]
    assert [(r["service"], r["exit_code"]) for r in restarts] == [("learner_protagonist", -signal.SIGKILL)]
    assert resent(tmp_path, "restart") > 0, "no actor sent anything again"
    check_replay_exactly_once(tmp_path)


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
    check_replay_exactly_once(tmp_path)


def test_the_coordinator_killed_in_an_evaluation_round_runs_the_round_again(tmp_path: Path) -> None:
    """SIGKILL while an evaluation round is being run, with some of its starts reported: the restarted
    coordinator does not have their results (the state file holds the round, not its results) and the
    actors, still running, remember which starts of that ``eval_round`` they ran and would not run them
    again; it announces the round again under the next number, the actors run it, and the run completes."""
    killed_at: dict[str, Any] = {}

    def ready(st: Status) -> bool:
        if st.info["phase"] == "evaluation" and st.counters["episodes_eval_episodes"] >= 2:
            killed_at.update(eval_episodes=st.counters["episodes_eval_episodes"])
            return True
        return False

    # a long corridor and a long horizon: an untrained policy's evaluation episodes run their 300 steps, so
    # a round of its 39 starts lasts long enough to be caught in the middle
    proc = run_and_kill(tmp_path, ["arl.iterations=2", "env.kwargs.horizon=300",
                                   f"env.kwargs.layout={json.dumps(SNAKE)}", "service.ticket_lease_s=10"],
                        "coordinator", ready)
    summary = check_complete_run(tmp_path, proc, tickets=False)
    assert summary["episodes"]["duplicates"] == 0
    restarts = [json.loads(line) for line in (tmp_path / "restarts.jsonl").read_text().splitlines()]
    assert [(r["service"], r["exit_code"]) for r in restarts] == [("coordinator", -signal.SIGKILL)]
    log = (tmp_path / "logs" / "coordinator.log").read_text()
    assert "goes on as round 2" in log and "the coordinator restarted" in log, log[-3000:]
    rounds = [e["round"] for e in json.loads((tmp_path / "evaluations.json").read_text())]
    assert rounds == [2, 3], rounds  # round 1 was cut short and run again as 2
    check_no_episode_counted_twice(tmp_path)


def test_the_coordinator_state_never_counts_a_metrics_line_a_crash_lost(tmp_path: Path) -> None:
    """The state file is written only after the metrics lines it counts are flushed, and records how far
    they went; a resume drops lines written after it (a crash between the two writes)."""
    from types import SimpleNamespace

    from services.coordinator.loop import _state_record, _truncate_metrics
    from services.runtime import write_json_atomic

    state, path = tmp_path / "coordinator_state.json", tmp_path / "metrics.jsonl"
    core = SimpleNamespace(snapshot=lambda: {"clock": {"phase": "adversary"}})
    with path.open("a") as metrics:
        metrics.write('{"kind": "episode", "counted": true}\n')  # still in the buffer: a SIGKILL would lose it
        write_json_atomic(state, _state_record(core, metrics))  # type: ignore[arg-type]
        assert json.loads(state.read_text())["metrics_bytes"] == path.stat().st_size > 0  # flushed first
        metrics.write('{"kind": "episode", "counted": true, "after": "the state"}\n')
    _truncate_metrics(path, json.loads(state.read_text())["metrics_bytes"])
    assert path.read_text().splitlines() == ['{"kind": "episode", "counted": true}']


SNAKE = ["###########", "#S........#", "#########.#", "#.........#", "#.#########", "#........G#", "###########"]
"""A corridor 27 cells long from start to goal: an untrained policy's episode runs to its horizon."""


def test_batches_lost_while_a_learner_is_frozen_past_its_link_lease_are_sent_again(tmp_path: Path) -> None:
    """The protagonist learner SIGSTOPped for 3 s (a hung process, a VM paused) while the actors step inside
    long protagonist episodes with credit to spare: after the 1 s link lease the router closes its link and
    what the actors put meanwhile is lost, every time (a router kill on an idle machine sometimes lost
    nothing). SIGCONT: its session connects again, its status shows the holes, the actors send those
    batches again; counts exact, every transition any actor sent in its learner's replay once."""
    def freeze(pid: int) -> None:
        os.kill(pid, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(pid, signal.SIGCONT)

    overrides = ["arl.iterations=3", "arl.adversary_episodes=4", "arl.protagonist_episodes=16",
                 "env.kwargs.horizon=400", f"env.kwargs.layout={json.dumps(SNAKE)}", "service.batch_transitions=32",
                 "service.max_lag_steps=20000", "protagonist.buffer_size=100000", "adversary.buffer_size=100000",
                 "protagonist.updates_per_step=0.2", "adversary.updates_per_step=0.2"]
    proc = run_and_kill(tmp_path, overrides, "learner_protagonist",
                        lambda st: st.info.get("phase") == "protagonist" and st.counters["ingested"] > 400,
                        act=freeze)
    summary = check_complete_run(tmp_path, proc, tickets=False)
    assert summary["episodes"]["duplicates"] == 0
    assert not (tmp_path / "restarts.jsonl").exists()  # frozen, not killed: nothing restarted
    assert resent(tmp_path, "lost") > 0, "the freeze lost nothing in transit"
    sizes = check_replay_exactly_once(tmp_path)
    print(f"learner frozen: {resent(tmp_path, 'lost')} batches resent, replay {sizes}")


def test_batches_lost_in_a_router_outage_are_sent_again_and_the_replay_holds_each_once(tmp_path: Path) -> None:
    """The router SIGKILLed mid-episode (actor-0's step count moving in a protagonist phase), twice, with no
    learner restart, while the actors are inside long episodes (a long corridor to the goal, so an untrained
    policy's episode runs its 400-step horizon; batches of 32; credit to spare): they go on stepping and
    putting batches while it is gone, and those are lost in transit. Their learners' status shows the
    holes (``info.received``); the actors send those batches again: counts exact, and every transition
    any actor sent is in its learner's replay exactly once, no seq gap left."""
    # Iterations enough that a whole one follows the second outage: batches lost in the run's last seconds
    # are not sent again (an actor leaves at `done` with what it holds; docs/reliability.md, still open):
    # with 2, the idle CI machine ended the run before the resend (12 seq gaps left).
    overrides = ["arl.iterations=4", "arl.adversary_episodes=8", "arl.protagonist_episodes=16",
                 "env.kwargs.horizon=400", f"env.kwargs.layout={json.dumps(SNAKE)}", "service.batch_transitions=32",
                 "service.max_lag_steps=20000", "protagonist.buffer_size=100000", "adversary.buffer_size=100000",
                 "protagonist.updates_per_step=0.2", "adversary.updates_per_step=0.2"]
    with Stepping("actor-0", "protagonist") as stepping:
        # Two episodes of the phase counted first: the actors hold their tickets' ids (fetched by a query,
        # which an outage at the phase's start would hold up, so that nothing is stepped or lost) and are
        # inside their next episodes, with most of the phase's 16 still to run (at 8, a phase could end
        # within the outage: 1 run in 3 lost nothing).
        proc = run_with_router_restart(tmp_path, SMOKE, overrides, 1, outage_s=1.5, phases=("protagonist",),
                                       in_phase=2, ready=stepping, outages=2)
    summary = check_complete_run(tmp_path, proc, tickets=False)  # a ticket given up in the flap may run twice
    assert summary["episodes"]["duplicates"] == 0
    if resent(tmp_path, "lost") == 0:  # the outages lost nothing (seen on an idle machine): nothing to resend
        pytest.skip("neither outage lost a batch in transit this time: the resend was not exercised")
    assert resent(tmp_path, "restart") == 0  # no learner restarted: the resends are of batches lost in transit
    sizes = check_replay_exactly_once(tmp_path)
    print(f"router outage: {resent(tmp_path, 'lost')} batches resent, replay {sizes}")
