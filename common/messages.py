"""The wire schema of every message between processes, and its msgpack codec (the only one).

Every message is one msgpack map with string keys. Two keys form the envelope, ``schema`` (the integer
:data:`SCHEMA_VERSION`) and ``kind`` (which message it is); every other key is a field of that kind,
named as the field of its dataclass here. Every field is required (``nil`` where a field allows it);
unknown keys are rejected. Arrays travel as a map ``{"dtype": str, "shape": [int, ...], "data": bin}``
holding the array's little-endian, C-order raw bytes. ``docs/protocol.md`` is the reference for writers
in other languages.

========================  ======================  =====================================================
kind                      class                   from -> to
========================  ======================  =====================================================
``"transitions"``         :class:`TransitionBatch`  actor -> learner of that role
``"episode"``             :class:`EpisodeReport`    actor -> coordinator
``"phase"``               :class:`PhaseAnnouncement` coordinator -> everyone
``"weights"``             :class:`Weights`          learner -> actors (policy) / adversary learner (value)
``"status"``              :class:`Status`           any process -> whoever asks
``"tickets"``             :class:`Tickets`          actor <-> coordinator (a query and its reply)
========================  ======================  =====================================================

Receiving: ``decode(data, expect)`` (or ``decode_as(data, expect, Kind)``) returns a message or raises
:class:`DecodeError` with a short machine-readable ``reason`` (see :data:`DROP_REASONS`), and never any
other exception, whatever the bytes. It checks, in this order: the total size, msgpack with strict limits
(no ext types, string map keys, bounded lengths, depth and total item count), the envelope, the run id,
the field set, each field's type and range, array dtypes and byte lengths (before ``np.frombuffer``),
array shapes against the run's ``obs_dim``/``act_dim`` and each other, and NaN/inf. Decoded arrays are
read-only views of the received bytes (no copy); copy them to keep them writable.

Sending: ``encode(msg)`` converts arrays to their wire dtypes, then applies the same checks as decoding
(shapes against the message's own dims), so a process never sends what its receivers would drop; it
raises :class:`EncodeError` (same reasons) otherwise.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import re
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar, Final, Literal, TypeAlias, TypeVar

import msgpack
import numpy as np

from common.keys import is_valid_id
from common.roles import PHASES, ROLES, TRAINING_PHASES, Phase, Role

SCHEMA_VERSION: Final = 5
"""The wire schema version. Any change to the wire format (a field added, removed, renamed, retyped or
given a new meaning) bumps it; a decoder accepts only :data:`SUPPORTED_SCHEMAS`."""

SUPPORTED_SCHEMAS: Final = frozenset({SCHEMA_VERSION})

ACTOR_KINDS: Final = ("sim", "hardware")
"""Provenance of transitions and episodes (schema 5): a simulated env, or a robot (docs/robot.md)."""

NETS: Final = ("policy", "value")
"""What a :class:`Weights` message holds: a policy (for actors) or a value net (``V_P``)."""

DROP_REASONS: Final = (
    "too_large",  # total size, a string/array/map/batch/tensor count, or total item count over a limit
    "too_deep",  # containers nested deeper than allowed
    "not_msgpack",  # not one complete msgpack value (truncated, trailing bytes, bad utf-8, ext type ...)
    "bad_type",  # a value of the wrong msgpack type (the top level not a map, a str where bin belongs ...)
    "missing_field",  # a required key is absent (envelope or field)
    "unknown_field",  # a key this schema version does not define
    "bad_version",  # ``schema`` is not a supported version
    "unknown_kind",  # ``kind`` names no message
    "unexpected_kind",  # a valid message, but not the kind this receiver takes
    "wrong_run",  # a message of another run
    "bad_value",  # out of range: negative count, unknown role/phase, invalid id or name ...
    "bad_dtype",  # an array dtype not allowed for that field
    "bad_length",  # an array's raw byte length is not prod(shape) * itemsize
    "bad_shape",  # an array's shape disagrees with the run's dims, the other arrays or the rank limit
    "non_finite",  # NaN or infinity in a float field or array
)
"""Every reason :func:`decode` gives; services may count their own reasons (e.g. ``"stale"``) alongside."""

ActorKind: TypeAlias = Literal["sim", "hardware"]
Net: TypeAlias = Literal["policy", "value"]
Scalar: TypeAlias = bool | int | float | str
StartRepr: TypeAlias = str | int | tuple[float, ...]
"""How an episode's start travels: a named start (``"train"``, ``"eval"``, or an env's own label), an
integer (a seed or an index into the env's start list), or an explicit state as a tuple of floats."""

_INT64_MIN: Final = -(2**63)
_INT64_MAX: Final = 2**63 - 1
_NAME_RE: Final = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:/\-]*")
_SECRET_RE: Final = re.compile(r"[A-Za-z0-9_-]{0,64}")
MAX_SECRET_LEN: Final = 64


# --------------------------------------------------------------------------------------------------
# Errors and limits
# --------------------------------------------------------------------------------------------------
class MessageError(ValueError):
    """A message that cannot cross the wire; ``reason`` is one of :data:`DROP_REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(reason, detail)  # both in args: the error pickles (e.g. to a parent process)
        self.reason = reason
        self.detail = detail

    def __str__(self) -> str:
        return f"{self.reason}: {self.detail}" if self.detail else self.reason


class DecodeError(MessageError):
    """Received bytes that are dropped (and counted under ``reason``)."""


class EncodeError(MessageError):
    """A message this process refuses to send, because its receivers would drop it."""


@dataclass(frozen=True, slots=True)
class Limits:
    """Bounds on what a decoder accepts (and an encoder produces). The defaults are the protocol's."""

    max_message_bytes: int = 32 * 1024 * 1024
    """Total encoded size, checked before unpacking."""
    max_batch: int = 16384
    """Transitions in one batch."""
    max_tensors: int = 256
    """Named tensors in one weights message."""
    max_rank: int = 8
    """Dimensions of one tensor."""
    max_str_len: int = 1024
    """Any string, map keys included (msgpack ``max_str_len``)."""
    max_name_len: int = 128
    """A tensor name, counter or meta key, drop reason, named start."""
    max_array_len: int = 256
    """Items of one msgpack array (shapes, explicit starts, lists in status info)."""
    max_map_len: int = 4096
    """Entries of one msgpack map (tensors, credits, counters)."""
    max_items: int = 65536
    """Map entries plus array items over the whole message: bounds the objects unpacking may create."""
    max_depth: int = 4
    """Nesting of containers inside :attr:`Status.info`."""
    max_start_len: int = 64
    """Floats in an explicit start state."""

    def validate(self) -> list[str]:
        return [f"{name}: must be at least 1" for name in self.__slots__ if getattr(self, name) < 1]


DEFAULT_LIMITS: Final = Limits()


@dataclass(frozen=True, slots=True)
class RunShape:
    """What a receiver expects of a run's messages: its id and the env's dims (plus the limits)."""

    run_id: str | None
    """Messages of any other run are dropped (``"wrong_run"``); ``None`` accepts any run (tools)."""
    obs_dim: int
    act_dim: int
    limits: Limits = DEFAULT_LIMITS

    def validate(self) -> list[str]:
        problems = []
        if self.run_id is not None and not is_valid_id(self.run_id):
            problems.append(f"run_id: invalid id {self.run_id!r}")
        for name in ("obs_dim", "act_dim"):
            if getattr(self, name) < 1:
                problems.append(f"{name}: must be at least 1")
        return problems


