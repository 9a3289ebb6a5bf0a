"""Fuzzing of every decoder, the services' guard paths and the config loaders (not a test):
``python bench/fuzz.py`` (1,000,000 cases), ``--quick`` (a short version), ``--cases N``, ``--seed S``.

The generator is **mutation-based** and written here (numpy's seeded ``Generator``, no hypothesis: under
1 ms a case, where hypothesis's strategies took about 50 ms an example on the same machine, too slow for a
million; ``tests/test_fuzz.py`` adds hypothesis's property-based strategies on top, and runs :func:`run`
for a few thousand cases). Each case starts
from a valid message or config and is then damaged at one of three levels:

- **bytes**: random bytes; byte flips, truncation, insertion, deletion, splices of two messages; msgpack
  type markers and huge length headers written over any byte; nesting 1 to 2,000 containers deep;
- **structure** (msgpack-valid but wrong): a field, array part or map entry anywhere replaced by a
  hostile value (wrong type, NaN/inf, int64/uint64 edges, long or invalid strings, nested containers,
  arrays with other dtypes, shapes, byte lengths or bool bytes), deleted, duplicated under an unknown
  key, or swapped with another field; kind and schema changed;
- **configs**: the parsed dict of every file in ``configs/`` with a value anywhere replaced (types,
  NaN, huge ints, deep nesting, shared-reference bombs), keys removed or added, or its YAML text
  corrupted (syntax characters, anchors and aliases, tags, tabs, binary bytes, deep flow nesting), and
  ``--set`` overrides with random keys and YAML values.

Targets and their property (a case that breaks it is a **crash**, counted and shown with a reproducer;
a case that takes longer than :data:`HANG_S` is interrupted and counted as a crash too):

- ``decode``: any bytes -> a message (which encodes again and decodes to the same kind) or
  :class:`DecodeError` with a reason of :data:`DROP_REASONS`; never another exception;
- ``decode_or_drop/<kind>``: the message of that kind, or ``None`` with exactly one drop counted under a
  reason of :data:`DROP_REASONS`;
- ``guard/weights``: decoded weights through the receivers' path: :func:`weights_fit` answers a bool,
  and weights it accepts build a policy (``NumpyPolicy``) or value net whose outputs on finite
  observations are finite, so an actor can always send what it acted;
- ``guard/phase``: decoded announcements through :class:`PhaseGate` (offers, the coordinator's replies):
  the applied ``seq`` only grows, ``done`` is applied only when trusted or confirmed;
- ``guard/transitions``: decoded batches through :class:`SeqSeen` (a batch counts once);
- ``config/parse``: any dict -> a :class:`ServiceRunConfig` or :class:`ConfigError` whose every line is
  one line naming its key (``key: problem``);
- ``config/load``: any YAML text and ``--set`` overrides through :func:`load_service_config` -> the same.

The last line is ``fuzz: N cases, C crashes, S s``.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import platform
import re
import signal
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from common.config import ConfigError, parse, to_dict  # noqa: E402
from common.messages import (  # noqa: E402
    DROP_REASONS,
    KINDS,
    DecodeError,
    DropCounter,
    EpisodeReport,
    Message,
    PhaseAnnouncement,
    RunShape,
    Status,
    Tickets,
    TransitionBatch,
    Weights,
    decode,
    decode_or_drop,
    encode,
)
from common.sac.numpy_policy import NumpyPolicy, NumpyValue  # noqa: E402
from common.service_config import ServiceRunConfig, load_service_config  # noqa: E402
from services.guard import PhaseGate, SeqSeen, mlp_shapes, weights_fit  # noqa: E402

RUN = "fuzz"
OBS, ACT = 3, 2
HIDDEN = (4, 4)
SHAPE = RunShape(RUN, OBS, ACT)
NETS = {(role, "policy"): mlp_shapes([OBS, *HIDDEN, 2 * ACT]) for role in ("protagonist", "adversary")}
NETS.update({(role, "value"): mlp_shapes([OBS, *HIDDEN, 1]) for role in ("protagonist", "adversary")})
HANG_S = 5.0
"""A case that runs longer than this is interrupted and counted as a crash (a hang)."""
FULL_CASES = 1_000_000
QUICK_CASES = 20_000
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
ERROR_LINE = re.compile(r"\S[^\n]*?: \S[^\n]*")
"""A config error line: ``key: problem`` (or ``--set 'ITEM': problem``), on one line."""
MAX_ERROR_LINE = 1000


class HangError(Exception):
    pass


class PropertyError(AssertionError):
    pass


def check(ok: bool, what: str) -> None:
    if not ok:
        raise PropertyError(what)


# --------------------------------------------------------------------------------------------------
# Valid seeds
# --------------------------------------------------------------------------------------------------
def _mlp(rng: np.random.Generator, sizes: list[int]) -> dict[str, np.ndarray]:
    return {name: rng.standard_normal(shape).astype(np.float32) for name, shape in mlp_shapes(sizes).items()}


def valid_messages(rng: np.random.Generator) -> list[Message]:
    """Valid messages of every kind, in several forms each."""
    out: list[Message] = []
    for n in (1, 5):
        out.append(TransitionBatch(
            run_id=RUN, role="adversary" if n == 1 else "protagonist", actor_id="actor-0", seq=n, iteration=1,
            phase="adversary", episode_ids=np.arange(n), policy_versions=np.full(n, 2),
            obs=rng.standard_normal((n, OBS)), actions=rng.uniform(-1, 1, (n, ACT)),
            rewards=rng.standard_normal(n), next_obs=rng.standard_normal((n, OBS)),
            terminated=np.arange(n) % 2 == 0, truncated=np.zeros(n, bool)))
    for start in ("train", 7, (0.5, 1.5), "eval"):
        out.append(EpisodeReport(
            run_id=RUN, actor_id="a.1", episode_id=2**61 + 3, iteration=0, phase="protagonist",
            is_eval=start == "eval", start=start, start_index=2 if start == "eval" else -1,
            protagonist_return=-1.25, adversary_return=0.0, success=False, terminated=True, adversary_steps=4,
            protagonist_steps=12, adversary_version=3, protagonist_version=4, actor_steps=900,
            handover=(0.5, 2.5) if start != 7 else ()))
    for free in (False, True):
        out.append(PhaseAnnouncement(
            run_id=RUN, seq=10, iteration=1, iterations=3, phase="evaluation" if free else "adversary", quota=4,
            counted=1, adversary_version=2, protagonist_version=3, value_version=3,
            credits=None if free else {"actor-0": 64, "actor-1": 0}, tickets=None if free else {"actor-0": 1},
            eval_round=1, eval_version=3, eval_starts={"actor-0": (0, 2), "actor-1": ()} if free else None))
    for role, net in (("protagonist", "policy"), ("adversary", "policy"), ("protagonist", "value")):
        sizes = [OBS, *HIDDEN, 2 * ACT if net == "policy" else 1]
        out.append(Weights(run_id=RUN, role=role, net=net, version=5, tensors=_mlp(rng, sizes),  # type: ignore[arg-type]
                           meta={"activation": "relu", "squash": True, "scale": 1.5, "layers": 3}))
    out.append(Status(run_id=RUN, service="learner_protagonist", process_id="lp-1", time=1.7e9,
                      counters={"updates": 12, "rate": 1.5}, dropped={"bad_shape": 2},
                      info={"phase": "adversary", "n": {"a": [1, 2.5, None, True]}, "x": None}))
    out.append(Tickets(run_id=RUN, actor_id="actor-0", secret="s3cr3t_-", iteration=0, phase="adversary", ids=()))
    out.append(Tickets(run_id=RUN, actor_id="actor-0", secret="", iteration=1, phase="protagonist",
                       ids=(2**62 - 1, 5)))
    return out


def valid_configs() -> list[dict[str, Any]]:
    """Every config of ``configs/``, resolved to plain data as a run writes it."""
    return [to_dict(load_service_config(path)) for path in CONFIGS]


# --------------------------------------------------------------------------------------------------
# Hostile values
# --------------------------------------------------------------------------------------------------
_INTS = [0, 1, -1, 2, 7, 2**31 - 1, 2**31, 2**53 + 1, 2**62, 2**63 - 1, 2**63, 2**64 - 1, -(2**63), -(2**63) - 1]
_FLOATS = [0.0, -0.0, 0.5, -1.5, 1e308, -1e308, 3.4e38, 1e-320, math.nan, math.inf, -math.inf]
_STRINGS = ["", "x", "adversary", "protagonist", "evaluation", "done", "policy", "value", "train", "eval",
            RUN, "other-run", "actor-0", "a/b", "*", "$*", "..", ".hidden", "-x", "weights.0", "biases.0",
            "x" * 64, "x" * 65, "x" * 129, "y" * 1025, "é", "\x00", "a b", "float32", "int64", "bool", "uint8",
            "float64", "transitions", "episode", "phase", "weights", "status", "tickets", "null", "~", "1e400"]


def hostile(rng: np.random.Generator, depth: int = 2) -> Any:
    """A value a hostile (or buggy) writer might put anywhere."""
    k = int(rng.integers(12 if depth > 0 else 7))
    if k == 0:
        return _INTS[int(rng.integers(len(_INTS)))]
    if k == 1:
        return int(rng.integers(-(2**63), 2**63 - 1, dtype=np.int64))
    if k == 2:
        return _FLOATS[int(rng.integers(len(_FLOATS)))] if rng.random() < 0.6 else float(rng.standard_normal() * 1e3)
    if k == 3:
        return bool(rng.integers(2)) if rng.random() < 0.7 else None
    if k == 4:
        return _STRINGS[int(rng.integers(len(_STRINGS)))]
    if k == 5:
        return "".join(chr(int(c)) for c in rng.integers(32, 0x2FF, int(rng.integers(0, 20))))
    if k == 6:
        return rng.integers(0, 256, int(rng.integers(0, 40))).astype(np.uint8).tobytes()
    if k == 7:
        return [hostile(rng, depth - 1) for _ in range(int(rng.integers(0, 5)))]
    if k == 8:
        return {str(hostile(rng, 0))[:20]: hostile(rng, depth - 1) for _ in range(int(rng.integers(0, 4)))}
    if k == 9:
        return wire_array(rng)
    if k == 10:  # nested containers
        v: Any = hostile(rng, 0)
        for _ in range(int(rng.integers(1, 8))):
            v = [v] if rng.random() < 0.5 else {"k": v}
        return v
    return list(range(int(rng.integers(250, 260))))  # at the array length limit


def wire_array(rng: np.random.Generator) -> dict[str, Any]:
    """An array map, right or wrong in dtype, shape, byte length or values."""
    dtype = str(rng.choice(["float32", "int64", "bool", "uint8", "float64", "int8", "", "f4"]))
    rank = int(rng.integers(0, 10))
    shape: list[Any] = [int(rng.choice([0, 1, 2, 3, 4, 5, 6])) for _ in range(rank)]
    if rng.random() < 0.15 and shape:
        shape[int(rng.integers(rank))] = _INTS[int(rng.integers(len(_INTS)))]
    if rng.random() < 0.05 and shape:
        shape[int(rng.integers(rank))] = hostile(rng, 0)
    itemsize = {"float32": 4, "int64": 8, "bool": 1, "uint8": 1, "float64": 8}.get(dtype, 1)
    try:
        n = math.prod(max(0, int(d)) for d in shape)
    except (TypeError, ValueError, OverflowError):
        n = 1
    n = min(n, 4096)
    size = n * itemsize + int(rng.choice([0, 0, 0, 0, -1, 1, itemsize]))
    data = bytearray(rng.integers(0, 256, max(0, size)).astype(np.uint8).tobytes())
    if dtype == "float32" and rng.random() < 0.5 and n:  # mostly finite, sometimes NaN / inf / huge
        values = rng.standard_normal(n).astype("<f4")
        if rng.random() < 0.3:
            values[int(rng.integers(n))] = rng.choice(np.array([np.nan, np.inf, -np.inf, 3.4e38], dtype="<f4"))
        data = bytearray(values.tobytes())
    if dtype in ("bool", "uint8") and rng.random() < 0.6:
        data = bytearray((rng.random(max(0, size)) < 0.5).astype(np.uint8).tobytes())
    out: dict[str, Any] = {"dtype": dtype, "shape": shape, "data": bytes(data)}
    r = rng.random()
    if r < 0.05:
        del out[str(rng.choice(["dtype", "shape", "data"]))]
    elif r < 0.1:
        out["extra"] = 1
    return out


# --------------------------------------------------------------------------------------------------
# Mutations
# --------------------------------------------------------------------------------------------------
_MARKERS = [0xC0, 0xC1, 0xC2, 0xC3, 0xC4, 0xC5, 0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xCB, 0xCF, 0xD3, 0xD4, 0xD8,
            0xD9, 0xDA, 0xDB, 0xDC, 0xDD, 0xDE, 0xDF, 0x90, 0x9F, 0x80, 0x8F, 0xA0, 0xBF, 0xFF]


def mutate_bytes(data: bytes, rng: np.random.Generator, other: bytes) -> bytes:
    b = bytearray(data)
    op = int(rng.integers(9))
    if op == 0 and b:  # flip bytes
        for i in rng.integers(0, len(b), int(rng.integers(1, 8))):
            b[int(i)] = int(rng.integers(256))
    elif op == 1:  # truncate
        b = b[: int(rng.integers(0, len(b) + 1))]
    elif op == 2:  # insert bytes
        i = int(rng.integers(0, len(b) + 1))
        b[i:i] = rng.integers(0, 256, int(rng.integers(1, 16))).astype(np.uint8).tobytes()
    elif op == 3 and b:  # delete a span
        i = int(rng.integers(0, len(b)))
        del b[i : i + int(rng.integers(1, 16))]
    elif op == 4 and b:  # a type marker somewhere
        b[int(rng.integers(0, len(b)))] = _MARKERS[int(rng.integers(len(_MARKERS)))]
    elif op == 5 and b:  # a huge 32-bit length header somewhere (bin32, str32, array32, map32)
        i = int(rng.integers(0, len(b)))
        b[i:i + 5] = bytes([int(rng.choice([0xC6, 0xDB, 0xDD, 0xDF]))]) + int(rng.integers(0, 2**32)).to_bytes(4, "big")
    elif op == 6:  # splice two messages
        cut_a, cut_b = int(rng.integers(0, len(b) + 1)), int(rng.integers(0, len(other) + 1))
        b = b[:cut_a] + other[cut_b:]
    elif op == 7:  # deep nesting, then anything
        depth = int(rng.choice([2, 10, 100, 600, 1100, 2000]))
        b = bytearray(bytes([int(rng.choice([0x91, 0x81]))]) * depth) + b
        if b[0] == 0x81:
            b = bytearray(b"\x81\xa1k" * depth) + data
    else:  # random bytes
        b = bytearray(rng.integers(0, 256, int(rng.integers(0, 64))).astype(np.uint8).tobytes())
    return bytes(b)


def _paths(obj: Any, prefix: tuple[Any, ...] = (), budget: list[int] | None = None) -> list[tuple[Any, ...]]:
    """Paths to every value in ``obj`` (at most 5,000: a shared-reference bomb has billions)."""
    budget = [5000] if budget is None else budget
    out = [prefix]
    budget[0] -= 1
    if budget[0] <= 0:
        return out
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k), budget)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i), budget)
    return out


def _parent(obj: Any, path: tuple[Any, ...]) -> Any:
    for key in path[:-1]:
        obj = obj[key]
    return obj


def mutate_structure(wire: dict[str, Any], rng: np.random.Generator, make: Callable[[np.random.Generator], Any],
                     rounds: int = 3) -> Any:
    """``wire`` (a deep copy) with 1 to ``rounds`` structural changes at random places; ``make`` makes values."""
    obj: Any = copy.deepcopy(wire)
    for _ in range(int(rng.integers(1, rounds + 1))):
        paths = _paths(obj)
        path = paths[int(rng.integers(len(paths)))]
        op = int(rng.integers(10))
        if not path:
            if op == 0:
                return make(rng)  # the top level itself
            continue
        parent = _parent(obj, path)
        key = path[-1]
        if op <= 4:
            parent[key] = make(rng)
        elif op == 5 and isinstance(parent, dict):
            del parent[key]
        elif op == 6 and isinstance(parent, dict):
            parent[str(rng.choice(["extra", "schema2", "Kind", "", "run_id "]))] = parent[key]
        elif op == 7:  # swap with another value of the same container
            other = list(parent.keys()) if isinstance(parent, dict) else list(range(len(parent)))
            k2 = other[int(rng.integers(len(other)))]
            parent[key], parent[k2] = parent[k2], parent[key]
        elif op == 8:  # change the type of a scalar, keep its value
            v = parent[key]
            if isinstance(v, bool):
                parent[key] = int(v)
            elif isinstance(v, int):
                as_float = float(v) if abs(v) < 2**1000 else math.inf
                parent[key] = [as_float, str(v), v != 0, -v - 1, v + 2**63][int(rng.integers(5))]
            elif isinstance(v, float):
                parent[key] = [int(v) if math.isfinite(v) else 0, str(v), -v][int(rng.integers(3))]
            elif isinstance(v, str):
                parent[key] = [v.encode(), v.upper(), v + "/", v * 3][int(rng.integers(4))]
            elif isinstance(v, bytes):
                parent[key] = [v[:-1], v + v[:1], v.decode("latin-1"), b"\x02" * len(v)][int(rng.integers(4))]
        elif isinstance(parent, list) and parent:
            del parent[key]
    return obj


# --------------------------------------------------------------------------------------------------
# Targets
# --------------------------------------------------------------------------------------------------
@dataclass
class Outcome:
    cases: int = 0
    crashes: int = 0
    seconds: float = 0.0
    slowest_s: float = 0.0
    accepted: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)

    def note(self, reason: str) -> None:
        self.reasons[reason] = self.reasons.get(reason, 0) + 1


class Fuzzer:
    """The generators (seeded) and every target's property."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.messages = valid_messages(np.random.default_rng(seed + 1))
        self.seeds = [encode(m) for m in self.messages]
        self.wires = [msgpack.unpackb(s, raw=False) for s in self.seeds]
        self.by_kind = {cls: [encode(m) for m in self.messages if isinstance(m, cls)] for cls in KINDS.values()}
        self.configs = valid_configs()
        self.config_texts = [p.read_text() for p in CONFIGS]
        self.tmp = Path(tempfile.mkdtemp(prefix="arl-fuzz-"))
        self.gate_state: list[Any] = [PhaseGate(DropCounter()), -1]
        self.seq_seen = SeqSeen()
        self.seq_counted: dict[tuple[str, int, bytes], int] = {}

    # --- inputs ---------------------------------------------------------------------------------
    def message_bytes(self, pool: list[bytes] | None = None) -> bytes:
        rng = self.rng
        pool = pool or self.seeds
        i = int(rng.integers(len(pool)))
        r = rng.random()
        if r < 0.1:
            return pool[i]  # valid as it is
        if r < 0.55:
            return mutate_bytes(pool[i], rng, self.seeds[int(rng.integers(len(self.seeds)))])
        wire = msgpack.unpackb(pool[i], raw=False)
        obj = mutate_structure(wire, rng, hostile)
        try:
            return msgpack.packb(obj, use_bin_type=True, use_single_float=bool(rng.random() < 0.3))
        except (OverflowError, ValueError, TypeError):  # an int beyond uint64, too deep for msgpack-python
            return mutate_bytes(pool[i], rng, pool[i])

    # --- message targets --------------------------------------------------------------------------
    def t_decode(self, out: Outcome) -> None:
        data = self.message_bytes()
        try:
            msg = decode(data, SHAPE)
        except DecodeError as exc:
            check(exc.reason in DROP_REASONS, f"undocumented reason {exc.reason!r}")
            out.note(exc.reason)
            return
        check(type(msg) in KINDS.values(), f"decoded a {type(msg).__name__}")
        again = decode(encode(msg), SHAPE)  # a valid message re-encodes (EncodeError would be a crash)
        check(type(again) is type(msg), "re-encoded message decodes to another kind")
        out.accepted += 1

    def t_decode_or_drop(self, kind: type[Message]) -> Callable[[Outcome], None]:
        def target(out: Outcome) -> None:
            pool = self.by_kind[kind] if self.rng.random() < 0.8 else self.seeds
            data = self.message_bytes(pool)
            drops = DropCounter()
            msg = decode_or_drop(data, SHAPE, kind, drops)  # type: ignore[type-var]
            if msg is None:
                snap = drops.snapshot()
                check(drops.total() == 1 and set(snap) <= set(DROP_REASONS), f"drop counted as {snap}")
                out.note(next(iter(snap)))
            else:
                check(isinstance(msg, kind) and drops.total() == 0, f"returned {type(msg).__name__}, drops {drops}")
                out.accepted += 1
        return target

    def t_guard_weights(self, out: Outcome) -> None:
        rng = self.rng
        pool = self.by_kind[Weights]
        i = int(rng.integers(len(pool)))
        if rng.random() < 0.5:  # values only: every tensor of a fitting shape, filled with hostile floats
            w = msgpack.unpackb(pool[i], raw=False)
            for t in w["tensors"].values():
                n = len(t["data"]) // 4
                kind = int(rng.integers(4))
                if kind == 0:
                    values = rng.standard_normal(n) * float(rng.choice([1.0, 1e3, 1e10, 1e19, 1e30, 3e38]))
                elif kind == 1:
                    values = rng.choice(np.array([3.4e38, -3.4e38, 1e-45, 0.0, 1e20, -1e20]), n)
                elif kind == 2:
                    values = np.full(n, float(rng.choice([3.4e38, -3.4e38, 1e19, 1e-38])))
                else:
                    values = rng.uniform(-1, 1, n)
                t["data"] = np.clip(values, -3.4e38, 3.4e38).astype("<f4").tobytes()
            data = msgpack.packb(w, use_bin_type=True)
        else:
            data = self.message_bytes(pool)
        drops = DropCounter()
        msg = decode_or_drop(data, SHAPE, Weights, drops)
        if msg is None:
            out.note(next(iter(drops.snapshot())))
            return
        fits = weights_fit(msg, NETS)
        check(isinstance(fits, bool), "weights_fit answered no bool")
        if not fits:
            out.note("wrong_shape")
            return
        out.accepted += 1
        arrays = {k: np.array(v) for k, v in msg.tensors.items()}
        obs = np.clip(rng.standard_normal((4, OBS)) * float(rng.choice([1.0, 100.0, 1e6, 1e30])), -3e38, 3e38)
        obs = obs.astype(np.float32)
        if msg.net == "policy":
            policy = NumpyPolicy(arrays, seed=0)
            for deterministic in (True, False):
                action = policy.act(obs, deterministic=deterministic)
                check(action.shape == (4, ACT) and bool(np.isfinite(action).all())
                      and bool((np.abs(action) <= 1).all()), f"policy acted {action.tolist()}")
        else:
            v = NumpyValue(arrays)(obs)
            check(v.shape == (4,), f"value of shape {v.shape}")

    def t_guard_phase(self, out: Outcome) -> None:
        rng = self.rng
        gate, last = self.gate_state
        if rng.random() < 0.01:  # a fresh gate now and then (a process that restarts)
            gate, last = PhaseGate(DropCounter()), -1
        pool = self.by_kind[PhaseAnnouncement]
        w = msgpack.unpackb(pool[int(rng.integers(len(pool)))], raw=False)
        w["seq"] = int(max(0, last + int(rng.choice([-3, 0, 1, 1, 1, 2, 50, 9_999, 10_001, 2**40]))))
        w["phase"] = str(rng.choice(["adversary", "protagonist", "evaluation", "done"], p=[0.3, 0.3, 0.2, 0.2]))
        data = (msgpack.packb(w, use_bin_type=True) if rng.random() < 0.7 else self.message_bytes(pool))
        drops = DropCounter()
        msg = decode_or_drop(data, SHAPE, PhaseAnnouncement, drops)
        if msg is None:
            out.note(next(iter(drops.snapshot())))
            self.gate_state = [gate, last]
            return
        out.accepted += 1
        trusted = bool(rng.random() < 0.2)
        before = gate.current
        applied = gate.offer(msg, trusted)
        if applied is not None:
            check(before is None or applied.seq > before.seq, "applied an older seq")
            check(trusted or applied.phase != "done", "applied an untrusted done")
        if gate.pending() and rng.random() < 0.3:  # the coordinator answers (or not)
            replies = [msg] if rng.random() < 0.5 else []
            gate.resolve(replies)
        cur = gate.current
        seq = -1 if cur is None else cur.seq
        check(seq >= last or last == -1 or cur is None, f"seq went back {last} -> {seq}")
        self.gate_state = [gate, max(last, seq)]

    def t_guard_transitions(self, out: Outcome) -> None:
        rng = self.rng
        pool = self.by_kind[TransitionBatch]
        w = msgpack.unpackb(pool[int(rng.integers(len(pool)))], raw=False)
        w["seq"] = int(rng.integers(0, 50))
        w["actor_id"] = str(rng.choice(["actor-0", "actor-1", "x"]))
        data = msgpack.packb(w, use_bin_type=True) if rng.random() < 0.6 else self.message_bytes(pool)
        drops = DropCounter()
        msg = decode_or_drop(data, SHAPE, TransitionBatch, drops)
        if msg is None:
            out.note(next(iter(drops.snapshot())))
            return
        out.accepted += 1
        first = self.seq_seen.first_time(msg.actor_id, msg.seq, data)
        key = (msg.actor_id, msg.seq, data)  # a replay is the same bytes again (services/guard.py)
        count = self.seq_counted.get(key, 0) + (1 if first else 0)
        check(count == 1, f"batch {key} ingested {count} times")
        self.seq_counted[key] = count
        out.note("first" if first else "duplicate")

    # --- config targets ---------------------------------------------------------------------------
    def config_value(self, rng: np.random.Generator) -> Any:
        k = int(rng.integers(6))
        if k == 0:  # a shared-reference bomb: small in memory, huge when walked or printed
            leaf: Any = [1]
            for _ in range(int(rng.integers(3, 9))):
                leaf = [leaf] * 9
            return leaf
        if k == 1:  # deep nesting
            v: Any = 1
            for _ in range(int(rng.choice([5, 50, 500]))):
                v = [v] if rng.random() < 0.5 else {"k": v}
            return v
        if k == 2:
            return [10**400, -(10**400), 2**63, 2**64, -(2**63) - 1][int(rng.integers(5))]
        if k == 3:
            return str(rng.choice(["a" * 5000, "\x00", "cuda:x", "arl/Nope-v0", "tcp/", "../../etc", "~", "/tmp"]))
        v = hostile(rng)
        return v.decode("latin-1") if isinstance(v, bytes) and rng.random() < 0.5 else v

    def check_config_error(self, exc: ConfigError) -> None:
        check(bool(exc.errors), "ConfigError without a line")
        for line in exc.errors:
            check(isinstance(line, str) and "\n" not in line and len(line) <= MAX_ERROR_LINE
                  and ERROR_LINE.fullmatch(line) is not None, f"config error line {line[:300]!r}")

    def t_config_parse(self, out: Outcome) -> None:
        rng = self.rng
        base = self.configs[int(rng.integers(len(self.configs)))]
        data = mutate_structure(base, rng, self.config_value, rounds=2) if rng.random() < 0.95 else base
        try:
            cfg = parse(ServiceRunConfig, data)
        except ConfigError as exc:
            self.check_config_error(exc)
            out.note("config_error")
            return
        check(isinstance(cfg, ServiceRunConfig), "parsed no config")
        self.check_valid_config(cfg)
        out.accepted += 1

    def check_valid_config(self, cfg: ServiceRunConfig) -> None:
        """What a parsed config promises its users: finite numbers, ints within int64."""
        def walk(obj: Any, key: str) -> None:
            if isinstance(obj, float):
                check(math.isfinite(obj), f"{key}: non-finite {obj} accepted")
            elif isinstance(obj, int) and not isinstance(obj, bool):
                check(-(2**63) <= obj < 2**63, f"{key}: {obj} beyond int64 accepted")
            elif isinstance(obj, dict):
                for k, v in obj.items():
                    if key not in ("env.kwargs", "service.zenoh.overrides"):  # free-form: the env checks its own
                        walk(v, f"{key}.{k}")
            elif isinstance(obj, list):
                for i, v in enumerate(obj):
                    walk(v, f"{key}[{i}]")
        d = to_dict(cfg)
        for name, section in d.items():
            walk(section, name)

    def yaml_text(self, rng: np.random.Generator) -> str:
        r = rng.random()
        if r < 0.4:
            base = self.configs[int(rng.integers(len(self.configs)))]
            obj = mutate_structure(base, rng, self.config_value, rounds=2)
            try:
                text = yaml.safe_dump(obj, sort_keys=False)
            except (yaml.YAMLError, RecursionError, ValueError, TypeError):
                text = self.config_texts[0]
        else:
            text = self.config_texts[int(rng.integers(len(self.config_texts)))]
        if r >= 0.3:  # corrupt the text
            b = list(text)
            for _ in range(int(rng.integers(1, 4))):
                i = int(rng.integers(0, len(b) + 1))
                op = int(rng.integers(6))
                if op == 0 and b:
                    del b[i:i + int(rng.integers(1, 20))]
                elif op == 1:
                    b[i:i] = list(str(rng.choice(["&a ", "*a", "*b ", "!!python/object:os.system ", "!!binary ",
                                                  "\t", ": ", "- ", "{", "}", "[", "]", "'", '"', "%YAML 1.1\n",
                                                  "--- ", "...", "? ", "|", ">", "<<: *a", "!!float ", "\x00",
                                                  "\ufeff", "\x85", ".nan", ".inf", "1e400", "0x", "2001-01-01"])))
                elif op == 2:
                    b[i:i] = list("[" * int(rng.choice([10, 200, 2000])))
                elif op == 3:
                    b[i:i] = list("a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n")
                elif op == 4 and b:
                    j = int(rng.integers(0, len(b)))
                    b[i:i] = b[j:j + int(rng.integers(1, 40))]
                else:
                    b[i:i] = [chr(int(c)) for c in rng.integers(0, 256, int(rng.integers(1, 8)))]
            text = "".join(b)
        return text

    def overrides(self, rng: np.random.Generator) -> list[str]:
        keys = ["seed", "arl.iterations", "arl.adversary_horizon", "protagonist.lr", "protagonist.hidden",
                "service.actors", "service.zenoh.connect", "service.router_port", "service.credentials",
                "service.linger_s", "env.kwargs.horizon", "eval.every_iterations", "nope", "arl.nope.deeper",
                "seed.x", "", ".", "service..actors", "service.zenoh.overrides.a/b", "arl.adversary"]
        values = ["1", "-1", "0", "1e400", ".nan", ".inf", "[", "]", "{a: 1}", "[1, 2]", "null", "true", "x" * 3000,
                  "'", "&a [1]", "*a", "!!python/object:os.system", "0x10", "2001-01-01", "[" * 300 + "]" * 300,
                  "[" * 3000, "10" + "0" * 400, "tcp/127.0.0.1:1", "\x00", "a: b: c", "- - -", "\t"]
        out = []
        for _ in range(int(rng.integers(0, 4))):
            key = keys[int(rng.integers(len(keys)))]
            value = values[int(rng.integers(len(values)))]
            sep = "=" if rng.random() < 0.95 else ""
            out.append(f"{key}{sep}{value}")
        return out

    def t_config_load(self, out: Outcome) -> None:
        rng = self.rng
        path = self.tmp / "config.yaml"
        if rng.random() < 0.03:
            path.write_bytes(rng.integers(0, 256, 64).astype(np.uint8).tobytes())  # not text at all
        else:
            path.write_text(self.yaml_text(rng), errors="surrogatepass")
        target: Path = path if rng.random() < 0.98 else self.tmp  # a folder instead of a file
        try:
            cfg = load_service_config(target, self.overrides(rng))
        except ConfigError as exc:
            self.check_config_error(exc)
            out.note("config_error")
            return
        check(isinstance(cfg, ServiceRunConfig), "loaded no config")
        self.check_valid_config(cfg)
        out.accepted += 1

    def targets(self) -> dict[str, tuple[Callable[[Outcome], None], float]]:
        """name -> (target, its share of the cases)."""
        out: dict[str, tuple[Callable[[Outcome], None], float]] = {"decode": (self.t_decode, 0.35)}
        for cls in KINDS.values():
            out[f"decode_or_drop/{cls.KIND}"] = (self.t_decode_or_drop(cls), 0.05)
        out["guard/weights"] = (self.t_guard_weights, 0.08)
        out["guard/phase"] = (self.t_guard_phase, 0.08)
        out["guard/transitions"] = (self.t_guard_transitions, 0.08)
        out["config/parse"] = (self.t_config_parse, 0.08)
        out["config/load"] = (self.t_config_load, 0.03)
        return out


