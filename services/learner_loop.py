"""One role's learner process (``services.learner_protagonist`` / ``services.learner_adversary``): the Zenoh
adapter of :class:`services.learner_core.LearnerCore`.

The core holds the agent, the replay buffer, the owed updates, the versions and the batches seen, and
decides everything; it sees no Zenoh, no thread and no clock. This loop is the wiring: the Zenoh
callbacks decode-or-drop what arrives and queue it (transitions, phase announcements the gate applied,
``V_P`` for the adversary); the loop takes what is queued, hands it to the core, asks it for a turn
(``receive -> core -> publish``) and carries the turn out: weights on ``weights/<role>`` (and
``value/protagonist``), checkpoint sets, the status. The status queryable answers from the core under
the same lock, from the moment it is declared.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from typing import Any

import zenoh

from common.keys import RunKeys
from common.messages import DropCounter, PhaseAnnouncement, TransitionBatch, Weights, decode_or_drop, encode
from common.roles import ADVERSARY, PROTAGONIST, learner_service
from common.sac.agent import set_torch_threads
from common.service_config import run_shape
from common.zenoh_session import open_session
from services.guard import PhaseGate
from services.learner_core import LearnerCore, Turn, load_set, save_set
from services.runtime import ServiceArgs, env_dims, log, stop_event

MOST_PER_TURN = 64
"""Most queued messages handed to the core between two turns."""
WAIT_S = 0.02
"""How long an idle loop (nothing owed) waits for a message before its turn."""


def run(args: ServiceArgs, role: str) -> int:
    cfg, svc, pid = args.config, args.config.service, args.process_id
    service, keys, stop = learner_service(role), RunKeys(svc.run_id), stop_event()
    say = log(service, pid)
    obs_dim, act_dim, _ = env_dims(cfg)
    shape = run_shape(cfg, obs_dim, act_dim)
    set_torch_threads(1)
    drops = DropCounter()
    core = LearnerCore(cfg, role, obs_dim, act_dim, drops, pid, {"pid": os.getpid()})
    ckpt_dir = args.run_dir / "checkpoints" / role
    if (resumed := load_set(core, ckpt_dir)) is not None:
        say(resumed)
    gate = PhaseGate(drops)
    inbox: queue.Queue[tuple[Any, bytes]] = queue.Queue()  # (message, its bytes) from the callbacks
    lock = threading.Lock()  # the core is single-threaded: the loop and the status queryable take turns
    if (insecure := svc.security_line()) is not None:
        say(insecure)
    with open_session(svc.zenoh_client(args.connect, service)) as session:
        def on_transitions(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            msg = decode_or_drop(data, shape, TransitionBatch, drops)
            if msg is not None and core.sender_ok(msg, keys.actor_of(sample.key_expr)):
                inbox.put((msg, data))

        def on_phase(sample: zenoh.Sample) -> None:
            msg = decode_or_drop(sample.payload.to_bytes(), shape, PhaseAnnouncement, drops)
            if msg is not None and gate.offer(msg) is not None:
                inbox.put((msg, b""))

        def on_value(sample: zenoh.Sample) -> None:
            if (msg := decode_or_drop(sample.payload.to_bytes(), shape, Weights, drops)) is not None:
                inbox.put((msg, b""))

        def on_status_query(query: zenoh.Query) -> None:
            with lock:
                st = core.status(time.time(), inbox.qsize())
            query.reply(keys.status(service, pid), encode(st, shape.limits))

        def ask(key: str, kind: type[Any]) -> list[Any]:
            replies = [decode_or_drop(r.ok.payload.to_bytes(), shape, kind, drops)
                       for r in session.get(key, timeout=1.0) if r.ok is not None]
            return [m for m in replies if m is not None]

        def hand(msg: Any, data: bytes) -> None:
            if isinstance(msg, TransitionBatch):
                core.ingest(msg, data, time.time())
            elif isinstance(msg, PhaseAnnouncement):
                core.phase_applied(msg)
            else:
                core.value_received(msg)

        def carry_out(turn: Turn) -> None:
            for w in turn.weights:
                (weights_pub if w.net == "policy" else value_pub).put(encode(w, shape.limits))
            if turn.checkpoint:
                save_set(core, ckpt_dir, time.time())
            if turn.status:
                status_pub.put(encode(core.status(time.time(), inbox.qsize()), shape.limits))
            for text in turn.logs:
                say(text)

        session.declare_subscriber(keys.transitions_sub(role), on_transitions)
        session.declare_subscriber(keys.phase, on_phase)
        if role == ADVERSARY:
            session.declare_subscriber(keys.value(PROTAGONIST), on_value)
        session.declare_queryable(keys.status(service, pid), on_status_query)
        weights_pub = session.declare_publisher(keys.weights(role), congestion_control=zenoh.CongestionControl.BLOCK)
        value_pub = session.declare_publisher(keys.value(role), congestion_control=zenoh.CongestionControl.BLOCK)
        status_pub = session.declare_publisher(keys.status(service, pid))
        token = session.liveliness().declare_token(keys.alive(service, pid))  # after the subscribers
        # Late join: go on above the newest version the run holds; the current phase (and V_P) from their queryables.
        held = ask(keys.weights(role), Weights)
        phase = [m for m in ask(keys.phase, PhaseAnnouncement) if gate.offer(m, trusted=True) is not None]
        value = ask(keys.value(PROTAGONIST), Weights) if role == ADVERSARY else []
        with lock:
            for line in [core.run_holds(m) for m in held]:
                if line is not None:
                    say(line)
            for msg in phase + value:
                hand(msg, b"")
            turn = core.start(time.time())
        carry_out(turn)
        while not stop.is_set():
            confirmed = gate.resolve(ask(keys.phase, PhaseAnnouncement)) if gate.pending() else None
            taken = _take(inbox, WAIT_S if core.idle() else 0.0, MOST_PER_TURN)
            with lock:
                for msg, data in ([(confirmed, b"")] if confirmed is not None else []) + taken:
                    hand(msg, data)  # a held announcement (done, a jump in seq) the coordinator confirmed, first
                turn = core.work(time.time(), inbox.qsize())
            carry_out(turn)  # outside the lock: it only reads the core (a status query waits for no set)
            if turn.finished:
                break
        carry_out(core.stop())
        time.sleep(svc.linger_s)  # a closing session drops what is still queued: let it go out first
        token.undeclare()
    return 0


def _take(inbox: queue.Queue[Any], wait_s: float, most: int) -> list[Any]:
    """Up to ``most`` queued items, waiting up to ``wait_s`` for the first."""
    out: list[Any] = []
    try:
        out.append(inbox.get(timeout=wait_s) if wait_s > 0 else inbox.get_nowait())
        while len(out) < most:
            out.append(inbox.get_nowait())
    except queue.Empty:
        pass
    return out


def main(role: str) -> int:
    from services.runtime import exit_on_setup_error, parser, service_args

    service = learner_service(role)
    args = parser(service, f"The {role} learner: replay buffer, SAC updates, versioned weights.").parse_args()
    return exit_on_setup_error(service, lambda: run(service_args(service, args), role))


__all__ = ["main", "run"]