# --------------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------------
SEQ_EPOCH_SHIFT: Final = 32
"""A batch's ``seq`` is ``epoch << SEQ_EPOCH_SHIFT`` plus the batch's number within its process."""
SEQ_EPOCH_ORIGIN: Final = 1_767_225_600
"""2026-01-01T00:00:00Z: epochs are whole seconds since then."""


def seq_start(now: float) -> int:
    """The first ``seq`` of an actor process started at Unix time ``now``: a process started later under the
    same actor id (a restart) never reuses a seq of an earlier one, so learners that remember what they
    ingested (``duplicate``) keep taking its batches."""
    return max(0, int(now) - SEQ_EPOCH_ORIGIN) << SEQ_EPOCH_SHIFT


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TransitionBatch:
    """``n`` consecutive-or-not transitions of one role from one actor, with their provenance.

    ``rewards`` are the environment's for the protagonist; for the adversary 0 on a step that did not end
    the task (its learner puts ``-V_P(next_obs)`` there whenever it samples) and the fixed terminal reward
    of :func:`common.arl.episode.adversary_terminal_reward` on one that did. Evaluation episodes send no
    transitions. docs/protocol.md section 10.3 has the rules.
    """

    KIND: ClassVar[str] = "transitions"
    run_id: str
    role: Role
    actor_id: str
    seq: int
    """Batch counter of this actor process and role: the high bits (``seq >> SEQ_EPOCH_SHIFT``) are the
    process's epoch (:func:`seq_start`), the low bits count batches from 0, +1 each. A gap tells the
    learner batches were lost; a new epoch is a new process under the same actor id."""
    iteration: int
    """The iteration announced when these steps were taken."""
    phase: Phase
    """The phase announced when these steps were taken (``"adversary"`` or ``"protagonist"``)."""
    episode_ids: np.ndarray
    """int64 [n]: the actor-local episode id of each transition."""
    policy_versions: np.ndarray
    """int64 [n]: the version of the ``role`` policy that chose each action (0: no weights yet)."""
    obs: np.ndarray
    """float32 [n, obs_dim]."""
    actions: np.ndarray
    """float32 [n, act_dim]: the policy's action in ``[-1, 1]``, before it is mapped onto the env's box."""
    rewards: np.ndarray
    """float32 [n]."""
    next_obs: np.ndarray
    """float32 [n, obs_dim]."""
    terminated: np.ndarray
    """bool [n]: the episode reached a terminal state (no bootstrapping)."""
    truncated: np.ndarray
    """bool [n]: the episode (or this role's segment) was cut by its time limit."""
    actor_kind: ActorKind = "sim"
    """Where these steps were taken: ``"sim"`` or ``"hardware"`` (schema 5)."""
    robot_id: str = ""
    """The robot's id for ``"hardware"`` (an id), empty for ``"sim"`` (schema 5)."""

    @property
    def n(self) -> int:
        return int(self.rewards.shape[0])


@dataclass(frozen=True, slots=True, kw_only=True)
class EpisodeReport:
    """One finished episode (adversary segment then protagonist segment), sent once by its actor."""

    KIND: ClassVar[str] = "episode"
    run_id: str
    actor_id: str
    episode_id: int
    """Actor-local; ``(actor_id, episode_id)`` identifies an episode in the run."""
    iteration: int
    """Iteration announced when the episode started."""
    phase: Phase
    """Phase announced when the episode started (the coordinator counts it towards that phase)."""
    is_eval: bool
    """An evaluation episode (test distribution, no learning, no transitions sent)."""
    start: StartRepr
    """Where the episode started (see :data:`StartRepr`); ``"train"`` for a draw from ``mu_R``."""
    start_index: int
    """Index of ``start`` in the env's ``eval_starts()`` list, or -1."""
    protagonist_return: float
    """Sum of the env's rewards over the protagonist's steps."""
    adversary_return: float
    """Sum of the env's rewards over the adversary's steps (its training reward, ``-V_P``, is the
    adversary learner's to compute)."""
    success: bool
    """The task was solved on some protagonist step (``info["success"]``)."""
    terminated: bool
    """The episode ended in a terminal state (rather than by its time limits)."""
    adversary_steps: int
    """Env steps of the adversary (held ones included: ``ceil(adversary_steps / repeat)`` decisions)."""
    protagonist_steps: int
    adversary_version: int
    """Version of the adversary policy on its last step (0 when it took none or had no weights)."""
    protagonist_version: int
    """Version of the protagonist policy on its last step."""
    actor_steps: int
    """The actor's cumulative training transitions (protagonist steps, adversary decisions) including this
    episode: what credits count (flow control)."""
    handover: tuple[float, ...] = ()
    """The observation the protagonist started from (where the adversary left it; the start itself
    without an adversary), or where the adversary's step ended the task (schema 4; an instrument)."""
    actor_kind: ActorKind = "sim"
    """Where the episode ran: ``"sim"`` or ``"hardware"`` (schema 5)."""
    robot_id: str = ""
    """The robot's id for ``"hardware"``, empty for ``"sim"`` (schema 5)."""
    stop_reason: str = ""
    """Why a hardware episode ended early (``"stale_state"``, ``"protective_stop"``, ``"estop"``,
    ``"non_finite_action"`` ...), empty otherwise (schema 5)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class PhaseAnnouncement:
    """The coordinator's phase clock, sent at every phase change and periodically (heartbeat, credits).

    Flow control: ``credits`` maps each admitted actor to the cumulative number of training steps
    (transitions of both roles, evaluation steps excluded) it may have taken since it started. An actor
    takes a training step only while its own count is below its credit, and waits otherwise (it keeps
    receiving weights and announcements). Credits are cumulative, so a lost or repeated announcement
    neither creates nor destroys any. An actor not in the map waits until it is admitted. ``None``
    means free-running: no throttling.
    """

    KIND: ClassVar[str] = "phase"
    run_id: str
    seq: int
    """Strictly increasing over the run; a receiver ignores an announcement older than one it applied."""
    iteration: int
    """Current iteration, from 0."""
    iterations: int
    """Total iterations ``N`` of the run."""
    phase: Phase
    quota: int
    """Episodes this phase lasts (``K_A`` or ``K_P``)."""
    counted: int
    """Episodes of this phase counted so far."""
    adversary_version: int
    """Current adversary policy version: an actor behind it fetches the weights."""
    protagonist_version: int
    """Current protagonist policy version."""
    value_version: int
    """Current version of the protagonist's value net ``V_P``."""
    credits: Mapping[str, int] | None
    """Actor id -> cumulative training step allowance, or ``None`` (free-running)."""
    tickets: Mapping[str, int] | None
    """Actor id -> how many training episodes it may have started in this ``(iteration, phase)``, or
    ``None`` (free-running: start episodes until the phase changes)."""
    eval_round: int
    """The evaluation round in progress (phase ``"evaluation"``) or the last one; 0 before the first."""
    eval_version: int
    """The protagonist version that round evaluates."""
    eval_starts: Mapping[str, tuple[int, ...]] | None
    """Actor id -> indices into the env's ``eval_starts()`` that actor owes in round ``eval_round``;
    ``None`` when no round is being run."""


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Weights:
    """A versioned set of named float32 tensors: a role's policy, or its value net (``net="value"``)."""

    KIND: ClassVar[str] = "weights"
    run_id: str
    role: Role
    net: Net
    version: int
    """Increases with every publication of this role's ``net``; 0 is the initial (untrained) net."""
    tensors: Mapping[str, np.ndarray]
    """Name -> float32 array (e.g. a torch ``state_dict``); bit-exact across the wire."""
    meta: Mapping[str, Scalar]
    """Small scalar facts a reader needs to use the tensors (activation, action scale ...)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Status:
    """A snapshot of one process, as its status queryable replies (or as it publishes)."""

    KIND: ClassVar[str] = "status"
    run_id: str
    service: str
    process_id: str
    time: float
    """Unix time in seconds when the snapshot was taken."""
    counters: Mapping[str, int | float]
    """Numbers that only grow or that are sampled: steps, updates, queue sizes, rates."""
    dropped: Mapping[str, int]
    """Messages dropped so far, by reason (:meth:`DropCounter.snapshot`)."""
    info: Mapping[str, Any]
    """Anything else, as JSON-like data (nil, bool, int, float, str, lists, string-keyed maps)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Tickets:
    """An actor's ticket ids, asked for privately (a query on ``tickets/<actor_id>``, schema 3).

    The query's payload is this message from the actor (``ids`` empty, ``secret`` its own: the first one
    the coordinator sees for an actor id binds it, and later queries must carry the same); the reply is
    this message from the coordinator (``secret`` empty): the ids of the tickets it holds unfinished in
    ``(iteration, phase)``. A training episode is run with a ticket id as its ``episode_id``, and counts
    only if that id was given to that actor: ids are 62 random bits, so they cannot be guessed.
    """

    KIND: ClassVar[str] = "tickets"
    run_id: str
    actor_id: str
    secret: str
    """The actor's secret: 0 to 64 characters of ``[A-Za-z0-9_-]`` (empty in replies)."""
    iteration: int
    phase: Phase
    ids: tuple[int, ...]
    """Ticket ids (int64 >= 0), at most ``max_batch``; empty in a request."""


