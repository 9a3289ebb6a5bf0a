"""The one msgpack codec of the project: messages declared once, as dataclasses whose fields carry a rule.

A message is a frozen dataclass with a ``KIND`` and fields annotated ``Annotated[<type>, <rule>]``, the
rule being one of the :class:`Field` kinds below (``Int(lo=0)``, ``Id()``, ``Array("float32", ("n",
"obs_dim"), finite=True)`` ...). That one line is the field's name, Python type, wire type, shape rule and
limits. A :class:`Codec` takes the message classes of one protocol (the run protocol of
:mod:`common.messages`, the robot driver protocol of :mod:`common.robot_protocol`) and derives from those
declarations what each of the four hand-written layers of schema 5 used to do:

- **decode** (wire -> message): size, the bounded msgpack reader (:func:`unpack`), the envelope, the exact
  field set, then each field's *read* (its wire type: ``bad_type``, array dtypes and byte lengths ...),
  then each field's *checks* (ranges, ids, shapes against the run and each other, NaN/inf);
- **normalise** (message -> message, when sending): each field's Python value made the wire's (numpy
  scalars to Python ones, arrays to their little-endian wire dtype), then the same checks, so a process
  never sends what its receivers would drop;
- **encode**: the normalised fields laid out as the wire map, envelope first, fields in declaration order.

The order in which faults are found is part of the protocol (a message with two faults is dropped for the
first): maps (``early``) are read before the other fields, every read comes before every check, and checks
run by ``stage`` (:data:`VALUES` ... :data:`LAST`) and then in field order. A protocol may check each field
right after reading it instead (``single_pass``: the robot protocol). Errors are :class:`DecodeError` (and
:class:`EncodeError` when sending) with a reason of ``DROP_REASONS`` in :mod:`common.messages`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import operator
import re
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar, Final

import msgpack
import numpy as np

from common.keys import is_valid_id

INT64_MIN: Final = -(2**63)
INT64_MAX: Final = 2**63 - 1
NAME_RE: Final = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:/\-]*")

# Check stages: when a field's value is checked, relative to the other fields' (then field order).
VALUES: Final = 0
"""Scalars: ranges, choices, ids, names (and most NaN/inf checks)."""
RULES: Final = 1
"""Rules over several fields of a message (:attr:`Rule.stage`'s default)."""
BATCH: Final = 2
"""The batch size ``n`` from the array that defines it (``Array(batch=True)``)."""
SHAPES: Final = 3
"""Every other array's shape against ``n`` and the run's dims."""
RANGES: Final = 4
"""Array value ranges (``Array(lo=0)``)."""
FINITE: Final = 5
"""Arrays' NaN/inf, and scalars declared ``stage=FINITE``."""
LAST: Final = 6


# --------------------------------------------------------------------------------------------------
# Errors and limits
# --------------------------------------------------------------------------------------------------
class MessageError(ValueError):
    """A message that cannot cross the wire; ``reason`` is one of ``common.messages.DROP_REASONS``."""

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
    """Bounds on what a decoder accepts (and an encoder produces). The defaults are the run protocol's."""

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


# --------------------------------------------------------------------------------------------------
# The bounded msgpack reader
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


def unpack(data: bytes | bytearray | memoryview, limits: Limits) -> Any:
    """One msgpack value from ``data`` within ``limits``; :class:`DecodeError` otherwise."""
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


# --------------------------------------------------------------------------------------------------
# Value helpers (shared by the field kinds)
# --------------------------------------------------------------------------------------------------
def read_int(v: Any, name: str) -> int:
    if type(v) is not int:  # bool is not int here
        raise DecodeError("bad_type", f"{name}: expected an integer, got {type(v).__name__}")
    return v


def read_float(v: Any, name: str) -> float:
    if type(v) is float:
        return v
    if type(v) is int:
        return float(v)
    raise DecodeError("bad_type", f"{name}: expected a number, got {type(v).__name__}")


def read_str(v: Any, name: str) -> str:
    if type(v) is not str:
        raise DecodeError("bad_type", f"{name}: expected a string, got {type(v).__name__}")
    return v


def read_map(v: Any, name: str) -> dict[str, Any]:
    if type(v) is not dict:
        raise DecodeError("bad_type", f"{name}: expected a map, got {type(v).__name__}")
    for key in v:
        if type(key) is not str:
            raise DecodeError("bad_type", f"{name}: map keys must be strings")
    return v


def enc_int(v: Any, name: str) -> int:
    if isinstance(v, bool):
        raise DecodeError("bad_type", f"{name}: expected an integer, got bool")
    try:
        return operator.index(v)
    except TypeError:
        raise DecodeError("bad_type", f"{name}: expected an integer, got {type(v).__name__}") from None


def enc_float(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise DecodeError("bad_type", f"{name}: expected a number, got {type(v).__name__}")
    return float(v)


def enc_str(v: Any, name: str) -> str:
    if not isinstance(v, str):
        raise DecodeError("bad_type", f"{name}: expected a string, got {type(v).__name__}")
    return str(v)


def enc_len(v: Any, name: str, lim: Limits) -> None:
    if len(v) > lim.max_map_len:
        raise DecodeError("too_large", f"{name}: {len(v)} entries > {lim.max_map_len}")


def enc_number(v: Any, name: str) -> int | float:
    if isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)):
        return int(v)
    return enc_float(v, name)


def enc_scalar(v: Any, name: str) -> bool | int | float | str:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, str):
        return str(v)
    return enc_number(v, name)


def check_id(v: str, name: str) -> None:
    if not is_valid_id(v):
        raise DecodeError("bad_value", f"{name}: invalid id {v[:80]!r}")


def check_name(v: str, name: str, limits: Limits) -> None:
    if len(v) > limits.max_name_len:
        raise DecodeError("too_large", f"{name}: {len(v)} characters > {limits.max_name_len}")
    if NAME_RE.fullmatch(v) is None:
        raise DecodeError("bad_value", f"{name}: invalid name {v[:80]!r}")


