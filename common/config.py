"""Typed configuration: dataclasses parsed from plain dicts (YAML), every error reported at once.

A config class is a ``@dataclass``. ``parse(Cls, data)`` checks every key against the fields, converts
what is safe to convert (an int where a float is expected, a list where a tuple is), recurses into
nested dataclasses, and calls the optional method ``validate(self) -> list[str]`` for checks across
fields. Unknown keys, missing required keys, wrong types and failed checks are collected and raised
together as one :class:`ConfigError` whose lines name the dotted key and the problem.
"""

from __future__ import annotations

import dataclasses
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
        self.errors = list(errors)
        self.source = source
        super().__init__(f"invalid {source}:\n  " + "\n  ".join(self.errors))


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping (safe loader only: no object construction from the file)."""
    text = Path(path).read_text()
    data = yaml.safe_load(text)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError([f"<top level>: expected a mapping, got {type(data).__name__}"], str(path))
    return data


def parse(cls: type[T], data: Any, source: str = "config") -> T:
    """Build ``cls`` from ``data`` or raise :class:`ConfigError` listing every problem found."""
    errors: list[str] = []
    value = _convert(cls, data, "", errors)
    if errors:
        raise ConfigError(errors, source)
    return typing.cast(T, value)


def to_dict(obj: Any) -> Any:
    """The plain-data form of a parsed config (for saving the resolved config beside a run)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def _name(key: str) -> str:
    return key or "<top level>"


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _convert(tp: Any, value: Any, key: str, errors: list[str]) -> Any:
    if tp is Any:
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
        errors.append(f"{_name(key)}: expected {_type_name(tp)}, got {value!r}")
        return None
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            errors.append(f"{_name(key)}: must be one of {list(allowed)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _convert_dataclass(tp, value, key, errors)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            errors.append(f"{_name(key)}: expected a list, got {type(value).__name__} {value!r}")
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
            errors.append(f"{_name(key)}: expected a mapping, got {type(value).__name__} {value!r}")
            return None
        ktp, vtp = get_args(tp) or (Any, Any)
        return {
            _convert(ktp, k, f"{key}.<key>", errors): _convert(vtp, v, f"{key}.{k}", errors)
            for k, v in value.items()
        }
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            errors.append(f"{_name(key)}: expected a number, got {value!r}")
            return None
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            errors.append(f"{_name(key)}: expected an integer, got {value!r}")
            return None
        return value
    if tp is bool:
        if not isinstance(value, bool):
            errors.append(f"{_name(key)}: expected true or false, got {value!r}")
            return None
        return value
    if tp is str:
        if not isinstance(value, str):
            errors.append(f"{_name(key)}: expected a string, got {value!r}")
            return None
        return value
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    errors.append(f"{_name(key)}: expected {_type_name(tp)}, got {value!r}")
    return None


def _convert_dataclass(cls: type, value: Any, key: str, errors: list[str]) -> Any:
    if dataclasses.is_dataclass(value) and isinstance(value, cls):
        value = to_dict(value)
    if value is None:
        value = {}
    if not isinstance(value, dict):
        errors.append(f"{_name(key)}: expected a mapping, got {type(value).__name__} {value!r}")
        return None
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    prefix = f"{key}." if key else ""
    before = len(errors)
    for unknown in sorted(set(value) - set(fields), key=str):
        known = ", ".join(sorted(fields))
        errors.append(f"{prefix}{unknown}: unknown key (known keys: {known})")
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
        errors.append(f"{_name(key)}: {exc}")
        return None
    check = getattr(obj, "validate", None)
    if callable(check):
        for problem in check() or []:
            errors.append(f"{prefix}{problem}")
    return obj
