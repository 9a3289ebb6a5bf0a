"""An actor's retain buffer: trims what its learner's checkpoint holds, resends the rest after a restart, and
resends what its learner shows it never received (lost in transit)."""

from __future__ import annotations

from services.actor.retain import Retain
from services.guard import SeqSeen


def status(incarnation: str, durable: dict[str, int]) -> dict[str, object]:
    return {"incarnation": incarnation, "durable": durable}


def test_durable_batches_are_dropped_and_the_rest_is_resent_after_a_restart() -> None:
    r = Retain("a0", capacity=100)
    for seq in range(10):
        r.sent("protagonist", seq, f"p{seq}".encode())
    r.learner_status("protagonist", status("first", {"a0": 3, "other": 9}))
    assert r.held() == 6 and r.take_pending() == []  # 0..3 are in the checkpoint; no restart seen yet
    r.learner_status("protagonist", status("first", {"a0": 5}))
    assert r.held() == 4 and r.take_pending() == []
    r.learner_status("protagonist", status("second", {"a0": 5}))  # it restarted from the set holding 0..5
    again = r.take_pending()
    assert again == [("protagonist", f"p{seq}".encode()) for seq in range(6, 10)]
    assert r.take_pending() == [] and r.resent == 4 and r.restarts_seen == 1
    r.sent("protagonist", 4, b"old")  # an old seq sent again is not kept twice
    assert r.held() == 4


def test_roles_are_apart_and_malformed_status_changes_nothing() -> None:
    r = Retain("a0", capacity=100)
    r.sent("protagonist", 0, b"p0")
    r.sent("adversary", 0, b"a0")
    r.learner_status("adversary", status("x", {"a0": 0}))
    assert r.held() == 1
    for info in ({}, {"incarnation": 3, "durable": {}}, {"incarnation": "y", "durable": {"a0": "1"}},
                 {"incarnation": "y", "durable": {"a0": True}}, {"incarnation": "y", "durable": [1]}):
        r.learner_status("protagonist", info)
    assert r.held() == 1 and r.take_pending() == []


def test_a_full_buffer_counts_what_it_pushed_out_and_zero_keeps_nothing() -> None:
    r = Retain("a0", capacity=3)
    for seq in range(5):
        r.sent("protagonist", seq, b"x")
    assert r.held() == 3 and r.overflow == 2
    off = Retain("a0", capacity=0)
    off.sent("protagonist", 0, b"x")
    assert off.held() == 0 and off.overflow == 0


def test_the_learner_watermark_is_the_contiguous_prefix_and_holes_count_what_is_missing() -> None:
    seen = SeqSeen()
    for seq in (0, 1, 2, 4, 5):
        assert seen.first_time("a0", seq, b"batch %d" % seq)
    assert not seen.first_time("a0", 4, b"batch 4")  # a replay: the same bytes
    assert seen.first_time("a0", 4, b"forged")  # another batch at a seen seq: not a replay, no new seq
    seen.first_time("a1", 1, b"x")
    assert seen.watermarks() == {"a0": 2, "a1": -1}  # 3 (and a1's 0) never came: not durable past it
    assert seen.holes() == 2
    again = SeqSeen.from_json(seen.to_json())
    assert again.watermarks() == {"a0": 2, "a1": -1} and not again.first_time("a0", 5, b"batch 5")
    again.first_time("a0", 3, b"batch 3")
    again.first_time("a1", 0, b"y")
    assert again.watermarks() == {"a0": 5, "a1": 1} and again.holes() == 0


def test_a_restarted_actor_is_a_new_stream_not_a_replay() -> None:
    from common.messages import SEQ_EPOCH_SHIFT, seq_start

    first, second = seq_start(1_800_000_000.0), seq_start(1_800_000_007.0)
    assert second - first == 7 << SEQ_EPOCH_SHIFT
    seen = SeqSeen()
    for seq in (first, first + 1, first + 2):
        assert seen.first_time("a0", seq, b"batch %d" % seq)
    assert seen.watermarks() == {"a0": first + 2}
    assert seen.first_time("a0", second, b"batch %d" % second)  # the same id restarted: new batches
    assert seen.watermarks() == {"a0": second} and seen.holes() == 0
    seen.first_time("a0", second + 2, b"z")
    assert seen.watermarks() == {"a0": second} and seen.holes() == 1


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_received_reports_the_newest_stream_its_top_and_its_holes_as_ranges() -> None:
    seen = SeqSeen()
    for seq in (0, 1, 5, 6, 9):
        seen.first_time("a0", seq, b"%d" % seq)
    assert seen.received() == {"a0": {"top": 9, "missing": [2, 4, 7, 8]}} and seen.holes() == 5
    seen.first_time("a0", 3, b"3")  # splits 2..4
    seen.first_time("a0", 8, b"8")  # shrinks 7..8
    assert seen.received()["a0"]["missing"] == [2, 2, 4, 4, 7, 7] and seen.holes() == 3
    for seq in (2, 4, 7):
        seen.first_time("a0", seq, b"%d" % seq)
    assert seen.received() == {"a0": {"top": 9, "missing": []}} and seen.holes() == 0
    assert seen.watermarks() == {"a0": 9}
    for seq in range(10, 60, 2):  # 24 holes: only the lowest RECEIVED_RANGES are listed
        seen.first_time("a0", seq, b"%d" % seq)
    assert seen.received(max_ranges=16)["a0"]["missing"][:4] == [11, 11, 13, 13]
    assert len(seen.received(max_ranges=16)["a0"]["missing"]) == 32
    seen.first_time("b", 0, b"b")
    assert list(seen.received(max_actors=1)) == ["b"]  # the latest to send a new seq
    again = SeqSeen.from_json(seen.to_json())  # a restarted learner reports the same
    assert again.received() == seen.received() and again.holes() == seen.holes()


