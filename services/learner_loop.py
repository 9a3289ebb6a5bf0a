"""One role's learner process (``services.learner_protagonist`` / ``services.learner_adversary``): the Zenoh
adapter of :class:`services.learner_core.LearnerCore`.

The core holds the agent, the replay buffer, the owed updates, the versions and the batches seen, and
decides everything; it sees no Zenoh, no thread and no clock. This loop is the wiring: the Zenoh
callbacks decode-or-drop what arrives and queue it (transitions, phase announcements the gate applied,
``V_P`` for the adversary); the loop takes what is queued, hands it to the core, asks it for a turn
(``receive -> core -> publish``) and carries the turn out: weights on ``weights/<role>`` (and
``value/protagonist``), checkpoint sets, the status. The status queryable answers from the core under
the same lock, from the moment it is declared. :class:`LearnerNode` holds the adapter's state and
callbacks; :func:`run` declares them on the session and runs the loop.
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
from common.zenoh_session import session_scope
from services.guard import PhaseGate
from services.learner_core import LearnerCore, Turn, load_set, save_set
from services.runtime import ServiceArgs, env_dims, log, stop_event

MOST_PER_TURN = 64
"""Most queued messages handed to the core between two turns."""
WAIT_S = 0.02
"""How long an idle loop (nothing owed) waits for a message before its turn."""


def run(args: ServiceArgs, role: str) -> int:
    node = LearnerNode(args, role)  # the core, resumed from its checkpoint set where there is one
    keys, svc, service, pid = node.keys, node.svc, node.service, node.pid
    if (insecure := svc.security_line()) is not None:
        node.say(insecure)
    with session_scope(svc.zenoh_client(args.connect, service)) as session:
        node.session, block = session, zenoh.CongestionControl.BLOCK
        session.declare_subscriber(keys.transitions_sub(role), node.on_transitions)
        session.declare_subscriber(keys.phase, node.on_phase)
        if role == ADVERSARY:
            session.declare_subscriber(keys.value(PROTAGONIST), node.on_value)
        session.declare_queryable(keys.status(service, pid), node.on_status_query)
        node.weights_pub = session.declare_publisher(keys.weights(role), congestion_control=block)
        node.value_pub = session.declare_publisher(keys.value(role), congestion_control=block)
        node.status_pub = session.declare_publisher(keys.status(service, pid))
        token = session.liveliness().declare_token(keys.alive(service, pid))  # after the subscribers
        node.start()
        while not node.stop.is_set():
            if node.turn().finished:
                break
        node.carry_out(node.core.stop())
        time.sleep(svc.linger_s)  # a closing session drops what is still queued: let it go out first
        token.undeclare()
    return 0


class LearnerNode:
    """The adapter's state and callbacks: the Zenoh callbacks decode-or-drop what arrives and queue it for
    :meth:`turn`, which hands it to the core (:class:`LearnerCore`) and carries its turn out."""

    def __init__(self, args: ServiceArgs, role: str) -> None:
        cfg, svc, pid = args.config, args.config.service, args.process_id
        self.role, self.svc, self.pid = role, svc, pid
        self.service, self.keys, self.stop = learner_service(role), RunKeys(svc.run_id), stop_event()
        self.say = log(self.service, pid)
        obs_dim, act_dim, _ = env_dims(cfg)
        self.shape = run_shape(cfg, obs_dim, act_dim)
        set_torch_threads(1)
        self.drops = DropCounter()
        self.core = LearnerCore(cfg, role, obs_dim, act_dim, self.drops, pid, {"pid": os.getpid()})
        self.ckpt_dir = args.run_dir / "checkpoints" / role
        if (resumed := load_set(self.core, self.ckpt_dir)) is not None:
            self.say(resumed)
        self.gate = PhaseGate(self.drops)
        self.inbox: queue.Queue[tuple[Any, bytes]] = queue.Queue()  # (message, its bytes) from the callbacks
        self.lock = threading.Lock()  # the core is single-threaded: the loop and the status queryable take turns
        self.session: Any = None  # and the publishers: declared by run() once the session is open
        self.weights_pub: Any = None
        self.value_pub: Any = None
        self.status_pub: Any = None

    # --- the Zenoh callbacks ---------------------------------------------------------------------------------

    def on_transitions(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        msg = decode_or_drop(data, self.shape, TransitionBatch, self.drops)
        if msg is not None and self.core.sender_ok(msg, self.keys.actor_of(sample.key_expr)):
            self.inbox.put((msg, data))

    def on_phase(self, sample: zenoh.Sample) -> None:
        msg = decode_or_drop(sample.payload.to_bytes(), self.shape, PhaseAnnouncement, self.drops)
        if msg is not None and self.gate.offer(msg) is not None:
            self.inbox.put((msg, b""))

    def on_value(self, sample: zenoh.Sample) -> None:
        if (msg := decode_or_drop(sample.payload.to_bytes(), self.shape, Weights, self.drops)) is not None:
            self.inbox.put((msg, b""))

    def on_status_query(self, query: zenoh.Query) -> None:
        with self.lock:
            st = self.core.status(time.time(), self.inbox.qsize())
        query.reply(self.keys.status(self.service, self.pid), encode(st, self.shape.limits))

    # --- the loop --------------------------------------------------------------------------------------------

    def start(self) -> None:
        """Late join: go on above the newest version the run holds; the current phase (and V_P) from their
        queryables."""
        keys, role = self.keys, self.role
        held = self.ask(keys.weights(role), Weights)
        phase = [m for m in self.ask(keys.phase, PhaseAnnouncement) if self.gate.offer(m, trusted=True) is not None]
        value = self.ask(keys.value(PROTAGONIST), Weights) if role == ADVERSARY else []
        with self.lock:
            for line in [self.core.run_holds(m) for m in held]:
                if line is not None:
                    self.say(line)
            for msg in phase + value:
                self.hand(msg, b"")
            turn = self.core.start(time.time())
        self.carry_out(turn)

    def turn(self) -> Turn:
        """What is queued (and a held announcement the coordinator confirmed, first) to the core, its turn
        carried out."""
        confirmed = self.gate.resolve(self.ask(self.keys.phase, PhaseAnnouncement)) if self.gate.pending() else None
        taken = _take(self.inbox, WAIT_S if self.core.idle() else 0.0, MOST_PER_TURN)
        with self.lock:
            for msg, data in ([(confirmed, b"")] if confirmed is not None else []) + taken:
                self.hand(msg, data)  # a held announcement (done, a jump in seq) the coordinator confirmed, first
            turn = self.core.work(time.time(), self.inbox.qsize())
        self.carry_out(turn)  # outside the lock: it only reads the core (a status query waits for no set)
        return turn

    def ask(self, key: str, kind: type[Any]) -> list[Any]:
        replies = [decode_or_drop(r.ok.payload.to_bytes(), self.shape, kind, self.drops)
                   for r in self.session.get(key, timeout=1.0) if r.ok is not None]
        return [m for m in replies if m is not None]

    def hand(self, msg: Any, data: bytes) -> None:
        if isinstance(msg, TransitionBatch):
            self.core.ingest(msg, data, time.time())
        elif isinstance(msg, PhaseAnnouncement):
            self.core.phase_applied(msg)
        else:
            self.core.value_received(msg)

    def carry_out(self, turn: Turn) -> None:
        for w in turn.weights:
            (self.weights_pub if w.net == "policy" else self.value_pub).put(encode(w, self.shape.limits))
        if turn.checkpoint:
            save_set(self.core, self.ckpt_dir, time.time())
        if turn.status:
            self.status_pub.put(encode(self.core.status(time.time(), self.inbox.qsize()), self.shape.limits))
        for text in turn.logs:
            self.say(text)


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


__all__ = ["LearnerNode", "main", "run"]
