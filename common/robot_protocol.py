"""The robot driver protocol: what a hardware actor and a robot driver say to each other over Zenoh.

docs/robot.md is the reference (keys, fields, timing, the states, and the mapping onto ROS 2
``sensor_msgs/JointState`` and a joint-position command topic). Every message is one msgpack map with
string keys: ``schema`` (the integer :data:`ROBOT_SCHEMA`), ``kind`` (see :data:`ROBOT_KINDS`) and the
fields of its dataclass here, all required, no others. Joint vectors travel as msgpack arrays of floats
(7 for the iiwa; any length 1..:data:`MAX_JOINTS`, the same within one message). Times are Unix seconds
(float) of the sender's wall clock; hosts are expected to be synchronised (NTP/PTP) to well under a
control period.

The fields are declared once, as in :mod:`common.messages` (``Annotated[<type>, <rule>]``), and
:data:`CODEC` is the same codec (:class:`common.codec.Codec`), so decoding is as strict: size first, then
the bounded msgpack reader (bounded lengths, no ext types), the envelope, the exact field set, each
field's type and range, NaN/inf, each field checked as soon as it is read (``single_pass``).
:func:`decode_robot` raises :class:`common.messages.DecodeError` with a reason from
:data:`common.messages.DROP_REASONS` or :data:`ROBOT_DROP_REASONS`, and nothing else;
:func:`decode_robot_or_drop` counts it. :func:`encode_robot` applies the same checks before sending, so
nothing is sent that a receiver would drop.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, ClassVar, Final, TypeAlias, TypeVar

from common.codec import Bool, Codec, DecodeError, Float, Id, Int, Limits, NumberMap, Str, Vector
from common.messages import DropCounter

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


# The field rules shared by several fields (each message's field names them, see below).
_SEQ: Final = Int(0, coerce=False)
_SEQ_OR_NONE: Final = Int(-1, coerce=False)
"""A seq, or -1 for none."""
_TIME: Final = Float(lo=0.0, coerce=False)
_JOINTS: Final = Vector(1, MAX_JOINTS, group="joints")
"""1 to :data:`MAX_JOINTS` finite floats, every joint vector of a message the same length."""
_TEXT: Final = Str(max_len=MAX_TEXT, coerce=False)


class HardwareUnavailableError(RuntimeError):
    """A robot that did not get ready (reset, operator) in time, or a hardware actor that is stopping."""


@dataclass(frozen=True, slots=True, kw_only=True)
class JointState:
    """The driver's measurement, published once per control period (ROS: ``sensor_msgs/JointState``)."""

    KIND: ClassVar[str] = "joint_state"
    robot_id: Annotated[str, Id(typed=False)]
    seq: Annotated[int, _SEQ]
    """Counts the driver's control periods since it started (a gap: states were lost)."""
    time: Annotated[float, _TIME]
    """When the positions were measured (driver's wall clock)."""
    positions: Annotated[tuple[float, ...], _JOINTS]
    """rad, one per joint, in the robot's joint order."""
    velocities: Annotated[tuple[float, ...], _JOINTS]
    """rad/s, measured (or estimated from positions)."""
    command_seq: Annotated[int, _SEQ_OR_NONE]
    """The ``seq`` of the last :class:`JointCommand` the driver applied (-1: none since the last reset)."""
    state: Annotated[str, Str(DRIVER_STATES, max_len=MAX_TEXT, coerce=False)]
    """The driver's state (:data:`DRIVER_STATES`) when measured."""


@dataclass(frozen=True, slots=True, kw_only=True)
class JointCommand:
    """Joint-position targets for the next control period (ROS: a ``JointTrajectoryPoint``-like
    position command with a time stamp)."""

    KIND: ClassVar[str] = "joint_command"
    robot_id: Annotated[str, Id(typed=False)]
    seq: Annotated[int, _SEQ]
    """Strictly increasing per sender session; the driver drops a seq not above the last applied."""
    time: Annotated[float, _TIME]
    """When the sender made it."""
    deadline: Annotated[float, _TIME]
    """The driver drops the command if it arrives after this time (sender's clock = driver's)."""
    positions: Annotated[tuple[float, ...], _JOINTS]
    """Target joint positions (rad) to reach by the end of the next control period."""