Message: TypeAlias = TransitionBatch | EpisodeReport | PhaseAnnouncement | Weights | Status | Tickets
M = TypeVar("M", TransitionBatch, EpisodeReport, PhaseAnnouncement, Weights, Status, Tickets)

KINDS: Final[dict[str, type[Message]]] = {
    cls.KIND: cls for cls in (TransitionBatch, EpisodeReport, PhaseAnnouncement, Weights, Status, Tickets)
}

_FIELDS: Final[dict[str, tuple[str, ...]]] = {
    kind: tuple(f.name for f in dataclasses.fields(cls)) for kind, cls in KINDS.items()
}
_WIRE_KEYS: Final[dict[str, frozenset[str]]] = {
    kind: frozenset(("schema", "kind", *fields)) for kind, fields in _FIELDS.items()
}


# --------------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------------
class _TooManyItemsError(Exception):
    pass


@lru_cache(maxsize=16)
def _unpack_kwargs(limits: Limits) -> dict[str, Any]:
    return {
        "raw": False,  # str -> str (utf-8 checked), bin -> bytes
        "strict_map_key": True,  # map keys must be str (or bin): no ints, no containers
        "use_list": True,
        "max_bin_len": limits.max_message_bytes,
        "max_str_len": limits.max_str_len,
        "max_array_len": limits.max_array_len,
        "max_map_len": limits.max_map_len,
        "max_ext_len": 0,  # no ext types at all (timestamps included)
    }


def _unpack(data: bytes | bytearray | memoryview, limits: Limits) -> Any:
    # msgpack bounds each container's declared length, but a message made of many small containers
    # could still make millions of objects out of a few MB; the hooks count every container's items.
    budget = [limits.max_items]

    def count(container: Any) -> Any:
        budget[0] -= len(container)
        if budget[0] < 0:
            raise _TooManyItemsError
        return container

    try:
        return msgpack.unpackb(data, object_hook=count, list_hook=count, **_unpack_kwargs(limits))
    except _TooManyItemsError:
        raise DecodeError("too_large", f"more than {limits.max_items} items in all") from None
    except msgpack.StackError:
        raise DecodeError("too_deep", "containers nested too deep") from None
    except Exception as exc:  # msgpack raises ValueError subclasses, UnicodeDecodeError, TypeError ...
        text = str(exc)
        if "exceeds max_" in text and "max_ext_len" not in text:  # ext types are not msgpack we speak
            raise DecodeError("too_large", text) from None
        raise DecodeError("not_msgpack", f"{type(exc).__name__}: {text}"[:200]) from None


def _envelope(data: Any, expect: RunShape) -> tuple[dict[str, Any], str]:
    limits = expect.limits
    if isinstance(data, memoryview):
        size = data.nbytes
    elif isinstance(data, (bytes, bytearray)):
        size = len(data)
    else:
        raise DecodeError("bad_type", f"expected bytes, got {type(data).__name__}")
    if size > limits.max_message_bytes:
        raise DecodeError("too_large", f"{size} bytes > {limits.max_message_bytes}")
    obj = _unpack(data, limits)
    if type(obj) is not dict:
        raise DecodeError("bad_type", f"top level is {type(obj).__name__}, expected a map")
    if "schema" not in obj:
        raise DecodeError("missing_field", "schema")
    schema = obj["schema"]
    if type(schema) is not int or schema not in SUPPORTED_SCHEMAS:
        raise DecodeError("bad_version", f"schema {schema!r}, supported {sorted(SUPPORTED_SCHEMAS)}")
    if "kind" not in obj:
        raise DecodeError("missing_field", "kind")
    kind = obj["kind"]
    if type(kind) is not str or kind not in KINDS:
        raise DecodeError("unknown_kind", repr(kind)[:80])
    keys = obj.keys()
    wire_keys = _WIRE_KEYS[kind]
    if keys != wire_keys:
        extra = keys - wire_keys
        if extra:
            raise DecodeError("unknown_field", f"{kind}: {sorted(map(str, extra))[:5]}")
        raise DecodeError("missing_field", f"{kind}: {sorted(wire_keys - keys)}")
    run_id = obj["run_id"]
    if type(run_id) is not str:
        raise DecodeError("bad_type", "run_id: expected a string")
    if expect.run_id is not None and run_id != expect.run_id:
        raise DecodeError("wrong_run", f"{run_id[:64]!r} != {expect.run_id!r}")
    return obj, kind


def decode(data: bytes | bytearray | memoryview, expect: RunShape) -> Message:
    """The message in ``data``, checked against ``expect``; :class:`DecodeError` if it must be dropped."""
    obj, kind = _envelope(data, expect)
    return _DECODERS[kind](obj, expect)


def decode_as(data: bytes | bytearray | memoryview, expect: RunShape, kind: type[M]) -> M:
    """Like :func:`decode`, for a receiver that takes only ``kind`` (``"unexpected_kind"`` otherwise)."""
    obj, name = _envelope(data, expect)
    if name != kind.KIND:
        raise DecodeError("unexpected_kind", f"{name}, expected {kind.KIND}")
    return _DECODERS[name](obj, expect)  # type: ignore[return-value]


def decode_or_drop(
    data: bytes | bytearray | memoryview, expect: RunShape, kind: type[M], drops: DropCounter
) -> M | None:
    """:func:`decode_as`, or ``None`` after counting the reason in ``drops``: a subscriber's one-liner."""
    try:
        return decode_as(data, expect, kind)
    except DecodeError as exc:
        drops.add(exc.reason)
        return None


# --- field readers (wire values -> Python values, type checks only) -----------------------------------
def _int(v: Any, name: str) -> int:
    if type(v) is not int:  # bool is not int here
        raise DecodeError("bad_type", f"{name}: expected an integer, got {type(v).__name__}")
    return v


def _float(v: Any, name: str) -> float:
    if type(v) is float:
        return v
    if type(v) is int:
        return float(v)
    raise DecodeError("bad_type", f"{name}: expected a number, got {type(v).__name__}")


def _bool(v: Any, name: str) -> bool:
    if type(v) is not bool:
        raise DecodeError("bad_type", f"{name}: expected a boolean, got {type(v).__name__}")
    return v