def check_range(v: int, name: str, lo: int = 0, hi: int = INT64_MAX) -> None:
    if not lo <= v <= hi:
        raise DecodeError("bad_value", f"{name}: {v} not in [{lo}, {hi}]")


def check_finite(v: float, name: str) -> None:
    if not math.isfinite(v):
        raise DecodeError("non_finite", name)


def check_scalar(v: Any, name: str, lim: Limits) -> None:
    t = type(v)
    if t is bool:
        return
    if t is int:
        check_range(v, name, INT64_MIN)
    elif t is float:
        check_finite(v, name)
    elif t is str:
        if len(v) > lim.max_str_len:
            raise DecodeError("too_large", f"{name}: string too long")
    else:
        raise DecodeError("bad_type", f"{name}: expected a scalar, got {t.__name__}")


# --- arrays: a map {"dtype": str, "shape": [int, ...], "data": bin} of little-endian C-order bytes --------
WIRE_DTYPES: Final[dict[str, np.dtype]] = {
    "float32": np.dtype("<f4"),
    "int64": np.dtype("<i8"),
    "bool": np.dtype("u1"),  # one byte, 0 or 1; viewed as numpy bool after the value check
    "uint8": np.dtype("u1"),  # accepted wherever bool is (C/C++ writers)
}
ACCEPTED: Final[dict[str, tuple[str, ...]]] = {"float32": ("float32",), "int64": ("int64",), "bool": ("bool", "uint8")}
"""The wire dtype names a reader takes for an array declared of each dtype."""
_ARRAY_KEYS: Final = frozenset(("dtype", "shape", "data"))
_F4: Final = np.dtype("<f4")
_SEND_DTYPE: Final[dict[str, np.dtype]] = {"float32": _F4, "int64": np.dtype("<i8"), "bool": np.dtype("?")}


def read_array(v: Any, name: str, allowed: tuple[str, ...], limits: Limits) -> np.ndarray:
    """The array in wire map ``v`` (a read-only view of its bytes), every fault a :class:`DecodeError`."""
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
    dtype = WIRE_DTYPES[dtype_name]
    if len(data) != count * dtype.itemsize:
        raise DecodeError(
            "bad_length", f"{name}: {len(data)} bytes for shape {shape[:8]} of {dtype_name}"[:200]
        )
    arr = np.frombuffer(data, dtype=dtype).reshape(tuple(shape))
    if dtype.kind == "u":  # bool or uint8 on the wire
        if arr.size and arr.max() > 1:
            raise DecodeError("bad_value", f"{name}: booleans must be 0 or 1")
        arr = arr.view(np.bool_)
    return arr


def enc_array(v: Any, name: str, dtype: str) -> np.ndarray:
    """``v`` as a C-contiguous little-endian array of wire ``dtype`` (no lossy casts: ``bad_dtype``)."""
    try:
        arr = np.asarray(v)
    except (TypeError, ValueError) as exc:
        raise DecodeError("bad_dtype", f"{name}: {exc}"[:200]) from None
    kind = arr.dtype.kind
    if dtype == "bool":
        ok = kind == "b" or (kind in "iu" and (arr.size == 0 or bool(((arr == 0) | (arr == 1)).all())))
    elif dtype == "int64":
        ok = kind in "iu"
    else:
        ok = kind in "fiu"
    if not ok:
        raise DecodeError("bad_dtype", f"{name}: {arr.dtype} cannot be sent as {dtype}")
    return arr.astype(_SEND_DTYPE[dtype], order="C", copy=False)


def wire_array(a: np.ndarray, dtype_name: str) -> dict[str, Any]:
    # A memoryview packs as bin without another copy (``a`` is C-contiguous and little-endian here).
    return {"dtype": dtype_name, "shape": list(a.shape), "data": a.reshape(-1).view(np.uint8).data}


def check_finite_array(a: np.ndarray, name: str) -> None:
    if a.size and not np.isfinite(a).all():
        raise DecodeError("non_finite", name)


# --------------------------------------------------------------------------------------------------
# Field kinds
# --------------------------------------------------------------------------------------------------
class Context:
    """What a field's read and checks see besides its own value: the limits, the dims it is checked
    against (the run's when decoding; bound from the message's own arrays when encoding) and the
    message's other values."""

    __slots__ = ("dims", "limits", "values")

    def __init__(self, limits: Limits, dims: dict[str, int], values: dict[str, Any] | None = None) -> None:
        self.limits = limits
        self.dims = dims
        self.values: dict[str, Any] = values if values is not None else {}


Check = Callable[[Any, Context], None]
Checks = list[tuple[int, Check] | tuple[int, Check, str]]
"""What :meth:`Field.checks` gives: ``(stage, check)`` or ``(stage, check, guard)``."""


class Field:
    """A field's rule. Subclasses define :meth:`read` (wire value -> Python, types only), :meth:`norm`
    (a sender's Python value -> the wire's Python type), :meth:`checks` (value rules, each at a stage) and
    :meth:`wire` (the normalised value -> what msgpack packs). ``name`` is set by the :class:`Codec`."""

    early: ClassVar[bool] = False
    """Read (and normalised) before the fields that are not: maps, in schema 5's order of faults."""
    early_norm: ClassVar[bool | None] = None
    """Normalised early (``None``: as :attr:`early`)."""
    sized: ClassVar[bool] = False
    """A sender's value has its entries counted (``too_large`` past ``max_map_len``) in the early phase,
    before it is normalised in field order."""
    name: str = "?"
    guard: str | None = None
    """A Python expression of ``{v}`` true when :meth:`read` and :meth:`norm` would return the value
    unchanged: the generated functions test it inline and call them only when it fails (a speed-up of
    the same result)."""

    def read(self, v: Any, c: Context) -> Any:
        raise NotImplementedError

    def norm(self, v: Any, c: Context) -> Any:
        return self.read(v, c)

    def checks(self) -> Checks:
        """``(stage, check)``, or ``(stage, check, guard)`` with an expression of ``{v}`` (and ``dims``)
        true when ``check`` would pass, tested inline first (as :attr:`guard`)."""
        return []

    def wire(self, v: Any) -> Any:
        return v

    def named(self, name: str) -> Field:
        out = copy.copy(self)
        out.name = name
        return out


