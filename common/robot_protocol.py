"""The robot driver protocol: what a hardware actor and a robot driver say to each other over Zenoh.

docs/robot.md is the reference (keys, fields, timing, the states, and the mapping onto ROS 2
``sensor_msgs/JointState`` and a joint-position command topic). Every message is one msgpack map with
string keys: ``schema`` (the integer :data:`ROBOT_SCHEMA`), ``kind`` (see :data:`ROBOT_KINDS`) and the
fields of its dataclass here, all required, no others. Joint vectors travel as msgpack arrays of floats
(7 for the iiwa; any length 1..:data:`MAX_JOINTS`, the same within one message). Times are Unix seconds
(float) of the sender's wall clock; hosts are expected to be synchronised (NTP/PTP) to well under a
control period.

Decoding is as strict as :mod:`common.messages` (it uses that module's bounded msgpack reader): size
first, then msgpack with bounded lengths and no ext types, the envelope, the exact field set, each
field's type and range, NaN/inf. :func:`decode_robot` raises :class:`common.messages.DecodeError`
with a reason from :data:`common.messages.DROP_REASONS` or :data:`ROBOT_DROP_REASONS`, and nothing
else; :func:`decode_robot_or_drop` counts it. :func:`encode_robot` applies the same checks before
sending, so nothing is sent that a receiver would drop.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Final, TypeAlias, TypeVar

import msgpack

from common.keys import is_valid_id
from common.messages import DecodeError, DropCounter, EncodeError, Limits, _unpack

ROBOT_SCHEMA: Final = 1
"""Version of the driver protocol (independent of :data:`common.messages.SCHEMA_VERSION`)."""

MAX_JOINTS: Final = 32
MAX_TEXT: Final = 256
"""Longest reason, label or operator name."""
MAX_COUNTERS: Final = 64
LIMITS: Final = Limits(max_message_bytes=16 * 1024, max_str_len=MAX_TEXT, max_array_len=MAX_JOINTS,
                       max_map_len=MAX_COUNTERS, max_items=512)
"""What a robot message may hold: small, bounded (a joint state of 7 joints is ~200 bytes)."""

DRIVER_STATES: Final = ("idle", "resetting", "awaiting_operator", "ready", "moving", "protective_stop", "estop")
"""``idle``: up, no start taken yet (or after a reset was refused); ``resetting``: the scripted reset
motion at safe speed; ``awaiting_operator``: at the start's configuration, waiting for the operator's
:class:`ResetConfirm` (e.g. the S entangled by hand); ``ready``: holding position, commands accepted;
``moving``: following commands; ``protective_stop``: stopped by the robot (collision, limit, a
following error), holding, commands refused until a reset; ``estop``: latched emergency stop, holding,
everything refused until the operator releases it."""

ACCEPTS_COMMANDS: Final = frozenset({"ready", "moving"})

ROBOT_DROP_REASONS: Final = (
    "wrong_robot",  # a message for another robot id
    "out_of_order",  # a seq not above the last one applied (a repeat or a reordering)
    "late",  # a command past its deadline
    "outside_limits",  # targets outside the driver's own joint limits (its last line of defence)
    "too_far",  # a target further from the current position than the driver allows per period
    "refused_state",  # a command or reset in a state that does not accept it (e-stop, protective stop ...)
    "unconfirmed",  # a reset confirmation for a reset that is not awaiting one
)


class HardwareUnavailableError(RuntimeError):
    """A robot that did not get ready (reset, operator) in time, or a hardware actor that is stopping."""


@dataclass(frozen=True, slots=True, kw_only=True)
class JointState:
    """The driver's measurement, published once per control period (ROS: ``sensor_msgs/JointState``)."""

    KIND: ClassVar[str] = "joint_state"
    robot_id: str
    seq: int
    """Counts the driver's control periods since it started (a gap: states were lost)."""
    time: float
    """When the positions were measured (driver's wall clock)."""
    positions: tuple[float, ...]
    """rad, one per joint, in the robot's joint order."""
    velocities: tuple[float, ...]
    """rad/s, measured (or estimated from positions)."""
    command_seq: int
    """The ``seq`` of the last :class:`JointCommand` the driver applied (-1: none since the last reset)."""
    state: str
    """The driver's state (:data:`DRIVER_STATES`) when measured."""


@dataclass(frozen=True, slots=True, kw_only=True)
class JointCommand:
    """Joint-position targets for the next control period (ROS: a ``JointTrajectoryPoint``-like
    position command with a time stamp)."""

    KIND: ClassVar[str] = "joint_command"
    robot_id: str
    seq: int
    """Strictly increasing per sender session; the driver drops a seq not above the last applied."""
    time: float
    """When the sender made it."""
    deadline: float
    """The driver drops the command if it arrives after this time (sender's clock = driver's)."""
    positions: tuple[float, ...]
    """Target joint positions (rad) to reach by the end of the next control period."""