def _str(v: Any, name: str) -> str:
    if type(v) is not str:
        raise DecodeError("bad_type", f"{name}: expected a string, got {type(v).__name__}")
    return v


def _map(v: Any, name: str) -> dict[str, Any]:
    if type(v) is not dict:
        raise DecodeError("bad_type", f"{name}: expected a map, got {type(v).__name__}")
    for key in v:
        if type(key) is not str:
            raise DecodeError("bad_type", f"{name}: map keys must be strings")
    return v


_WIRE_DTYPES: Final[dict[str, np.dtype]] = {
    "float32": np.dtype("<f4"),
    "int64": np.dtype("<i8"),
    "bool": np.dtype("u1"),  # one byte, 0 or 1; viewed as numpy bool after the value check
    "uint8": np.dtype("u1"),  # accepted wherever bool is (C/C++ writers)
}
_FLOAT: Final = ("float32",)
_INT: Final = ("int64",)
_BOOL: Final = ("bool", "uint8")
_ARRAY_KEYS: Final = frozenset(("dtype", "shape", "data"))


def _array(v: Any, name: str, allowed: tuple[str, ...], limits: Limits) -> np.ndarray:
    if type(v) is not dict:
        raise DecodeError("bad_type", f"{name}: expected an array map, got {type(v).__name__}")
    if v.keys() != _ARRAY_KEYS:
        if v.keys() - _ARRAY_KEYS:
            raise DecodeError("unknown_field", f"{name}: {sorted(map(str, v.keys() - _ARRAY_KEYS))[:5]}")
        raise DecodeError("missing_field", f"{name}: {sorted(_ARRAY_KEYS - v.keys())}")
    dtype_name = v["dtype"]
    if type(dtype_name) is not str or dtype_name not in allowed:
        raise DecodeError("bad_dtype", f"{name}: {str(dtype_name)[:20]!r}, expected one of {list(allowed)}")
    shape = v["shape"]
    if type(shape) is not list:
        raise DecodeError("bad_type", f"{name}.shape: expected a list")
    if len(shape) > limits.max_rank:
        raise DecodeError("bad_shape", f"{name}: rank {len(shape)} > {limits.max_rank}")
    count = 1
    nonzero = 1
    for dim in shape:
        if type(dim) is not int:
            raise DecodeError("bad_type", f"{name}.shape: dimensions must be integers")
        if dim < 0:
            raise DecodeError("bad_shape", f"{name}: negative dimension {dim}")
        count *= dim  # Python ints: a huge declared shape cannot overflow, it just fails the length check
        nonzero *= max(dim, 1)
    if nonzero > limits.max_message_bytes:  # e.g. [0, 2**62]: no bytes, but more than numpy can shape
        raise DecodeError("bad_shape", f"{name}: dimensions too large {shape[:8]}"[:200])
    data = v["data"]
    if type(data) is not bytes:
        raise DecodeError("bad_type", f"{name}.data: expected bin, got {type(data).__name__}")
    dtype = _WIRE_DTYPES[dtype_name]
    if len(data) != count * dtype.itemsize:
        raise DecodeError(
            "bad_length", f"{name}: {len(data)} bytes for shape {shape[:8]} of {dtype_name}"[:200]
        )
    arr = np.frombuffer(data, dtype=dtype).reshape(tuple(shape))
    if dtype_name in _BOOL:
        if arr.size and arr.max() > 1:
            raise DecodeError("bad_value", f"{name}: booleans must be 0 or 1")
        arr = arr.view(np.bool_)
    return arr


def _start(v: Any, limits: Limits) -> StartRepr:
    if type(v) is str or type(v) is int:
        return v
    if type(v) is list:
        if not v:
            raise DecodeError("bad_value", "start: an explicit start needs at least one number")
        if len(v) > limits.max_start_len:
            raise DecodeError("too_large", f"start: {len(v)} numbers > {limits.max_start_len}")
        return tuple(_float(x, "start[]") for x in v)
    raise DecodeError("bad_type", f"start: expected a string, an integer or a list of numbers, got {type(v).__name__}")


def _float_tuple(v: Any, name: str, limits: Limits) -> tuple[float, ...]:
    if type(v) is not list:
        raise DecodeError("bad_type", f"{name}: expected a list of numbers, got {type(v).__name__}")
    if len(v) > limits.max_start_len:
        raise DecodeError("too_large", f"{name}: {len(v)} numbers > {limits.max_start_len}")
    return tuple(_float(x, f"{name}[]") for x in v)


def _json_like(v: Any, name: str, depth: int) -> Any:
    t = type(v)
    if v is None or t is bool or t is int or t is str:
        return v
    if t is float:
        if not math.isfinite(v):
            raise DecodeError("non_finite", name)
        return v
    if t is list or t is dict:
        if depth <= 0:
            raise DecodeError("too_deep", f"{name}: nested too deep")
        if t is list:
            for item in v:
                _json_like(item, name, depth - 1)
        else:
            for key, item in v.items():
                if type(key) is not str:
                    raise DecodeError("bad_type", f"{name}: map keys must be strings")
                _json_like(item, f"{name}.{key}"[:100], depth - 1)
        return v
    raise DecodeError("bad_type", f"{name}: {t.__name__} is not allowed")


def _decode_transitions(o: dict[str, Any], expect: RunShape) -> TransitionBatch:
    lim = expect.limits
    msg = TransitionBatch(
        run_id=o["run_id"],
        role=_str(o["role"], "role"),  # type: ignore[arg-type]  # range checked below
        actor_id=_str(o["actor_id"], "actor_id"),
        seq=_int(o["seq"], "seq"),
        iteration=_int(o["iteration"], "iteration"),
        phase=_str(o["phase"], "phase"),  # type: ignore[arg-type]
        episode_ids=_array(o["episode_ids"], "episode_ids", _INT, lim),
        policy_versions=_array(o["policy_versions"], "policy_versions", _INT, lim),
        obs=_array(o["obs"], "obs", _FLOAT, lim),
        actions=_array(o["actions"], "actions", _FLOAT, lim),
        rewards=_array(o["rewards"], "rewards", _FLOAT, lim),
        next_obs=_array(o["next_obs"], "next_obs", _FLOAT, lim),
        terminated=_array(o["terminated"], "terminated", _BOOL, lim),
        truncated=_array(o["truncated"], "truncated", _BOOL, lim),
        actor_kind=_str(o["actor_kind"], "actor_kind"),  # type: ignore[arg-type]
        robot_id=_str(o["robot_id"], "robot_id"),
    )
    _check_transitions(msg, expect.obs_dim, expect.act_dim, lim)
    return msg


def _decode_episode(o: dict[str, Any], expect: RunShape) -> EpisodeReport:
    msg = EpisodeReport(
        run_id=o["run_id"],
        actor_id=_str(o["actor_id"], "actor_id"),
        episode_id=_int(o["episode_id"], "episode_id"),
        iteration=_int(o["iteration"], "iteration"),
        phase=_str(o["phase"], "phase"),  # type: ignore[arg-type]
        is_eval=_bool(o["is_eval"], "is_eval"),
        start=_start(o["start"], expect.limits),
        start_index=_int(o["start_index"], "start_index"),
        protagonist_return=_float(o["protagonist_return"], "protagonist_return"),
        adversary_return=_float(o["adversary_return"], "adversary_return"),
        success=_bool(o["success"], "success"),
        terminated=_bool(o["terminated"], "terminated"),
        adversary_steps=_int(o["adversary_steps"], "adversary_steps"),
        protagonist_steps=_int(o["protagonist_steps"], "protagonist_steps"),
        adversary_version=_int(o["adversary_version"], "adversary_version"),
        protagonist_version=_int(o["protagonist_version"], "protagonist_version"),
        actor_steps=_int(o["actor_steps"], "actor_steps"),
        handover=_float_tuple(o["handover"], "handover", expect.limits),
        actor_kind=_str(o["actor_kind"], "actor_kind"),  # type: ignore[arg-type]
        robot_id=_str(o["robot_id"], "robot_id"),
        stop_reason=_str(o["stop_reason"], "stop_reason"),
    )
    _check_episode(msg, expect.limits)
    return msg


