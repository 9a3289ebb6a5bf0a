"""The codec: round trips of every kind, every drop reason from crafted bytes, a bounded fuzz loop.

Hostile inputs are written with ``msgpack`` directly: the test plays a foreign (or malicious) writer,
independent of the codec under test. Nothing outside ``common/messages.py`` and these tests calls msgpack.
"""

from __future__ import annotations

import itertools
import re
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from common.messages import (
    DROP_REASONS,
    SCHEMA_VERSION,
    DecodeError,
    DropCounter,
    EncodeError,
    EpisodeReport,
    Limits,
    Message,
    PhaseAnnouncement,
    RunShape,
    Status,
    TransitionBatch,
    Weights,
    decode,
    decode_as,
    decode_or_drop,
    encode,
)

RUN = "run-1"
OBS, ACT = 3, 2
SHAPE = RunShape(RUN, OBS, ACT)
PROTOCOL_MD = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


# --- valid messages --------------------------------------------------------------------------------
def transitions(n: int = 4, **changes: Any) -> TransitionBatch:
    rng = np.random.default_rng(0)
    fields: dict[str, Any] = dict(
        run_id=RUN, role="adversary", actor_id="actor-0", seq=7, iteration=1, phase="adversary",
        episode_ids=np.arange(n) // 2, policy_versions=np.full(n, 3),
        obs=rng.standard_normal((n, OBS)), actions=rng.uniform(-1, 1, (n, ACT)),
        rewards=rng.standard_normal(n), next_obs=rng.standard_normal((n, OBS)),
        terminated=np.zeros(n, bool), truncated=np.arange(n) % 2 == 1,
    )
    fields.update(changes)
    return TransitionBatch(**fields)


def episode(**changes: Any) -> EpisodeReport:
    fields: dict[str, Any] = dict(
        run_id=RUN, actor_id="actor-0", episode_id=12, iteration=1, phase="protagonist", is_eval=False,
        start="train", start_index=-1, protagonist_return=-4.25, adversary_return=-1.5, success=True,
        terminated=True, adversary_steps=10, protagonist_steps=37, adversary_version=4,
        protagonist_version=5, actor_steps=4711,
    )
    fields.update(changes)
    return EpisodeReport(**fields)


def phase(**changes: Any) -> PhaseAnnouncement:
    fields: dict[str, Any] = dict(
        run_id=RUN, seq=42, iteration=1, iterations=10, phase="adversary", quota=100, counted=17,
        adversary_version=4, protagonist_version=5, value_version=5, credits={"actor-0": 5000, "actor-1": 4800},
        tickets={"actor-0": 3, "actor-1": 2}, eval_round=2, eval_version=5,
        eval_starts={"actor-0": (0, 2, 4), "actor-1": (1, 3), "actor-2": ()},
    )
    fields.update(changes)
    return PhaseAnnouncement(**fields)


