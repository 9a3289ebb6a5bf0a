"""Typed configuration: dataclasses parsed from plain dicts (YAML), every error reported at once.

A config class is a ``@dataclass``. ``parse(Cls, data)`` checks every key against the fields, converts
what is safe to convert (an int where a float is expected, a list where a tuple is), recurses into
nested dataclasses, and calls the optional method ``validate(self) -> list[str]`` for checks across
fields. Unknown keys, missing required keys, wrong types and failed checks are collected and raised
together as one :class:`ConfigError` whose lines name the dotted key and the problem.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import reprlib
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

T = TypeVar("T")

_MISSING = object()


class ConfigError(ValueError):
    """A config that cannot be used; ``errors`` holds one line per problem, each naming its key."""

    def __init__(self, errors: list[str], source: str = "config") -> None:
        self.errors = [_one_line(line, 500) for line in errors]  # one line each, bounded
        self.source = source
        super().__init__(f"invalid {source}:\n  " + "\n  ".join(self.errors))


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping (safe loader only: no object construction from the file); a file that cannot
    be read or is not YAML is a :class:`ConfigError` of one line."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"<file>: cannot read {str(path)!r}: {_one_line(exc)}"], str(path)) from None
    data = safe_yaml(text, "<file>", str(path))
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError([f"<top level>: expected a mapping, got {type(data).__name__}"], str(path))
    return data


MAX_YAML_CHARS = 1 << 20
"""Longest config text (a file or one ``--set`` value) read."""
MAX_YAML_DEPTH = 100
"""Deepest flow nesting (``[`` / ``{``) read: PyYAML's parser is recursive and slows down quadratically
(2,000 levels take seconds before it gives up), so deeper text is refused before it is parsed."""


def _flow_depth(text: str) -> int:
    """The deepest nesting of ``[``/``{`` in ``text`` outside quotes and comments (an upper bound)."""
    depth = deepest = 0
    quote = ""
    prev = "\n"
    for ch in text:
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"" and prev in " \t\n[{,:":  # a quoted scalar starts (not an apostrophe in a word)
            quote = ch
        elif ch == "#" and prev in " \t\n":
            quote = "\n"  # a comment runs to the end of the line
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth = max(0, depth - 1)
        prev = ch
    return deepest


def safe_yaml(text: str, key: str, source: str = "config") -> Any:
    """``yaml.safe_load(text)``, or a :class:`ConfigError` naming ``key`` (where the text came from)."""
    if len(text) > MAX_YAML_CHARS:
        raise ConfigError([f"{key}: {len(text)} characters of YAML, at most {MAX_YAML_CHARS}"], source)
    if _flow_depth(text) > MAX_YAML_DEPTH:
        raise ConfigError([f"{key}: invalid YAML: nested deeper than {MAX_YAML_DEPTH} levels"], source)
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or getattr(exc, "context", None) or type(exc).__name__
        raise ConfigError([f"{key}: invalid YAML{where}: {_one_line(problem)}"], source) from None
    except RecursionError:
        raise ConfigError([f"{key}: invalid YAML: nested too deep"], source) from None
    except (ValueError, TypeError, OverflowError) as exc:  # a tag's constructor refused its text (!!float x)
        raise ConfigError([f"{key}: invalid YAML value: {_one_line(exc)}"], source) from None


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 3, 6, 6, 6, 80, 80
INT64 = (-(2**63), 2**63 - 1)
"""The range of every integer in a config (what numpy, torch and the wire take)."""


def show(value: Any) -> str:
    """A short, bounded repr of ``value`` for an error line (a config value may be huge or deep)."""
    return _one_line(_REPR.repr(value))


def _one_line(value: Any, limit: int = 200) -> str:
    text = " ".join(str(value).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def parse(cls: type[T], data: Any, source: str = "config") -> T:
    """Build ``cls`` from ``data`` or raise :class:`ConfigError` listing every problem found."""
    errors: list[str] = []
    value = _convert(cls, data, "", errors)
    if errors:
        raise ConfigError(errors, source)
    return typing.cast(T, value)


def to_dict(obj: Any, _memo: dict[int, Any] | None = None) -> Any:
    """The plain-data form of a parsed config (for saving the resolved config beside a run). A list or
    map that appears several times (YAML aliases) is converted once and shared, never copied out."""
    memo: dict[int, Any] = {} if _memo is None else _memo
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name), memo) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple, dict)):
        if id(obj) not in memo:
            if isinstance(obj, dict):
                memo[id(obj)] = {k: to_dict(v, memo) for k, v in obj.items()}
            else:
                memo[id(obj)] = [to_dict(v, memo) for v in obj]
        return memo[id(obj)]
    return obj


def path_is(kind: str, value: str) -> bool:
    """Whether ``value`` names an existing file (``kind="file"``) or folder (``"dir"``); False for a
    name the OS cannot even look up (too long, a NUL byte), so a config check never raises."""
    try:
        return Path(value).is_file() if kind == "file" else Path(value).is_dir()
    except (OSError, ValueError):
        return False


def _name(key: str) -> str:
    return key or "<top level>"


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


MAX_DEPTH = 32
"""Deepest nesting of free-form values (``env.kwargs``, ``zenoh.overrides``): the resolved config is
written back as YAML, recursively."""


def _depth(value: Any, limit: int) -> int:
    """The nesting depth of lists and maps in ``value``, counted up to ``limit + 1`` (each shared
    container once: an alias bomb is cheap)."""
    seen: set[int] = set()
    level, deepest = [value], 0
    while level and deepest <= limit:
        nxt: list[Any] = []
        for v in level:
            if isinstance(v, (list, tuple, dict)) and id(v) not in seen:
                seen.add(id(v))
                nxt.extend(v.values() if isinstance(v, dict) else v)
        if nxt or any(isinstance(v, (list, tuple, dict)) for v in level):
            deepest += 1
        level = nxt
    return deepest


def _convert(tp: Any, value: Any, key: str, errors: list[str]) -> Any:
    if tp is Any:
        if _depth(value, MAX_DEPTH) > MAX_DEPTH:
            errors.append(f"{_name(key)}: nested deeper than {MAX_DEPTH} levels")
            return None
        return value
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        candidates = [a for a in args if a is not type(None)]
        for arg in candidates:
            trial: list[str] = []
            out = _convert(arg, value, key, trial)
            if not trial:
                return out
        if len(candidates) == 1:
            return _convert(candidates[0], value, key, errors)
        errors.append(f"{_name(key)}: expected {_type_name(tp)}, got {show(value)}")
        return None
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            errors.append(f"{_name(key)}: must be one of {list(allowed)}, got {show(value)}")
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _convert_dataclass(tp, value, key, errors)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            errors.append(f"{_name(key)}: expected a list, got {type(value).__name__} {show(value)}")
            return None
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                errors.append(f"{_name(key)}: expected {len(args)} items, got {len(value)}")
                return None
            items = [_convert(a, v, f"{key}[{i}]", errors) for i, (a, v) in enumerate(zip(args, value, strict=True))]
        else:
            item_tp = args[0] if args else Any
            items = [_convert(item_tp, v, f"{key}[{i}]", errors) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            errors.append(f"{_name(key)}: expected a mapping, got {type(value).__name__} {show(value)}")
            return None
        ktp, vtp = get_args(tp) or (Any, Any)
        return {
            _convert(ktp, k, f"{key}.<key>", errors): _convert(vtp, v, f"{key}.{k}", errors)
            for k, v in value.items()
        }
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            errors.append(f"{_name(key)}: expected a number, got {show(value)}")
            return None
        number = float(value) if isinstance(value, float) or abs(value) < 2**1000 else math.inf
        if not math.isfinite(number):
            errors.append(f"{_name(key)}: expected a finite number, got {show(value)}")
            return None
        return number
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            errors.append(f"{_name(key)}: expected an integer, got {show(value)}")
            return None
        if not INT64[0] <= value <= INT64[1]:
            errors.append(f"{_name(key)}: expected an integer within int64, got {show(value)}")
            return None
        return value
    if tp is bool:
        if not isinstance(value, bool):
            errors.append(f"{_name(key)}: expected true or false, got {show(value)}")
            return None
        return value
    if tp is str:
        if not isinstance(value, str):
            errors.append(f"{_name(key)}: expected a string, got {show(value)}")
            return None
        return value
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    errors.append(f"{_name(key)}: expected {_type_name(tp)}, got {show(value)}")
    return None


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)  # evaluates every annotation's text: once per class, not per parse


def _convert_dataclass(cls: type, value: Any, key: str, errors: list[str]) -> Any:
    if dataclasses.is_dataclass(value) and isinstance(value, cls):
        value = to_dict(value)
    if value is None:
        value = {}
    if not isinstance(value, dict):
        errors.append(f"{_name(key)}: expected a mapping, got {type(value).__name__} {show(value)}")
        return None
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    prefix = f"{key}." if key else ""
    before = len(errors)
    for unknown in sorted(set(value) - set(fields), key=str):
        known = ", ".join(sorted(fields))
        name = unknown if isinstance(unknown, str) and unknown.isidentifier() else show(unknown)
        errors.append(f"{prefix}{_one_line(name, 80)}: unknown key (known keys: {known})")
    kwargs: dict[str, Any] = {}
    for name, field in fields.items():
        if name in value:
            kwargs[name] = _convert(hints[name], value[name], prefix + name, errors)
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            errors.append(f"{prefix}{name}: required key is missing")
    if len(errors) > before:
        return None
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as exc:  # a __post_init__ that refuses the values
        errors.append(f"{_name(key)}: {_one_line(exc)}")
        return None
    check = getattr(obj, "validate", None)
    if callable(check):
        for problem in check() or []:
            errors.append(f"{prefix}{problem}")
    return obj