def received(top: int, *missing: int, queue: int = 0) -> tuple[dict[str, object], dict[str, object]]:
    info = {"incarnation": "one", "durable": {"a0": -1}, "received": {"a0": {"top": top, "missing": list(missing)}}}
    return info, {"queue": queue}


def test_a_batch_lost_in_transit_is_resent_once_it_is_older_than_the_bound_and_not_again_before() -> None:
    clock = Clock()
    r = Retain("a0", capacity=100, resend_after_s=5.0, clock=clock)
    for seq in range(6):
        r.sent("protagonist", seq, b"p%d" % seq)
    r.learner_status("protagonist", *received(5, 2, 3))
    assert r.take_missing() == []  # 2 and 3 are missing, but only just sent
    clock.now = 5.0
    r.learner_status("protagonist", *received(5, 2, 3, queue=9))  # 4 and 5 came after them: lost, not queued
    assert r.take_missing() == [("protagonist", b"p2"), ("protagonist", b"p3")]
    clock.now = 7.0
    r.learner_status("protagonist", *received(5, 2, 3))  # the resent ones are still on their way
    assert r.take_missing() == []
    clock.now = 10.0
    r.learner_status("protagonist", *received(5, 3, 3, queue=2))  # 2 arrived; 3's copy may wait in its inbox
    assert r.take_missing() == []
    r.sent("protagonist", 6, b"p6")  # sent after that copy: ingested, so the copy of 3 was lost too
    r.learner_status("protagonist", *received(6, 3, 3, queue=5))
    assert r.take_missing() == []  # statuses come at 10-20 Hz: kept batches are looked at 10 times per bound
    clock.now = 10.5
    r.learner_status("protagonist", *received(6, 3, 3, queue=5))
    assert r.take_missing() == [("protagonist", b"p3")] and r.resent_missing == 3
    clock.now = 16.0  # that copy lost too, and nothing sent since: an empty inbox says it is not on its way
    r.learner_status("protagonist", *received(6, 3, 3, queue=1))
    assert r.take_missing() == []
    clock.now = 16.5
    r.learner_status("protagonist", *received(6, 3, 3, queue=0))
    assert r.take_missing() == [("protagonist", b"p3")]
    assert r.take_pending() == [] and r.resent == 0  # no restart: nothing else goes again


def test_a_batch_above_the_learners_newest_is_resent_only_while_its_inbox_is_empty() -> None:
    clock = Clock()
    r = Retain("a0", capacity=100, resend_after_s=5.0, clock=clock)
    for seq in range(4):
        r.sent("protagonist", seq, b"p%d" % seq)
    clock.now = 6.0
    r.learner_status("protagonist", *received(1, queue=3))  # 2, 3 may be waiting in its inbox
    assert r.take_missing() == []
    clock.now = 6.5
    r.learner_status("protagonist", *received(1, queue=0))  # they are not: lost
    assert r.take_missing() == [("protagonist", b"p2"), ("protagonist", b"p3")]
    info, counters = received(1)
    info["received"] = {}  # a learner that ingested nothing of this actor (a short list: it is not cut)
    clock.now = 12.0
    r.learner_status("protagonist", info, counters)
    assert [p for _, p in r.take_missing()] == [b"p0", b"p1", b"p2", b"p3"]


def test_a_resend_needs_a_sound_received_entry_and_is_off_at_zero() -> None:
    clock = Clock()
    r = Retain("a0", capacity=100, resend_after_s=5.0, clock=clock)
    for seq in range(4):
        r.sent("protagonist", seq, b"p%d" % seq)
    clock.now = 6.0
    info, counters = received(3, 1, 1)
    for bad in ({"a0": {"top": 3, "missing": [1]}}, {"a0": {"top": 3, "missing": [2, 1]}},
                {"a0": {"top": 3, "missing": [1, 3]}}, {"a0": {"top": True, "missing": []}},
                {"a0": {"top": 3, "missing": [0, 1, 1, 2]}}, {"a0": [3]}, [1, 2],
                {f"x{i}": {"top": 0, "missing": []} for i in range(1024)}):  # a cut list without a0: unknown
        r.learner_status("protagonist", {**info, "received": bad}, counters)
    assert r.take_missing() == [] and r.held() == 4
    r.learner_status("protagonist", info, counters)
    assert r.take_missing() == [("protagonist", b"p1")]
    off = Retain("a0", capacity=100, resend_after_s=0.0, clock=clock)
    off.sent("protagonist", 0, b"p0")
    clock.now = 100.0
    off.learner_status("protagonist", *received(-1))
    assert off.take_missing() == [] and off.held() == 1


def test_without_replay_checkpoints_the_received_watermark_trims() -> None:
    r = Retain("a0", capacity=100)
    for seq in range(6):
        r.sent("protagonist", seq, b"p%d" % seq)
    r.learner_status("protagonist", {"incarnation": "one", "received": {"a0": {"top": 5, "missing": [3, 3]}}})
    assert r.held() == 3  # 0..2 are ingested (every one up to 2); 3 is missing, 4 and 5 wait above it


def test_resend_after_s_is_validated() -> None:
    from common.service_config import ServiceConfig

    assert not [e for e in ServiceConfig().validate() if "resend_after_s" in e]
    for bad in (-1.0, 0.05, float("nan")):
        errors = ServiceConfig(resend_after_s=bad).validate()
        assert any(e.startswith("resend_after_s: must be 0 (off) or above status_every_s") for e in errors), bad
    assert not [e for e in ServiceConfig(resend_after_s=0.0).validate() if "resend_after_s" in e]