class RunId(Field):
    """The envelope's run id: its type is checked with the envelope (before ``wrong_run``); a sender's
    must be an id."""

    def read(self, v: Any, c: Context) -> Any:
        return v

    def norm(self, v: Any, c: Context) -> str:
        v = enc_str(v, self.name)
        check_id(v, self.name)
        return v


class Int(Field):
    """An integer in ``[lo, hi]``. ``coerce``: a sender may pass numpy integers (anything with
    ``__index__``); otherwise only Python ints."""

    guard = "type({v}) is int"

    def __init__(self, lo: int = 0, hi: int = INT64_MAX, *, coerce: bool = True, stage: int = VALUES) -> None:
        self.lo, self.hi, self.coerce, self.stage = lo, hi, coerce, stage

    def read(self, v: Any, c: Context) -> int:
        if type(v) is not int:  # bool is not int here
            raise DecodeError("bad_type", f"{self.name}: expected an integer, got {type(v).__name__}")
        return v

    def norm(self, v: Any, c: Context) -> int:
        return enc_int(v, self.name) if self.coerce else read_int(v, self.name)

    def checks(self) -> Checks:
        lo, hi, name = self.lo, self.hi, self.name

        def check(v: int, c: Context) -> None:
            if not lo <= v <= hi:
                raise DecodeError("bad_value", f"{name}: {v} not in [{lo}, {hi}]")

        return [(self.stage, check, f"{lo!r} <= {{v}} <= {hi!r}")]


class Float(Field):
    """A finite number (an int on the wire is taken), at least ``lo`` if given."""

    guard = "type({v}) is float"

    def __init__(self, lo: float | None = None, *, coerce: bool = True, stage: int = VALUES) -> None:
        self.lo, self.coerce, self.stage = lo, coerce, stage

    def read(self, v: Any, c: Context) -> float:
        if type(v) is float:
            return v
        if type(v) is int:
            return float(v)
        raise DecodeError("bad_type", f"{self.name}: expected a number, got {type(v).__name__}")

    def norm(self, v: Any, c: Context) -> float:
        return enc_float(v, self.name) if self.coerce else read_float(v, self.name)

    def checks(self) -> Checks:
        lo, name, isfinite = self.lo, self.name, math.isfinite

        def check(v: float, c: Context) -> None:
            if not isfinite(v):
                raise DecodeError("non_finite", name)
            if lo is not None and v < lo:
                raise DecodeError("bad_value", f"{name}: {v} < {lo}")

        return [(self.stage, check, "isfinite({v})" if lo is None else f"isfinite({{v}}) and {{v}} >= {lo!r}")]


class Bool(Field):
    guard = "type({v}) is bool"

    def __init__(self, *, coerce: bool = True) -> None:
        self.coerce = coerce

    def read(self, v: Any, c: Context) -> bool:
        if type(v) is not bool:
            raise DecodeError("bad_type", f"{self.name}: expected a boolean, got {type(v).__name__}")
        return v

    def norm(self, v: Any, c: Context) -> bool:
        if not isinstance(v, (bool, np.bool_)) or (not self.coerce and type(v) is not bool):
            raise DecodeError("bad_type", f"{self.name}: expected a boolean, got {type(v).__name__}")
        return bool(v)


class Str(Field):
    """A string: one of ``choices`` if given, at most ``max_len`` characters if given (``too_large``).
    ``coerce``: a sender's ``str`` subclasses are taken (as plain strings)."""

    coerce = True
    guard = "type({v}) is str"

    def __init__(self, choices: tuple[str, ...] = (), *, max_len: int | None = None, coerce: bool = True) -> None:
        self.choices, self.max_len, self.coerce = choices, max_len, coerce

    def read(self, v: Any, c: Context) -> str:
        if type(v) is not str:
            raise DecodeError("bad_type", f"{self.name}: expected a string, got {type(v).__name__}")
        return v

    def norm(self, v: Any, c: Context) -> str:
        return enc_str(v, self.name) if self.coerce else read_str(v, self.name)

    def check(self, v: str, c: Context) -> None:
        if self.max_len is not None and len(v) > self.max_len:
            raise DecodeError("too_large", f"{self.name}: longer than {self.max_len}")
        if self.choices and v not in self.choices:
            raise DecodeError("bad_value", f"{self.name}: {v[:40]!r}, expected one of {list(self.choices)}")

    def checks(self) -> Checks:
        if not self.choices and self.max_len is None:
            return []
        guards = ([f"len({{v}}) <= {self.max_len!r}"] if self.max_len is not None else []) + (
            [f"{{v}} in {tuple(self.choices)!r}"] if self.choices else [])
        return [(VALUES, self.check, " and ".join(guards))]


class Id(Str):
    """An id (``common.keys.is_valid_id``). ``typed=False``: any other value is ``bad_value``, not
    ``bad_type`` (the robot protocol's robot ids)."""

    def __init__(self, *, typed: bool = True) -> None:
        super().__init__()
        self.typed = typed
        self.guard = "type({v}) is str" if typed else "is_valid_id({v})"

    def read(self, v: Any, c: Context) -> str:
        if not self.typed:
            if not is_valid_id(v):
                raise DecodeError("bad_value", f"{self.name}: not an id (1-64 characters of [A-Za-z0-9._-])")
            return v
        return read_str(v, self.name)

    def norm(self, v: Any, c: Context) -> str:
        return self.read(v, c) if not self.typed else enc_str(v, self.name)

    def check(self, v: str, c: Context) -> None:
        check_id(v, self.name)

    def checks(self) -> Checks:
        return [(VALUES, self.check, "is_valid_id({v})")] if self.typed else []