@dataclass(frozen=True, slots=True, kw_only=True)
class DriverStatus:
    """The driver's state machine, published on every change and once a second."""

    KIND: ClassVar[str] = "driver_status"
    robot_id: str
    seq: int
    time: float
    state: str
    reason: str
    """Why the driver is in ``state`` (``"collision"``, ``"watchdog"``, ``"estop: <source>: ..."``)."""
    operator_prompt: str
    """What a person must do now (``"entangle the S at start train/2, then confirm"``), else empty."""
    reset_seq: int
    """The seq of the reset request being served or last served (-1: none)."""
    counters: Mapping[str, int | float]
    """The driver's counts: commands applied, dropped, watchdog holds, stops, periods, overruns ..."""


@dataclass(frozen=True, slots=True, kw_only=True)
class ResetRequest:
    """Move at safe speed to ``positions``; with ``operator_prompt``, then wait for a person."""

    KIND: ClassVar[str] = "reset_request"
    robot_id: str
    seq: int
    time: float
    positions: tuple[float, ...]
    label: str
    """Which start this is (``"train/2"``), shown to the operator."""
    operator_prompt: str
    """Empty: ready as soon as the arm is there; else the driver waits in ``awaiting_operator``."""


@dataclass(frozen=True, slots=True, kw_only=True)
class ResetConfirm:
    """The operator's word that the start ``reset_seq`` is set up (only the operator may send it)."""

    KIND: ClassVar[str] = "reset_confirm"
    robot_id: str
    reset_seq: int
    time: float
    operator: str


@dataclass(frozen=True, slots=True, kw_only=True)
class EStop:
    """An emergency stop (``engaged``) from any tool, or its release (only on the operator's key)."""

    KIND: ClassVar[str] = "estop"
    source: str
    time: float
    engaged: bool
    reason: str


RobotMessage: TypeAlias = JointState | JointCommand | DriverStatus | ResetRequest | ResetConfirm | EStop
R = TypeVar("R", JointState, JointCommand, DriverStatus, ResetRequest, ResetConfirm, EStop)
ROBOT_KINDS: Final[dict[str, type[RobotMessage]]] = {
    c.KIND: c for c in (JointState, JointCommand, DriverStatus, ResetRequest, ResetConfirm, EStop)}
_FIELDS: Final = {k: tuple(f.name for f in dataclasses.fields(c)) for k, c in ROBOT_KINDS.items()}
_JOINT_FIELDS: Final = frozenset({"positions", "velocities"})
_FLOAT_FIELDS: Final = frozenset({"time", "deadline"})
_INT_FIELDS: Final = frozenset({"seq", "command_seq", "reset_seq"})
_TEXT_FIELDS: Final = frozenset({"state", "reason", "operator_prompt", "label", "operator", "source"})


