"""The learner's core (:class:`services.learner_core.LearnerCore`) driven directly, in milliseconds: no Zenoh,
no process, time passed in. Ingest and de-duplication, the owed-update rule (the same as ``arl train``'s),
versions above the run's, checkpoint sets and their durable watermarks, and a status at any moment.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.arl.learner import RoleLearner
from common.checkpoint_set import latest_set
from common.messages import DropCounter, PhaseAnnouncement, TransitionBatch, Weights, encode, seq_start
from common.service_config import ServiceRunConfig, load_service_config, run_shape
from services.learner_core import DRAIN_S, RESTARTED_DRAIN_S, UPDATES_PER_TURN, LearnerCore, load_set, save_set

SMOKE = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"
OBS, ACT = 2, 2  # the smoke maze's
T0 = 1_800_000_000.0


def config(*overrides: str) -> ServiceRunConfig:
    return load_service_config(SMOKE, list(overrides))


def core_of(role: str = "protagonist", *overrides: str) -> LearnerCore:
    return LearnerCore(config(*overrides), role, OBS, ACT, DropCounter(), incarnation=f"inc-{role}")


def batch(actor: str, seq: int, n: int, phase: str = "protagonist", role: str = "protagonist", version: int = 0,
          salt: float = 0.0) -> tuple[TransitionBatch, bytes]:
    rng = np.random.default_rng(seq + int(salt * 1000))
    msg = TransitionBatch(
        run_id="smoke", role=role, actor_id=actor, seq=seq, iteration=0, phase=phase,  # type: ignore[arg-type]
        episode_ids=np.zeros(n, np.int64), policy_versions=np.full(n, version, np.int64),
        obs=rng.uniform(-1, 1, (n, OBS)).astype(np.float32), actions=rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
        rewards=np.full(n, salt, np.float32), next_obs=rng.uniform(-1, 1, (n, OBS)).astype(np.float32),
        terminated=np.zeros(n, bool), truncated=np.zeros(n, bool))
    return msg, encode(msg)


def announcement(phase: str, seq: int = 1, credits: dict[str, int] | None = None) -> PhaseAnnouncement:
    return PhaseAnnouncement(run_id="smoke", seq=seq, iteration=0, iterations=2, phase=phase,  # type: ignore[arg-type]
                             quota=4, counted=0, adversary_version=0, protagonist_version=0, value_version=0,
                             credits=credits, tickets=None, eval_round=0, eval_version=0, eval_starts=None)


def test_the_owed_rule_is_arl_trains_at_learning_starts() -> None:
    """The transition that makes the buffer hold ``learning_starts`` is the first that owes, in the service
    as in ``arl train`` (RoleLearner.add): the learner loop had its own rule, one transition later."""
    for ups in (1.0, 0.5, 2.0):
        overrides = ("protagonist.learning_starts=32", f"protagonist.updates_per_step={ups}")
        core = core_of("protagonist", *overrides)
        reference = RoleLearner(OBS, ACT, config(*overrides).protagonist, seed=0)
        for seq in range(5):  # 5 batches of 8: the 32nd transition is the last of the 4th batch
            msg, data = batch("a0", seq, 8)
            assert core.ingest(msg, data, T0)
            for i in range(msg.n):
                reference.add(msg.obs[i], msg.actions[i], float(msg.rewards[i]), msg.next_obs[i], False, False,
                              learn=True)
        assert core.counters.learned_transitions == 40 - 32 + 1, ups
        assert core.learner.owed == pytest.approx(reference.updates + reference.owed), ups
        assert reference.updates == int(9 * ups)


def test_a_batch_is_ingested_once_from_an_admitted_actor_and_only_its_own_phase_owes() -> None:
    core = core_of("protagonist", "protagonist.learning_starts=0", "service.max_staleness_versions=3")
    drops = core.drops
    msg, data = batch("a0", 0, 8)
    assert core.ingest(msg, data, T0)
    assert not core.ingest(msg, data, T0) and drops["duplicate"] == 1  # a replay: the same bytes
    forged, forged_data = batch("a0", 1, 8, salt=0.5)
    real, real_data = batch("a0", 1, 8, salt=0.25)
    assert core.ingest(forged, forged_data, T0) and core.ingest(real, real_data, T0)  # a forged seq shadows nothing
    other_phase, data2 = batch("a0", 2, 8, phase="adversary")
    assert core.ingest(other_phase, data2, T0)  # stored, owes nothing
    assert core.counters.ingested == 32 and core.counters.ingested_own_phase == 24 and len(core.learner.buffer) == 32
    assert core.learner.owed == 24 and core.status(T0, 0).counters["backlog"] == 24
    core.phase_applied(announcement("protagonist", credits={"a0": 100}))
    stranger, data3 = batch("a9", 0, 8)
    assert not core.ingest(stranger, data3, T0) and drops["not_admitted"] == 1
    core.counters.version = 10
    stale, data4 = batch("a0", 3, 8, version=6)  # 4 versions behind, over the 3 allowed
    assert not core.ingest(stale, data4, T0) and drops["stale"] == 1
    assert core.counters.ingested == 40 and len(core.learner.buffer) == 32  # counted as done, not stored
    assert not core.sender_ok(msg, "a1") and not core.sender_ok(batch("a0", 4, 1, role="adversary")[0], "a0")
    assert drops["wrong_sender"] == 2 and core.sender_ok(msg, "a0")


def test_updates_are_paid_a_few_per_turn_and_a_version_follows_every_weights_every_updates() -> None:
    core = core_of("protagonist", "protagonist.learning_starts=0", "service.weights_every_updates=20")
    start = core.start(T0)
    assert [(w.net, w.version) for w in start.weights] == [("policy", 0), ("value", 0)]
    msg, data = batch("a0", 0, 40)
    core.ingest(msg, data, T0)
    versions = []
    for turn_no in range(5):
        turn = core.work(T0 + 0.01 * turn_no, 0)
        versions += [w.version for w in turn.weights if w.net == "policy"]
        assert core.counters.updates == UPDATES_PER_TURN * (turn_no + 1)
    assert core.idle() and core.counters.updates == 40 and core.learner.agent.num_updates == 40
    assert versions == [1]  # at the turn that reached 20 updates (24): 16 since
    core.phase_applied(announcement("adversary"))  # its phase is over and nothing is owed: hand the rest over
    assert [(w.net, w.version) for w in core.work(T0 + 0.1, 0).weights] == [("policy", 2), ("value", 2)]


def test_the_adversary_owes_until_a_value_net_arrives_and_hands_over_its_last_version() -> None:
    core = core_of("adversary", "adversary.learning_starts=0", "service.weights_every_updates=1000")
    core.start(T0)
    msg, data = batch("a0", 0, 16, phase="adversary", role="adversary")
    core.ingest(msg, data, T0)
    assert core.work(T0, 0).weights == [] and core.counters.updates == 0 and core.learner.owed == 16
    value = core_of("protagonist").start(T0).weights[1]
    core.value_received(Weights(run_id="smoke", role="protagonist", net="policy", version=5,
                                tensors=value.tensors, meta={}))
    assert core.drops["wrong_key"] == 1
    core.value_received(value)
    core.phase_applied(announcement("adversary"))
    core.work(T0, 0)
    assert core.counters.updates == UPDATES_PER_TURN and core.counters.value_version == value.version
    core.phase_applied(announcement("protagonist", seq=2))  # its phase is over: pay the rest, hand the version over
    turn = core.work(T0 + 0.1, 0)
    assert core.idle() and [w.version for w in turn.weights] == [1]
    assert core.work(T0 + 0.2, 0).weights == []  # once; the same version again only after REPUBLISH_S


def test_a_restarted_learner_goes_on_above_the_version_the_run_holds() -> None:
    core = core_of("protagonist")
    held = core_of("protagonist").start(T0).weights[0]
    again = Weights(run_id="smoke", role="protagonist", net="policy", version=7, tensors=held.tensors, meta={})
    assert core.run_holds(again) == "the run already has version 7 of protagonist: going on from 8"
    older = Weights(run_id="smoke", role="protagonist", net="policy", version=3, tensors=held.tensors, meta={})
    assert core.run_holds(older) is None and core.counters.version == 8
    assert [w.version for w in core.start(T0).weights] == [8, 8]  # policy and V_P


def test_a_resume_from_a_checkpoint_set_keeps_counts_replay_seen_batches_and_durable_watermarks(tmp_path: Path) -> None:
    core = core_of("protagonist", "protagonist.learning_starts=0")
    first = seq_start(T0)
    sent = {seq: batch("a0", first + seq, 4) for seq in (0, 1, 2, 3, 5)}  # 4 is lost in transit
    for msg, data in sent.values():
        core.ingest(msg, data, T0)
    core.work(T0, 0)
    assert core.status(T0, 0).info["durable"] == {}  # nothing durable before the first set
    save_set(core, tmp_path, T0 + 1)
    assert core.status(T0, 0).info["durable"] == {"a0": first + 3}
    assert core.counters.seq_gaps == 1
    resumed = core_of("protagonist", "protagonist.learning_starts=0")
    resumed.incarnation = "inc-second"
    line = load_set(resumed, tmp_path)
    assert line == f"resumed from {latest_set(tmp_path).path}: 8 updates, version 0"  # type: ignore[union-attr]
    assert resumed.counters == core.counters and resumed.learner.owed == core.learner.owed == 12
    assert len(resumed.learner.buffer) == 20 and resumed.learner.agent.num_updates == 8
    st = resumed.status(T0 + 2, 0)
    assert st.info["durable"] == {"a0": first + 3} and st.info["incarnation"] == "inc-second"
    assert st.info["ingested_by_actor"] == {"a0": 20}
    msg, data = sent[2]
    assert not resumed.ingest(msg, data, T0 + 2)  # the set holds it: a resend is a duplicate
    lost, lost_data = batch("a0", first + 4, 4)
    assert resumed.ingest(lost, lost_data, T0 + 2) and resumed.counters.seq_gaps == 0
    save_set(resumed, tmp_path, T0 + 3)
    assert resumed.status(T0 + 3, 0).info["durable"] == {"a0": first + 5}


def test_a_status_is_answered_before_the_first_turn_and_the_first_update() -> None:
    core = core_of("adversary")
    st = core.status(T0, 3)
    assert st.counters["updates_per_s"] == 0.0 and st.counters["updates"] == 0 and st.counters["queue"] == 3
    assert st.service == "learner_adversary" and st.info["role"] == "adversary"
    cfg = config()
    encode(st, run_shape(cfg, OBS, ACT).limits)  # a status the queryable can send


def test_the_work_is_over_once_done_nothing_is_owed_or_queued_and_no_batch_came_for_a_while() -> None:
    core = core_of("protagonist", "protagonist.learning_starts=0")
    core.start(T0)
    msg, data = batch("a0", 0, 4)
    core.ingest(msg, data, T0)
    core.phase_applied(announcement("done", seq=5))
    assert not core.work(T0 + 0.1, 0).finished  # still within DRAIN_S of the last batch
    assert not core.work(T0 + DRAIN_S + 0.1, 0).finished  # within RESTARTED_DRAIN_S of its start
    late = T0 + RESTARTED_DRAIN_S  # (a learner restarted at the end waits for the actors' resends)
    msg, data = batch("a0", 1, 4)
    core.ingest(msg, data, late)
    assert not core.work(late + DRAIN_S - 0.1, 0).finished  # within DRAIN_S of the last batch
    assert not core.work(late + DRAIN_S + 0.1, 1).finished  # a batch is queued
    assert core.work(late + DRAIN_S + 0.2, 0).finished and core.idle()
    last = core.stop()
    assert last.checkpoint and last.status and last.logs[0].startswith("stopping: 8 transitions ingested")


def test_done_waits_for_a_batch_lost_below_an_actors_newest_as_long_as_its_actor_takes_to_resend_it() -> None:
    """A router outage in a run's last seconds lost a batch: its actor sends it again ``resend_after_s``
    after it sent it, so the learner must not end (and write its final checkpoint set) after DRAIN_S."""
    core = core_of("protagonist", "protagonist.learning_starts=0", "service.resend_after_s=5")
    core.start(T0)
    for seq in (0, 2):  # seq 1 lost in transit
        msg, data = batch("a0", seq, 4)
        core.ingest(msg, data, T0)
    core.phase_applied(announcement("done", seq=5))
    late = T0 + RESTARTED_DRAIN_S
    assert core.drain_s() == 2 * 5 + DRAIN_S
    assert not core.work(late + DRAIN_S + 0.1, 0).finished  # the hole: its actor has not resent it yet
    assert not core.work(T0 + 2 * 5 + DRAIN_S - 0.1, 0).finished
    assert core.work(T0 + 2 * 5 + DRAIN_S + 0.1, 0).finished  # bounded: an actor gone for good
    msg, data = batch("a0", 1, 4)
    core.ingest(msg, data, late)  # resent: the hole is filled, and DRAIN_S of quiet is enough again
    assert core.drain_s() == DRAIN_S and core.counters.seq_gaps == 0
    assert not core.work(late + DRAIN_S - 0.1, 0).finished
    assert core.work(late + DRAIN_S + 0.1, 0).finished
    again = core_of("protagonist", "protagonist.learning_starts=0", "service.resend_after_s=0")
    for seq in (0, 2):
        msg, data = batch("a0", seq, 4)
        again.ingest(msg, data, T0)
    assert again.drain_s() == DRAIN_S  # no resending: nothing to wait for


def test_only_a_hole_in_an_actors_newest_stream_is_open() -> None:
    from services.guard import SeqSeen
    seen = SeqSeen()
    assert not seen.open_holes()
    seen.first_time("a0", 0, b"x")
    seen.first_time("a0", 2, b"y")
    assert seen.open_holes() and seen.holes() == 1
    seen.first_time("a0", seq_start(T0), b"z")  # the actor restarted: its old stream's hole is closed for good
    assert not seen.open_holes() and seen.holes() == 1
    seen.first_time("a0", seq_start(T0) + 2, b"w")
    assert seen.open_holes()