class Name(Str):
    """A name (``[A-Za-z0-9_][A-Za-z0-9_.:/-]*``, at most ``max_name_len``), or empty."""

    def check(self, v: str, c: Context) -> None:
        if v:
            check_name(v, self.name, c.limits)

    def checks(self) -> Checks:
        return [(VALUES, self.check)]


class Pattern(Str):
    """A string that matches ``pattern`` whole (``bad_value`` with ``what`` otherwise)."""

    def __init__(self, pattern: str, what: str) -> None:
        super().__init__()
        self.pattern, self.what = re.compile(pattern), what

    def check(self, v: str, c: Context) -> None:
        if self.pattern.fullmatch(v) is None:
            raise DecodeError("bad_value", f"{self.name}: {self.what}")

    def checks(self) -> Checks:
        return [(VALUES, self.check)]


class ProvenanceId(Str):
    """The robot id of a message whose ``actor_kind`` (declared before it, with its choices) is
    ``"hardware"``: an id; empty otherwise."""

    def __init__(self, kind_field: str = "actor_kind") -> None:
        super().__init__()
        self.kind_field = kind_field

    def check(self, v: str, c: Context) -> None:
        if c.values[self.kind_field] == "hardware":
            check_id(v, self.name)
        elif v:
            raise DecodeError("bad_value", f"{self.name}: must be empty for a sim actor")

    def checks(self) -> Checks:
        return [(VALUES, self.check)]


class Start(Field):
    """Where an episode started: a name, an integer, or an explicit state (1 to ``max_start_len`` finite
    numbers; a list on the wire, a tuple in Python)."""

    def __init__(self, *, stage: int = VALUES) -> None:
        self.stage = stage

    def read(self, v: Any, c: Context) -> str | int | tuple[float, ...]:
        if type(v) is str or type(v) is int:
            return v
        if type(v) is list:
            if not v:
                raise DecodeError("bad_value", "start: an explicit start needs at least one number")
            if len(v) > c.limits.max_start_len:
                raise DecodeError("too_large", f"start: {len(v)} numbers > {c.limits.max_start_len}")
            return tuple(read_float(x, "start[]") for x in v)
        raise DecodeError("bad_type",
                          f"start: expected a string, an integer or a list of numbers, got {type(v).__name__}")

    def norm(self, v: Any, c: Context) -> str | int | tuple[float, ...]:
        if isinstance(v, str):
            return str(v)
        if isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)):
            return int(v)
        if isinstance(v, (bool, np.bool_)) or not hasattr(v, "__iter__"):
            raise DecodeError("bad_type", f"start: expected str, int or a sequence of numbers, got {type(v).__name__}")
        values = tuple(enc_float(x, "start[]") for x in v)  # tuple, list or numpy array of numbers
        if not values:
            raise DecodeError("bad_value", "start: an explicit start needs at least one number")
        if len(values) > c.limits.max_start_len:
            raise DecodeError("too_large", f"start: {len(values)} numbers > {c.limits.max_start_len}")
        return values

    def check(self, v: Any, c: Context) -> None:
        if isinstance(v, str):
            check_name(v, "start", c.limits)
        elif isinstance(v, int):
            check_range(v, "start", INT64_MIN)
        else:
            for x in v:
                check_finite(x, "start[]")

    def checks(self) -> Checks:
        return [(self.stage, self.check)]

    def wire(self, v: Any) -> Any:
        return list(v) if isinstance(v, tuple) else v


class Floats(Field):
    """A list of finite numbers (a tuple in Python), at most ``max_start_len`` of them."""

    def __init__(self, *, stage: int = VALUES) -> None:
        self.stage = stage

    def read(self, v: Any, c: Context) -> tuple[float, ...]:
        if type(v) is not list:
            raise DecodeError("bad_type", f"{self.name}: expected a list of numbers, got {type(v).__name__}")
        if len(v) > c.limits.max_start_len:
            raise DecodeError("too_large", f"{self.name}: {len(v)} numbers > {c.limits.max_start_len}")
        item = f"{self.name}[]"
        return tuple(read_float(x, item) for x in v)

    def norm(self, v: Any, c: Context) -> tuple[float, ...]:
        item = f"{self.name}[]"
        return tuple(enc_float(x, item) for x in v)

    def check(self, v: tuple[float, ...], c: Context) -> None:
        if len(v) > c.limits.max_start_len:
            raise DecodeError("too_large", f"{self.name}: {len(v)} numbers > {c.limits.max_start_len}")
        for x in v:
            check_finite(x, f"{self.name}[]")

    def checks(self) -> Checks:
        return [(self.stage, self.check)]

    def wire(self, v: Any) -> Any:
        return list(v)


class Vector(Field):
    """A list of ``min_len`` to ``max_len`` finite numbers (a tuple in Python); every vector of one
    ``group`` in a message has the same length. Read and checked in one go (the robot protocol)."""

    def __init__(self, min_len: int, max_len: int, group: str) -> None:
        self.min_len, self.max_len, self.group = min_len, max_len, group

    def read(self, v: Any, c: Context) -> tuple[float, ...]:
        name = self.name
        if type(v) not in (list, tuple):
            raise DecodeError("bad_type", f"{name}: expected a list of numbers")
        if not self.min_len <= len(v) <= self.max_len:
            raise DecodeError("bad_shape", f"{name}: {len(v)} joints, expected {self.min_len}..{self.max_len}")
        n = c.dims.setdefault(self.group, len(v))
        if len(v) != n:
            raise DecodeError("bad_shape", f"{name}: {len(v)} joints, the other vector has {n}")
        out = []
        for x in v:
            if type(x) not in (float, int):  # bool's type is bool: refused too
                raise DecodeError("bad_type", f"{name}: expected numbers")
            if not math.isfinite(x):
                raise DecodeError("non_finite", name)
            out.append(float(x))
        return tuple(out)

    def wire(self, v: Any) -> Any:
        return list(v)


