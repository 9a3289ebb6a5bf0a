"""Hostile load against a running ``arl run`` (issue #10 item 5; not a test, ``tests/test_hostile.py`` runs it):
``python bench/hostile.py`` (10,000 messages of every class), ``--per-class N``, ``--only CLASS``.

It starts a real ``arl run`` of ``configs/smoke.yaml`` (secure, the default: credentials and access control
at the router; ``service.max_message_bytes`` lowered to 64 KiB so that an oversize message is cheap), waits
until it counts, then sends, class after class, ``N`` messages of every bad class on 127.0.0.1, each from
the principal whose leaked credentials would send it, through one publisher per class (``put`` with
``BLOCK``: Zenoh loses nothing in a burst). After each class it reads back every service's
``status.dropped`` (as ``arl status`` does, with the observer's credentials) until the named reason's
counter at each receiver has gone up by what was sent, and records by how much it went up. Then it waits
for the run to end and checks it: exit 0, exact counts per phase, no service restarted, no traceback.

The classes (:func:`attack_classes`) and the principals:

- with the ``actor`` credentials (what an actor's leak gives; the router lets them through to a service):
  transitions (to a learner) damaged as bytes and as structure by ``bench/fuzz.py``'s mutators (their
  reasons, mixed, told in advance by decoding each message here, as the receiver will), one class per
  decoder reason (truncated, oversize, huge length headers, too deep, not a map, a field missing or
  unknown, another schema version or kind, a message of another kind or run, values out of range, wrong
  dtypes, byte lengths or shapes, NaN/inf), a key that names another actor, an actor never admitted and
  replays of one batch; episode reports from an actor never admitted, impersonating ``actor-0`` (episode
  ids it never got as tickets), under another actor's key, with NaN; tickets queries for ``actor-0`` with
  guessed secrets or under another actor's key;
- with the ``actor`` credentials, on keys the router must refuse them: fake weights and value nets of a
  high version, a fake ``done``, a forged learner status. A witness session with a principal that may read
  the key (observer, or coordinator for weights) counts what gets through: it must be 0;
- with a learner's credentials (weights): another architecture, NaN, another role's weights on this key;
  with the coordinator's (phase): ``done`` and seq jumps that its own queryable does not confirm. The
  witness counts them through the router, every receiver drops them.

The generators of the damaged messages are ``bench/fuzz.py``'s (:func:`mutate_bytes`,
:func:`mutate_structure`, :func:`hostile`); the forged messages are built here (``tests/test_attacks.py``
uses the same builders). Every loop is bounded; every session is closed; processes are stopped by PID.
The last line is ``hostile_crashes: C``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import yaml
import zenoh

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.fuzz import hostile, mutate_bytes, mutate_structure  # noqa: E402
from common.keys import RunKeys  # noqa: E402
from common.messages import (  # noqa: E402
    DropCounter,
    EpisodeReport,
    PhaseAnnouncement,
    RunShape,
    Status,
    Tickets,
    TransitionBatch,
    Weights,
    decode_or_drop,
    encode,
)
from common.service_config import load_service_config  # noqa: E402
from common.zenoh_session import open_session  # noqa: E402
from services.guard import mlp_shapes  # noqa: E402
from services.launch import query_status  # noqa: E402

BLOCK = zenoh.CongestionControl.BLOCK
HUGE = 10**12
"""A version or seq above anything real: what a forger picks so that its message wins."""
SMOKE = ROOT / "configs" / "smoke.yaml"
PER_CLASS = 10_000
WINDOW = 500
"""Messages of a class in flight at once by default (0: a flood, see :func:`run_class`)."""
MAX_MESSAGE_BYTES = 65536
OBS, ACT = 2, 2  # the smoke maze
ACTORS = ("actor-0", "actor-1")
LEARNERS = ("learner_protagonist", "learner_adversary")
RUN_ARGS = ["service.actors=2", f"service.max_message_bytes={MAX_MESSAGE_BYTES}"]


# --------------------------------------------------------------------------------------------------
# Forged messages (well-formed: what a forger with credentials sends)
# --------------------------------------------------------------------------------------------------
def forged_weights(keys: RunKeys, role: str, version: int, obs_dim: int = OBS, act_dim: int = ACT,
                   hidden: tuple[int, ...] = (64, 64), net: str = "policy", value: float = 0.5) -> bytes:
    out = 2 * act_dim if net == "policy" else 1
    tensors = {name: np.full(shape, value, np.float32) for name, shape in mlp_shapes([obs_dim, *hidden, out]).items()}
    return encode(Weights(run_id=keys.run_id, role=role, net=net, version=version,  # type: ignore[arg-type]
                          tensors=tensors, meta={}))


def forged_done(keys: RunKeys, seq: int, phase: str = "done") -> bytes:
    return encode(PhaseAnnouncement(
        run_id=keys.run_id, seq=seq, iteration=119, iterations=120, phase=phase, quota=0, counted=0,  # type: ignore[arg-type]
        adversary_version=0, protagonist_version=0, value_version=0, credits=None, tickets=None,
        eval_round=0, eval_version=0, eval_starts=None))


def forged_report(keys: RunKeys, actor_id: str, episode_id: int, iteration: int, phase: str,
                  protagonist_return: float = 99.0) -> bytes:
    return encode(EpisodeReport(
        run_id=keys.run_id, actor_id=actor_id, episode_id=episode_id, iteration=iteration, phase=phase,  # type: ignore[arg-type]
        is_eval=False, start="train", start_index=-1, protagonist_return=protagonist_return, adversary_return=0.0,
        success=True, terminated=True, adversary_steps=1, protagonist_steps=1, adversary_version=0,
        protagonist_version=0, actor_steps=2))


def forged_batch(keys: RunKeys, actor_id: str, seq: int, n: int = 8, phase: str = "protagonist",
                 role: str = "protagonist", reward: float = 50.0, terminated: bool = True) -> bytes:
    """``n`` transitions of ``role`` under ``actor_id`` (a ``phase`` other than ``role``: it owes no update)."""
    return encode(TransitionBatch(
        run_id=keys.run_id, role=role, actor_id=actor_id, seq=seq, iteration=0, phase=phase,  # type: ignore[arg-type]
        episode_ids=np.zeros(n, np.int64), policy_versions=np.zeros(n, np.int64),
        obs=np.zeros((n, OBS), np.float32), actions=np.zeros((n, ACT), np.float32),
        rewards=np.full(n, reward, np.float32),
        next_obs=np.zeros((n, OBS), np.float32), terminated=np.full(n, terminated), truncated=np.zeros(n, bool)))


def forged_status(keys: RunKeys, service: str, process_id: str) -> bytes:
    return encode(Status(run_id=keys.run_id, service=service, process_id=process_id, time=time.time(),
                         counters={"updates": HUGE, "ingested": HUGE, "backlog": 0}, dropped={}, info={}))


# --------------------------------------------------------------------------------------------------
# Classes of bad messages
# --------------------------------------------------------------------------------------------------
@dataclass
class Attack:
    """One class: ``count`` messages made by ``make(i)`` sent by ``principal`` on ``key``.

    ``expect`` maps ``(process_id, reason)`` to how many of the class that receiver must drop under that
    reason (filled by :meth:`prepare`); ``denied`` classes must not get through the router at all (the
    witness on ``key`` counts what does)."""

    name: str
    principal: str
    key: str
    make: Callable[[int], bytes]
    receivers: tuple[str, ...] = ()
    reason: str | None = None  # the reason of every message (None: told per message by the oracle)
    kind: type = TransitionBatch  # what the receivers decode it as (for the oracle)
    query: bool = False  # a query (tickets), not a put
    denied: bool = False
    oracle: bool = False  # check every message here (mixed reasons); else the first ORACLE_SAMPLE
    first: bytes | None = None  # sent once before the class (ingested: the replays are of it)
    count: int = 0  # filled by prepare(), with expect
    expect: dict[tuple[str, str], int] = field(default_factory=dict)
    kept: list[bytes] | None = None  # an oracle class's messages (made once, the ones that do not decode)

    def payload(self, i: int) -> bytes:
        return self.kept[i] if self.kept is not None else self.make(i)

    def lane(self) -> str:
        """Classes of one lane are sent one after the other, lanes at the same time: no two classes at once
        share a receiver's reason (or a key the witness watches), so each counter rise is one class's."""
        if self.principal == "actor" and self.key.split("/")[-2] == "transitions":
            return self.key.split("/")[-3]  # a learner's own
        if self.key.endswith("/phase") or self.kind is Status:
            return "phase"
        return "coordinator"  # episodes, tickets, weights (its non_finite is shared: one after the other)


ORACLE_SAMPLE = 200
"""Messages of a fixed-reason class decoded here to check that it is what it says (a mixed class: all)."""
DECODER_REASONS: frozenset[str] = frozenset({
    "too_large", "too_deep", "not_msgpack", "bad_type", "missing_field", "unknown_field", "bad_version",
    "unknown_kind", "unexpected_kind", "wrong_run", "bad_value", "bad_dtype", "bad_length", "bad_shape",
    "non_finite"})


def _wire(data: bytes) -> dict[str, Any]:
    return msgpack.unpackb(data, raw=False)


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def attack_classes(keys: RunKeys, clock: tuple[int, str]) -> list[Attack]:
    """Every class; ``clock`` is the run's ``(iteration, phase)`` now (reports carry it)."""
    rng = np.random.default_rng(0)
    it, ph = clock
    lp, la = "learner_protagonist", "learner_adversary"
    tp, ta = keys.transitions("protagonist", "mallory"), keys.transitions("adversary", "mallory")
    good = forged_batch(keys, "mallory", 1, n=4)
    good_a = forged_batch(keys, "mallory", 1, n=4, role="adversary", phase="protagonist")
    wire, wire_a = _wire(good), _wire(good_a)
    report = forged_report(keys, "mallory", 1, it, ph)

    def with_(base: dict[str, Any], **changes: Any) -> Callable[[int], bytes]:
        def make(i: int) -> bytes:
            w = dict(base, seq=i + 2) if "seq" in base else dict(base)
            for k, v in changes.items():
                w[k] = v(i) if callable(v) else v
            return _pack(w)
        return make

    def fuzz_bytes(i: int) -> bytes:
        return mutate_bytes(good, rng, report)

    def fuzz_structure(i: int) -> bytes:
        try:
            return _pack(mutate_structure(wire_a, rng, hostile))
        except (OverflowError, ValueError, TypeError):  # an int beyond uint64, too deep for msgpack-python
            return mutate_bytes(good_a, rng, good_a)

    def array(dtype: str, shape: list[int], data: bytes) -> dict[str, Any]:
        return {"dtype": dtype, "shape": shape, "data": data}

    def nan_field(i: int) -> dict[str, Any]:
        w = dict(wire_a, seq=i + 2)
        name = ("obs", "actions", "rewards", "next_obs")[i % 4]
        values = np.zeros(4 * (1 if name == "rewards" else 2), "<f4")
        values[i % len(values)] = (np.nan, np.inf, -np.inf)[i % 3]
        w[name] = array("float32", [4] if name == "rewards" else [4, 2], values.tobytes())
        return _pack(w)

    def deep(i: int) -> bytes:
        return b"\x91" * (1100 + i % 900) + good  # past msgpack's own stack limit

    def huge_header(i: int) -> bytes:  # an array or a map that says it holds billions
        return bytes([(0xDD, 0xDF)[i % 2]]) + int(2**31 + i).to_bytes(4, "big") + b"\x01" * 16

    oversize_body = np.random.default_rng(1).integers(0, 256, MAX_MESSAGE_BYTES + 1024).astype(np.uint8).tobytes()

    def oversize(i: int) -> bytes:
        return struct.pack("<I", i) + oversize_body

    weights_lp = keys.weights("protagonist")
    right = forged_weights(keys, "protagonist", HUGE, hidden=(32, 32))
    right_w = _wire(right)

    def nan_weights(i: int) -> bytes:
        w = dict(right_w, version=HUGE + i)
        t = dict(w["tensors"])
        name = sorted(t)[i % len(t)]
        a = np.frombuffer(t[name]["data"], "<f4").copy()
        a[i % len(a)] = (np.nan, np.inf, -np.inf)[i % 3]
        t[name] = dict(t[name], data=a.tobytes())
        w["tensors"] = t
        return _pack(w)

    value_w = _wire(forged_weights(keys, "protagonist", HUGE, hidden=(32, 32), net="value"))
    other_arch = _wire(forged_weights(keys, "protagonist", HUGE, obs_dim=5, hidden=(32, 32)))
    other_role = _wire(forged_weights(keys, "adversary", HUGE, hidden=(32, 32)))
    done_w = _wire(forged_done(keys, HUGE))
    jump_w = _wire(forged_done(keys, HUGE, phase="adversary"))
    rep_w = _wire(report)
    status_w = _wire(forged_status(keys, "learner_protagonist", "forged"))
    ask = _wire(encode(Tickets(run_id=keys.run_id, actor_id="actor-0", secret="guess", iteration=0,
                               phase="adversary", ids=())))
    big = 2**61
    # one transition as actor-0 at seq 0 (a stream of its own, long before any real one): the first copy is
    # ingested, every other one is a replay
    replayed = forged_batch(keys, "actor-0", 0, n=1, phase="adversary")

    return [
        # --- transitions, with the actor credentials: the decoder's reasons ---------------------------
        Attack("fuzz_bytes", "actor", tp, fuzz_bytes, (lp,), oracle=True),
        Attack("fuzz_structure", "actor", ta, fuzz_structure, (la,), oracle=True),
        Attack("truncated", "actor", tp, lambda i: good[: (i % (len(good) - 1)) + 1], (lp,), "not_msgpack"),
        Attack("oversize", "actor", ta, oversize, (la,), "too_large"),
        Attack("huge_length_header", "actor", tp, huge_header, (lp,), "too_large"),
        Attack("too_deep", "actor", ta, deep, (la,), "too_deep"),
        Attack("not_a_map", "actor", tp, lambda i: _pack([1, 2, i]), (lp,), "bad_type"),
        Attack("missing_field", "actor", ta, with_({k: v for k, v in wire_a.items() if k != "obs"}), (la,),
               "missing_field"),
        Attack("unknown_field", "actor", tp, with_(wire, extra=lambda i: i), (lp,), "unknown_field"),
        Attack("bad_version", "actor", ta, with_(wire_a, schema=lambda i: (4, 99, 0, -1)[i % 4]), (la,),
               "bad_version"),
        Attack("unknown_kind", "actor", tp, with_(wire, kind=lambda i: f"kind{i % 7}"), (lp,), "unknown_kind"),
        Attack("unexpected_kind", "actor", ta, lambda i: _pack(dict(rep_w, episode_id=i)), (la,),
               "unexpected_kind"),
        Attack("wrong_run", "actor", tp, with_(wire, run_id=lambda i: f"other-{i % 100}"), (lp,), "wrong_run"),
        Attack("bad_value", "actor", ta, with_(wire_a, iteration=lambda i: -1 - i), (la,), "bad_value"),
        Attack("bad_dtype", "actor", tp, with_(wire, obs=array("float64", [4, 2], bytes(64))), (lp,), "bad_dtype"),
        Attack("bad_length", "actor", ta, with_(wire_a, rewards=lambda i: array("float32", [4], bytes(i % 16))),
               (la,), "bad_length"),
        Attack("bad_shape", "actor", tp, with_(wire, obs=array("float32", [4, 3], bytes(48)),
                                               next_obs=array("float32", [4, 3], bytes(48))), (lp,), "bad_shape"),
        Attack("nan", "actor", ta, nan_field, (la,), "non_finite"),
        # --- transitions the decoder takes, the learner refuses -------------------------------------
        Attack("other_actors_key", "actor", keys.transitions("protagonist", "actor-1"),
               with_(wire, actor_id="actor-0"), (lp,), "wrong_sender"),
        Attack("not_admitted", "actor", ta, with_(_wire(forged_batch(keys, "mallory", 0, n=1, role="adversary"))),
               (la,), "not_admitted"),
        # the first one (one transition, as actor-0, seq 0 of a stream of its own) is ingested; its copies not
        Attack("replay", "actor", keys.transitions("protagonist", "actor-0"), lambda i: replayed, (lp,),
               "duplicate", first=replayed),
        # --- episode reports and tickets, with the actor credentials ----------------------------------
        Attack("report_not_admitted", "actor", keys.episodes("mallory"), lambda i: _pack(dict(rep_w, episode_id=i)),
               ("coordinator",), "not_admitted", EpisodeReport),
        Attack("report_as_actor_0", "actor", keys.episodes("actor-0"),
               lambda i: _pack(dict(rep_w, actor_id="actor-0", episode_id=big + i)), ("coordinator",), "no_ticket",
               EpisodeReport),
        Attack("report_other_actors_key", "actor", keys.episodes("actor-1"),
               lambda i: _pack(dict(rep_w, actor_id="actor-0", episode_id=big + i)), ("coordinator",),
               "wrong_sender", EpisodeReport),
        Attack("report_nan", "actor", keys.episodes("mallory"),
               lambda i: _pack(dict(rep_w, episode_id=i, protagonist_return=(float("nan"), float("inf"))[i % 2])),
               ("coordinator",), "non_finite", EpisodeReport),
        Attack("tickets_guessed_secret", "actor", keys.tickets("actor-0"),
               lambda i: _pack(dict(ask, secret=f"guess{i}")), ("coordinator",), "wrong_secret", Tickets, query=True),
        Attack("tickets_other_actors_key", "actor", keys.tickets("actor-0"),
               lambda i: _pack(dict(ask, actor_id="actor-1", secret=f"guess{i}")), ("coordinator",), "wrong_sender",
               Tickets, query=True),
        # --- keys the actor credentials may not publish: the router refuses them ----------------------
        Attack("denied_weights", "actor", weights_lp, lambda i: _pack(dict(right_w, version=HUGE + i)), denied=True,
               kind=Weights),
        Attack("denied_value", "actor", keys.value("protagonist"),
               lambda i: _pack(dict(value_w, version=HUGE + i)), denied=True, kind=Weights),
        Attack("denied_done", "actor", keys.phase, lambda i: _pack(dict(done_w, seq=HUGE + i)), denied=True,
               kind=PhaseAnnouncement),
        Attack("denied_learner_status", "actor", keys.status("learner_protagonist", "forged"),
               lambda i: _pack(dict(status_w, time=float(i))), denied=True, kind=Status),
        # --- a learner's credentials (weights/protagonist): every receiver checks what it adopts ------
        Attack("weights_other_architecture", "learner_protagonist", weights_lp,
               lambda i: _pack(dict(other_arch, version=HUGE + i)), (*ACTORS, "coordinator"), "wrong_shape", Weights),
        Attack("weights_nan", "learner_protagonist", weights_lp, nan_weights, (*ACTORS, "coordinator"),
               "non_finite", Weights),
        Attack("weights_of_another_role", "learner_protagonist", weights_lp,
               lambda i: _pack(dict(other_role, version=HUGE + i)), (*ACTORS, "coordinator"), "wrong_key", Weights),
        # --- the coordinator's credentials (phase): believed only when its queryable confirms ---------
        Attack("phase_done", "coordinator", keys.phase, lambda i: _pack(dict(done_w, seq=HUGE + i)),
               (*ACTORS, *LEARNERS), "unconfirmed_done", PhaseAnnouncement),
        Attack("phase_seq_jump", "coordinator", keys.phase, lambda i: _pack(dict(jump_w, seq=HUGE + i)),
               (*ACTORS, *LEARNERS), "seq_jump", PhaseAnnouncement),
    ]