def _on_alarm(signum: int, frame: Any) -> None:
    raise HangError(f"a case ran longer than {HANG_S} s")


def run(cases: int, seed: int = 0, only: str | None = None, show: Callable[[str], None] = print,
        max_examples: int = 3) -> dict[str, Outcome]:
    """Run ``cases`` cases in all, shared among the targets (or all in target ``only``); the outcomes."""
    fuzzer = Fuzzer(seed)
    targets = fuzzer.targets()
    if only is not None:
        targets = {only: (targets[only][0], 1.0)}
    total_share = sum(share for _, share in targets.values())
    results: dict[str, Outcome] = {}
    use_alarm = hasattr(signal, "setitimer") and signal.getsignal(signal.SIGALRM) in (signal.SIG_DFL, None)
    previous = signal.signal(signal.SIGALRM, _on_alarm) if use_alarm else None
    try:
        for name, (target, share) in targets.items():
            n = max(1, round(cases * share / total_share))
            out = results[name] = Outcome()
            t_start = time.perf_counter()
            for _ in range(n):
                t0 = time.perf_counter()
                if use_alarm:
                    signal.setitimer(signal.ITIMER_REAL, HANG_S)
                try:
                    target(out)
                except Exception as exc:  # the property: nothing else escapes (HangError included)
                    out.crashes += 1
                    if len(out.examples) < max_examples:
                        tb = traceback.extract_tb(exc.__traceback__)
                        where = f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else "?"
                        out.examples.append(f"{type(exc).__name__} at {where}: {str(exc)[:300]}")
                finally:
                    if use_alarm:
                        signal.setitimer(signal.ITIMER_REAL, 0)
                dt = time.perf_counter() - t0
                out.slowest_s = max(out.slowest_s, dt)
                out.cases += 1
            out.seconds = time.perf_counter() - t_start
            show(f"{name:<28} {out.cases:>9,} cases {out.crashes:>4} crashes {out.seconds:7.1f} s "
                 f"(slowest case {out.slowest_s * 1e3:6.1f} ms)  accepted {out.accepted:,}  "
                 f"{_top(out.reasons)}")
            for example in out.examples:
                show(f"    crash: {example}")
    finally:
        if use_alarm:
            signal.signal(signal.SIGALRM, previous)
    return results


def _top(reasons: dict[str, int], n: int = 5) -> str:
    items = sorted(reasons.items(), key=lambda kv: -kv[1])[:n]
    return ", ".join(f"{k} {v:,}" for k, v in items)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help=f"{QUICK_CASES:,} cases instead of {FULL_CASES:,}")
    p.add_argument("--cases", type=int, default=None, help="cases in all (overrides --quick)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", default=None, help="one target, e.g. decode or config/load")
    args = p.parse_args(argv)
    cases = args.cases or (QUICK_CASES if args.quick else FULL_CASES)
    print(f"fuzz: {cases:,} cases, seed {args.seed}, mutation-based generator; python {platform.python_version()}, "
          f"{platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    t0 = time.perf_counter()
    results = run(cases, args.seed, args.only)
    total = sum(o.cases for o in results.values())
    crashes = sum(o.crashes for o in results.values())
    print(f"fuzz: {total:,} cases, {crashes} crashes, {time.perf_counter() - t0:.1f} s")
    return 1 if crashes else 0


if __name__ == "__main__":
    sys.exit(main())
