"""An actor's retain buffer: trims what its learner's checkpoint holds, resends the rest after a restart."""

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