def prepare(attack: Attack, count: int, shape: RunShape) -> None:
    """What the class's receivers must count, told by decoding its messages here (the receivers' own
    decoder, with the run's limits): an oracle class keeps only messages that do not decode, with their
    reasons; a fixed-reason class is checked on its first :data:`ORACLE_SAMPLE` messages (and made again,
    the same, as it is sent)."""
    tries, made = 0, 0
    kept: list[bytes] = []
    reasons: dict[str, int] = {}
    while made < count:
        tries += 1
        if tries > 20 * count + 100:
            raise RuntimeError(f"{attack.name}: its generator made too few messages of the class")
        data = attack.make(tries - 1)
        if attack.oracle or made < ORACLE_SAMPLE:
            drops = DropCounter()
            msg = decode_or_drop(data, shape, attack.kind, drops)
            got = next(iter(drops.snapshot()), None)
            if attack.oracle:
                if got is None:
                    continue  # it decodes: not a message of this class (it would be ingested or counted)
                reasons[got] = reasons.get(got, 0) + 1
            elif attack.reason in DECODER_REASONS and got != attack.reason:
                raise RuntimeError(f"{attack.name}: message {made} is dropped as {got!r} here, not {attack.reason!r}")
            elif attack.reason not in DECODER_REASONS and msg is None:
                raise RuntimeError(f"{attack.name}: message {made} does not decode ({got!r})")
        made += 1
        if attack.oracle:
            kept.append(data)
        elif made >= ORACLE_SAMPLE:
            break
    attack.count = count
    attack.kept = kept if attack.oracle else None
    if attack.denied:
        return
    by_reason = reasons if attack.oracle else {str(attack.reason): count}
    for receiver in attack.receivers:
        for reason, n in by_reason.items():
            attack.expect[(receiver, reason)] = n



