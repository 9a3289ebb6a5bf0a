"""The attacks of issue #10 against a running ``arl run`` (real processes, real Zenoh on 127.0.0.1).

Two layers, each tested on its own:

- **secure by default**: with an actor's credentials (leaked), fake weights, a fake ``done`` and another
  role's keys are refused by the router; reports as a real actor (``actor-0``) count for nothing without
  its ticket ids, which only its own secret gets; nothing is adopted, nobody exits, the run completes
  exactly;
- **defence in depth**: in an ``insecure`` run (so every message reaches the services, as it would with
  a router misconfigured), the services themselves reject weights of another architecture, a fake
  ``done`` or seq jump, episode reports from an actor never admitted or without a ticket, transitions
  from an actor never admitted and replayed batches; each rejection is counted by reason in the
  services' status, and the run completes with exact counts.

Every loop here is bounded; every session is closed; processes are stopped by PID only.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from common.keys import RunKeys
from common.messages import PhaseAnnouncement, Tickets, TransitionBatch, encode
from common.service_config import ServiceConfig
from common.zenoh_session import loopback_client_config, open_session
from services.launch import query_status
from tests.test_hostile import HOSTILE
from tests.test_service import ROOT, SMOKE, _env, check_complete_run, learner_counters, transitions_sent

BLOCK = zenoh.CongestionControl.BLOCK
HUGE = 10**12
# Long enough to attack it mid-run (~5 iterations a second here), short enough for CI: 120 iterations of 4 + 4.
RUN_ARGS = ["arl.iterations=120", "service.actors=2"]


def _launch(out: Path, *overrides: str) -> subprocess.Popen[str]:
    args = [sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(out), "--quiet"]
    for item in [*RUN_ARGS, *overrides]:
        args += ["--set", item]
    return subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_counting(out: Path, launcher: subprocess.Popen[str], at_least: int = 2, timeout_s: float = 90) -> None:
    state = out / "coordinator_state.json"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert launcher.poll() is None, launcher.communicate()[0]
        if state.is_file() and json.loads(state.read_text())["totals"]["counted"] >= at_least:
            return
        time.sleep(0.05)
    raise AssertionError("the run did not start counting")


def _finish(out: Path, launcher: subprocess.Popen[str]) -> subprocess.CompletedProcess[str]:
    try:
        text, _ = launcher.communicate(timeout=150)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            launcher.wait(timeout=30)
    return subprocess.CompletedProcess(launcher.args, launcher.returncode, text, "")


def _cfg(out: Path) -> dict[str, Any]:
    return yaml.safe_load((out / "config.yaml").read_text())


def _statuses(session: zenoh.Session, keys: RunKeys) -> dict[str, Any]:
    return {st.process_id: st for st in query_status(session, keys, timeout_s=1.0)}


# The forged messages: bench/hostile.py's builders (its hostile load sends them by the ten thousand).
_weights = HOSTILE.forged_weights
_done = HOSTILE.forged_done
_report = HOSTILE.forged_report
_batch = HOSTILE.forged_batch


def _all_alive(session: zenoh.Session, keys: RunKeys) -> set[str]:
    return set(_statuses(session, keys))


EVERYONE = {"coordinator", "learner_protagonist", "learner_adversary", "actor-0", "actor-1"}


@pytest.mark.slow
def test_an_actors_leaked_credentials_cannot_take_a_secure_run_over(tmp_path: Path) -> None:
    launcher = _launch(tmp_path)
    _wait_counting(tmp_path, launcher)
    cfg = _cfg(tmp_path)
    keys = RunKeys(cfg["service"]["run_id"])
    port = cfg["service"]["router_port"]
    svc = ServiceConfig(run_id=keys.run_id, credentials=cfg["service"]["credentials"])
    with open_session(svc.zenoh_client([f"tcp/127.0.0.1:{port}"], "actor")) as thief, \
            open_session(svc.zenoh_client([f"tcp/127.0.0.1:{port}"], "observer")) as observer:
        time.sleep(0.5)
        for _ in range(5):  # (1) fake weights with a high version, (2) another architecture, (3) done
            thief.put(keys.weights("protagonist"), _weights(keys, "protagonist", HUGE), congestion_control=BLOCK)
            thief.put(keys.weights("adversary"), _weights(keys, "adversary", HUGE, obs_dim=5),
                      congestion_control=BLOCK)
            thief.put(keys.value("protagonist"), _weights(keys, "protagonist", HUGE), congestion_control=BLOCK)
            thief.put(keys.phase, _done(keys, HUGE), congestion_control=BLOCK)
            time.sleep(0.1)
        # The thief may still read what actors read, but not what the coordinator holds for itself.
        assert [r for r in thief.get(keys.status_sub(), timeout=1.0) if r.ok is not None] == []
        # (5) as actor-0: its ticket ids are 62 random bits, and only actor-0's secret gets them.
        ask = encode(Tickets(run_id=keys.run_id, actor_id="actor-0", secret="guess", iteration=0,
                             phase="adversary", ids=()))
        assert [r for r in thief.get(keys.tickets("actor-0"), payload=ask, timeout=1.0) if r.ok is not None] == []
        state = json.loads((tmp_path / "coordinator_state.json").read_text())
        it, ph = state["clock"]["iteration"], state["clock"]["phase"]
        for episode_id in range(20):  # the episode ids actor-0 would have used before tickets had ids
            thief.put(keys.episodes("actor-0"), _report(keys, "actor-0", episode_id, it, ph),
                      congestion_control=BLOCK)
        thief.put(keys.episodes("mallory"), _report(keys, "mallory", 1, it, ph), congestion_control=BLOCK)
        time.sleep(1.0)
        st = _statuses(observer, keys)
        assert set(st) >= EVERYONE, sorted(st)  # nobody exited
        for actor in ("actor-0", "actor-1"):
            assert st[actor].counters["protagonist_version"] < HUGE
            assert st[actor].counters["adversary_version"] < HUGE
        versions = st["coordinator"].info["versions"]
        assert max(versions.values()) < HUGE, versions  # nothing fake cached
        deadline = time.monotonic() + 20
        while not {"wrong_secret", "no_ticket", "not_admitted"} <= set(st["coordinator"].dropped):
            assert time.monotonic() < deadline, st["coordinator"].dropped
            time.sleep(0.2)
            st = _statuses(observer, keys)
    proc = _finish(tmp_path, launcher)
    check_complete_run(tmp_path, proc)
    assert "INSECURE" not in proc.stdout


@pytest.mark.slow
def test_an_actors_own_leaked_credentials_cannot_feed_a_learner_as_another_actor(tmp_path: Path) -> None:
    """``arl run`` gives each actor a principal of its own: with actor-0's (leaked), transitions and
    episode reports under actor-1's keys are denied at the router, so none reaches a replay buffer (with
    the shared ``actor`` principal, the same batches at seqs actor-1 had not used would be ingested:
    ``test_batches_forged_at_a_real_actors_next_seqs_do_not_stall_the_run``)."""
    launcher = _launch(tmp_path, "arl.iterations=30")
    _wait_counting(tmp_path, launcher)
    cfg = _cfg(tmp_path)
    keys = RunKeys(cfg["service"]["run_id"])
    svc = ServiceConfig(run_id=keys.run_id, credentials=cfg["service"]["credentials"])
    with open_session(svc.zenoh_client([f"tcp/127.0.0.1:{cfg['service']['router_port']}"], "actor.actor-0")) as thief:
        state = json.loads((tmp_path / "coordinator_state.json").read_text())
        it, ph = state["clock"]["iteration"], state["clock"]["phase"]
        time.sleep(0.5)
        for seq in range(50):
            for role in ("protagonist", "adversary"):
                thief.put(keys.transitions(role, "actor-1"), _batch(keys, "actor-1", seq, role=role),
                          congestion_control=BLOCK)
            thief.put(keys.episodes("actor-1"), _report(keys, "actor-1", seq, it, ph), congestion_control=BLOCK)
        time.sleep(1.0)
    proc = _finish(tmp_path, launcher)
    check_complete_run(tmp_path, proc)
    ingested = sum(learner_counters(tmp_path, role)["ingested"] for role in ("protagonist", "adversary"))
    assert ingested == transitions_sent(tmp_path)  # only what the real actors sent: 800 forged, none taken


@pytest.mark.slow
def test_the_services_reject_what_the_router_would_have_refused(tmp_path: Path) -> None:
    launcher = _launch(tmp_path, "service.insecure=true")
    _wait_counting(tmp_path, launcher)
    cfg = _cfg(tmp_path)
    keys = RunKeys(cfg["service"]["run_id"])
    port = cfg["service"]["router_port"]
    captured: list[bytes] = []
    with open_session(loopback_client_config(port)) as mallory:
        sub = mallory.declare_subscriber(keys.transitions_sub("protagonist"),
                                         lambda s: captured.append(s.payload.to_bytes()))
        deadline = time.monotonic() + 60
        while not captured and time.monotonic() < deadline:
            time.sleep(0.05)
        assert captured, "no protagonist batch seen to replay"
        sub.undeclare()
        state = json.loads((tmp_path / "coordinator_state.json").read_text())
        it, ph = state["clock"]["iteration"], state["clock"]["phase"]
        for i in range(3):
            # (2) another architecture, at a version above anything real
            mallory.put(keys.weights("protagonist"), _weights(keys, "protagonist", HUGE, obs_dim=5),
                        congestion_control=BLOCK)
            # (3) done, with a huge seq and with a plausible one
            mallory.put(keys.phase, _done(keys, HUGE), congestion_control=BLOCK)
            # (5) reports from an actor never admitted
            mallory.put(keys.episodes("mallory"), _report(keys, "mallory", 10**9 + i, it, ph), congestion_control=BLOCK)
            # (6) transitions from an actor never admitted, and a replay of a real batch
            mallory.put(keys.transitions("protagonist", "mallory"), _batch(keys, "mallory", i),
                        congestion_control=BLOCK)
            mallory.put(keys.transitions("protagonist", _actor_of(keys, captured[0])), captured[0],
                        congestion_control=BLOCK)
            time.sleep(0.1)
        want = {"coordinator": {"wrong_shape", "not_admitted"},
                "learner_protagonist": {"unconfirmed_done", "not_admitted", "duplicate"},
                "learner_adversary": {"unconfirmed_done"},
                "actor-0": {"wrong_shape", "unconfirmed_done"}, "actor-1": {"wrong_shape", "unconfirmed_done"}}
        seen: dict[str, set[str]] = {}
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            st = _statuses(mallory, keys)
            seen = {pid: set(s.dropped) for pid, s in st.items()}
            if all(want[p] <= seen.get(p, set()) for p in want):
                break
            time.sleep(0.2)
        assert all(want[p] <= seen.get(p, set()) for p in want), seen
        assert set(_statuses(mallory, keys)) >= EVERYONE  # nobody exited
    proc = _finish(tmp_path, launcher)
    check_complete_run(tmp_path, proc)  # exact counts: nothing fake counted, every real episode counted
    assert "INSECURE" in proc.stdout  # the open mode says so
    for name in ("actor-0", "coordinator", "learner_protagonist", "router"):
        assert "INSECURE" in (tmp_path / "logs" / f"{name}.log").read_text(), name
    episodes = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert not [m for m in episodes if m["kind"] == "episode" and m["actor_id"] == "mallory"]


def _actor_of(keys: RunKeys, data: bytes) -> str:
    from common.messages import RunShape, decode_as

    return decode_as(data, RunShape(keys.run_id, 2, 2), TransitionBatch).actor_id


def test_a_done_or_seq_jump_is_believed_only_when_the_coordinator_confirms_it() -> None:
    from common.messages import DropCounter
    from services.guard import MAX_SEQ_JUMP, PhaseGate

    def ann(seq: int, phase: str = "adversary") -> PhaseAnnouncement:
        return PhaseAnnouncement(
            run_id="r", seq=seq, iteration=0, iterations=1, phase=phase, quota=1, counted=0,  # type: ignore[arg-type]
            adversary_version=0, protagonist_version=0, value_version=0, credits=None, tickets=None,
            eval_round=0, eval_version=0, eval_starts=None)

    drops = DropCounter()
    gate = PhaseGate(drops)
    assert gate.offer(ann(0), trusted=True) is not None
    assert gate.offer(ann(1)) is not None  # the next one: applied at once
    assert gate.offer(ann(HUGE, "done")) is None and gate.offer(ann(2, "done")) is None  # held
    assert gate.offer(ann(3 + MAX_SEQ_JUMP)) is None  # held
    assert gate.pending()
    applied = gate.resolve([ann(2)])  # the coordinator says: seq 2, adversary
    assert applied is not None and applied.seq == 2 and gate.phase == "adversary"
    assert drops.snapshot() == {"unconfirmed_done": 2, "seq_jump": 1}
    assert gate.offer(ann(3, "done")) is None
    assert gate.resolve([]) is None and gate.pending()  # no answer yet: asked again later
    assert gate.resolve([ann(3, "done")]) is not None and gate.phase == "done"  # the real end


def _forged(keys: RunKeys, actor_id: str, seq: int) -> bytes:
    """A one-transition protagonist batch under ``actor_id`` (adversary phase: it owes no update)."""
    return HOSTILE.forged_batch(keys, actor_id, seq, n=1, phase="adversary", reward=0.0, terminated=False)


@pytest.mark.slow
def test_batches_forged_at_a_real_actors_next_seqs_do_not_stall_the_run(tmp_path: Path) -> None:
    """Issue #10 case 7, reproduced: one-transition batches forged under ``actor-0`` at the seqs it would
    use next (an actor's leaked credentials may publish under any actor id; here the run is insecure so
    that the forger can read the seq actor-0 is at) made its real batches "duplicates" (the same
    ``(actor, seq)``): the protagonist learner stopped ingesting them, and the credit pool lost every
    transition in them. Enough of them stall a run for good (2,000 forged seqs against a default
    120-iteration run: no episode counted after iteration 72, every actor out of credit; docs/reliability.md).
    The learner now tells a replay by its bytes: every real transition is ingested (exactly: what the
    actors sent, plus the 30 forged ones), only the true replay is a duplicate, the counts are exact."""
    launcher = _launch(tmp_path, "arl.iterations=30", "service.insecure=true")
    _wait_counting(tmp_path, launcher)
    cfg = _cfg(tmp_path)
    keys = RunKeys(cfg["service"]["run_id"])
    seqs: list[int] = []
    with open_session(loopback_client_config(cfg["service"]["router_port"])) as thief:
        sub = thief.declare_subscriber(keys.transitions("protagonist", "actor-0"),
                                       lambda s: seqs.append(_seq_of(keys, s.payload.to_bytes())))
        deadline = time.monotonic() + 60
        while not seqs and time.monotonic() < deadline:
            time.sleep(0.01)
        sub.undeclare()
        assert seqs, "no batch of actor-0 seen"
        for seq in range(max(seqs) + 1, max(seqs) + 31):
            thief.put(keys.transitions("protagonist", "actor-0"), _forged(keys, "actor-0", seq),
                      congestion_control=BLOCK)
        replay = _forged(keys, "actor-0", max(seqs) + 30)
        thief.put(keys.transitions("protagonist", "actor-0"), replay, congestion_control=BLOCK)  # the same bytes
        time.sleep(1.0)
    proc = _finish(tmp_path, launcher)
    check_complete_run(tmp_path, proc)
    ingested = sum(learner_counters(tmp_path, role)["ingested"] for role in ("protagonist", "adversary"))
    assert ingested == transitions_sent(tmp_path) + 30  # no real batch lost, each forged one taken once
    log = (tmp_path / "logs" / "learner_protagonist.log").read_text()
    assert re.search(r"'duplicate': 1[,}]", log), log[-2000:]  # the replay of the same bytes, and only it


def _seq_of(keys: RunKeys, data: bytes) -> int:
    from common.messages import RunShape, decode_as

    return decode_as(data, RunShape(keys.run_id, 2, 2), TransitionBatch).seq


def test_a_replay_is_told_by_its_bytes_so_a_forged_seq_does_not_shadow_the_real_batch() -> None:
    from services.guard import SeqSeen

    seen = SeqSeen()
    assert seen.first_time("actor-0", 7, b"forged")
    assert seen.first_time("actor-0", 7, b"real")  # the real batch of that seq is still ingested
    assert not seen.first_time("actor-0", 7, b"real")  # a replay of it is not
    assert not seen.first_time("actor-0", 7, b"forged")
    assert seen.first_time("actor-1", 7, b"real")