class Array(Field):
    """An n-d array of wire ``dtype`` (``"float32"``, ``"int64"``, ``"bool"``). ``shape``: each dimension an
    int, ``"n"`` (the batch size) or a dim's name (``"obs_dim"``: the run's when decoding, the first array
    declaring it when encoding). ``batch``: this 1-d array defines ``n`` (1 to ``max_batch``). ``lo``:
    the smallest value allowed; ``finite``: no NaN/inf."""

    def __init__(self, dtype: str, shape: tuple[int | str, ...], *, lo: int | None = None,
                 finite: bool = False, batch: bool = False) -> None:
        self.dtype, self.shape, self.lo, self.finite, self.batch = dtype, shape, lo, finite, batch
        self.accepted = ACCEPTED[dtype]

    def read(self, v: Any, c: Context) -> np.ndarray:
        return read_array(v, self.name, self.accepted, c.limits)

    def norm(self, v: Any, c: Context) -> np.ndarray:
        return enc_array(v, self.name, self.dtype)

    def bind(self, a: np.ndarray, dims: dict[str, int]) -> None:
        """Bind the dims this array declares first from its own shape (a sender's)."""
        for i, d in enumerate(self.shape):
            if isinstance(d, str) and d != "n" and d not in dims:
                dims[d] = a.shape[i] if a.ndim == len(self.shape) else -1

    def check_batch(self, a: np.ndarray, c: Context) -> None:
        if a.ndim != 1:
            raise DecodeError("bad_shape", f"{self.name}: rank {a.ndim}, expected 1")
        n = a.shape[0]
        if n > c.limits.max_batch:
            raise DecodeError("too_large", f"{n} transitions > {c.limits.max_batch}")
        if n < 1:
            raise DecodeError("bad_shape", "an empty batch")
        c.dims["n"] = n

    def check_shape(self, a: np.ndarray, c: Context) -> None:
        expected = tuple(c.dims[d] if isinstance(d, str) else d for d in self.shape)
        if a.shape != expected:
            raise DecodeError("bad_shape", f"{self.name}: shape {a.shape}, expected {expected}")

    def check_lo(self, a: np.ndarray, c: Context) -> None:
        if a.size and a.min() < self.lo:
            raise DecodeError("bad_value", f"{self.name}: a value below {self.lo}")

    def check_finite(self, a: np.ndarray, c: Context) -> None:
        check_finite_array(a, self.name)

    def checks(self) -> Checks:
        expected = "(" + "".join(f"dims[{d!r}], " if isinstance(d, str) else f"{d!r}, " for d in self.shape) + ")"
        out: Checks = [
            (BATCH, self.check_batch) if self.batch else (SHAPES, self.check_shape, f"{{v}}.shape == {expected}")]
        if self.lo is not None:
            out.append((RANGES, self.check_lo))
        if self.finite:
            out.append((FINITE, self.check_finite))
        return out

    def wire(self, v: np.ndarray) -> Any:
        return wire_array(v, self.dtype)


class Indices(Field):
    """At most ``max_batch`` integers >= 0 (a tuple in Python), as an int64 array on the wire."""

    early_norm = True

    def read(self, v: Any, c: Context) -> tuple[int, ...]:
        lim = c.limits
        arr = read_array(v, self.name, ACCEPTED["int64"], lim)
        if arr.ndim != 1 or arr.shape[0] > lim.max_batch:
            raise DecodeError("bad_shape",
                              f"{self.name}: expected at most {lim.max_batch} indices, got shape {arr.shape}")
        if arr.size and arr.min() < 0:
            raise DecodeError("bad_value", f"{self.name}: negative index")
        return tuple(int(x) for x in arr)

    def norm(self, v: Any, c: Context) -> tuple[int, ...]:
        item = f"{self.name}[]"
        ids = tuple(enc_int(i, item) for i in v)
        if len(ids) > c.limits.max_batch or any(i < 0 for i in ids):
            raise DecodeError("bad_value", f"{self.name}: at most {c.limits.max_batch} values >= 0")
        return ids

    def wire(self, v: tuple[int, ...]) -> Any:
        return wire_array(np.asarray(v, dtype="<i8").reshape(-1), "int64")


class IdMap(Field):
    """A map of ids to ``value`` (an :class:`Int` or :class:`Indices` rule), or nil if ``nullable``."""

    early = True

    def __init__(self, value: Field, *, nullable: bool = False) -> None:
        self.value, self.nullable = value, nullable
        self.value_checks: list[Check] = []

    def named(self, name: str) -> Field:
        out = super().named(name)
        assert isinstance(out, IdMap)
        out.value = self.value.named(f"{name}[]")
        out.value_checks = [check[1] for check in out.value.checks()]
        return out

    def read(self, v: Any, c: Context) -> dict[str, Any] | None:
        if v is None and self.nullable:
            return None
        read_value = self.value.read
        m = read_map(v, self.name)
        if isinstance(self.value, Int):  # the wire's ints are the values: check their types, keep the map
            for x in m.values():
                if type(x) is not int:
                    read_value(x, c)  # raises
            return m
        return {k: read_value(x, c) for k, x in m.items()}

    def norm(self, v: Any, c: Context) -> dict[str, Any] | None:
        if v is None and self.nullable:
            return None
        enc_len(v, self.name, c.limits)
        norm_value = self.value.norm
        key = f"{self.name} key"
        out = {}
        for k, x in v.items():  # the value first, as schema 5 did (a fault in both: the value's reason)
            value = norm_value(x, c)
            out[enc_str(k, key)] = value
        return out

    def check(self, v: dict[str, Any] | None, c: Context) -> None:
        if v is None:
            return
        key = f"{self.name} key"
        value_checks = self.value_checks
        for k, x in v.items():
            check_id(k, key)
            for fn in value_checks:
                fn(x, c)

    def checks(self) -> Checks:
        return [(VALUES, self.check)]

    def wire(self, v: dict[str, Any] | None) -> Any:
        if v is None:
            return None
        wire_value = self.value.wire
        return {k: wire_value(x) for k, x in v.items()}