# --------------------------------------------------------------------------------------------------
# Sending and reading back
# --------------------------------------------------------------------------------------------------
class Witness:
    """Sessions that may read the denied keys, counting what of ours gets through the router."""

    def __init__(self, sessions: dict[str, zenoh.Session], keys: RunKeys, shape: RunShape) -> None:
        self.counts: dict[str, int] = {}
        self.lock = threading.Lock()
        self.subs = []
        for principal, key in (("observer", keys.phase), ("coordinator", keys.weights_sub()),
                               ("coordinator", keys.value("protagonist")), ("observer", keys.status_sub())):
            self.subs.append(sessions[principal].declare_subscriber(key, self._on(shape)))

    def _on(self, shape: RunShape) -> Callable[[zenoh.Sample], None]:
        def on(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            try:
                w = msgpack.unpackb(data, raw=False)
            except Exception:
                return
            ours = isinstance(w, dict) and (
                (isinstance(w.get("version"), int) and w["version"] >= HUGE)
                or (isinstance(w.get("seq"), int) and w["seq"] >= HUGE and w.get("kind") == "phase")
                or w.get("process_id") == "forged")
            if ours:
                with self.lock:
                    self.counts[str(sample.key_expr)] = self.counts.get(str(sample.key_expr), 0) + 1
        return on

    def seen(self, key: str) -> int:
        with self.lock:
            return sum(n for k, n in self.counts.items() if k == key)

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()


def send(attack: Attack, session: zenoh.Session, window: int = 0,
         pace: Callable[[int], bool] | None = None, max_outstanding: int = 64) -> int:
    """Send the class's messages; with a ``window``, ``pace(sent)`` after every ``window`` of them (it waits
    for the receivers to catch up, see :func:`run_class`; False: they did not, stop). How many were sent."""
    if attack.query:
        slots = threading.Semaphore(max_outstanding)
        for i in range(attack.count):
            slots.acquire()
            session.get(attack.key, handler=zenoh.handlers.Callback(lambda reply: None, slots.release),
                        payload=attack.payload(i), timeout=5.0)
        for _ in range(max_outstanding):  # every query answered (or timed out)
            slots.acquire()
        return attack.count
    pub = session.declare_publisher(attack.key, congestion_control=BLOCK)
    try:
        deadline = time.monotonic() + 3.0  # a publisher sends nothing until it knows who subscribes
        while not attack.denied and not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        if attack.first is not None:
            pub.put(attack.first)
            time.sleep(0.5)  # ingested before its copies come
        for i in range(attack.count):
            pub.put(attack.payload(i))
            if pace is not None and window and (i + 1) % window == 0 and not pace(i + 1):
                return i + 1
    finally:
        pub.undeclare()
    return attack.count


def dropped(session: zenoh.Session, keys: RunKeys) -> dict[str, tuple[int, dict[str, int]]]:
    """Per process id: its pid and its ``status.dropped``."""
    return {st.process_id: (int(st.info.get("pid", -1)), dict(st.dropped))
            for st in query_status(session, keys, timeout_s=1.0)}


@dataclass
class Outcome:
    attack: Attack
    sent: int = 0
    seconds: float = 0.0  # to send it
    settled: float = 0.0  # from the first message sent to every count read back
    counted: dict[tuple[str, str], int] = field(default_factory=dict)
    through: int = 0  # what the witness saw of it
    ok: bool = False


def run_class(attack: Attack, sessions: dict[str, zenoh.Session], observer: zenoh.Session, keys: RunKeys,
              witness: Witness, window: int = 0, settle_s: float = 20.0) -> Outcome:
    """Send one class and read back what its receivers counted. With a ``window``, at most about that many
    of its messages are in flight at once: after each ``window`` sent, wait (at most ``settle_s``) until
    every receiver has counted all but ``window`` of them. A flood (``window`` 0) can hold a receiver's
    link blocked past Zenoh's limit (``wait_before_close``, 5 s; or its 1 s lease): the link is closed and
    what was in flight on it is lost before the service sees it (measured: docs/reliability.md)."""
    out = Outcome(attack)
    before = dropped(observer, keys)
    seen_before = witness.seen(attack.key)
    receivers = {p for p, _ in attack.expect}

    def read() -> dict[str, int]:
        now = dropped(observer, keys)
        moved = {(p, r): n - before.get(p, (0, {}))[1].get(r, 0) for p, (_, d) in now.items() for r, n in d.items()}
        out.counted = {k: moved.get(k, 0) for k in attack.expect}
        out.through = witness.seen(attack.key) - seen_before
        per: dict[str, int] = {p: 0 for p in receivers}
        for (p, _), n in out.counted.items():
            per[p] += n
        return per

    def pace(sent: int) -> bool:
        deadline = time.monotonic() + settle_s
        while time.monotonic() < deadline:
            per = read()
            if min(per.values(), default=sent) >= sent - window:
                return True
            time.sleep(0.02)
        return False  # a receiver is gone, or lost what was sent to it: give the class up

    t0 = time.monotonic()
    out.sent = send(attack, sessions[attack.principal], window, None if attack.denied else pace)
    sent_at = time.monotonic()
    out.seconds = sent_at - t0
    while True:
        read()
        waited = time.monotonic() - sent_at
        out.settled = time.monotonic() - t0
        if attack.denied and waited > 1.0:  # a second for anything in flight to arrive
            out.ok = out.through == 0
            return out
        if not attack.denied and all(out.counted[k] >= n for k, n in attack.expect.items()):
            out.ok = True
            return out
        if waited > settle_s or out.sent < attack.count:
            return out
        time.sleep(0.05)


# --------------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------------
def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


def launch(out: Path, overrides: list[str]) -> subprocess.Popen[str]:
    args = [sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(out), "--quiet"]
    for item in [*RUN_ARGS, *overrides]:
        args += ["--set", item]
    return subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_counting(out: Path, launcher: subprocess.Popen[str], at_least: int = 2, timeout_s: float = 90) -> None:
    state = out / "coordinator_state.json"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if launcher.poll() is not None:
            raise RuntimeError(f"arl run exited with {launcher.returncode} before it counted: "
                               f"{launcher.communicate()[0]}")
        with contextlib.suppress(OSError, ValueError):
            if json.loads(state.read_text())["totals"]["counted"] >= at_least:
                return
        time.sleep(0.05)
    raise RuntimeError("the run did not start counting")


@contextlib.contextmanager
def principals(out: Path, names: tuple[str, ...]) -> Iterator[dict[str, zenoh.Session]]:
    svc = load_service_config(out / "config.yaml").service
    opened: dict[str, zenoh.Session] = {}
    try:
        for name in names:
            opened[name] = open_session(svc.zenoh_client(None, name))
        yield opened
    finally:
        for s in opened.values():
            s.close()


def _metrics(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def counts_exact(out: Path, uncounted: bool = False) -> str | None:
    """None when every phase counted exactly its quota (summary and metrics) and no episode came twice,
    else what is wrong; an episode received but not counted (its ticket voided: a flap) is wrong unless
    ``uncounted``."""
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    arl = cfg["arl"]
    want = {}
    for i in range(arl["iterations"]):
        if arl["adversary_episodes"]:
            want[f"{i}/adversary"] = arl["adversary_episodes"]
        want[f"{i}/protagonist"] = arl["protagonist_episodes"]
    summary = json.loads((out / "summary.json").read_text())
    counted: dict[str, int] = {}
    for m in _metrics(out):
        if m["kind"] == "episode" and m["counted"]:
            key = f"{m['iteration']}/{m['phase']}"
            counted[key] = counted.get(key, 0) + 1
    if not summary["done"] or summary["counts"] != want or counted != want:
        return f"counts differ: summary {summary['counts']}, metrics {counted}, want {want}"
    if summary["episodes"]["duplicates"] or (summary["episodes"]["uncounted"] and not uncounted):
        return f"episodes {summary['episodes']}"
    return None


@dataclass
class Result:
    outcomes: list[Outcome]
    crashes: list[str]
    problems: list[str]
    seconds: float
    run_dir: Path
    returncode: int | None = None
    stdout: str = ""
    load_s: float = 0.0
    flaps: list[str] = field(default_factory=list)  # liveliness leaves during the load (a link closed)


def hostile_load(out: Path, per_class: int = PER_CLASS, iterations: int = 200, only: list[str] | None = None,
                 window: int = WINDOW, show: Callable[[str], None] = print) -> Result:
    """Start the run in ``out``, send every class (or ``only`` these) ``per_class`` times, wait for its end."""
    t0, t_wall = time.monotonic(), time.time()
    launcher = launch(out, [f"arl.iterations={iterations}"])
    outcomes: dict[str, Outcome] = {}
    crashes: list[str] = []
    problems: list[str] = []
    text = ""
    load_s = load_end = 0.0
    try:
        # made while the run starts: the run's id and limits are the config's and RUN_ARGS'
        cfg = load_service_config(SMOKE, RUN_ARGS)
        keys = RunKeys(cfg.service.run_id)
        shape = RunShape(keys.run_id, OBS, ACT, cfg.service.limits)
        attacks = [a for a in attack_classes(keys, (0, "adversary")) if not only or a.name in only]
        t_prep = time.monotonic()
        for a in attacks:
            prepare(a, per_class, shape)
        show(f"hostile: {len(attacks)} classes x {per_class:,} messages made and checked in "
             f"{time.monotonic() - t_prep:.1f} s")
        wait_counting(out, launcher)
        started = time.monotonic()
        with principals(out, ("observer", "actor", "learner_protagonist", "coordinator")) as sessions:
            observer = sessions["observer"]
            witness = Witness(sessions, keys, shape)
            time.sleep(0.5)
            pids = dropped(observer, keys)
            show(f"hostile: services before the load: {sorted(pids)}")
            lanes: dict[str, list[Attack]] = {}
            for a in attacks:
                lanes.setdefault(a.lane(), []).append(a)

            def lane(todo: list[Attack]) -> None:
                for a in todo:
                    if launcher.poll() is not None:
                        problems.append(f"the run ended (exit {launcher.returncode}) before class {a.name}: "
                                        "raise --iterations")
                        return
                    outcomes[a.name] = o = run_class(a, sessions, observer, keys, witness, window)
                    show(_row(o))

            threads = [threading.Thread(target=lane, args=(todo,), daemon=True) for todo in lanes.values()]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            load_s, load_end = time.monotonic() - started, time.monotonic() - t0
            after = dropped(observer, keys) if launcher.poll() is None else None
            witness.close()
        if after is not None:
            for name, (pid, _) in pids.items():
                if name not in after or after[name][0] != pid:
                    crashes.append(f"{name} (pid {pid}) is gone or restarted after the load")
        state = json.loads((out / "coordinator_state.json").read_text())
        show(f"hostile: the load took {load_s:.1f} s ({time.monotonic() - t0:.1f} s from launch); the run was at "
             f"iteration {state['clock']['iteration']} of {iterations}")
        text, _ = launcher.communicate(timeout=450)
    finally:
        if launcher.poll() is None:  # an error above: stop the run (by its own PID)
            launcher.send_signal(signal.SIGINT)
            launcher.wait(timeout=30)
    if launcher.returncode != 0:
        crashes.append(f"arl run exited with {launcher.returncode}: {text[-2000:]}")
    if (out / "restarts.jsonl").is_file():
        crashes.append(f"services restarted: {(out / 'restarts.jsonl').read_text().strip()}")
    for log in sorted((out / "logs").glob("*.log")):
        if "Traceback" in log.read_text(errors="replace"):
            crashes.append(f"a traceback in {log.name}")
    if launcher.returncode == 0 and (wrong := counts_exact(out)) is not None:
        problems.append(wrong)
    flaps = [f"{m['process_id']} at +{m['time'] - t_wall:.0f} s" for m in _metrics(out)
             if m["kind"] == "membership" and m["event"] == "leave" and m["time"] < t_wall + load_end]
    if flaps:
        show(f"hostile: Zenoh links closed and reopened (liveliness leave, then join): {', '.join(flaps)}")
    ordered = [outcomes[a.name] for a in attacks if a.name in outcomes]
    problems += [f"class {o.attack.name}: {'got through the router' if o.attack.denied else 'not counted'}"
                 for o in ordered if not o.ok]
    return Result(ordered, crashes, problems, time.monotonic() - t0, out, launcher.returncode, text, load_s, flaps)


def _row(o: Outcome) -> str:
    a = o.attack
    sent = o.sent
    if a.denied:
        verdict = "router denied" if o.ok else f"GOT THROUGH ({o.through})"
        return (f"{a.name:<28} {a.principal:<20} {sent:>7,}  {'-':<44} {verdict}  "
                f"{o.seconds:5.1f} s / {o.settled:5.1f} s")
    by_reason: dict[str, list[tuple[str, int, int]]] = {}
    for (p, r), n in a.expect.items():
        by_reason.setdefault(r, []).append((p, n, o.counted.get((p, r), 0)))
    parts = []
    for r, rows in sorted(by_reason.items(), key=lambda kv: -kv[1][0][1]):
        exact = all(c == n for _, n, c in rows)
        low = min(c - n for _, n, c in rows)
        parts.append(f"{r} {rows[0][1]:,}x{len(rows)}" + ("" if exact else f" ({'+' if low >= 0 else ''}{low})"))
    where = ",".join(sorted({p.replace("learner_", "l_") for p, _ in a.expect}))
    shown = "; ".join(parts[:4]) + ("; ..." if len(parts) > 4 else "")
    verdict = "counted" if o.ok else "SHORT"
    through = f" (through the router: {o.through:,})" if o.through else ""
    return (f"{a.name:<28} {a.principal:<20} {sent:>7,}  {where:<44} {verdict}: {shown}{through}  "
            f"{o.seconds:5.1f} s / {o.settled:5.1f} s")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--per-class", type=int, default=PER_CLASS, help=f"messages of each class (default {PER_CLASS:,})")
    p.add_argument("--iterations", type=int, default=200, help="the run's arl.iterations (it must outlast the load)")
    p.add_argument("--window", type=int, default=WINDOW,
                   help=f"messages of a class in flight at once (default {WINDOW:,}; 0: a flood, no pacing)")
    p.add_argument("--only", action="append", default=None, help="one class (repeatable)")
    p.add_argument("--out", default=None, help="the run's folder (default: a temporary one, removed)")
    args = p.parse_args(argv)
    print(f"hostile: {args.per_class:,} per class, window {args.window:,}, against arl run configs/smoke.yaml "
          f"(arl.iterations={args.iterations}); python {platform.python_version()}, {os.cpu_count()} cores, "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"{'class':<28} {'principal':<20} {'sent':>7}  {'receivers':<44} outcome")
    with tempfile.TemporaryDirectory(prefix="arl-hostile-") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        r = hostile_load(out, args.per_class, args.iterations, args.only, args.window)
        sent = sum(o.sent for o in r.outcomes)
        print(f"hostile: {sent:,} messages in {len(r.outcomes)} classes, {r.seconds:.1f} s from launch to the end "
              f"of the run; run exit {r.returncode}; "
              f"counts {'exact' if not any(p.startswith('counts') for p in r.problems) else 'NOT exact'}")
        for line in r.problems + r.crashes:
            print(f"hostile: {line}")
        print(f"hostile_crashes: {len(r.crashes)}")
    return 1 if r.crashes or r.problems else 0


if __name__ == "__main__":
    sys.exit(main())