def _decode_phase(o: dict[str, Any], expect: RunShape) -> PhaseAnnouncement:
    credits = o["credits"]
    if credits is not None:
        credits = {k: _int(v, "credits[]") for k, v in _map(credits, "credits").items()}
    tickets = o["tickets"]
    if tickets is not None:
        tickets = {k: _int(v, "tickets[]") for k, v in _map(tickets, "tickets").items()}
    eval_starts = o["eval_starts"]
    if eval_starts is not None:
        eval_starts = {k: _index_list(v, f"eval_starts[{k[:64]}]", expect.limits)
                       for k, v in _map(eval_starts, "eval_starts").items()}
    msg = PhaseAnnouncement(
        run_id=o["run_id"],
        seq=_int(o["seq"], "seq"),
        iteration=_int(o["iteration"], "iteration"),
        iterations=_int(o["iterations"], "iterations"),
        phase=_str(o["phase"], "phase"),  # type: ignore[arg-type]
        quota=_int(o["quota"], "quota"),
        counted=_int(o["counted"], "counted"),
        adversary_version=_int(o["adversary_version"], "adversary_version"),
        protagonist_version=_int(o["protagonist_version"], "protagonist_version"),
        value_version=_int(o["value_version"], "value_version"),
        credits=credits,
        tickets=tickets,
        eval_round=_int(o["eval_round"], "eval_round"),
        eval_version=_int(o["eval_version"], "eval_version"),
        eval_starts=eval_starts,
    )
    _check_phase(msg)
    return msg


def _index_list(v: Any, name: str, limits: Limits) -> tuple[int, ...]:
    """An int64 array of at most ``max_batch`` indices >= 0, as a tuple."""
    arr = _array(v, name, _INT, limits)
    if arr.ndim != 1 or arr.shape[0] > limits.max_batch:
        raise DecodeError("bad_shape", f"{name}: expected at most {limits.max_batch} indices, got shape {arr.shape}")
    if arr.size and arr.min() < 0:
        raise DecodeError("bad_value", f"{name}: negative index")
    return tuple(int(x) for x in arr)


def _decode_weights(o: dict[str, Any], expect: RunShape) -> Weights:
    lim = expect.limits
    tensors_in = _map(o["tensors"], "tensors")
    if len(tensors_in) > lim.max_tensors:
        raise DecodeError("too_large", f"tensors: {len(tensors_in)} > {lim.max_tensors}")
    tensors = {name: _array(t, f"tensors[{name[:40]}]", _FLOAT, lim) for name, t in tensors_in.items()}
    msg = Weights(
        run_id=o["run_id"],
        role=_str(o["role"], "role"),  # type: ignore[arg-type]
        net=_str(o["net"], "net"),  # type: ignore[arg-type]
        version=_int(o["version"], "version"),
        tensors=tensors,
        meta=_map(o["meta"], "meta"),
    )
    _check_weights(msg, lim)
    return msg


def _decode_status(o: dict[str, Any], expect: RunShape) -> Status:
    lim = expect.limits
    msg = Status(
        run_id=o["run_id"],
        service=_str(o["service"], "service"),
        process_id=_str(o["process_id"], "process_id"),
        time=_float(o["time"], "time"),
        counters=_map(o["counters"], "counters"),
        dropped=_map(o["dropped"], "dropped"),
        info=_map(o["info"], "info"),
    )
    _check_status(msg, lim)
    return msg


def _decode_tickets(o: dict[str, Any], expect: RunShape) -> Tickets:
    msg = Tickets(
        run_id=o["run_id"],
        actor_id=_str(o["actor_id"], "actor_id"),
        secret=_str(o["secret"], "secret"),
        iteration=_int(o["iteration"], "iteration"),
        phase=_str(o["phase"], "phase"),  # type: ignore[arg-type]
        ids=_index_list(o["ids"], "ids", expect.limits),
    )
    _check_tickets(msg)
    return msg


_DECODERS: Final[dict[str, Callable[[dict[str, Any], RunShape], Message]]] = {
    "tickets": _decode_tickets,
    "transitions": _decode_transitions,
    "episode": _decode_episode,
    "phase": _decode_phase,
    "weights": _decode_weights,
    "status": _decode_status,
}


# --------------------------------------------------------------------------------------------------
# Checks shared by both directions (values already of the right Python/numpy type)
# --------------------------------------------------------------------------------------------------
def _check_id(v: str, name: str) -> None:
    if not is_valid_id(v):
        raise DecodeError("bad_value", f"{name}: invalid id {v[:80]!r}")


def _check_name(v: str, name: str, limits: Limits) -> None:
    if len(v) > limits.max_name_len:
        raise DecodeError("too_large", f"{name}: {len(v)} characters > {limits.max_name_len}")
    if _NAME_RE.fullmatch(v) is None:
        raise DecodeError("bad_value", f"{name}: invalid name {v[:80]!r}")


def _check_range(v: int, name: str, lo: int = 0, hi: int = _INT64_MAX) -> None:
    if not lo <= v <= hi:
        raise DecodeError("bad_value", f"{name}: {v} not in [{lo}, {hi}]")


def _check_enum(v: str, name: str, allowed: tuple[str, ...]) -> None:
    if v not in allowed:
        raise DecodeError("bad_value", f"{name}: {v[:40]!r}, expected one of {list(allowed)}")


def _check_finite(v: float, name: str) -> None:
    if not math.isfinite(v):
        raise DecodeError("non_finite", name)


def _check_finite_array(a: np.ndarray, name: str) -> None:
    if a.size and not np.isfinite(a).all():
        raise DecodeError("non_finite", name)


def _check_shape(a: np.ndarray, name: str, shape: tuple[int, ...]) -> None:
    if a.shape != shape:
        raise DecodeError("bad_shape", f"{name}: shape {a.shape}, expected {shape}")


def _check_transitions(m: TransitionBatch, obs_dim: int, act_dim: int, lim: Limits) -> None:
    _check_enum(m.role, "role", ROLES)
    _check_id(m.actor_id, "actor_id")
    _check_range(m.seq, "seq")
    _check_range(m.iteration, "iteration")
    _check_enum(m.phase, "phase", TRAINING_PHASES)
    _check_provenance(m.actor_kind, m.robot_id)
    if m.rewards.ndim != 1:
        raise DecodeError("bad_shape", f"rewards: rank {m.rewards.ndim}, expected 1")
    n = m.rewards.shape[0]
    if n > lim.max_batch:
        raise DecodeError("too_large", f"{n} transitions > {lim.max_batch}")
    if n < 1:
        raise DecodeError("bad_shape", "an empty batch")
    for name, arr, shape in (
        ("episode_ids", m.episode_ids, (n,)),
        ("policy_versions", m.policy_versions, (n,)),
        ("obs", m.obs, (n, obs_dim)),
        ("actions", m.actions, (n, act_dim)),
        ("next_obs", m.next_obs, (n, obs_dim)),
        ("terminated", m.terminated, (n,)),
        ("truncated", m.truncated, (n,)),
    ):
        _check_shape(arr, name, shape)
    if m.episode_ids.min() < 0:
        raise DecodeError("bad_value", "episode_ids: negative id")
    if m.policy_versions.min() < 0:
        raise DecodeError("bad_value", "policy_versions: negative version")
    for name, arr in (("obs", m.obs), ("actions", m.actions), ("rewards", m.rewards), ("next_obs", m.next_obs)):
        _check_finite_array(arr, name)


