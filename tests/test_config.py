"""Config parsing: every problem is reported at once, each naming its key."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest

from common.config import ConfigError, load_yaml, parse, to_dict


@dataclass
class Inner:
    rate: float = 1.0
    names: list[str] = field(default_factory=list)

    def validate(self) -> list[str]:
        return [] if self.rate > 0 else [f"rate: must be positive, got {self.rate}"]


@dataclass
class Outer:
    steps: int
    mode: Literal["peer", "client"] = "peer"
    inner: Inner = field(default_factory=Inner)
    limit: int | None = None
    pair: tuple[int, int] = (1, 2)


def test_parse_builds_nested_dataclasses_and_converts_ints_to_floats():
    cfg = parse(Outer, {"steps": 3, "inner": {"rate": 2, "names": ["a"]}, "pair": [4, 5]})
    assert cfg == Outer(steps=3, inner=Inner(rate=2.0, names=["a"]), pair=(4, 5))
    assert isinstance(cfg.inner.rate, float)
    assert to_dict(cfg) == {"steps": 3, "mode": "peer", "inner": {"rate": 2.0, "names": ["a"]},
                            "limit": None, "pair": [4, 5]}
    assert parse(Outer, to_dict(cfg)) == cfg


def test_every_error_is_reported_at_once_with_its_key():
    with pytest.raises(ConfigError) as err:
        parse(Outer, {"stepz": 3, "mode": "router", "inner": {"rate": -1.0, "extra": 1}, "limit": "x",
                      "pair": [1]})
    errors = err.value.errors
    assert any(e.startswith("stepz: unknown key") for e in errors), errors
    assert "steps: required key is missing" in errors
    assert any(e.startswith("mode: must be one of ['peer', 'client']") for e in errors), errors
    assert any(e.startswith("inner.extra: unknown key") for e in errors), errors
    assert any(e.startswith("limit:") for e in errors), errors
    assert "pair: expected 2 items, got 1" in errors
    # inner had an unknown key, so its cross-field check did not run on a half-built object
    assert not any("rate: must be positive" in e for e in errors)
    assert len(errors) == 6, errors


def test_cross_field_checks_name_the_nested_key():
    with pytest.raises(ConfigError) as err:
        parse(Outer, {"steps": 1, "inner": {"rate": 0.0}})
    assert err.value.errors == ["inner.rate: must be positive, got 0.0"]


def test_booleans_are_not_numbers_and_numbers_are_not_strings():
    with pytest.raises(ConfigError) as err:
        parse(Outer, {"steps": True, "inner": {"names": [1]}})
    assert err.value.errors == ["steps: expected an integer, got True", "inner.names[0]: expected a string, got 1"]


def test_load_yaml_rejects_a_non_mapping_and_never_builds_objects(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_yaml(path)
    path.write_text("x: !!python/object/apply:os.system ['echo hacked']\n")
    with pytest.raises(Exception) as err:
        load_yaml(path)
    assert "python/object" in str(err.value)