def _check(kind: str, values: dict[str, Any], err: type[DecodeError] | type[EncodeError]) -> dict[str, Any]:
    """Type- and range-check the fields of ``kind`` (wire or Python values), returning them normalised."""
    out: dict[str, Any] = {}
    n_joints = None
    for name in _FIELDS[kind]:
        v = values[name]
        if name in _JOINT_FIELDS:
            if type(v) not in (list, tuple):
                raise err("bad_type", f"{name}: expected a list of numbers")
            if not 1 <= len(v) <= MAX_JOINTS:
                raise err("bad_shape", f"{name}: {len(v)} joints, expected 1..{MAX_JOINTS}")
            if n_joints is not None and len(v) != n_joints:
                raise err("bad_shape", f"{name}: {len(v)} joints, the other vector has {n_joints}")
            n_joints = len(v)
            vec = []
            for x in v:
                if type(x) not in (float, int) or isinstance(x, bool):
                    raise err("bad_type", f"{name}: expected numbers")
                if not math.isfinite(x):
                    raise err("non_finite", name)
                vec.append(float(x))
            out[name] = tuple(vec)
        elif name in _FLOAT_FIELDS:
            if type(v) not in (float, int) or isinstance(v, bool):
                raise err("bad_type", f"{name}: expected a number")
            if not math.isfinite(v) or v < 0:
                raise err("non_finite" if not math.isfinite(v) else "bad_value", name)
            out[name] = float(v)
        elif name in _INT_FIELDS:
            if type(v) is not int:
                raise err("bad_type", f"{name}: expected an integer")
            if not (-1 if name != "seq" else 0) <= v < 2**63:
                raise err("bad_value", f"{name}: {v} out of range")
            out[name] = v
        elif name in _TEXT_FIELDS:
            if type(v) is not str:
                raise err("bad_type", f"{name}: expected a string")
            if len(v) > MAX_TEXT:
                raise err("too_large", f"{name}: longer than {MAX_TEXT}")
            if name == "state" and v not in DRIVER_STATES:
                raise err("bad_value", f"state: {v[:40]!r} is not one of {list(DRIVER_STATES)}")
            out[name] = v
        elif name == "robot_id":
            if not is_valid_id(v):
                raise err("bad_value", "robot_id: not an id (1-64 characters of [A-Za-z0-9._-])")
            out[name] = v
        elif name == "engaged":
            if type(v) is not bool:
                raise err("bad_type", "engaged: expected a boolean")
            out[name] = v
        elif name == "counters":
            if not isinstance(v, Mapping):
                raise err("bad_type", "counters: expected a map")
            counters: dict[str, int | float] = {}
            for key, x in v.items():
                if type(key) is not str or not key or len(key) > 64:
                    raise err("bad_value", "counters: keys must be names of 1-64 characters")
                if type(x) not in (float, int) or isinstance(x, bool):
                    raise err("bad_type", f"counters[{key[:40]}]: expected a number")
                if not math.isfinite(x):
                    raise err("non_finite", f"counters[{key[:40]}]")
                counters[key] = x
            out[name] = counters
        else:  # pragma: no cover - every field is listed above
            raise AssertionError(name)
    return out


def decode_robot(data: bytes | bytearray | memoryview, kind: type[R]) -> R:
    """The ``kind`` message in ``data``; :class:`DecodeError` (with its reason) if it must be dropped."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("bad_type", f"expected bytes, got {type(data).__name__}")
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if size > LIMITS.max_message_bytes:
        raise DecodeError("too_large", f"{size} bytes > {LIMITS.max_message_bytes}")
    obj = _unpack(data, LIMITS)
    if type(obj) is not dict:
        raise DecodeError("bad_type", "top level is not a map")
    if "schema" not in obj:
        raise DecodeError("missing_field", "schema")
    if type(obj["schema"]) is not int or obj["schema"] != ROBOT_SCHEMA:
        raise DecodeError("bad_version", f"schema {obj['schema']!r}, supported [{ROBOT_SCHEMA}]")
    name = obj.get("kind")
    if type(name) is not str or name not in ROBOT_KINDS:
        raise DecodeError("unknown_kind", repr(name)[:80])
    if name != kind.KIND:
        raise DecodeError("unexpected_kind", f"{name}, expected {kind.KIND}")
    wire = set(_FIELDS[name]) | {"schema", "kind"}
    if set(obj) != wire:
        extra = set(obj) - wire
        if extra:
            raise DecodeError("unknown_field", f"{name}: {sorted(map(str, extra))[:5]}")
        raise DecodeError("missing_field", f"{name}: {sorted(wire - set(obj))}")
    return kind(**_check(name, obj, DecodeError))


def decode_robot_or_drop(data: bytes | bytearray | memoryview, kind: type[R], drops: DropCounter) -> R | None:
    """:func:`decode_robot`, or None after counting the reason in ``drops``."""
    try:
        return decode_robot(data, kind)
    except DecodeError as exc:
        drops.add(exc.reason)
        return None


def encode_robot(msg: RobotMessage) -> bytes:
    """The wire bytes of ``msg``; :class:`EncodeError` if a receiver would drop it."""
    values = {name: getattr(msg, name) for name in _FIELDS[msg.KIND]}
    checked = _check(msg.KIND, values, EncodeError)
    wire: dict[str, Any] = {"schema": ROBOT_SCHEMA, "kind": msg.KIND}
    for name, v in checked.items():
        wire[name] = list(v) if isinstance(v, tuple) else v
    data: bytes = msgpack.packb(wire, use_bin_type=True)
    if len(data) > LIMITS.max_message_bytes:
        raise EncodeError("too_large", f"{len(data)} bytes")
    return data


__all__ = [
    "ACCEPTS_COMMANDS", "DRIVER_STATES", "LIMITS", "MAX_JOINTS", "ROBOT_DROP_REASONS", "ROBOT_KINDS", "ROBOT_SCHEMA",
    "DriverStatus", "EStop", "HardwareUnavailableError", "JointCommand", "JointState", "ResetConfirm",
    "ResetRequest", "RobotMessage",
    "decode_robot", "decode_robot_or_drop", "encode_robot",
]