def _check_episode(m: EpisodeReport, lim: Limits) -> None:
    _check_id(m.actor_id, "actor_id")
    for name in ("episode_id", "iteration", "adversary_steps", "protagonist_steps",
                 "adversary_version", "protagonist_version", "actor_steps"):
        _check_range(getattr(m, name), name)
    _check_range(m.start_index, "start_index", -1)
    _check_enum(m.phase, "phase", PHASES)
    _check_provenance(m.actor_kind, m.robot_id)
    if m.stop_reason:
        _check_name(m.stop_reason, "stop_reason", lim)
    if m.adversary_steps + m.protagonist_steps < 1:
        raise DecodeError("bad_value", "an episode of no steps")
    _check_finite(m.protagonist_return, "protagonist_return")
    _check_finite(m.adversary_return, "adversary_return")
    if len(m.handover) > lim.max_start_len:
        raise DecodeError("too_large", f"handover: {len(m.handover)} numbers > {lim.max_start_len}")
    for x in m.handover:
        _check_finite(x, "handover[]")
    start = m.start
    if isinstance(start, str):
        _check_name(start, "start", lim)
    elif isinstance(start, int):
        _check_range(start, "start", _INT64_MIN)
    else:
        for x in start:
            _check_finite(x, "start[]")


def _check_provenance(actor_kind: str, robot_id: str) -> None:
    _check_enum(actor_kind, "actor_kind", ACTOR_KINDS)
    if actor_kind == "hardware":
        _check_id(robot_id, "robot_id")
    elif robot_id:
        raise DecodeError("bad_value", "robot_id: must be empty for a sim actor")


def _check_phase(m: PhaseAnnouncement) -> None:
    for name in ("seq", "iteration", "iterations", "quota", "counted",
                 "adversary_version", "protagonist_version", "value_version", "eval_round", "eval_version"):
        _check_range(getattr(m, name), name)
    _check_enum(m.phase, "phase", PHASES)
    if m.credits is not None:
        for actor_id, credit in m.credits.items():
            _check_id(actor_id, "credits key")
            _check_range(credit, f"credits[{actor_id}]")
    if m.tickets is not None:
        for actor_id, count in m.tickets.items():
            _check_id(actor_id, "tickets key")
            _check_range(count, f"tickets[{actor_id}]")
    if m.eval_starts is not None:
        for actor_id in m.eval_starts:
            _check_id(actor_id, "eval_starts key")


def _check_tickets(m: Tickets) -> None:
    _check_id(m.actor_id, "actor_id")
    if _SECRET_RE.fullmatch(m.secret) is None:
        raise DecodeError("bad_value", f"secret: 0 to {MAX_SECRET_LEN} characters of [A-Za-z0-9_-]")
    _check_range(m.iteration, "iteration")
    _check_enum(m.phase, "phase", PHASES)


def _check_scalar(v: Any, name: str, lim: Limits) -> None:
    t = type(v)
    if t is bool:
        return
    if t is int:
        _check_range(v, name, _INT64_MIN)
    elif t is float:
        _check_finite(v, name)
    elif t is str:
        if len(v) > lim.max_str_len:
            raise DecodeError("too_large", f"{name}: string too long")
    else:
        raise DecodeError("bad_type", f"{name}: expected a scalar, got {t.__name__}")


def _check_weights(m: Weights, lim: Limits) -> None:
    _check_enum(m.role, "role", ROLES)
    _check_enum(m.net, "net", NETS)
    _check_range(m.version, "version")
    if not m.tensors:
        raise DecodeError("bad_value", "tensors: none")
    if len(m.tensors) > lim.max_tensors:
        raise DecodeError("too_large", f"tensors: {len(m.tensors)} > {lim.max_tensors}")
    for name, t in m.tensors.items():
        _check_name(name, "tensor name", lim)
        _check_finite_array(t, name)
    if len(m.meta) > lim.max_map_len:
        raise DecodeError("too_large", "meta: too many entries")
    for key, value in m.meta.items():
        _check_name(key, "meta key", lim)
        _check_scalar(value, f"meta.{key}", lim)


def _check_status(m: Status, lim: Limits) -> None:
    _check_id(m.service, "service")
    _check_id(m.process_id, "process_id")
    _check_finite(m.time, "time")
    for key, value in m.counters.items():
        _check_name(key, "counter name", lim)
        if type(value) is bool or type(value) not in (int, float):
            raise DecodeError("bad_type", f"counters.{key}: expected a number")
        _check_scalar(value, f"counters.{key}", lim)
    for key, value in m.dropped.items():
        _check_name(key, "drop reason", lim)
        if type(value) is not int:
            raise DecodeError("bad_type", f"dropped.{key}: expected an integer")
        _check_range(value, f"dropped.{key}")
    for key, value in m.info.items():  # the info map itself does not count towards the depth
        _check_name(key, "info key", lim)
        _json_like(value, f"info.{key}", lim.max_depth)


# --------------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------------
def encode(msg: Message, limits: Limits = DEFAULT_LIMITS) -> bytes:
    """The wire bytes of ``msg``; :class:`EncodeError` if its receivers would drop it."""
    try:
        wire = _to_wire(msg, limits)
        data: bytes = msgpack.packb(wire, use_bin_type=True)
    except DecodeError as exc:
        raise EncodeError(exc.reason, exc.detail) from None
    except (TypeError, ValueError, OverflowError) as exc:  # a field of a type nothing can encode
        raise EncodeError("bad_type", f"{type(exc).__name__}: {exc}"[:200]) from None
    if len(data) > limits.max_message_bytes:
        raise EncodeError("too_large", f"{len(data)} bytes > {limits.max_message_bytes}")
    return data


def _to_wire(msg: Message, lim: Limits) -> dict[str, Any]:
    """Normalise ``msg`` (wire dtypes, plain ints/floats), check it as a receiver would, and lay it out
    as the wire map: envelope first, then the fields in dataclass order."""
    normalise = _NORMALISERS.get(type(msg))
    if normalise is None:
        raise DecodeError("unknown_kind", f"not a message: {type(msg).__name__}")
    m = normalise(msg, lim)
    wire: dict[str, Any] = {"schema": SCHEMA_VERSION, "kind": m.KIND}
    for name in _FIELDS[m.KIND]:
        wire[name] = getattr(m, name)
    match m:
        case TransitionBatch():
            for name in _TRANSITION_ARRAYS:
                arr = wire[name]
                wire[name] = _wire_array(arr, _WIRE_DTYPE_OF[arr.dtype])
        case EpisodeReport():
            wire["handover"] = list(m.handover)
            if isinstance(m.start, tuple):
                wire["start"] = list(m.start)
        case Weights():
            wire["tensors"] = {name: _wire_array(t, "float32") for name, t in m.tensors.items()}
            wire["meta"] = dict(m.meta)
        case PhaseAnnouncement():
            if m.credits is not None:
                wire["credits"] = dict(m.credits)
            if m.tickets is not None:
                wire["tickets"] = dict(m.tickets)
            if m.eval_starts is not None:
                wire["eval_starts"] = {k: _wire_array(np.asarray(v, dtype="<i8"), "int64")
                                       for k, v in m.eval_starts.items()}
        case Tickets():
            wire["ids"] = _wire_array(np.asarray(m.ids, dtype="<i8").reshape(-1), "int64")
        case Status():
            wire["counters"] = dict(m.counters)
            wire["dropped"] = dict(m.dropped)
            wire["info"] = dict(m.info)
    return wire


