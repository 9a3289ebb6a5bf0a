"""Speed and agreement of the codec against a baseline revision's (not a test): ``python bench/codec.py``.

The baseline is the codec as it was before the message declarations (``common/messages.py`` and
``common/robot_protocol.py`` of ``--baseline REV``, default :data:`BASELINE`: the last revision with the
hand-written codec), loaded from git into modules of their own beside today's, so both run in this one
process on the same bytes.

1. **speed**: for each message kind, encode (message -> bytes) and decode (bytes -> message) of a typical
   message, in CPU time, best of ``--repeats`` rounds alternating baseline and today's; a ratio < 1 is
   faster today.
2. **agreement** (``--agree N``, 0 to skip): N cases of ``bench/fuzz.py``'s generator (valid messages,
   byte-level and structural damage, up to three faults a case) and of the robot protocol's messages
   damaged the same way, decoded by both: the same drop reason, or equal messages; and every valid
   message encodes to the same bytes. A disagreement is printed with its bytes and counted.

3. **msgspec** (``--msgspec``: ``bench/codec_msgspec.py``, which needs msgspec, no dependency of the project): the
   alternative the declarations were measured against. Structs for four kinds with the constraints
   msgspec can express, decoding today's bytes straight (``direct``: without this protocol's limits on
   string, array and map lengths and on the total item count, which msgspec does not have) and through the
   bounded reader first (``bounded``: ``common.codec.unpack``, then ``msgspec.convert``); either checks
   less than the codec (names, NaN in scalars, the provenance and explicit-start rules): a lower bound.

The last line is ``codec: decode X.XXx, encode Y.YYx of the baseline (geometric mean), N disagreements``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import common.messages as today  # noqa: E402
import common.robot_protocol as today_robot  # noqa: E402

BASELINE = "138e676"
"""The last revision of the hand-written codec (dataclass, ``_decode_X``, ``_norm_X``, ``_check_X``)."""
RUN = "bench"
OBS, ACT = 7, 7


def load_baseline(rev: str) -> tuple[types.ModuleType, types.ModuleType]:
    """``common/messages.py`` and ``common/robot_protocol.py`` of ``rev`` as modules of their own."""
    mods = []
    for path, name in (("common/messages.py", "baseline_messages"), ("common/robot_protocol.py", "baseline_robot")):
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"], check=True, capture_output=True,
                             text=True).stdout
        src = src.replace("from common.messages import", "from baseline_messages import")
        mod = types.ModuleType(name)
        mod.__file__ = f"<{rev}:{path}>"
        sys.modules[name] = mod  # dataclasses look their module up while the classes are made
        exec(compile(src, mod.__file__, "exec"), mod.__dict__)
        mods.append(mod)
    return mods[0], mods[1]


# --------------------------------------------------------------------------------------------------
# Typical messages, made by either implementation
# --------------------------------------------------------------------------------------------------
def run_messages(m: types.ModuleType) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    n = 64
    tensors = {}
    for i, (a, b) in enumerate(((OBS, 256), (256, 256), (256, 2 * ACT))):
        tensors[f"net.{i}.weight"] = rng.standard_normal((b, a)).astype(np.float32)
        tensors[f"net.{i}.bias"] = rng.standard_normal(b).astype(np.float32)
    return {
        "transitions": m.TransitionBatch(
            run_id=RUN, role="protagonist", actor_id="actor-0", seq=7, iteration=1, phase="protagonist",
            episode_ids=np.arange(n) // 16, policy_versions=np.full(n, 3),
            obs=rng.standard_normal((n, OBS)).astype(np.float32),
            actions=rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
            rewards=rng.standard_normal(n).astype(np.float32),
            next_obs=rng.standard_normal((n, OBS)).astype(np.float32),
            terminated=np.zeros(n, bool), truncated=np.arange(n) % 16 == 15),
        "episode": m.EpisodeReport(
            run_id=RUN, actor_id="actor-0", episode_id=2**61 + 12, iteration=1, phase="protagonist", is_eval=False,
            start="train", start_index=-1, protagonist_return=-4.25, adversary_return=-1.5, success=True,
            terminated=True, adversary_steps=10, protagonist_steps=37, adversary_version=4, protagonist_version=5,
            actor_steps=4711, handover=tuple(rng.standard_normal(OBS).tolist())),
        "phase": m.PhaseAnnouncement(
            run_id=RUN, seq=42, iteration=1, iterations=10, phase="adversary", quota=100, counted=17,
            adversary_version=4, protagonist_version=5, value_version=5,
            credits={f"actor-{i}": 5000 + i for i in range(8)}, tickets={f"actor-{i}": 3 for i in range(8)},
            eval_round=2, eval_version=5, eval_starts=None),
        "weights": m.Weights(run_id=RUN, role="protagonist", net="policy", version=5, tensors=tensors,
                             meta={"activation": "relu", "action_scale": 1.0, "layers": 3, "squash": True}),
        "status": m.Status(
            run_id=RUN, service="learner_protagonist", process_id="lp-1", time=1.7e9,
            counters={"updates": 1200, "ingested": 9000, "updates_per_s": 85.5, "queue": 3},
            dropped={"bad_shape": 2, "stale": 1},
            info={"phase": "adversary", "buffer": {"size": 9000, "capacity": 10**6}, "hosts": ["a", "b"], "x": None}),
        "tickets": m.Tickets(run_id=RUN, actor_id="actor-0", secret="", iteration=1, phase="protagonist",
                             ids=tuple(range(2**40, 2**40 + 16))),
    }


def robot_messages(m: types.ModuleType) -> dict[str, Any]:
    q = (0.1, -0.2, 0.3, -1.2, 0.0, 0.9, 0.05)
    return {
        "joint_state": m.JointState(robot_id="iiwa-1", seq=3, time=1.7e9, positions=q, velocities=(0.0,) * 7,
                                    command_seq=2, state="moving"),
        "joint_command": m.JointCommand(robot_id="iiwa-1", seq=1_700_000_000_000_000, time=1.7e9, deadline=1.7e9 + 0.04,
                                        positions=q),
        "driver_status": m.DriverStatus(robot_id="iiwa-1", seq=9, time=1.7e9, state="ready", reason="watchdog",
                                        operator_prompt="", reset_seq=4,
                                        counters={"applied": 120, "holds": 1, "period_p99_ms": 20.4}),
        "reset_request": m.ResetRequest(robot_id="iiwa-1", seq=5, time=1.7e9, positions=q, label="train/2",
                                        operator_prompt="entangle the S at start train/2, then confirm"),
        "reset_confirm": m.ResetConfirm(robot_id="iiwa-1", reset_seq=5, time=1.7e9, operator="op"),
        "estop": m.EStop(source="operator", time=1.7e9, engaged=True, reason="button"),
    }


# --------------------------------------------------------------------------------------------------
# Speed
# --------------------------------------------------------------------------------------------------
def per_call_s(fn: Callable[[], Any], budget_s: float = 0.02) -> float:
    """CPU seconds of this process a call of ``fn``, over a loop of about ``budget_s`` (CPU time, not wall
    time: on a shared machine the wall clock also counts the time other processes ran)."""
    n = 1
    while True:
        t0 = time.process_time()
        for _ in range(n):
            fn()
        dt = time.process_time() - t0
        if dt >= budget_s or n >= 1 << 20:
            return dt / n
        n *= 2 if dt < budget_s / 4 else 1 + math.ceil(budget_s / max(dt, 1e-9))


def speed(base: types.ModuleType, base_robot: types.ModuleType, repeats: int) -> tuple[list[float], list[float]]:
    shape_b = base.RunShape(RUN, OBS, ACT)
    shape_t = today.RunShape(RUN, OBS, ACT)
    cases: list[tuple[str, Callable[[], Any], Callable[[], Any], Callable[[], Any], Callable[[], Any]]] = []
    mb, mt = run_messages(base), run_messages(today)
    for kind in mt:
        db, dt = base.encode(mb[kind]), today.encode(mt[kind])
        assert db == dt, f"{kind}: the encodings differ"
        cases.append((kind, lambda m=mb[kind]: base.encode(m), lambda m=mt[kind]: today.encode(m),
                      lambda d=db: base.decode(d, shape_b), lambda d=dt: today.decode(d, shape_t)))
    rb, rt = robot_messages(base_robot), robot_messages(today_robot)
    for kind in rt:
        db, dt = base_robot.encode_robot(rb[kind]), today_robot.encode_robot(rt[kind])
        assert db == dt, f"{kind}: the encodings differ"
        cls_b, cls_t = type(rb[kind]), type(rt[kind])
        cases.append((kind, lambda m=rb[kind]: base_robot.encode_robot(m),
                      lambda m=rt[kind]: today_robot.encode_robot(m),
                      lambda d=db, c=cls_b: base_robot.decode_robot(d, c),
                      lambda d=dt, c=cls_t: today_robot.decode_robot(d, c)))
    print(f"{'kind':<15} {'bytes':>8} | {'encode us: base':>15} {'today':>8} {'ratio':>6} | "
          f"{'decode us: base':>15} {'today':>8} {'ratio':>6}")
    enc_ratios, dec_ratios = [], []
    for kind, enc_b, enc_t, dec_b, dec_t in cases:
        best = [math.inf] * 4
        for _ in range(repeats):  # alternate, so both see the same machine load
            for i, fn in enumerate((enc_b, enc_t, dec_b, dec_t)):
                best[i] = min(best[i], per_call_s(fn))
        enc_ratios.append(best[1] / best[0])
        dec_ratios.append(best[3] / best[2])
        size = len(enc_t())
        print(f"{kind:<15} {size:>8} | {best[0] * 1e6:>15.2f} {best[1] * 1e6:>8.2f} {enc_ratios[-1]:>6.2f} | "
              f"{best[2] * 1e6:>15.2f} {best[3] * 1e6:>8.2f} {dec_ratios[-1]:>6.2f}")
    return enc_ratios, dec_ratios


# --------------------------------------------------------------------------------------------------
# Agreement
# --------------------------------------------------------------------------------------------------
def _outcome(fn: Callable[[], Any]) -> tuple[str, Any]:
    try:
        return "ok", fn()
    except Exception as exc:  # a reason, or a crash (which the comparison shows)
        reason = getattr(exc, "reason", None)
        return ("drop", reason) if reason is not None else ("crash", type(exc).__name__)


def _same_message(a: Any, b: Any) -> bool:
    if type(a).__name__ != type(b).__name__:
        return False
    for name in (f.name for f in dataclasses.fields(a)):
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.dtype == y.dtype
                    and x.shape == y.shape and x.tobytes() == y.tobytes()):
                return False
        elif isinstance(x, dict) and x and isinstance(next(iter(x.values())), np.ndarray):
            if x.keys() != y.keys() or any(x[k].tobytes() != y[k].tobytes() or x[k].shape != y[k].shape for k in x):
                return False
        elif x != y or type(x) is not type(y):
            return False
    return True


def agree(base: types.ModuleType, base_robot: types.ModuleType, cases: int, seed: int) -> int:
    from fuzz import Fuzzer, mutate_bytes, mutate_structure

    fuzzer = Fuzzer(seed)
    rng = fuzzer.rng
    shape_b, shape_t = base.RunShape("fuzz", 3, 2), today.RunShape("fuzz", 3, 2)
    robot_seeds = [today_robot.encode_robot(m) for m in robot_messages(today_robot).values()]
    robot_pairs = [(getattr(base_robot, type(m).__name__), type(m)) for m in robot_messages(today_robot).values()]
    bad = 0
    outcomes: dict[str, int] = {}

    def report(what: str, data: bytes, ob: Any, ot: Any) -> None:
        nonlocal bad
        bad += 1
        if bad <= 10:
            print(f"DISAGREE {what}: baseline {ob if ob[0] != 'ok' else 'ok'}, today {ot if ot[0] != 'ok' else 'ok'}"
                  f"; bytes {data[:300]!r}")

    for i in range(cases):
        if i % 4 != 3:  # the run protocol
            data = fuzzer.message_bytes()
            ob = _outcome(lambda d=data: base.decode(d, shape_b))  # type: ignore[misc]
            ot = _outcome(lambda d=data: today.decode(d, shape_t))  # type: ignore[misc]
            key = ot[1] if ot[0] == "drop" else ot[0]
            outcomes[key] = outcomes.get(key, 0) + 1
            if ob[0] != ot[0] or (ob[0] == "drop" and ob[1] != ot[1]):
                report("decode", data, ob, ot)
            elif ob[0] == "ok":
                if not _same_message(ob[1], ot[1]):
                    report("decoded message", data, ob, ot)
                elif base.encode(ob[1]) != today.encode(ot[1]):
                    report("re-encoding", data, ob, ot)
        else:  # the robot protocol: bytes and structure damaged as bench/fuzz.py does
            j = int(rng.integers(len(robot_seeds)))
            seed_bytes = robot_seeds[j]
            if rng.random() < 0.4:
                data = mutate_bytes(seed_bytes, rng, robot_seeds[int(rng.integers(len(robot_seeds)))])
            else:
                obj = mutate_structure(msgpack.unpackb(seed_bytes, raw=False), rng, _robot_hostile)
                try:
                    data = msgpack.packb(obj, use_bin_type=True)
                except (OverflowError, ValueError, TypeError):
                    data = seed_bytes
            cls_b, cls_t = robot_pairs[j] if rng.random() < 0.9 else robot_pairs[(j + 1) % len(robot_pairs)]
            ob = _outcome(lambda d=data, k=cls_b: base_robot.decode_robot(d, k))  # type: ignore[misc]
            ot = _outcome(lambda d=data, k=cls_t: today_robot.decode_robot(d, k))  # type: ignore[misc]
            key = "robot/" + (ot[1] if ot[0] == "drop" else ot[0])
            outcomes[key] = outcomes.get(key, 0) + 1
            if ob[0] != ot[0] or (ob[0] == "drop" and ob[1] != ot[1]):
                report("robot decode", data, ob, ot)
            elif ob[0] == "ok" and (not _same_message(ob[1], ot[1])
                                    or base_robot.encode_robot(ob[1]) != today_robot.encode_robot(ot[1])):
                report("robot message", data, ob, ot)
    enc_bad, enc_outcomes = agree_encode(base, fuzzer, cases // 4)
    bad += enc_bad
    print(f"encode agreement: {cases // 4} cases, {enc_bad} disagreements; outcomes {enc_outcomes}")
    top = sorted(outcomes.items(), key=lambda kv: -kv[1])[:12]
    print(f"agreement: {cases} cases, {bad} disagreements; outcomes {dict(top)}")
    return bad


def agree_encode(base: types.ModuleType, fuzzer: Any, cases: int) -> tuple[int, dict[str, int]]:
    """Valid messages with one field (``faults``: two) replaced by a hostile value, encoded by both."""
    from fuzz import hostile

    rng = fuzzer.rng
    bad = 0
    outcomes: dict[str, int] = {}
    for i in range(cases):
        msg = fuzzer.messages[int(rng.integers(len(fuzzer.messages)))]
        values = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
        for name in rng.choice(list(values), size=1 if i % 2 else 2, replace=False):
            r = rng.random()
            old = values[name]
            if r < 0.5:
                values[name] = hostile(rng)
            elif isinstance(old, np.ndarray):
                values[name] = [old.astype(np.float64), old[:-1], old.reshape(-1), old.astype(np.int8), old * 2][
                    int(rng.integers(5))]
            elif isinstance(old, (int, float)) and not isinstance(old, bool):
                values[name] = [np.int64(old) if isinstance(old, int) else np.float32(old), -old - 1, math.nan,
                                True, str(old)][int(rng.integers(5))]
            else:
                values[name] = hostile(rng)
        cls_b, cls_t = getattr(base, type(msg).__name__), type(msg)
        ob = _outcome(lambda v=values, k=cls_b: base.encode(k(**v)))  # type: ignore[misc]
        ot = _outcome(lambda v=values, k=cls_t: today.encode(k(**v)))  # type: ignore[misc]
        key = ot[1] if ot[0] == "drop" else ot[0]
        outcomes[key] = outcomes.get(key, 0) + 1
        if ob[0] != ot[0] or ob[1] != ot[1]:
            bad += 1
            if bad <= 10:
                print(f"DISAGREE encode {type(msg).__name__}: baseline {ob}, today {ot}; "
                      f"fields {[k for k in values if values[k] is not getattr(msg, k)]}")
    return bad, dict(sorted(outcomes.items(), key=lambda kv: -kv[1])[:8])


def _robot_hostile(rng: np.random.Generator) -> Any:
    from fuzz import hostile

    r = rng.random()
    if r < 0.3:  # near the robot protocol's own edges
        return [[], [0.0] * 33, [0.1] * 6, [math.nan] * 7, [True] * 7, -1, -2, 2**63, -0.5, "x" * 257,
                "estop", "ready", {"k" * 65: 1}, {"": 1}, {"a": math.inf}, {"a": "1"}][int(rng.integers(16))]
    return hostile(rng)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default=BASELINE, help="the git revision to compare against")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--agree", type=int, default=20000, help="differential cases (0: none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--msgspec", action="store_true", help="also time msgspec's best case (needs msgspec)")
    args = ap.parse_args(argv)
    try:
        base, base_robot = load_baseline(args.baseline)
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"codec: cannot read the baseline {args.baseline} from git (a shallow clone?): {exc}", file=sys.stderr)
        return 2
    enc, dec = speed(base, base_robot, args.repeats)
    if args.msgspec:
        from codec_msgspec import reference  # needs msgspec

        reference(args.repeats)
    bad = agree(base, base_robot, args.agree, args.seed) if args.agree else 0

    def gmean(xs: list[float]) -> float:
        return math.exp(sum(math.log(x) for x in xs) / len(xs))

    print(f"codec: decode {gmean(dec):.2f}x, encode {gmean(enc):.2f}x of the baseline (geometric mean), "
          f"{bad} disagreements")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
