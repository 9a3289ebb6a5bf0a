"""Fuzzing in the suite: hypothesis's property-based strategies against every decoder and the config
loaders, a short run of ``bench/fuzz.py``'s mutation fuzzer over all its targets, and one regression
test per crash the fuzzer found (each fails on the code before its fix).

The property everywhere: an input decodes to a valid message (or config), or is refused with a
documented drop reason (or a :class:`ConfigError` of one line per problem, naming the key), never any
other exception, never a hang. ``python bench/fuzz.py`` runs the full million cases.
"""

from __future__ import annotations

import importlib
import math
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.config import ConfigError, parse, to_dict
from common.messages import DROP_REASONS, KINDS, DecodeError, DropCounter, RunShape, decode, decode_or_drop, encode
from common.sac.numpy_policy import NumpyPolicy
from common.service_config import ServiceRunConfig, load_service_config

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"


FUZZ: Any = importlib.import_module("bench.fuzz")  # (bench/ is a namespace package beside tests/)
SHAPE: RunShape = FUZZ.SHAPE
VALID = FUZZ.valid_messages(np.random.default_rng(0))
WIRES = [msgpack.unpackb(encode(m), raw=False) for m in VALID]
LINE = re.compile(r"\S[^\n]*?: \S[^\n]*")
FAST = settings(max_examples=200, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def assert_decodes_or_drops(data: bytes) -> None:
    try:
        msg = decode(data, SHAPE)
    except DecodeError as exc:
        assert exc.reason in DROP_REASONS, exc.reason
        return
    assert type(msg) in KINDS.values()
    assert type(decode(encode(msg), SHAPE)) is type(msg)  # what decodes is a valid message: it re-encodes


def assert_config_error(exc: ConfigError) -> None:
    assert exc.errors
    for line in exc.errors:
        assert "\n" not in line and len(line) <= 1000 and LINE.fullmatch(line), line


# --- hypothesis: messages ----------------------------------------------------------------------------
msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=40) | st.binary(max_size=64)
    | st.sampled_from(["adversary", "protagonist", "evaluation", "done", "float32", "int64", "bool", "fuzz"]),
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner, max_size=6),
    max_leaves=30)


@FAST
@given(st.binary(max_size=600))
def test_arbitrary_bytes_decode_or_drop(data: bytes) -> None:
    assert_decodes_or_drops(data)


@FAST
@given(st.sampled_from(range(len(WIRES))), st.data())
def test_valid_messages_with_hostile_fields_decode_or_drop(index: int, data: st.DataObject) -> None:
    """msgpack-valid but wrong: fields of a valid message replaced (also inside arrays), removed or added."""
    wire = dict(WIRES[index])
    for _ in range(data.draw(st.integers(1, 3))):
        key = data.draw(st.sampled_from(sorted(wire)))
        action = data.draw(st.sampled_from(["replace", "array", "delete", "add"]))
        if action == "replace":
            wire[key] = data.draw(msgpack_values)
        elif action == "array" and isinstance(wire[key], dict) and wire[key]:
            arr = dict(wire[key])
            part = data.draw(st.sampled_from(sorted(arr)))
            arr[part] = data.draw(msgpack_values | st.lists(st.integers(-5, 2**40), max_size=9))
            wire[key] = arr
        elif action == "delete":
            del wire[key]
        else:
            wire[data.draw(st.text(max_size=10))] = data.draw(msgpack_values)
    assert_decodes_or_drops(msgpack.packb(wire, use_bin_type=True))


@FAST
@given(msgpack_values)
def test_any_msgpack_value_decodes_or_drops(value: Any) -> None:
    assert_decodes_or_drops(msgpack.packb(value, use_bin_type=True))


@FAST
@given(st.sampled_from(sorted(KINDS)), st.binary(max_size=300), st.sampled_from(range(len(WIRES))))
def test_decode_or_drop_counts_exactly_one_documented_reason(kind: str, noise: bytes, index: int) -> None:
    seed = encode(VALID[index])
    data = seed[: len(noise) % (len(seed) + 1)] + noise  # a valid start, then anything
    drops = DropCounter()
    msg = decode_or_drop(data, SHAPE, KINDS[kind], drops)  # type: ignore[type-var]
    if msg is None:
        assert drops.total() == 1 and set(drops.snapshot()) <= set(DROP_REASONS)
    else:
        assert isinstance(msg, KINDS[kind]) and drops.total() == 0