_TRANSITION_ARRAYS: Final = (
    "episode_ids", "policy_versions", "obs", "actions", "rewards", "next_obs", "terminated", "truncated"
)


def _norm_transitions(msg: TransitionBatch, lim: Limits) -> TransitionBatch:
    m = TransitionBatch(
        run_id=_enc_id(msg.run_id, "run_id"),
        role=_enc_str(msg.role, "role"),  # type: ignore[arg-type]  # checked below
        actor_id=_enc_str(msg.actor_id, "actor_id"),
        seq=_enc_int(msg.seq, "seq"),
        iteration=_enc_int(msg.iteration, "iteration"),
        phase=_enc_str(msg.phase, "phase"),  # type: ignore[arg-type]
        episode_ids=_enc_array(msg.episode_ids, "episode_ids", np.int64),
        policy_versions=_enc_array(msg.policy_versions, "policy_versions", np.int64),
        obs=_enc_array(msg.obs, "obs", np.float32),
        actions=_enc_array(msg.actions, "actions", np.float32),
        rewards=_enc_array(msg.rewards, "rewards", np.float32),
        next_obs=_enc_array(msg.next_obs, "next_obs", np.float32),
        terminated=_enc_array(msg.terminated, "terminated", np.bool_),
        truncated=_enc_array(msg.truncated, "truncated", np.bool_),
        actor_kind=_enc_str(msg.actor_kind, "actor_kind"),  # type: ignore[arg-type]
        robot_id=_enc_str(msg.robot_id, "robot_id"),
    )
    # The receiver checks against the run's dims; the sender against its own arrays' dims.
    obs_dim = m.obs.shape[1] if m.obs.ndim == 2 else -1
    act_dim = m.actions.shape[1] if m.actions.ndim == 2 else -1
    _check_transitions(m, obs_dim, act_dim, lim)
    return m


def _norm_episode(msg: EpisodeReport, lim: Limits) -> EpisodeReport:
    m = EpisodeReport(
        run_id=_enc_id(msg.run_id, "run_id"),
        actor_id=_enc_str(msg.actor_id, "actor_id"),
        episode_id=_enc_int(msg.episode_id, "episode_id"),
        iteration=_enc_int(msg.iteration, "iteration"),
        phase=_enc_str(msg.phase, "phase"),  # type: ignore[arg-type]
        is_eval=_enc_bool(msg.is_eval, "is_eval"),
        start=_enc_start(msg.start, lim),
        start_index=_enc_int(msg.start_index, "start_index"),
        protagonist_return=_enc_float(msg.protagonist_return, "protagonist_return"),
        adversary_return=_enc_float(msg.adversary_return, "adversary_return"),
        success=_enc_bool(msg.success, "success"),
        terminated=_enc_bool(msg.terminated, "terminated"),
        adversary_steps=_enc_int(msg.adversary_steps, "adversary_steps"),
        protagonist_steps=_enc_int(msg.protagonist_steps, "protagonist_steps"),
        adversary_version=_enc_int(msg.adversary_version, "adversary_version"),
        protagonist_version=_enc_int(msg.protagonist_version, "protagonist_version"),
        actor_steps=_enc_int(msg.actor_steps, "actor_steps"),
        handover=tuple(_enc_float(x, "handover[]") for x in msg.handover),
        actor_kind=_enc_str(msg.actor_kind, "actor_kind"),  # type: ignore[arg-type]
        robot_id=_enc_str(msg.robot_id, "robot_id"),
        stop_reason=_enc_str(msg.stop_reason, "stop_reason"),
    )
    _check_episode(m, lim)
    return m


def _norm_phase(msg: PhaseAnnouncement, lim: Limits) -> PhaseAnnouncement:
    credits = None
    if msg.credits is not None:
        _enc_len(msg.credits, "credits", lim)
        credits = {_enc_str(k, "credits key"): _enc_int(v, "credits[]") for k, v in msg.credits.items()}
    tickets = None
    if msg.tickets is not None:
        _enc_len(msg.tickets, "tickets", lim)
        tickets = {_enc_str(k, "tickets key"): _enc_int(v, "tickets[]") for k, v in msg.tickets.items()}
    eval_starts = None
    if msg.eval_starts is not None:
        _enc_len(msg.eval_starts, "eval_starts", lim)
        eval_starts = {}
        for k, v in msg.eval_starts.items():
            indices = tuple(_enc_int(i, "eval_starts[][]") for i in v)
            if len(indices) > lim.max_batch or any(i < 0 for i in indices):
                raise DecodeError("bad_value", f"eval_starts[{k}]: at most {lim.max_batch} indices >= 0")
            eval_starts[_enc_str(k, "eval_starts key")] = indices
    m = PhaseAnnouncement(
        run_id=_enc_id(msg.run_id, "run_id"),
        seq=_enc_int(msg.seq, "seq"),
        iteration=_enc_int(msg.iteration, "iteration"),
        iterations=_enc_int(msg.iterations, "iterations"),
        phase=_enc_str(msg.phase, "phase"),  # type: ignore[arg-type]
        quota=_enc_int(msg.quota, "quota"),
        counted=_enc_int(msg.counted, "counted"),
        adversary_version=_enc_int(msg.adversary_version, "adversary_version"),
        protagonist_version=_enc_int(msg.protagonist_version, "protagonist_version"),
        value_version=_enc_int(msg.value_version, "value_version"),
        credits=credits,
        tickets=tickets,
        eval_round=_enc_int(msg.eval_round, "eval_round"),
        eval_version=_enc_int(msg.eval_version, "eval_version"),
        eval_starts=eval_starts,
    )
    _check_phase(m)
    return m


def _norm_weights(msg: Weights, lim: Limits) -> Weights:
    tensors = {}
    for name, t in msg.tensors.items():
        arr = np.asarray(t)
        if arr.dtype.kind != "f" or arr.dtype.itemsize != 4:
            # No silent casts: what the learner holds is what the actor gets, bit for bit.
            raise DecodeError("bad_dtype", f"tensor {name!r}: {arr.dtype}, expected float32")
        if arr.ndim > lim.max_rank:
            raise DecodeError("bad_shape", f"tensor {name!r}: rank {arr.ndim} > {lim.max_rank}")
        tensors[_enc_str(name, "tensor name")] = arr.astype(_F4, order="C", copy=False)
    _enc_len(msg.meta, "meta", lim)
    m = Weights(
        run_id=_enc_id(msg.run_id, "run_id"),
        role=_enc_str(msg.role, "role"),  # type: ignore[arg-type]
        net=_enc_str(msg.net, "net"),  # type: ignore[arg-type]
        version=_enc_int(msg.version, "version"),
        tensors=tensors,
        meta={_enc_str(k, "meta key"): _enc_scalar(v, f"meta.{k}") for k, v in msg.meta.items()},
    )
    _check_weights(m, lim)
    return m


def _norm_status(msg: Status, lim: Limits) -> Status:
    for name in ("counters", "dropped", "info"):
        _enc_len(getattr(msg, name), name, lim)
    m = Status(
        run_id=_enc_id(msg.run_id, "run_id"),
        service=_enc_str(msg.service, "service"),
        process_id=_enc_str(msg.process_id, "process_id"),
        time=_enc_float(msg.time, "time"),
        counters={_enc_str(k, "counter name"): _enc_number(v, f"counters.{k}") for k, v in msg.counters.items()},
        dropped={_enc_str(k, "drop reason"): _enc_int(v, f"dropped.{k}") for k, v in msg.dropped.items()},
        info=_enc_json_like(msg.info, "info", lim),
    )
    _check_status(m, lim)
    return m