class Tensors(Field):
    """Named float32 arrays (1 to ``max_tensors``, names checked as names), bit-exact across the wire."""

    early = True

    def read(self, v: Any, c: Context) -> dict[str, np.ndarray]:
        lim = c.limits
        tensors = read_map(v, self.name)
        if len(tensors) > lim.max_tensors:
            raise DecodeError("too_large", f"{self.name}: {len(tensors)} > {lim.max_tensors}")
        allowed = ACCEPTED["float32"]
        return {k: read_array(t, f"{self.name}[{k[:40]}]", allowed, lim) for k, t in tensors.items()}

    def norm(self, v: Any, c: Context) -> dict[str, np.ndarray]:
        out = {}
        for k, t in v.items():
            arr = np.asarray(t)
            if arr.dtype.kind != "f" or arr.dtype.itemsize != 4:
                # No silent casts: what the learner holds is what the actor gets, bit for bit.
                raise DecodeError("bad_dtype", f"tensor {k!r}: {arr.dtype}, expected float32")
            if arr.ndim > c.limits.max_rank:
                raise DecodeError("bad_shape", f"tensor {k!r}: rank {arr.ndim} > {c.limits.max_rank}")
            out[enc_str(k, "tensor name")] = arr.astype(_F4, order="C", copy=False)
        return out

    def check(self, v: Mapping[str, np.ndarray], c: Context) -> None:
        if not v:
            raise DecodeError("bad_value", f"{self.name}: none")
        if len(v) > c.limits.max_tensors:
            raise DecodeError("too_large", f"{self.name}: {len(v)} > {c.limits.max_tensors}")
        for k, t in v.items():
            check_name(k, "tensor name", c.limits)
            check_finite_array(t, k)

    def checks(self) -> Checks:
        return [(VALUES, self.check)]

    def wire(self, v: Mapping[str, np.ndarray]) -> Any:
        return {k: wire_array(t, "float32") for k, t in v.items()}


class ScalarMap(Field):
    """A map of names to scalars (bool, int64, finite float, str). ``numbers``: int or float only;
    ``ints``: ints >= 0 only (counts)."""

    early, early_norm, sized = True, False, True

    def __init__(self, key: str, *, numbers: bool = False, ints: bool = False) -> None:
        self.key, self.numbers, self.ints = key, numbers, ints

    def read(self, v: Any, c: Context) -> dict[str, Any]:
        return read_map(v, self.name)

    def norm(self, v: Any, c: Context) -> dict[str, Any]:
        enc = enc_int if self.ints else enc_number if self.numbers else enc_scalar
        return {enc_str(k, self.key): enc(x, f"{self.name}.{k}") for k, x in v.items()}

    def checks(self) -> Checks:
        name, key_name, ints, numbers = self.name, self.key, self.ints, self.numbers

        def check(v: Mapping[str, Any], c: Context) -> None:
            lim = c.limits
            if len(v) > lim.max_map_len:
                raise DecodeError("too_large", f"{name}: too many entries")
            for key, value in v.items():
                check_name(key, key_name, lim)
                t = type(value)
                if ints:
                    if t is not int:
                        raise DecodeError("bad_type", f"{name}.{key}: expected an integer")
                    check_range(value, f"{name}.{key}")
                    continue
                if numbers and t is not int and t is not float:
                    raise DecodeError("bad_type", f"{name}.{key}: expected a number")
                check_scalar(value, f"{name}.{key}", lim)

        return [(VALUES, check)]

    def wire(self, v: Mapping[str, Any]) -> Any:
        return dict(v)


class NumberMap(Field):
    """A map of 1..``max_key`` character keys to finite numbers, read and checked in one go."""

    def __init__(self, max_key: int) -> None:
        self.max_key = max_key

    def read(self, v: Any, c: Context) -> dict[str, int | float]:
        if not isinstance(v, Mapping):
            raise DecodeError("bad_type", f"{self.name}: expected a map")
        out: dict[str, int | float] = {}
        for key, x in v.items():
            if type(key) is not str or not key or len(key) > self.max_key:
                raise DecodeError("bad_value", f"{self.name}: keys must be names of 1-{self.max_key} characters")
            if type(x) not in (float, int):
                raise DecodeError("bad_type", f"{self.name}[{key[:40]}]: expected a number")
            if not math.isfinite(x):
                raise DecodeError("non_finite", f"{self.name}[{key[:40]}]")
            out[key] = x
        return out


class JsonMap(Field):
    """Free-form JSON-like data under name keys: nil, bool, int, finite float, str, lists, string-keyed
    maps, nested at most ``max_depth`` below the map itself."""

    early, early_norm, sized = True, False, True

    def read(self, v: Any, c: Context) -> dict[str, Any]:
        return read_map(v, self.name)

    def norm(self, v: Any, c: Context) -> dict[str, Any]:
        lim = c.limits
        return {enc_str(k, f"{self.name} key"): _enc_json_like(x, f"{self.name}.{k}", lim, lim.max_depth)
                for k, x in v.items()}

    def check(self, v: Mapping[str, Any], c: Context) -> None:
        for key, value in v.items():  # the map itself does not count towards the depth
            check_name(key, f"{self.name} key", c.limits)
            _json_like(value, f"{self.name}.{key}", c.limits.max_depth)

    def checks(self) -> Checks:
        return [(VALUES, self.check)]

    def wire(self, v: Mapping[str, Any]) -> Any:
        return dict(v)