@dataclass(frozen=True, slots=True, kw_only=True)
class DriverStatus:
    """The driver's state machine, published on every change and once a second."""

    KIND: ClassVar[str] = "driver_status"
    robot_id: Annotated[str, Id(typed=False)]
    seq: Annotated[int, _SEQ]
    time: Annotated[float, _TIME]
    state: Annotated[str, Str(DRIVER_STATES, max_len=MAX_TEXT, coerce=False)]
    reason: Annotated[str, _TEXT]
    """Why the driver is in ``state`` (``"collision"``, ``"watchdog"``, ``"estop: <source>: ..."``)."""
    operator_prompt: Annotated[str, _TEXT]
    """What a person must do now (``"entangle the S at start train/2, then confirm"``), else empty."""
    reset_seq: Annotated[int, _SEQ_OR_NONE]
    """The seq of the reset request being served or last served (-1: none)."""
    counters: Annotated[Mapping[str, int | float], NumberMap(max_key=64)]
    """The driver's counts: commands applied, dropped, watchdog holds, stops, periods, overruns ..."""


@dataclass(frozen=True, slots=True, kw_only=True)
class ResetRequest:
    """Move at safe speed to ``positions``; with ``operator_prompt``, then wait for a person."""

    KIND: ClassVar[str] = "reset_request"
    robot_id: Annotated[str, Id(typed=False)]
    seq: Annotated[int, _SEQ]
    time: Annotated[float, _TIME]
    positions: Annotated[tuple[float, ...], _JOINTS]
    label: Annotated[str, _TEXT]
    """Which start this is (``"train/2"``), shown to the operator."""
    operator_prompt: Annotated[str, _TEXT]
    """Empty: ready as soon as the arm is there; else the driver waits in ``awaiting_operator``."""


@dataclass(frozen=True, slots=True, kw_only=True)
class ResetConfirm:
    """The operator's word that the start ``reset_seq`` is set up (only the operator may send it)."""

    KIND: ClassVar[str] = "reset_confirm"
    robot_id: Annotated[str, Id(typed=False)]
    reset_seq: Annotated[int, _SEQ_OR_NONE]
    time: Annotated[float, _TIME]
    operator: Annotated[str, _TEXT]


@dataclass(frozen=True, slots=True, kw_only=True)
class EStop:
    """An emergency stop (``engaged``) from any tool, or its release (only on the operator's key)."""

    KIND: ClassVar[str] = "estop"
    source: Annotated[str, _TEXT]
    time: Annotated[float, _TIME]
    engaged: Annotated[bool, Bool(coerce=False)]
    reason: Annotated[str, _TEXT]


RobotMessage: TypeAlias = JointState | JointCommand | DriverStatus | ResetRequest | ResetConfirm | EStop
R = TypeVar("R", JointState, JointCommand, DriverStatus, ResetRequest, ResetConfirm, EStop)
ROBOT_KINDS: Final[dict[str, type[RobotMessage]]] = {
    c.KIND: c for c in (JointState, JointCommand, DriverStatus, ResetRequest, ResetConfirm, EStop)}

CODEC: Final = Codec(ROBOT_SCHEMA, ROBOT_KINDS.values(), limits=LIMITS, kind_first=True, single_pass=True)
"""The driver protocol's codec: the run protocol's, with this protocol's envelope and order of checks."""


def decode_robot(data: bytes | bytearray | memoryview, kind: type[R]) -> R:
    """The ``kind`` message in ``data``; :class:`DecodeError` (with its reason) if it must be dropped."""
    return CODEC.decode(data, expect=kind)


def decode_robot_or_drop(data: bytes | bytearray | memoryview, kind: type[R], drops: DropCounter) -> R | None:
    """:func:`decode_robot`, or None after counting the reason in ``drops``."""
    try:
        return decode_robot(data, kind)
    except DecodeError as exc:
        drops.add(exc.reason)
        return None


def encode_robot(msg: RobotMessage) -> bytes:
    """The wire bytes of ``msg``; :class:`EncodeError` if a receiver would drop it."""
    return CODEC.encode(msg)


__all__ = [
    "ACCEPTS_COMMANDS", "CODEC", "DRIVER_STATES", "LIMITS", "MAX_JOINTS", "ROBOT_DROP_REASONS", "ROBOT_KINDS",
    "ROBOT_SCHEMA",
    "DriverStatus", "EStop", "HardwareUnavailableError", "JointCommand", "JointState", "ResetConfirm",
    "ResetRequest", "RobotMessage",
    "decode_robot", "decode_robot_or_drop", "encode_robot",
]