def mlp(sizes: tuple[int, ...] = (OBS, 64, 64, 2 * ACT), seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    tensors = {}
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        tensors[f"net.{i}.weight"] = rng.standard_normal((b, a)).astype(np.float32)
        tensors[f"net.{i}.bias"] = rng.standard_normal(b).astype(np.float32)
    return tensors


def weights(**changes: Any) -> Weights:
    fields: dict[str, Any] = dict(
        run_id=RUN, role="protagonist", net="policy", version=5, tensors=mlp(),
        meta={"activation": "relu", "action_scale": 1.0, "layers": 3, "squash": True},
    )
    fields.update(changes)
    return Weights(**fields)


def status(**changes: Any) -> Status:
    fields: dict[str, Any] = dict(
        run_id=RUN, service="learner_protagonist", process_id="lp-1", time=1_700_000_000.25,
        counters={"updates": 1200, "ingested": 9000, "updates_per_s": 85.5}, dropped={"bad_shape": 2},
        info={"phase": "adversary", "buffer": {"size": 9000, "capacity": 1000000}, "hosts": ["a", "b"], "x": None},
    )
    fields.update(changes)
    return Status(**fields)


ALL = [transitions, episode, phase, weights, status]


def wire(msg: Message) -> dict[str, Any]:
    """The wire map of a valid message, to be corrupted."""
    out = msgpack.unpackb(encode(msg), raw=False)
    assert isinstance(out, dict)
    return out


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def reason_of(data: bytes, expect: RunShape = SHAPE) -> str:
    with pytest.raises(DecodeError) as info:
        decode(data, expect)
    assert info.value.reason in DROP_REASONS
    return info.value.reason


# --- round trips ---------------------------------------------------------------------------------------
def test_transitions_round_trip() -> None:
    msg = transitions(5)
    out = decode_as(encode(msg), SHAPE, TransitionBatch)
    assert (out.run_id, out.role, out.actor_id, out.seq, out.iteration, out.phase) == (
        RUN, "adversary", "actor-0", 7, 1, "adversary")
    assert out.n == 5
    for name, dtype in [("obs", np.float32), ("actions", np.float32), ("rewards", np.float32),
                        ("next_obs", np.float32), ("episode_ids", np.int64), ("policy_versions", np.int64),
                        ("terminated", np.bool_), ("truncated", np.bool_)]:
        arr = getattr(out, name)
        assert arr.dtype == dtype, name
        np.testing.assert_array_equal(arr, np.asarray(getattr(msg, name)).astype(dtype), err_msg=name)
    assert not out.obs.flags.writeable  # a view of the received bytes


def test_episode_round_trip_with_every_start_form() -> None:
    for start in ["train", "eval", 17, -3, (0.5, 1.5), [2.0, -1.0, 0.25]]:
        msg = episode(start=start, start_index=3 if start == 17 else -1, is_eval=start != "train")
        out = decode_as(encode(msg), SHAPE, EpisodeReport)
        expected = tuple(start) if isinstance(start, list) else start
        assert out == episode(start=expected, start_index=msg.start_index, is_eval=msg.is_eval)
    numpy_start = decode_as(encode(episode(start=np.array([1, 2.5]))), SHAPE, EpisodeReport).start
    assert numpy_start == (1.0, 2.5)


def test_phase_round_trip_with_and_without_credits_and_tickets() -> None:
    for msg in [phase(), phase(credits=None), phase(credits={}), phase(tickets=None), phase(tickets={}),
                phase(credits=None, tickets=None), phase(phase="done", quota=0), phase(eval_starts=None),
                phase(phase="evaluation", quota=0, tickets={}), phase(eval_starts={"a": tuple(range(300))})]:
        assert decode_as(encode(msg), SHAPE, PhaseAnnouncement) == msg


def test_weights_round_trip_bit_exact() -> None:
    special = np.array([0.0, -0.0, 1e-45, -1e-45, 1.1754942e-38, np.finfo(np.float32).max,
                        np.finfo(np.float32).min, np.float32(np.pi)], dtype=np.float32)
    tensors = {**mlp(), "special": special, "log_alpha": np.array(-1.5, dtype=np.float32),
               "empty": np.zeros((0, 4), np.float32), "conv": np.ones((2, 3, 4, 5), np.float32)}
    for net, role in [("policy", "adversary"), ("value", "protagonist")]:
        msg = weights(tensors=tensors, net=net, role=role)
        out = decode_as(encode(msg), SHAPE, Weights)
        assert (out.role, out.net, out.version, dict(out.meta)) == (role, net, 5, dict(msg.meta))
        assert list(out.tensors) == list(tensors)
        for name, t in tensors.items():
            assert out.tensors[name].dtype == np.float32 and out.tensors[name].shape == t.shape
            assert out.tensors[name].tobytes() == t.tobytes(), name  # bit for bit, -0.0 and subnormals too


def test_weights_from_non_contiguous_and_big_endian_arrays() -> None:
    base = np.arange(12, dtype=np.float32).reshape(3, 4)
    tensors = {"t": base.T, "be": base.astype(">f4")}
    out = decode_as(encode(weights(tensors=tensors)), SHAPE, Weights)
    np.testing.assert_array_equal(out.tensors["t"], base.T)
    np.testing.assert_array_equal(out.tensors["be"], base)


def test_status_round_trip() -> None:
    msg = status()
    assert decode_as(encode(msg), SHAPE, Status) == msg
    tupled = status(info={"pair": (1, 2)})
    assert decode_as(encode(tupled), SHAPE, Status).info == {"pair": [1, 2]}


def test_encoding_is_deterministic() -> None:
    for make in ALL:
        assert encode(make()) == encode(make())


def test_run_id_none_accepts_any_run() -> None:
    other = episode(run_id="another-run")
    assert decode(encode(other), RunShape(None, OBS, ACT)) == other


def test_numpy_scalars_are_accepted_when_encoding() -> None:
    msg = episode(episode_id=np.int64(3), protagonist_return=np.float32(2.5), success=np.bool_(True))
    out = decode_as(encode(msg), SHAPE, EpisodeReport)
    assert (type(out.episode_id), type(out.protagonist_return), type(out.success)) == (int, float, bool)


# --- the sender refuses what the receivers would drop ------------------------------------------------------
@pytest.mark.parametrize(
    ("msg", "reason"),
    [
        (transitions(obs=np.full((4, OBS), np.nan)), "non_finite"),
        (transitions(rewards=np.array([0, 1, np.inf, 0])), "non_finite"),
        (transitions(role="referee"), "bad_value"),
        (transitions(phase="done"), "bad_value"),
        (transitions(actor_id="actor/0"), "bad_value"),
        (transitions(run_id="run*"), "bad_value"),
        (transitions(rewards=np.zeros(3)), "bad_shape"),
        (transitions(next_obs=np.zeros((4, OBS + 1))), "bad_shape"),
        (transitions(0), "bad_shape"),
        (transitions(terminated=np.array([0, 1, 2, 0])), "bad_dtype"),
        (transitions(obs=np.full((4, OBS), "x")), "bad_dtype"),
        (transitions(episode_ids=np.zeros(4)), "bad_dtype"),
        (transitions(seq=-1), "bad_value"),
        (transitions(seq=True), "bad_type"),
        (transitions(seq=2**63), "bad_value"),
        (episode(adversary_steps=0, protagonist_steps=0), "bad_value"),
        (episode(start=()), "bad_value"),
        (episode(start=True), "bad_type"),
        (episode(start=(1.0, float("nan"))), "non_finite"),
        (episode(protagonist_return=float("inf")), "non_finite"),
        (episode(success=1), "bad_type"),
        (phase(credits={"a*": 3}), "bad_value"),
        (phase(credits={"a": -3}), "bad_value"),
        (phase(tickets={"a*": 3}), "bad_value"),
        (phase(tickets={"a": -1}), "bad_value"),
        (phase(tickets={"a": 1.5}), "bad_type"),
        (phase(eval_starts={"a": (1, -1)}), "bad_value"),
        (phase(eval_starts={"a*": (1,)}), "bad_value"),
        (phase(eval_starts={"a": (1.5,)}), "bad_type"),
        (phase(eval_round=-1), "bad_value"),
        (phase(phase="evaluate"), "bad_value"),
        (weights(tensors={"w": np.zeros(3)}), "bad_dtype"),
        (weights(tensors={"w": np.zeros(3, np.float16)}), "bad_dtype"),
        (weights(tensors={}), "bad_value"),
        (weights(tensors={"w": np.array([np.nan], np.float32)}), "non_finite"),
        (weights(tensors={"bad name": np.zeros(1, np.float32)}), "bad_value"),
        (weights(net="critic"), "bad_value"),
        (weights(meta={"x": [1, 2]}), "bad_type"),
        (status(info={"deep": [[[[[1]]]]]}), "too_deep"),
        (status(info={"f": {1, 2}}), "bad_type"),
        (status(dropped={"x": 1.5}), "bad_type"),
    ],
    ids=lambda v: v if isinstance(v, str) else type(v).__name__,
)
def test_encode_refuses(msg: Message, reason: str) -> None:
    with pytest.raises(EncodeError) as info:
        encode(msg)
    assert info.value.reason == reason


def test_encode_refuses_what_is_not_a_message() -> None:
    with pytest.raises(EncodeError) as info:
        encode({"kind": "phase"})  # type: ignore[arg-type]
    assert info.value.reason == "unknown_kind"


def test_encode_refuses_oversized() -> None:
    with pytest.raises(EncodeError) as info:
        encode(weights(), Limits(max_message_bytes=10_000))
    assert info.value.reason == "too_large"


# --- every drop reason from crafted bytes ----------------------------------------------------------------------
def with_field(msg: Message, key: str, value: Any) -> bytes:
    w = wire(msg)
    w[key] = value
    return pack(w)


def without_field(msg: Message, key: str) -> bytes:
    w = wire(msg)
    del w[key]
    return pack(w)


def with_array(msg: Message, key: str, **changes: Any) -> bytes:
    w = wire(msg)
    w[key] = {**w[key], **changes}
    return pack(w)


def arr(a: np.ndarray, dtype: str | None = None) -> dict[str, Any]:
    return {"dtype": dtype or str(a.dtype), "shape": list(a.shape), "data": a.tobytes()}


TB = transitions()
LAX = Limits(max_batch=10**6, max_tensors=10**4, max_name_len=10**3)  # to write what receivers refuse
CASES: list[tuple[str, bytes, str]] = [
    # size, before anything is unpacked
    ("oversized", b"\x80" + b"\x00" * (SHAPE.limits.max_message_bytes), "too_large"),
    ("declared_huge_map", b"\xdf\xff\xff\xff\xff", "too_large"),
    ("declared_huge_array", b"\xdd\x7f\xff\xff\xff", "too_large"),
    ("declared_huge_str_key", b"\x81\xdb\x00\x10\x00\x00" + b"a" * 0x100000 + b"\xc0", "too_large"),
    ("many_small_containers", pack({f"k{i}": [0] * 200 for i in range(400)}), "too_large"),
    ("batch_over_max", encode(transitions(SHAPE.limits.max_batch + 1), LAX), "too_large"),
    ("too_many_tensors", encode(weights(tensors={f"t{i}": np.zeros(1, np.float32) for i in range(257)}), LAX),
     "too_large"),
    ("tensor_name_too_long", encode(weights(tensors={"t" * 129: np.zeros(1, np.float32)}), LAX), "too_large"),
    ("start_too_long", with_field(episode(), "start", [0.0] * 65), "too_large"),
    # nesting
    ("deep_arrays", b"\x91" * 5000 + b"\xc0", "too_deep"),
    ("deep_maps", b"\x81\xa1k" * 5000 + b"\xc0", "too_deep"),
    ("deep_status_info", with_field(status(), "info", {"a": [[[[[0]]]]]}), "too_deep"),
    # not msgpack at all
    ("empty", b"", "not_msgpack"),
    ("truncated", encode(TB)[:-1], "not_msgpack"),
    ("trailing_bytes", encode(TB) + b"\x00", "not_msgpack"),
    ("reserved_byte", b"\xc1", "not_msgpack"),
    ("ext_type", b"\xd4\x01\x00", "not_msgpack"),  # no ext types in this protocol
    ("timestamp_ext", b"\xd6\xff\x00\x00\x00\x00", "not_msgpack"),
    ("bad_utf8", b"\x81\xa2\xff\xfe\xc0", "not_msgpack"),
    ("int_map_key", b"\x81\x01\x02", "not_msgpack"),
    ("bin_declared_4gb_short_data", b"\x81\xa1k\xc6\xff\xff\xff\xf0abc", "not_msgpack"),
    ("text", b"hello, world", "not_msgpack"),
    ("pickle", b"\x80\x04\x95\x05\x00\x00\x00\x00\x00\x00\x00K\x01.", "not_msgpack"),
    # envelope
    ("top_level_list", pack([1, 2, 3]), "bad_type"),
    ("top_level_int", pack(7), "bad_type"),
    ("no_schema", without_field(TB, "schema"), "missing_field"),
    ("no_kind", without_field(TB, "kind"), "missing_field"),
    ("schema_2", with_field(TB, "schema", SCHEMA_VERSION + 1), "bad_version"),
    ("schema_0", with_field(TB, "schema", 0), "bad_version"),
    ("schema_str", with_field(TB, "schema", "1"), "bad_version"),
    ("schema_bool", with_field(TB, "schema", True), "bad_version"),
    ("kind_unknown", with_field(TB, "kind", "gradients"), "unknown_kind"),
    ("kind_int", with_field(TB, "kind", 3), "unknown_kind"),
    ("wrong_run", encode(transitions(run_id="run-2")), "wrong_run"),
    ("run_id_int", with_field(TB, "run_id", 1), "bad_type"),
    ("missing_field", without_field(TB, "seq"), "missing_field"),
    ("unknown_field", with_field(TB, "priority", 1), "unknown_field"),
    # scalar fields
    ("seq_float", with_field(TB, "seq", 1.0), "bad_type"),
    ("seq_bool", with_field(TB, "seq", False), "bad_type"),
    ("seq_negative", with_field(TB, "seq", -1), "bad_value"),
    ("role_unknown", with_field(TB, "role", "referee"), "bad_value"),
    ("role_bin", with_field(TB, "role", b"adversary"), "bad_type"),
    ("phase_done_in_batch", with_field(TB, "phase", "done"), "bad_value"),
    ("phase_evaluation_in_batch", with_field(TB, "phase", "evaluation"), "bad_value"),
    ("eval_starts_list", with_field(phase(), "eval_starts", {"a": [1, 2]}), "bad_type"),
    ("eval_starts_2d", with_field(phase(), "eval_starts", {"a": arr(np.zeros((2, 2), np.int64))}),
     "bad_shape"),
    ("eval_starts_float", with_field(phase(), "eval_starts", {"a": arr(np.zeros(2, np.float32))}),
     "bad_dtype"),
    ("eval_starts_negative", with_field(phase(), "eval_starts", {"a": arr(np.array([3, -2], np.int64))}),
     "bad_value"),
    ("actor_id_wildcard", with_field(TB, "actor_id", "**"), "bad_value"),
    ("actor_id_empty", with_field(TB, "actor_id", ""), "bad_value"),
    ("actor_id_space", with_field(TB, "actor_id", "a b"), "bad_value"),
    ("return_str", with_field(episode(), "protagonist_return", "1.0"), "bad_type"),
    ("success_int", with_field(episode(), "success", 1), "bad_type"),
    ("start_map", with_field(episode(), "start", {"x": 1}), "bad_type"),
    ("start_empty", with_field(episode(), "start", []), "bad_value"),
    ("start_index_-2", with_field(episode(), "start_index", -2), "bad_value"),
    ("no_steps", pack({**wire(episode()), "adversary_steps": 0, "protagonist_steps": 0}), "bad_value"),
    ("credits_list", with_field(phase(), "credits", [1]), "bad_type"),
    ("credits_bad_id", with_field(phase(), "credits", {"a?b": 1}), "bad_value"),
    ("credits_negative", with_field(phase(), "credits", {"a": -1}), "bad_value"),
    ("credits_float", with_field(phase(), "credits", {"a": 1.5}), "bad_type"),
    ("weights_net", with_field(weights(), "net", "critic"), "bad_value"),
    ("weights_no_tensors", with_field(weights(), "tensors", {}), "bad_value"),
    ("weights_tensor_name", with_field(weights(), "tensors", {"a b": arr(np.zeros(1, np.float32))}), "bad_value"),
    ("meta_list", with_field(weights(), "meta", {"x": [1]}), "bad_type"),
    ("status_counter_str", with_field(status(), "counters", {"x": "1"}), "bad_type"),
    ("status_dropped_negative", with_field(status(), "dropped", {"x": -1}), "bad_value"),
    ("status_service", with_field(status(), "service", "learner/x"), "bad_value"),
    # arrays
    ("array_not_map", with_field(TB, "obs", TB.obs.tobytes()), "bad_type"),
    ("array_missing_shape", pack({**wire(TB), "obs": {"dtype": "float32", "data": b""}}), "missing_field"),
    ("array_extra_key", with_array(TB, "obs", order="F"), "unknown_field"),
    ("array_data_as_str", with_array(TB, "rewards", data="\x00" * 16), "bad_type"),
    ("array_shape_not_list", with_array(TB, "rewards", shape=4), "bad_type"),
    ("array_shape_float", with_array(TB, "rewards", shape=[4.0]), "bad_type"),
    ("obs_float64", with_field(TB, "obs", arr(np.zeros((4, OBS))), ), "bad_dtype"),
    ("obs_object", with_array(TB, "obs", dtype="object"), "bad_dtype"),
    ("obs_float16", with_field(TB, "obs", arr(np.zeros((4, OBS), np.float16))), "bad_dtype"),
    ("terminated_int64", with_field(TB, "terminated", arr(np.zeros(4, np.int64))), "bad_dtype"),
    ("episode_ids_float32", with_field(TB, "episode_ids", arr(np.zeros(4, np.float32))), "bad_dtype"),
    ("weights_int64", with_field(weights(), "tensors", {"w": arr(np.zeros(2, np.int64))}), "bad_dtype"),
    ("dtype_int", with_array(TB, "obs", dtype=4), "bad_dtype"),
    ("data_short", with_array(TB, "obs", data=TB.obs.astype(np.float32).tobytes()[:-1]), "bad_length"),
    ("data_long", with_array(TB, "obs", data=TB.obs.astype(np.float32).tobytes() + b"\x00" * 4), "bad_length"),
    ("shape_lies", with_array(TB, "obs", shape=[4, OBS + 1]), "bad_length"),
    ("shape_huge", with_array(TB, "obs", shape=[2**40, 2**40]), "bad_shape"),
    ("shape_int64_max", with_array(TB, "rewards", shape=[2**63 - 1]), "bad_shape"),
    ("shape_zero_times_huge", with_array(TB, "rewards", shape=[0, 2**62], data=b""), "bad_shape"),
    ("shape_zero_times_uint64_max", with_array(TB, "rewards", shape=[0, 2**64 - 1], data=b""), "bad_shape"),
    ("shape_zeros_and_many_large", with_array(TB, "rewards", shape=[0] + [2**20] * 7, data=b""), "bad_shape"),
    ("shape_negative", with_array(TB, "rewards", shape=[-4]), "bad_shape"),
    ("rank_9", with_field(weights(), "tensors", {"w": arr(np.zeros((1,) * 9, np.float32))}), "bad_shape"),
    ("obs_dim_wrong", encode(transitions(obs=np.zeros((4, OBS + 1)), next_obs=np.zeros((4, OBS + 1)))), "bad_shape"),
    ("act_dim_wrong", encode(transitions(actions=np.zeros((4, ACT + 1)))), "bad_shape"),
    ("obs_flat", with_field(TB, "obs", arr(np.zeros(4 * OBS, np.float32))), "bad_shape"),
    ("n_disagree", with_field(TB, "rewards", arr(np.zeros(3, np.float32))), "bad_shape"),
    ("ids_disagree", with_field(TB, "episode_ids", arr(np.zeros(5, np.int64))), "bad_shape"),
    ("bool_value_2", with_field(TB, "terminated", arr(np.array([0, 2, 0, 0], np.uint8), "bool")), "bad_value"),
    ("episode_id_negative", with_field(TB, "episode_ids", arr(np.array([0, -1, 0, 0], np.int64))), "bad_value"),
    ("version_negative", with_field(TB, "policy_versions", arr(np.array([0, -1, 0, 0], np.int64))), "bad_value"),
    # NaN / inf
    ("obs_nan", with_field(TB, "obs", arr(np.full((4, OBS), np.nan, np.float32))), "non_finite"),
    ("next_obs_inf", with_field(TB, "next_obs", arr(np.full((4, OBS), np.inf, np.float32))), "non_finite"),
    ("rewards_-inf", with_field(TB, "rewards", arr(np.array([0, -np.inf, 0, 0], np.float32))), "non_finite"),
    ("actions_nan", with_field(TB, "actions", arr(np.array([[0, 0]] * 3 + [[np.nan, 0]], np.float32))), "non_finite"),
    ("weights_inf", with_field(weights(), "tensors", {"w": arr(np.array([1, np.inf], np.float32))}), "non_finite"),
    ("return_nan", with_field(episode(), "adversary_return", float("nan")), "non_finite"),
    ("start_inf", with_field(episode(), "start", [0.0, float("inf")]), "non_finite"),
    ("meta_nan", with_field(weights(), "meta", {"scale": float("nan")}), "non_finite"),
    ("status_time_inf", with_field(status(), "time", float("inf")), "non_finite"),
    ("status_info_nan", with_field(status(), "info", {"a": [1.0, float("nan")]}), "non_finite"),
]


@pytest.mark.parametrize(("data", "reason"), [(d, r) for _, d, r in CASES], ids=[c[0] for c in CASES])
def test_crafted_message_is_dropped_with_reason(data: bytes, reason: str) -> None:
    assert reason_of(data) == reason


def test_every_drop_reason_is_exercised() -> None:
    exercised = {r for _, _, r in CASES} | {"unexpected_kind"}  # the last one: decode_as, below
    assert exercised == set(DROP_REASONS)


def test_huge_finite_values_are_not_mistaken_for_inf() -> None:
    big = np.full((4, OBS), 3e38, np.float32)  # squares overflow: the exact check must run
    out = decode_as(encode(transitions(obs=big, next_obs=big)), SHAPE, TransitionBatch)
    assert np.isfinite(out.obs).all()


def test_uint8_is_accepted_for_bool_arrays() -> None:
    data = with_field(TB, "terminated", arr(np.array([0, 1, 0, 1], np.uint8)))
    out = decode_as(data, SHAPE, TransitionBatch)
    assert out.terminated.dtype == np.bool_ and out.terminated.tolist() == [False, True, False, True]


def test_float32_and_int_scalars_are_accepted_for_floats() -> None:
    # other writers may pack a float field as msgpack float32 or as an integer
    w = wire(episode())
    data = (msgpack.packb({**w, "protagonist_return": 3}, use_single_float=True))
    out = decode_as(data, SHAPE, EpisodeReport)
    assert out.protagonist_return == 3.0 and out.adversary_return == -1.5


def test_decode_as_refuses_other_kinds() -> None:
    with pytest.raises(DecodeError) as info:
        decode_as(encode(episode()), SHAPE, TransitionBatch)
    assert info.value.reason == "unexpected_kind"


def test_decode_refuses_non_bytes() -> None:
    with pytest.raises(DecodeError) as info:
        decode("not bytes", SHAPE)  # type: ignore[arg-type]
    assert info.value.reason == "bad_type"


def test_decode_accepts_bytearray_and_memoryview() -> None:
    data = encode(episode())
    assert decode(bytearray(data), SHAPE) == decode(memoryview(data), SHAPE) == episode()


def test_small_limits_apply() -> None:
    tight = RunShape(RUN, OBS, ACT, Limits(max_batch=2))
    with pytest.raises(DecodeError) as info:
        decode(encode(transitions(3)), tight)
    assert info.value.reason == "too_large"


def test_decode_or_drop_counts() -> None:
    drops = DropCounter()
    assert decode_or_drop(encode(episode()), SHAPE, EpisodeReport, drops) == episode()
    assert decode_or_drop(b"junk", SHAPE, EpisodeReport, drops) is None
    assert decode_or_drop(encode(phase()), SHAPE, EpisodeReport, drops) is None
    assert drops.snapshot() == {"not_msgpack": 1, "unexpected_kind": 1}
    assert drops.total() == 2 and drops["not_msgpack"] == 1 and drops["other"] == 0


# --- fuzz --------------------------------------------------------------------------------------------
def _mutate(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    op = rng.integers(5)
    if op == 0 and b:  # flip bytes
        for i in rng.integers(0, len(b), rng.integers(1, 8)):
            b[i] = int(rng.integers(256))
    elif op == 1:  # truncate
        b = b[: rng.integers(0, len(b) + 1)]
    elif op == 2:  # insert bytes
        i = int(rng.integers(0, len(b) + 1))
        b[i:i] = rng.integers(0, 256, rng.integers(1, 16)).astype(np.uint8).tobytes()
    elif op == 3 and b:  # delete a span
        i = int(rng.integers(0, len(b)))
        del b[i : i + int(rng.integers(1, 16))]
    else:  # set a byte to a msgpack type marker (container and size headers)
        if b:
            b[int(rng.integers(0, len(b)))] = int(rng.choice([0xC4, 0xC5, 0xC6, 0xDC, 0xDD, 0xDE, 0xDF, 0xD9, 0xDA,
                                                               0xDB, 0xC7, 0xC8, 0xC9, 0xD4, 0xC1, 0x9F, 0x8F]))
    return bytes(b)


def test_fuzz_decode_returns_a_message_or_raises_decode_error() -> None:
    rng = np.random.default_rng(1234)
    seeds = [encode(make()) for make in ALL] + [encode(transitions(1)), encode(episode(start=(1.0, 2.0)))]
    outcomes: dict[str, int] = {}
    deadline = time.monotonic() + 60
    for i in range(4000):
        if i % 10 == 0:
            data = rng.integers(0, 256, rng.integers(0, 64)).astype(np.uint8).tobytes()
        else:
            data = _mutate(seeds[i % len(seeds)], rng)
        try:
            decode(data, SHAPE)
            outcomes["ok"] = outcomes.get("ok", 0) + 1
        except DecodeError as exc:
            assert exc.reason in DROP_REASONS
            outcomes[exc.reason] = outcomes.get(exc.reason, 0) + 1
        assert time.monotonic() < deadline
    assert sum(outcomes.values()) == 4000
    assert len(outcomes) >= 6, outcomes  # the mutations reach deep into the checks, not only msgpack's


HOSTILE_VALUES: list[Any] = [
    None, True, False, 0, -1, 1, 2**31, 2**63 - 1, 2**63, 2**64 - 1, -(2**63), 1.5, -0.0, float("nan"),
    float("inf"), "", "x", "adversary", "done", "a/b", "x" * 1000, b"", b"\x00" * 7, b"\x01" * 8, [], [0], [1.0, 2.0],
    [0, 2**62], [2**64 - 1], [[1]], list(range(9)), {}, {"a": 1},
    {"dtype": "float32", "shape": [], "data": b"\x00" * 4}, {"dtype": "float32", "shape": [0, 2**40], "data": b""},
    {"dtype": "bool", "shape": [4], "data": b"\x02" * 4},
    {"a": {"b": {"c": {"d": {"e": 1}}}}},
]


def test_structural_fuzz_decode_returns_a_message_or_raises_decode_error() -> None:
    """Valid messages with one field, array part or map entry replaced by a hostile value."""
    rng = np.random.default_rng(99)
    bases = [wire(make()) for make in ALL]
    for i in range(3000):
        w = {k: (dict(v) if isinstance(v, dict) else v) for k, v in bases[i % len(bases)].items()}
        key = str(rng.choice(sorted(w)))
        target: dict[str, Any] = w
        if isinstance(w[key], dict) and w[key] and rng.random() < 0.6:  # go one level down
            target = w[key]
            key = str(rng.choice(sorted(target)))
            if isinstance(target[key], dict) and target[key] and rng.random() < 0.5:  # and another
                target[key] = dict(target[key])
                target = target[key]
                key = str(rng.choice(sorted(target)))
        target[key] = HOSTILE_VALUES[int(rng.integers(len(HOSTILE_VALUES)))]
        try:
            decode(pack(w), SHAPE)
        except DecodeError as exc:
            assert exc.reason in DROP_REASONS


# --- drop counter --------------------------------------------------------------------------------------------
def test_drop_counter_is_thread_safe() -> None:
    drops = DropCounter()

    def work(reason: str) -> None:
        for _ in range(20_000):
            drops.add(reason)

    threads = [threading.Thread(target=work, args=(r,)) for r in ("a", "b", "a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert drops.snapshot() == {"a": 40_000, "b": 40_000}
    drops.add("c", 5)
    assert drops.total() == 80_005


# --- speed -------------------------------------------------------------------------------------------------
def _per_call_us(fn: Any, n: int = 2000) -> float:
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def test_weights_of_a_64x64_mlp_encode_and_decode_in_tens_of_microseconds() -> None:
    msg = weights()
    data = encode(msg)
    enc = _per_call_us(lambda: encode(msg))
    dec = _per_call_us(lambda: decode(data, SHAPE))
    print(f"64x64 MLP weights ({len(data)} bytes): encode {enc:.1f} us, decode {dec:.1f} us")
    # ~30 us each here; the bound leaves room for a loaded 2-core machine
    assert enc < 300 and dec < 300


# --- the documented example ---------------------------------------------------------------------------------------
def doc_example_message() -> Message:
    """The message whose bytes docs/protocol.md shows (keep the two in step)."""
    return TransitionBatch(
        run_id="demo", role="protagonist", actor_id="a1", seq=0, iteration=0, phase="protagonist",
        episode_ids=np.array([0], np.int64), policy_versions=np.array([1], np.int64),
        obs=np.array([[0.5, -1.0]], np.float32), actions=np.array([[0.25]], np.float32),
        rewards=np.array([-0.1], np.float32), next_obs=np.array([[0.75, -1.0]], np.float32),
        terminated=np.array([False]), truncated=np.array([False]),
    )


def test_protocol_doc_example_decodes() -> None:
    text = PROTOCOL_MD.read_text()
    block = re.search(r"<!-- example-hex -->\s*```text\n(.*?)```", text, re.S)
    assert block, "docs/protocol.md lost its example-hex block"
    data = bytes.fromhex("".join(block.group(1).split()))
    expected = doc_example_message()
    assert data == encode(expected), "regenerate the example in docs/protocol.md"
    out = decode_as(data, RunShape("demo", 2, 1), TransitionBatch)
    assert out.actor_id == "a1" and out.obs.tolist() == [[0.5, -1.0]] and out.rewards.dtype == np.float32