def _enc_json_like(v: Any, name: str, lim: Limits, depth: int) -> Any:
    """Plain JSON-like data from ``v`` (tuples become lists, numpy scalars Python ones)."""
    if v is None or isinstance(v, (str, bool, np.bool_, int, float, np.integer, np.floating)):
        return None if v is None else enc_scalar(v, name)
    if isinstance(v, (list, tuple, Mapping)):
        if depth <= 0:
            raise DecodeError("too_deep", f"{name}: nested too deep")
        enc_len(v, name, lim)
        if isinstance(v, Mapping):
            return {enc_str(k, f"{name} key"): _enc_json_like(x, f"{name}.{k}", lim, depth - 1)
                    for k, x in v.items()}
        return [_enc_json_like(x, name, lim, depth - 1) for x in v]
    raise DecodeError("bad_type", f"{name}: {type(v).__name__} is not allowed")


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


@dataclass(frozen=True)
class Rule:
    """A rule over several fields of a message: ``fn(values, context)`` raises :class:`DecodeError`."""

    fn: Callable[[Mapping[str, Any], Context], None]
    stage: int = RULES


# --------------------------------------------------------------------------------------------------
# The codec
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Layout:
    """What a :class:`Codec` derives from one message class's declaration: straight-line functions (made
    once, as :mod:`dataclasses` makes ``__init__``) that call each field's rule in the protocol's order."""

    cls: type
    kind: str
    fields: tuple[Field, ...]
    """In declaration order (the wire's order)."""
    decode: Callable[[dict[str, Any], Context], Any]
    """The unpacked wire map (field set checked) -> the message."""
    normalise: Callable[[Any, Context], dict[str, Any]]
    """A sender's message -> its normalised, checked field values."""
    wire: Callable[[dict[str, Any]], dict[str, Any]]
    """Normalised field values -> the wire map, envelope first."""
    wire_keys: frozenset[str]


def _layout(cls: type, schema: int, single_pass: bool) -> Layout:
    hints = typing.get_type_hints(cls, include_extras=True)
    fields: list[Field] = []
    for declared in dataclasses.fields(cls):
        rules = [m for m in getattr(hints[declared.name], "__metadata__", ()) if isinstance(m, Field)]
        if len(rules) != 1:
            raise TypeError(f"{cls.__name__}.{declared.name}: expected one Field rule in its Annotated type")
        fields.append(rules[0].named(declared.name))
    kind = cls.KIND  # type: ignore[attr-defined]
    order = [f for f in fields if f.early] + [f for f in fields if not f.early]
    norm_early = {f.name: f.early if f.early_norm is None else f.early_norm for f in fields}
    env: dict[str, Any] = {"cls": cls, "isfinite": math.isfinite, "is_valid_id": is_valid_id, "enc_len": enc_len}
    staged: list[tuple[int, int, list[str]]] = []  # (stage, position, the lines that run the check)
    own: dict[str, list[str]] = {f.name: [] for f in fields}  # single pass: each field's checks
    for i, f in enumerate(fields):
        env[f"r_{f.name}"], env[f"n_{f.name}"], env[f"w_{f.name}"] = f.read, f.norm, f.wire
        for j, (stage, fn, *guard) in enumerate(f.checks()):
            env[f"k_{f.name}_{j}"] = fn
            call = f"k_{f.name}_{j}(v_{f.name}, c)"
            lines = [f"if not ({guard[0].format(v='v_' + f.name)}):", f"    {call}"] if guard else [call]
            if single_pass:
                own[f.name].extend(lines)
            else:
                staged.append((stage, i, lines))
    for j, rule in enumerate(getattr(cls, "RULES", ())):
        env[f"rule_{j}"] = rule.fn
        staged.append((rule.stage, len(fields) + j, [f"rule_{j}(values, c)"]))
    checks = [line for _, _, lines in sorted(staged, key=lambda s: (s[0], s[1])) for line in lines]

    def step(f: Field, source: str, fn: str) -> list[str]:
        """Assign ``v_<name>`` from ``source`` through ``fn`` (inline first where the field has a guard)."""
        v = f"v_{f.name}"
        if f.guard is not None:
            lines = [f"{v} = {source}", f"if not ({f.guard.format(v=v)}):", f"    {v} = {fn}_{f.name}({v}, c)"]
        else:
            lines = [f"{v} = {fn}_{f.name}({source}, c)"]
        return [*lines, f"values[{f.name!r}] = {v}", *own[f.name]]

    arrays = [f for f in fields if isinstance(f, Array)]
    for f in arrays:
        env[f"b_{f.name}"] = f.bind
    head = ["values = c.values", "dims = c.dims"]
    body = {
        "decode": ["def decode(obj, c):", *("    " + x for x in head),
                   *("    " + x for f in order for x in step(f, f"obj[{f.name!r}]", "r")),
                   "    msg = cls(**values)", *("    " + x for x in checks), "    return msg"],
        "normalise": ["def normalise(msg, c):", *("    " + x for x in head),
                      *("    " + x for f in fields for x in (  # the early phase: early fields, sized ones' counts
                          step(f, f"msg.{f.name}", "n") if norm_early[f.name]
                          else [f"enc_len(msg.{f.name}, {f.name!r}, c.limits)"] if f.sized else [])),
                      *("    " + x for f in fields if not norm_early[f.name] for x in step(f, f"msg.{f.name}", "n")),
                      *(f"    b_{f.name}(v_{f.name}, dims)" for f in arrays),
                      *("    " + x for x in checks), "    return values"],
        "wire": ["def wire(values):",
                 "    return {" + ", ".join([f"'schema': {schema!r}", f"'kind': {kind!r}"] + [
                     f"{f.name!r}: " + (f"values[{f.name!r}]" if type(f).wire is Field.wire
                                        else f"w_{f.name}(values[{f.name!r}])") for f in fields]) + "}"],
    }
    made: dict[str, Any] = {}
    for name, lines in body.items():
        exec(compile("\n".join(lines), f"<codec {kind}.{name}>", "exec"), env, made)
    return Layout(cls=cls, kind=kind, fields=tuple(fields), decode=made["decode"], normalise=made["normalise"],
                  wire=made["wire"], wire_keys=frozenset(("schema", "kind", *(f.name for f in fields))))


