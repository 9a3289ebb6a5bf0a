"""The wire schema of every message between processes (declared once, here), and its codec.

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

Each field is declared once, as ``name: Annotated[<Python type>, <rule>]``: the rule (a
:class:`common.codec.Field`: ``Int()``, ``Id()``, ``Array("float32", ("n", "obs_dim"), finite=True)`` ...)
is its wire type, shape rule and limits. :data:`CODEC` (a :class:`common.codec.Codec`, the project's one
codec, which the robot driver protocol uses too) derives decoding, normalisation and encoding from them.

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

import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Final, Literal, TypeAlias, TypeVar

import numpy as np

from common.codec import (
    DEFAULT_LIMITS,
    FINITE,
    LAST,
    Array,
    Bool,
    Codec,
    Context,
    DecodeError,
    EncodeError,
    Float,
    Floats,
    Id,
    IdMap,
    Indices,
    Int,
    JsonMap,
    Limits,
    MessageError,
    Name,
    Pattern,
    ProvenanceId,
    Rule,
    RunId,
    ScalarMap,
    Start,
    Str,
    Tensors,
)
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

MAX_SECRET_LEN: Final = 64
SECRET_PATTERN: Final = r"[A-Za-z0-9_-]{0,64}"
SECRET_RULE: Final = f"0 to {MAX_SECRET_LEN} characters of [A-Za-z0-9_-]"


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


def _some_steps(v: Mapping[str, Any], c: Context) -> None:
    if v["adversary_steps"] + v["protagonist_steps"] < 1:
        raise DecodeError("bad_value", "an episode of no steps")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TransitionBatch:
    """``n`` consecutive-or-not transitions of one role from one actor, with their provenance.

    ``rewards`` are the environment's for the protagonist; for the adversary 0 on a step that did not end
    the task (its learner puts ``-V_P(next_obs)`` there whenever it samples) and the fixed terminal reward
    of :func:`common.arl.episode.adversary_terminal_reward` on one that did. Evaluation episodes send no
    transitions. docs/protocol.md section 10.3 has the rules.
    """

    KIND: ClassVar[str] = "transitions"
    run_id: Annotated[str, RunId()]
    role: Annotated[Role, Str(ROLES)]
    actor_id: Annotated[str, Id()]
    seq: Annotated[int, Int()]
    """Batch counter of this actor process and role: the high bits (``seq >> SEQ_EPOCH_SHIFT``) are the
    process's epoch (:func:`seq_start`), the low bits count batches from 0, +1 each. A gap tells the
    learner batches were lost; a new epoch is a new process under the same actor id."""
    iteration: Annotated[int, Int()]
    """The iteration announced when these steps were taken."""
    phase: Annotated[Phase, Str(TRAINING_PHASES)]
    """The phase announced when these steps were taken (``"adversary"`` or ``"protagonist"``)."""
    episode_ids: Annotated[np.ndarray, Array("int64", ("n",), lo=0)]
    """int64 [n]: the actor-local episode id of each transition."""
    policy_versions: Annotated[np.ndarray, Array("int64", ("n",), lo=0)]
    """int64 [n]: the version of the ``role`` policy that chose each action (0: no weights yet)."""
    obs: Annotated[np.ndarray, Array("float32", ("n", "obs_dim"), finite=True)]
    """float32 [n, obs_dim]."""
    actions: Annotated[np.ndarray, Array("float32", ("n", "act_dim"), finite=True)]
    """float32 [n, act_dim]: the policy's action in ``[-1, 1]``, before it is mapped onto the env's box."""
    rewards: Annotated[np.ndarray, Array("float32", ("n",), finite=True, batch=True)]
    """float32 [n]."""
    next_obs: Annotated[np.ndarray, Array("float32", ("n", "obs_dim"), finite=True)]
    """float32 [n, obs_dim]."""
    terminated: Annotated[np.ndarray, Array("bool", ("n",))]
    """bool [n]: the episode reached a terminal state (no bootstrapping)."""
    truncated: Annotated[np.ndarray, Array("bool", ("n",))]
    """bool [n]: the episode (or this role's segment) was cut by its time limit."""
    actor_kind: Annotated[ActorKind, Str(ACTOR_KINDS)] = "sim"
    """Where these steps were taken: ``"sim"`` or ``"hardware"`` (schema 5)."""
    robot_id: Annotated[str, ProvenanceId()] = ""
    """The robot's id for ``"hardware"`` (an id), empty for ``"sim"`` (schema 5)."""

    @property
    def n(self) -> int:
        return int(self.rewards.shape[0])


@dataclass(frozen=True, slots=True, kw_only=True)
class EpisodeReport:
    """One finished episode (adversary segment then protagonist segment), sent once by its actor."""

    KIND: ClassVar[str] = "episode"
    RULES: ClassVar[tuple[Rule, ...]] = (Rule(_some_steps),)
    run_id: Annotated[str, RunId()]
    actor_id: Annotated[str, Id()]
    episode_id: Annotated[int, Int()]
    """Actor-local; ``(actor_id, episode_id)`` identifies an episode in the run."""
    iteration: Annotated[int, Int()]
    """Iteration announced when the episode started."""
    phase: Annotated[Phase, Str(PHASES)]
    """Phase announced when the episode started (the coordinator counts it towards that phase)."""
    is_eval: Annotated[bool, Bool()]
    """An evaluation episode (test distribution, no learning, no transitions sent)."""
    start: Annotated[StartRepr, Start(stage=LAST)]
    """Where the episode started (see :data:`StartRepr`); ``"train"`` for a draw from ``mu_R``."""
    start_index: Annotated[int, Int(lo=-1)]
    """Index of ``start`` in the env's ``eval_starts()`` list, or -1."""
    protagonist_return: Annotated[float, Float(stage=FINITE)]
    """Sum of the env's rewards over the protagonist's steps."""
    adversary_return: Annotated[float, Float(stage=FINITE)]
    """Sum of the env's rewards over the adversary's steps (its training reward, ``-V_P``, is the
    adversary learner's to compute)."""
    success: Annotated[bool, Bool()]
    """The task was solved on some protagonist step (``info["success"]``)."""
    terminated: Annotated[bool, Bool()]
    """The episode ended in a terminal state (rather than by its time limits)."""
    adversary_steps: Annotated[int, Int()]
    """Env steps of the adversary (held ones included: ``ceil(adversary_steps / repeat)`` decisions)."""
    protagonist_steps: Annotated[int, Int()]
    adversary_version: Annotated[int, Int()]
    """Version of the adversary policy on its last step (0 when it took none or had no weights)."""
    protagonist_version: Annotated[int, Int()]
    """Version of the protagonist policy on its last step."""
    actor_steps: Annotated[int, Int()]
    """The actor's cumulative training transitions (protagonist steps, adversary decisions) including this
    episode: what credits count (flow control)."""
    handover: Annotated[tuple[float, ...], Floats(stage=FINITE)] = ()
    """The observation the protagonist started from (where the adversary left it; the start itself
    without an adversary), or where the adversary's step ended the task (schema 4; an instrument)."""
    actor_kind: Annotated[ActorKind, Str(ACTOR_KINDS)] = "sim"
    """Where the episode ran: ``"sim"`` or ``"hardware"`` (schema 5)."""
    robot_id: Annotated[str, ProvenanceId()] = ""
    """The robot's id for ``"hardware"``, empty for ``"sim"`` (schema 5)."""
    stop_reason: Annotated[str, Name()] = ""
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
    run_id: Annotated[str, RunId()]
    seq: Annotated[int, Int()]
    """Strictly increasing over the run; a receiver ignores an announcement older than one it applied."""
    iteration: Annotated[int, Int()]
    """Current iteration, from 0."""
    iterations: Annotated[int, Int()]
    """Total iterations ``N`` of the run."""
    phase: Annotated[Phase, Str(PHASES)]
    quota: Annotated[int, Int()]
    """Episodes this phase lasts (``K_A`` or ``K_P``)."""
    counted: Annotated[int, Int()]
    """Episodes of this phase counted so far."""
    adversary_version: Annotated[int, Int()]
    """Current adversary policy version: an actor behind it fetches the weights."""
    protagonist_version: Annotated[int, Int()]
    """Current protagonist policy version."""
    value_version: Annotated[int, Int()]
    """Current version of the protagonist's value net ``V_P``."""
    credits: Annotated[Mapping[str, int] | None, IdMap(Int(), nullable=True)]
    """Actor id -> cumulative training step allowance, or ``None`` (free-running)."""
    tickets: Annotated[Mapping[str, int] | None, IdMap(Int(), nullable=True)]
    """Actor id -> how many training episodes it may have started in this ``(iteration, phase)``, or
    ``None`` (free-running: start episodes until the phase changes)."""
    eval_round: Annotated[int, Int()]
    """The evaluation round in progress (phase ``"evaluation"``) or the last one; 0 before the first."""
    eval_version: Annotated[int, Int()]
    """The protagonist version that round evaluates."""
    eval_starts: Annotated[Mapping[str, tuple[int, ...]] | None, IdMap(Indices(), nullable=True)]
    """Actor id -> indices into the env's ``eval_starts()`` that actor owes in round ``eval_round``;
    ``None`` when no round is being run."""


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Weights:
    """A versioned set of named float32 tensors: a role's policy, or its value net (``net="value"``)."""

    KIND: ClassVar[str] = "weights"
    run_id: Annotated[str, RunId()]
    role: Annotated[Role, Str(ROLES)]
    net: Annotated[Net, Str(NETS)]
    version: Annotated[int, Int()]
    """Increases with every publication of this role's ``net``; 0 is the initial (untrained) net."""
    tensors: Annotated[Mapping[str, np.ndarray], Tensors()]
    """Name -> float32 array (e.g. a torch ``state_dict``); bit-exact across the wire."""
    meta: Annotated[Mapping[str, Scalar], ScalarMap("meta key")]
    """Small scalar facts a reader needs to use the tensors (activation, action scale ...)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Status:
    """A snapshot of one process, as its status queryable replies (or as it publishes)."""

    KIND: ClassVar[str] = "status"
    run_id: Annotated[str, RunId()]
    service: Annotated[str, Id()]
    process_id: Annotated[str, Id()]
    time: Annotated[float, Float()]
    """Unix time in seconds when the snapshot was taken."""
    counters: Annotated[Mapping[str, int | float], ScalarMap("counter name", numbers=True)]
    """Numbers that only grow or that are sampled: steps, updates, queue sizes, rates."""
    dropped: Annotated[Mapping[str, int], ScalarMap("drop reason", ints=True)]
    """Messages dropped so far, by reason (:meth:`DropCounter.snapshot`)."""
    info: Annotated[Mapping[str, Any], JsonMap()]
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
    run_id: Annotated[str, RunId()]
    actor_id: Annotated[str, Id()]
    secret: Annotated[str, Pattern(SECRET_PATTERN, SECRET_RULE)]
    """The actor's secret: 0 to 64 characters of ``[A-Za-z0-9_-]`` (empty in replies)."""
    iteration: Annotated[int, Int()]
    phase: Annotated[Phase, Str(PHASES)]
    ids: Annotated[tuple[int, ...], Indices()]
    """Ticket ids (int64 >= 0), at most ``max_batch``; empty in a request."""


Message: TypeAlias = TransitionBatch | EpisodeReport | PhaseAnnouncement | Weights | Status | Tickets
M = TypeVar("M", TransitionBatch, EpisodeReport, PhaseAnnouncement, Weights, Status, Tickets)

CODEC: Final = Codec(
    SCHEMA_VERSION, (TransitionBatch, EpisodeReport, PhaseAnnouncement, Weights, Status, Tickets),
    supported=SUPPORTED_SCHEMAS, run_scoped=True,
)
"""The run protocol's codec, derived from the declarations above."""

KINDS: Final[dict[str, type[Message]]] = CODEC.kinds()


def decode(data: bytes | bytearray | memoryview, expect: RunShape) -> Message:
    """The message in ``data``, checked against ``expect``; :class:`DecodeError` if it must be dropped."""
    dims = {"obs_dim": expect.obs_dim, "act_dim": expect.act_dim}
    return CODEC.decode(data, expect.limits, dims, expect.run_id)


def decode_as(data: bytes | bytearray | memoryview, expect: RunShape, kind: type[M]) -> M:
    """Like :func:`decode`, for a receiver that takes only ``kind`` (``"unexpected_kind"`` otherwise)."""
    dims = {"obs_dim": expect.obs_dim, "act_dim": expect.act_dim}
    return CODEC.decode(data, expect.limits, dims, expect.run_id, kind)


def decode_or_drop(
    data: bytes | bytearray | memoryview, expect: RunShape, kind: type[M], drops: DropCounter
) -> M | None:
    """:func:`decode_as`, or ``None`` after counting the reason in ``drops``: a subscriber's one-liner."""
    try:
        return decode_as(data, expect, kind)
    except DecodeError as exc:
        drops.add(exc.reason)
        return None


def encode(msg: Message, limits: Limits = DEFAULT_LIMITS) -> bytes:
    """The wire bytes of ``msg``; :class:`EncodeError` if its receivers would drop it."""
    return CODEC.encode(msg, limits)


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
    "CODEC",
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