def _norm_tickets(msg: Tickets, lim: Limits) -> Tickets:
    ids = tuple(_enc_int(i, "ids[]") for i in msg.ids)
    if len(ids) > lim.max_batch or any(i < 0 for i in ids):
        raise DecodeError("bad_value", f"ids: at most {lim.max_batch} ids >= 0")
    m = Tickets(
        run_id=_enc_id(msg.run_id, "run_id"),
        actor_id=_enc_str(msg.actor_id, "actor_id"),
        secret=_enc_str(msg.secret, "secret"),
        iteration=_enc_int(msg.iteration, "iteration"),
        phase=_enc_str(msg.phase, "phase"),  # type: ignore[arg-type]
        ids=ids,
    )
    _check_tickets(m)
    return m


_NORMALISERS: Final[dict[type, Callable[[Any, Limits], Message]]] = {
    Tickets: _norm_tickets,
    TransitionBatch: _norm_transitions,
    EpisodeReport: _norm_episode,
    PhaseAnnouncement: _norm_phase,
    Weights: _norm_weights,
    Status: _norm_status,
}


_F4: Final = np.dtype("<f4")
_LITTLE: Final[dict[type, np.dtype]] = {t: np.dtype(t).newbyteorder("<") for t in (np.float32, np.int64, np.bool_)}
_WIRE_DTYPE_OF: Final = {np.dtype("<f4"): "float32", np.dtype("<i8"): "int64", np.dtype("?"): "bool"}


def _wire_array(a: np.ndarray, dtype_name: str) -> dict[str, Any]:
    # A memoryview packs as bin without another copy (``a`` is C-contiguous and little-endian here).
    return {"dtype": dtype_name, "shape": list(a.shape), "data": a.reshape(-1).view(np.uint8).data}


def _enc_int(v: Any, name: str) -> int:
    if isinstance(v, bool):
        raise DecodeError("bad_type", f"{name}: expected an integer, got bool")
    try:
        return operator.index(v)
    except TypeError:
        raise DecodeError("bad_type", f"{name}: expected an integer, got {type(v).__name__}") from None


def _enc_float(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise DecodeError("bad_type", f"{name}: expected a number, got {type(v).__name__}")
    return float(v)


def _enc_bool(v: Any, name: str) -> bool:
    if not isinstance(v, (bool, np.bool_)):
        raise DecodeError("bad_type", f"{name}: expected a boolean, got {type(v).__name__}")
    return bool(v)


def _enc_str(v: Any, name: str) -> str:
    if not isinstance(v, str):
        raise DecodeError("bad_type", f"{name}: expected a string, got {type(v).__name__}")
    return str(v)


def _enc_id(v: Any, name: str) -> str:
    v = _enc_str(v, name)
    _check_id(v, name)
    return v


def _enc_len(v: Any, name: str, lim: Limits) -> None:
    if len(v) > lim.max_map_len:
        raise DecodeError("too_large", f"{name}: {len(v)} entries > {lim.max_map_len}")


def _enc_start(v: Any, lim: Limits) -> StartRepr:
    if isinstance(v, str):
        return str(v)
    if isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (bool, np.bool_)) or not hasattr(v, "__iter__"):
        raise DecodeError("bad_type", f"start: expected str, int or a sequence of numbers, got {type(v).__name__}")
    values = tuple(_enc_float(x, "start[]") for x in v)  # tuple, list or numpy array of numbers
    if not values:
        raise DecodeError("bad_value", "start: an explicit start needs at least one number")
    if len(values) > lim.max_start_len:
        raise DecodeError("too_large", f"start: {len(values)} numbers > {lim.max_start_len}")
    return values


def _enc_number(v: Any, name: str) -> int | float:
    if isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)):
        return int(v)
    return _enc_float(v, name)


def _enc_scalar(v: Any, name: str) -> Scalar:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, str):
        return str(v)
    return _enc_number(v, name)


def _enc_json_like(v: Any, name: str, lim: Limits, depth: int = -1) -> Any:
    """Plain JSON-like data from ``v`` (tuples become lists, numpy scalars Python ones)."""
    if depth < 0:  # the top level: the ``info`` map itself does not count towards the depth
        return {_enc_str(k, "info key"): _enc_json_like(x, f"{name}.{k}", lim, lim.max_depth)
                for k, x in v.items()}
    if v is None or isinstance(v, (str, bool, np.bool_, int, float, np.integer, np.floating)):
        return None if v is None else _enc_scalar(v, name)
    if isinstance(v, (list, tuple, Mapping)):
        if depth <= 0:
            raise DecodeError("too_deep", f"{name}: nested too deep")
        _enc_len(v, name, lim)
        if isinstance(v, Mapping):
            return {_enc_str(k, f"{name} key"): _enc_json_like(x, f"{name}.{k}", lim, depth - 1)
                    for k, x in v.items()}
        return [_enc_json_like(x, name, lim, depth - 1) for x in v]
    raise DecodeError("bad_type", f"{name}: {type(v).__name__} is not allowed")


def _enc_array(v: Any, name: str, dtype: type) -> np.ndarray:
    try:
        arr = np.asarray(v)
    except (TypeError, ValueError) as exc:
        raise DecodeError("bad_dtype", f"{name}: {exc}"[:200]) from None
    kind = arr.dtype.kind
    if dtype is np.bool_:
        ok = kind == "b" or (kind in "iu" and (arr.size == 0 or bool(((arr == 0) | (arr == 1)).all())))
    elif dtype is np.int64:
        ok = kind in "iu"
    else:
        ok = kind in "fiu"
    if not ok:
        raise DecodeError("bad_dtype", f"{name}: {arr.dtype} cannot be sent as {np.dtype(dtype).name}")
    return arr.astype(_LITTLE[dtype], order="C", copy=False)


# --------------------------------------------------------------------------------------------------
# Drop accounting
# --------------------------------------------------------------------------------------------------
class DropCounter:
    """Thread-safe counts of dropped messages by reason (a subscriber callback thread adds, the status
    queryable reads). Reasons are short names: :data:`DROP_REASONS` or a service's own (``"stale"``)."""

    __slots__ = ("_counts", "_lock")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def add(self, reason: str, n: int = 1) -> None:
        """Count ``n`` more messages dropped for ``reason``."""
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + n

    def __getitem__(self, reason: str) -> int:
        with self._lock:
            return self._counts.get(reason, 0)

    def total(self) -> int:
        """Messages dropped for any reason."""
        with self._lock:
            return sum(self._counts.values())

    def snapshot(self) -> dict[str, int]:
        """A copy of the counts (what :attr:`Status.dropped` carries)."""
        with self._lock:
            return dict(self._counts)

    def __repr__(self) -> str:
        return f"DropCounter({self.snapshot()})"


__all__ = [
    "ACTOR_KINDS",
    "DEFAULT_LIMITS",
    "DROP_REASONS",
    "KINDS",
    "NETS",
    "PHASES",
    "ROLES",
    "SCHEMA_VERSION",
    "SUPPORTED_SCHEMAS",
    "TRAINING_PHASES",
    "DecodeError",
    "DropCounter",
    "EncodeError",
    "EpisodeReport",
    "Limits",
    "Message",
    "MessageError",
    "Net",
    "Phase",
    "PhaseAnnouncement",
    "Role",
    "RunShape",
    "Scalar",
    "StartRepr",
    "Status",
    "Tickets",
    "TransitionBatch",
    "Weights",
    "decode",
    "decode_as",
    "decode_or_drop",
    "encode",
]