class Codec:
    """Encoding, strict decoding and normalisation of one protocol's messages, from their declarations.

    ``schema``: the version written; ``supported``: the versions read. ``run_scoped``: messages carry a
    ``run_id`` checked against the receiver's (``wrong_run``) after the field set. ``kind_first``: a
    receiver's expected kind is checked before the field set, and a missing ``kind`` is ``unknown_kind``
    (the robot protocol); otherwise after, and ``missing_field``. ``single_pass``: see the module."""

    def __init__(self, schema: int, classes: Iterable[type], *, supported: frozenset[int] | None = None,
                 limits: Limits = DEFAULT_LIMITS, run_scoped: bool = False, kind_first: bool = False,
                 single_pass: bool = False) -> None:
        self.schema = schema
        self.supported = supported if supported is not None else frozenset({schema})
        self.limits = limits
        self.run_scoped, self.kind_first = run_scoped, kind_first
        self.layouts: dict[str, Layout] = {}
        self.by_class: dict[type, Layout] = {}
        for cls in classes:
            layout = _layout(cls, schema, single_pass)
            self.layouts[layout.kind] = layout
            self.by_class[cls] = layout

    def kinds(self) -> dict[str, type]:
        return {kind: layout.cls for kind, layout in self.layouts.items()}

    # --- receiving -------------------------------------------------------------------------------------
    def envelope(self, data: Any, limits: Limits, run_id: str | None = None,
                 expect: type | None = None) -> tuple[dict[str, Any], Layout]:
        """The unpacked map of ``data`` and its kind's layout, the envelope and field set checked."""
        if isinstance(data, memoryview):
            size = data.nbytes
        elif isinstance(data, (bytes, bytearray)):
            size = len(data)
        else:
            raise DecodeError("bad_type", f"expected bytes, got {type(data).__name__}")
        if size > limits.max_message_bytes:
            raise DecodeError("too_large", f"{size} bytes > {limits.max_message_bytes}")
        obj = unpack(data, limits)
        if type(obj) is not dict:
            raise DecodeError("bad_type", f"top level is {type(obj).__name__}, expected a map")
        if "schema" not in obj:
            raise DecodeError("missing_field", "schema")
        schema = obj["schema"]
        if type(schema) is not int or schema not in self.supported:
            raise DecodeError("bad_version", f"schema {schema!r}, supported {sorted(self.supported)}")
        if "kind" not in obj and not self.kind_first:
            raise DecodeError("missing_field", "kind")
        kind = obj.get("kind")
        if type(kind) is not str or kind not in self.layouts:
            raise DecodeError("unknown_kind", repr(kind)[:80])
        layout = self.layouts[kind]
        if self.kind_first and expect is not None and layout.cls is not expect:
            raise DecodeError("unexpected_kind", f"{kind}, expected {expect.KIND}")  # type: ignore[attr-defined]
        keys = obj.keys()
        wire_keys = layout.wire_keys
        if keys != wire_keys:
            extra = keys - wire_keys
            if extra:
                raise DecodeError("unknown_field", f"{kind}: {sorted(map(str, extra))[:5]}")
            raise DecodeError("missing_field", f"{kind}: {sorted(wire_keys - keys)}")
        if self.run_scoped:
            got = obj["run_id"]
            if type(got) is not str:
                raise DecodeError("bad_type", "run_id: expected a string")
            if run_id is not None and got != run_id:
                raise DecodeError("wrong_run", f"{got[:64]!r} != {run_id!r}")
        if not self.kind_first and expect is not None and layout.cls is not expect:
            raise DecodeError("unexpected_kind", f"{kind}, expected {expect.KIND}")  # type: ignore[attr-defined]
        return obj, layout

    def decode(self, data: Any, limits: Limits | None = None, dims: dict[str, int] | None = None,
               run_id: str | None = None, expect: type | None = None) -> Any:
        """The message in ``data`` (of class ``expect`` if given); :class:`DecodeError` if it is dropped.
        ``dims``: what array shapes name (``{"obs_dim": 3, ...}``; the codec adds ``n`` to it)."""
        lim = limits if limits is not None else self.limits
        obj, layout = self.envelope(data, lim, run_id, expect)
        return layout.decode(obj, Context(lim, dims if dims is not None else {}))

    # --- sending ---------------------------------------------------------------------------------------
    def _normalise(self, msg: Any, lim: Limits) -> tuple[dict[str, Any], Layout]:
        layout = self.by_class.get(type(msg))
        if layout is None:
            raise DecodeError("unknown_kind", f"not a message: {type(msg).__name__}")
        return layout.normalise(msg, Context(lim, {})), layout

    def normalise(self, msg: Any, limits: Limits | None = None) -> Any:
        """``msg`` with the wire's Python types, checked as a receiver would (dims from its own arrays)."""
        values, layout = self._normalise(msg, limits if limits is not None else self.limits)
        return layout.cls(**values)

    def encode(self, msg: Any, limits: Limits | None = None) -> bytes:
        """The wire bytes of ``msg``; :class:`EncodeError` if its receivers would drop it."""
        lim = limits if limits is not None else self.limits
        try:
            values, layout = self._normalise(msg, lim)
            data: bytes = msgpack.packb(layout.wire(values), use_bin_type=True)
        except DecodeError as exc:
            raise EncodeError(exc.reason, exc.detail) from None
        except (TypeError, ValueError, OverflowError) as exc:  # a field of a type nothing can encode
            raise EncodeError("bad_type", f"{type(exc).__name__}: {exc}"[:200]) from None
        if len(data) > lim.max_message_bytes:
            raise EncodeError("too_large", f"{len(data)} bytes > {lim.max_message_bytes}")
        return data