# --- hypothesis: configs -----------------------------------------------------------------------------
yaml_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=30),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=12), inner, max_size=5),
    max_leaves=20)
SMOKE_DICT = to_dict(load_service_config(SMOKE))
CONFIG_PATHS = FUZZ._paths(SMOKE_DICT)[1:]
FUZZ_TMP = Path(tempfile.mkdtemp(prefix="arl-test-fuzz-"))


@FAST
@given(st.lists(st.tuples(st.sampled_from(range(len(CONFIG_PATHS))), yaml_values), min_size=1, max_size=3))
def test_config_dict_parses_or_names_the_key(changes: list[tuple[int, Any]]) -> None:
    data = to_dict(load_service_config(SMOKE))
    for index, value in changes:
        path = CONFIG_PATHS[index]
        try:
            FUZZ._parent(data, path)[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue  # an earlier change removed the place
    try:
        cfg = parse(ServiceRunConfig, data)
    except ConfigError as exc:
        assert_config_error(exc)
        return
    assert isinstance(cfg, ServiceRunConfig)


@FAST
@given(st.text(max_size=400), st.lists(st.text(max_size=60), max_size=3))
def test_config_text_and_overrides_load_or_name_the_key(text: str, overrides: list[str]) -> None:
    path = FUZZ_TMP / "config.yaml"
    path.write_text(SMOKE.read_text() + "\n" + text, errors="surrogatepass")
    try:
        cfg = load_service_config(path, overrides)
    except ConfigError as exc:
        assert_config_error(exc)
        return
    assert isinstance(cfg, ServiceRunConfig)





# --- the mutation fuzzer, short ------------------------------------------------------------------------
def test_bench_fuzz_quick_finds_no_crash() -> None:
    lines: list[str] = []
    t0 = time.monotonic()
    results = FUZZ.run(6000, seed=1, show=lines.append)
    assert set(results) == set(FUZZ.Fuzzer(1).targets()), "every target ran"
    assert sum(o.cases for o in results.values()) >= 6000 - len(results)
    assert {name: o.crashes for name, o in results.items() if o.crashes} == {}, "\n".join(lines)
    for name, o in results.items():
        assert o.cases > 0 and (o.accepted > 0 or name.startswith("config")), (name, o)  # reaches valid inputs
        assert o.slowest_s < FUZZ.HANG_S
    assert time.monotonic() - t0 < 120


# --- regressions: the crashes the fuzzer found -----------------------------------------------------------
def test_policy_whose_float32_arithmetic_overflows_acts_finite() -> None:
    """guard/weights: finite weights that pass every check, whose net computes inf - inf: the actor got
    NaN actions and its encode of the transitions raised (the env thread died)."""
    shapes = FUZZ.mlp_shapes([3, 4, 4, 4])
    arrays = {name: np.full(shape, 3.0e38, np.float32) for name, shape in shapes.items()}
    for name in shapes:
        if name.startswith("weights"):
            arrays[name][1::2] = -3.0e38  # rows of both signs: inf - inf in the next layer
    policy = NumpyPolicy(arrays, seed=0)
    obs = np.array([[1.0, -2.0, 3.0], [1e30, 1e30, -1e30]], np.float32)
    for deterministic in (True, False):
        action = policy.act(obs, deterministic=deterministic)
        assert np.isfinite(action).all() and (np.abs(action) <= 1).all(), action


def _bomb(levels: int) -> list[Any]:
    leaf: list[Any] = [1]
    for _ in range(levels):
        leaf = [leaf] * 9
    return leaf


def _smoke_with(path: tuple[str, ...], value: Any) -> dict[str, Any]:
    data = to_dict(load_service_config(SMOKE))
    node = data
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value
    return data


def test_config_error_of_a_shared_reference_bomb_is_short_and_quick() -> None:
    """config/parse: the error line printed the whole value (``{value!r}``): 9**8 items, a hang."""
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as info:
        parse(ServiceRunConfig, _smoke_with(("protagonist", "batch_size"), _bomb(8)))
    assert time.monotonic() - t0 < 2.0
    assert_config_error(info.value)
    assert info.value.errors[0].startswith("protagonist.batch_size: expected an integer")


def test_to_dict_keeps_shared_values_shared() -> None:
    """A bomb in a free-form value (env.kwargs) was expanded by to_dict when the run wrote its config."""
    cfg = parse(ServiceRunConfig, _smoke_with(("env", "kwargs", "extra"), _bomb(9)))
    t0 = time.monotonic()
    out = to_dict(cfg)
    assert time.monotonic() - t0 < 1.0
    assert out["env"]["kwargs"]["extra"][0] is out["env"]["kwargs"]["extra"][1]


@pytest.mark.parametrize(("path", "value", "start"), [
    (("service", "linger_s"), 10**400, "service.linger_s: expected a finite number"),  # OverflowError before
    (("service", "linger_s"), math.nan, "service.linger_s: expected a finite number"),  # accepted: sleep(nan)
    (("service", "status_every_s"), math.inf, "service.status_every_s: expected a finite number"),
    (("service", "actors"), 2**63, "service.actors: expected an integer within int64"),
    (("seed",), -1, "seed: must be 0 or more"),  # accepted: the actors' generators refused it
    (("service", "credentials"), "d" * 5000, "service.credentials: no such folder"),  # OSError: name too long
    (("service", "zenoh", "config_file"), "f" * 5000, "service.zenoh.config_file: no such file"),
], ids=["huge-int-float", "nan", "inf", "beyond-int64", "negative-seed", "long-folder", "long-file"])
def test_config_values_the_fuzzer_found(path: tuple[str, ...], value: Any, start: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse(ServiceRunConfig, _smoke_with(path, value))
    assert_config_error(info.value)
    assert any(line.startswith(start) for line in info.value.errors), info.value.errors


def test_free_form_values_nested_too_deep_are_refused() -> None:
    """config/parse: env.kwargs 500 levels deep parsed, then to_dict (writing the resolved config)
    raised RecursionError."""
    value: Any = 1
    for _ in range(500):
        value = {"k": value}
    with pytest.raises(ConfigError) as info:
        parse(ServiceRunConfig, _smoke_with(("env", "kwargs", "deep"), value))
    assert info.value.errors == ["env.kwargs.deep: nested deeper than 32 levels"]


@pytest.mark.parametrize(("text", "start"), [
    ("seed: [1\n", "<file>: invalid YAML at line"),  # yaml.YAMLError escaped before
    ("seed: !!python/object:os.system 1\n", "<file>: invalid YAML"),
    ("seed: !!float kwargs\n", "<file>: invalid YAML value"),  # ValueError escaped before
    ("seed: " + "[" * 3000 + "\n", "<file>: invalid YAML: nested deeper than 100 levels"),  # ~12 s, RecursionError
], ids=["open-bracket", "python-tag", "bad-float", "deep"])
def test_config_files_the_fuzzer_found(tmp_path: Path, text: str, start: str) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(text)
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as info:
        load_service_config(path)
    assert time.monotonic() - t0 < 1.0
    assert_config_error(info.value)
    assert info.value.errors[0].startswith(start), info.value.errors


def test_unreadable_config_files_are_config_errors(tmp_path: Path) -> None:
    (tmp_path / "binary.yaml").write_bytes(b"\xff\xfe\x00seed")
    for target in (tmp_path / "binary.yaml", tmp_path):  # UnicodeDecodeError, IsADirectoryError before
        with pytest.raises(ConfigError) as info:
            load_service_config(target)
        assert info.value.errors[0].startswith("<file>: cannot read"), info.value.errors


@pytest.mark.parametrize(("override", "start"), [
    ("seed=[", "seed: invalid YAML"),  # yaml.YAMLError escaped before
    ("seed=" + "[" * 3000, "seed: invalid YAML: nested deeper than 100 levels"),
    ("service.actors=!!int x", "service.actors: invalid YAML value"),
    ("x" * 3000, "--set 'xxxx"),  # the whole item was printed
], ids=["open-bracket", "deep", "bad-tag", "long-item"])
def test_overrides_the_fuzzer_found(override: str, start: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_service_config(SMOKE, [override])
    assert_config_error(info.value)
    assert info.value.errors[0].startswith(start), info.value.errors
