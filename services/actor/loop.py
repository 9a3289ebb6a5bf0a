"""The actor: runs ARL episodes with the latest policies and sends what it saw. Torch-free on purpose.

One process, one Zenoh session, ``envs_per_actor`` env workers (:mod:`services.actor.worker`): one env
steps in a thread of this process; more step in worker processes of their own (spawned), so one actor
host uses all its cores. An episode starts only on a ticket of the coordinator's
(:meth:`Shared.take_work`), and belongs to the ``(iteration, phase)`` of its ticket.
In the phase ``"evaluation"`` the workers run the evaluation starts the coordinator gave this actor
instead: the protagonist alone, deterministic, from ``eval_starts()[i]``, one report each, no
transitions, no credit.
Per episode (the stepper ``common.arl.episode.Episode``): the adversary for ``H_A`` steps from ``mu_R``,
then the protagonist for ``H_P`` steps. Between steps the worker itself (never the episode):

1. waits while the coordinator's credit does not allow another training step (flow control; it sends
   its unsent transitions first, so the learners can catch up on them): :class:`StepGate`;
2. swaps in the newest weights that arrived (never waiting for any);
3. notes the (iteration, phase) announced now: each transition carries it, with the acting version.

Transitions are sent per role in batches (full, at every episode end, when the announced phase changes,
and before waiting). After each finished episode one :class:`EpisodeReport`. When the phase is
``done`` or the process is asked to stop, the episode in progress is abandoned (never reported, so
never counted), everything produced is sent, and the session stays open ``linger_s`` before closing.
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from common.arl.episode import ADVERSARY, PROTAGONIST
from common.credentials import actor_principal
from common.envs.factory import make_env
from common.keys import RunKeys
from common.messages import (
    DropCounter,
    EpisodeReport,
    PhaseAnnouncement,
    Status,
    Tickets,
    TransitionBatch,
    Weights,
    decode_or_drop,
    encode,
    seq_start,
)
from common.roles import learner_service, learners_for
from common.service_config import run_shape
from common.zenoh_session import session_scope
from services.actor.jobs import Jobs, NeedIds, Started, Wait
from services.actor.retain import Retain
from services.actor.worker import (
    EvalJob,
    Job,
    PolicySlot,
    StepGate,
    TrainJob,
    WeightBoard,
    Worker,
    WorkerSpec,
    start_children,
)
from services.guard import PhaseGate, network_shapes, weights_fit
from services.runtime import ServiceArgs, env_dims, log, stop_event

SERVICE = "actor"
WEIGHTS_QUEUE = 256
"""Weight messages a one-env actor holds until its env thread (or main thread) takes them; when it is
full, Zenoh's thread waits (none is lost: each is adopted or counted as a drop, as from a callback)."""


@dataclass
class Shared(Jobs):
    """State shared by the env workers (their threads here: a worker process's pump) and the subscribers of
    one actor process: what :class:`Jobs` decides, under a lock the workers wait on."""

    gate: StepGate = field(kw_only=True)
    lock: threading.Condition = field(default_factory=threading.Condition)
    episodes_reported: int = 0
    episodes_abandoned: int = 0
    next_episode: int = 0
    eval_episodes: int = 0
    ticket_waits: int = 0
    ticket_wait_s: float = 0.0
    transitions_sent: int = 0
    batches_sent: int = 0
    slots: dict[str, PolicySlot] = field(default_factory=lambda: {PROTAGONIST: PolicySlot(), ADVERSARY: PolicySlot()})
    drops: DropCounter = field(default_factory=DropCounter)

    def on_phase(self, msg: PhaseAnnouncement) -> None:
        with self.lock:
            if self.phase is None or msg.seq > self.phase.seq:
                self.phase = msg
                self.gate.announce(msg.phase, msg.iteration,
                                   None if msg.credits is None else msg.credits.get(self.actor_id, 0))
                self.lock.notify_all()

    def take_work(self, stop: threading.Event) -> Started:
        """Wait (lock held) for a job (:meth:`Jobs.next_job`); None at the end or on ``stop``."""
        t0 = time.monotonic()
        waited = False
        try:
            while not stop.is_set():
                job = self.next_job()
                if not isinstance(job, Wait):
                    return job  # (NEED_IDS: fetched outside the lock, then asked again)
                waited = True
                self.lock.wait(0.1)
            return None
        finally:
            if waited:
                self.ticket_waits += 1
                self.ticket_wait_s += time.monotonic() - t0


def run(args: ServiceArgs) -> int:
    """The actor process: connect, then run episodes in ``envs_per_actor`` workers until the run is done."""
    node = ActorNode(args)
    # A worker thread holds the GIL between steps: Zenoh's callbacks (weights, phase, status queries) get
    # it within this long (Python's default is 5 ms, two such waits a weight version's propagation).
    sys.setswitchinterval(0.0005)
    with session_scope(node.svc.zenoh_client(args.connect, node.principal)) as session:
        node.connect(session)
        tokens = node.join()
        node.start_workers()
        node.supervise()
        node.drain()
        node.leave(tokens)
    return 0


class ActorNode:
    """One actor process's adapter between Zenoh and its env workers: the subscribers and queryables feed
    :class:`Shared` (phase, tickets, weights) and :class:`Retain` (learners' statuses); the workers' batches
    and reports go out through its publishers. It is the workers' :class:`services.actor.worker.ActorSide`.

    Life: :meth:`connect` (declare), :meth:`join` (bind the id, fetch what is current, then the liveliness
    token that admits it), :meth:`start_workers`, :meth:`supervise` (until the workers end: resend, confirm
    held announcements, pass a stop on), :meth:`drain` (until the learners hold every batch), :meth:`leave`."""

    def __init__(self, args: ServiceArgs) -> None:
        cfg, svc = args.config, args.config.service
        self.cfg, self.svc = cfg, svc
        self.actor_id = actor_id = args.process_id
        self._say = log(SERVICE, actor_id)
        self.stop = stop_event()
        self.keys = RunKeys(svc.run_id)
        self.obs_dim, self.act_dim, _ = env_dims(cfg)
        self.shape = run_shape(cfg, self.obs_dim, self.act_dim)
        self.limits = self.shape.limits
        # A hardware actor (``--robot ID``, docs/robot.md): one env on the robot, behind the safety layer.
        self.robot_id: str | None = args.extra.get("robot")
        self.n_workers = svc.envs_per_actor if self.robot_id is None else 1
        self.step_gate = StepGate(self.n_workers)
        self.shared = Shared(actor_id, gate=self.step_gate)
        if self.robot_id is not None:
            self.shared.hardware_eval_episodes = svc.robot.eval_episodes
        self.secret = secrets.token_urlsafe(32)  # binds this actor id at the coordinator: only it gets its ids
        self.roles: list[str] = list(learners_for(cfg))  # whose weights it waits for, whose transitions it sends
        self.started = time.time()
        self.kind = "sim" if self.robot_id is None else "hardware"
        self.hardware_envs: list[Any] = []
        if self.robot_id is not None and svc.envs_per_actor != 1:
            self.say(f"a hardware actor steps one robot: envs_per_actor {svc.envs_per_actor} -> 1")
        if (insecure := svc.security_line()) is not None:
            self.say(insecure)
        self.gate = PhaseGate(self.shared.drops)
        self.nets = network_shapes(cfg, self.obs_dim, self.act_dim)
        self.principal = actor_principal(svc.credentials, actor_id, hardware=self.robot_id is not None)
        if not svc.insecure:
            self.say(f"authenticates as {self.principal}")
        # workers in processes of their own read the weights from shared memory, sized for the run's policies
        self.board = None if self.n_workers == 1 else WeightBoard(65536 + max(
            4 * sum(int(np.prod(s)) for s in self.nets[(r, "policy")].values()) for r in (PROTAGONIST, ADVERSARY)))
        self.retain = Retain(actor_id, svc.retain_batches, svc.resend_after_s)
        self.seq = {role: seq_start(self.started) for role in self.roles}  # a restart never reuses one
        self.send_lock = threading.Lock()
        self.threads: list[threading.Thread] = []
        self.procs: list[Any] = []

    # --- Zenoh in ---------------------------------------------------------------------------------------
    def connect(self, session: zenoh.Session) -> None:
        keys = self.keys
        self.session = session
        session.declare_subscriber(keys.phase, self.on_phase)
        for role in self.roles:
            session.declare_subscriber(keys.status_sub(learner_service(role)), self.on_learner_status)
        if self.board is None:
            # One env, in a thread of this process: the weights wait in a queue that the env thread itself
            # empties at its next step (it holds the GIL between steps: a callback waited for it, and then
            # for the OS to run Zenoh's thread again), and the main thread while the env thread waits.
            self.weights_in: zenoh.Subscriber[Any] | None = session.declare_subscriber(
                keys.weights_sub(), zenoh.handlers.FifoChannel(WEIGHTS_QUEUE))
        else:  # the workers are processes of their own: this one only posts to the board, from Zenoh's thread
            self.weights_in = None
            session.declare_subscriber(keys.weights_sub(), self.on_weights)
        session.declare_queryable(keys.status(SERVICE, self.actor_id), self.on_status_query)
        self.publishers = {role: session.declare_publisher(keys.transitions(role, self.actor_id),
                                                           congestion_control=zenoh.CongestionControl.BLOCK)
                           for role in self.roles}
        self.episodes_pub = session.declare_publisher(keys.episodes(self.actor_id),
                                                      congestion_control=zenoh.CongestionControl.BLOCK)

    def on_phase(self, sample: zenoh.Sample, trusted: bool = False) -> None:
        msg = decode_or_drop(sample.payload.to_bytes(), self.shape, PhaseAnnouncement, self.shared.drops)
        if msg is not None and self.gate.offer(msg, trusted) is not None:
            self.shared.on_phase(msg)

    def confirm_phase(self) -> None:
        """Ask the coordinator about announcements held by the gate (``done``, a jump in seq)."""
        replies = []
        for reply in self.session.get(self.keys.phase, timeout=1.0):
            if reply.ok is not None:
                msg = decode_or_drop(reply.ok.payload.to_bytes(), self.shape, PhaseAnnouncement, self.shared.drops)
                if msg is not None:
                    replies.append(msg)
        applied = self.gate.resolve(replies)
        if applied is not None:
            self.shared.on_phase(applied)

    def fetch_tickets(self) -> int:
        """Ask the coordinator (privately: a query with this actor's secret) for its ticket ids; the new
        ones go to the pool of their ``(iteration, phase)``. Returns how many were new, -1 without a reply."""
        ask = encode(Tickets(run_id=self.svc.run_id, actor_id=self.actor_id, secret=self.secret, iteration=0,
                             phase="adversary", ids=()), self.limits)
        new = -1
        for reply in self.session.get(self.keys.tickets(self.actor_id), payload=ask, timeout=2.0):
            if reply.ok is None:
                continue
            msg = decode_or_drop(reply.ok.payload.to_bytes(), self.shape, Tickets, self.shared.drops)
            if msg is None or msg.actor_id != self.actor_id:
                continue
            new = max(new, 0)
            with self.shared.lock:
                new += self.shared.add_tickets(msg)
        return new

    def take_weights(self) -> None:
        """Take the weights queued since the last call (none without the queue: the callback took them)."""
        queue = self.weights_in
        if queue is not None:
            while (sample := queue.try_recv()) is not None:
                self.on_weights(sample)

    def on_weights(self, sample: zenoh.Sample) -> None:
        received_at = time.time()
        shared = self.shared
        msg = decode_or_drop(sample.payload.to_bytes(), self.shape, Weights, shared.drops)
        if msg is None:
            return
        if msg.net != "policy" or str(sample.key_expr) != self.keys.weights(msg.role):
            shared.drops.add("wrong_key")
        elif not weights_fit(msg, self.nets):
            shared.drops.add("wrong_shape")  # another architecture: never adopted
        else:
            shared.slots[msg.role].offer(msg, received_at)
            if self.board is not None and not self.board.post(msg.role, msg.version, sample.payload.to_bytes()):
                shared.drops.add("too_large")

    def on_learner_status(self, sample: zenoh.Sample) -> None:
        msg = decode_or_drop(sample.payload.to_bytes(), self.shape, Status, self.shared.drops)
        if msg is None:
            return
        role = msg.service.removeprefix("learner_")  # ids are checked by the decoder
        if (role not in self.roles or msg.service != learner_service(role)
                or str(sample.key_expr) != self.keys.status(msg.service, msg.process_id)):
            self.shared.drops.add("wrong_key")
            return
        self.retain.learner_status(role, msg.info, msg.counters)

    def on_status_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status(SERVICE, self.actor_id), encode(self.status(), self.limits))

    def status(self) -> Status:
        shared, gate, retain, hw = self.shared, self.step_gate, self.retain, self.hardware_envs
        p = shared.phase
        return Status(
            run_id=self.svc.run_id, service=SERVICE, process_id=self.actor_id, time=time.time(),
            counters={"steps": gate.steps, "episodes": shared.episodes_reported,
                      "episodes_abandoned": shared.episodes_abandoned, "ticket_waits": shared.ticket_waits,
                      "ticket_wait_s": shared.ticket_wait_s, "eval_episodes": shared.eval_episodes,
                      "credit_waits": gate.waits[0],
                      "credit_wait_s": gate.waits[1], "transitions_sent": shared.transitions_sent,
                      "batches_sent": shared.batches_sent, "batches_retained": retain.held(),
                      "batches_resent": retain.resent, "batches_resent_missing": retain.resent_missing,
                      "retain_overflow": retain.overflow,
                      "learner_restarts_seen": retain.restarts_seen,
                      "weight_swaps": gate.swaps,
                      # the version every worker acts with (the oldest in use)
                      "protagonist_version": gate.in_use(PROTAGONIST),
                      "adversary_version": gate.in_use(ADVERSARY),
                      "uptime_s": time.time() - self.started,
                      **{f"safety_{k}": v for e in hw for k, v in e.safety.counts.items()},
                      **{f"stop_{k}": v for e in hw for k, v in e.stops.items()},
                      **({"safety_commands": sum(e.safety.commands for e in hw)} if hw else {})},
            dropped=shared.drops.snapshot(),
            info={"pid": os.getpid(), "phase": p.phase if p else None, "kind": self.kind, "robot_id": self.robot_id,
                  "credit": (p.credits or {}).get(self.actor_id) if p else None,
                  # each role's newest weights: when they arrived and were ready (decoded, checked), and
                  # since when the version in use is in use at every worker (Unix times, this host's clock)
                  "weights": {role: {"received": s.pending.version if s.pending else -1,
                                     "received_at": s.received_at, "ready_at": s.ready_at,
                                     "in_use": gate.in_use(role), "in_use_at": gate.in_use_since(role)}
                              for role, s in shared.slots.items()}})

    # --- joining ----------------------------------------------------------------------------------------
    def join(self) -> list[Any]:
        """Late join: ask for what is current (the coordinator answers), until there is something to act
        with; then the liveliness tokens (keep the references). First of all bind this actor id to its
        secret (its first tickets query): before its liveliness token, and so its credits, show the id."""
        keys, shared, stop = self.keys, self.shared, self.stop
        bound = False
        while not stop.is_set() and not (bound and _ready(shared, self.roles)):
            bound = bound or self.fetch_tickets() >= 0
            for key in [keys.phase] + [keys.weights(r) for r in self.roles]:
                for reply in self.session.get(key, timeout=1.0):
                    if reply.ok is not None:
                        if key == keys.phase:
                            self.on_phase(reply.ok, trusted=True)  # the coordinator's queryable
                        else:
                            self.on_weights(reply.ok)
            self.take_weights()  # (what the subscriber queued meanwhile; none without the queue)
            if not _ready(shared, self.roles):
                stop.wait(0.2)
        # A hardware actor says so first (the coordinator then gives it only tickets of robot.phases, and
        # no sim evaluation starts); then the actor token that admits it.
        tokens = []
        if self.robot_id is not None:
            tokens.append(self.session.liveliness().declare_token(keys.alive("hardware", self.actor_id)))
            time.sleep(0.2)
        tokens.append(self.session.liveliness().declare_token(keys.alive(SERVICE, self.actor_id)))
        self.say(f"ready: phase {shared.phase.phase if shared.phase else None}, versions "
                 f"{ {r: shared.slots[r].version for r in self.roles} }")
        return tokens

    # --- the workers ------------------------------------------------------------------------------------
    def start_workers(self) -> None:
        cfg, svc = self.cfg, self.svc
        provenance: dict[str, Any] = {"actor_kind": self.kind, "robot_id": self.robot_id or ""}
        specs = [WorkerSpec(index=i, run_id=svc.run_id, actor_id=self.actor_id, seed=cfg.seed,
                            actor_seed=_actor_seed(self.actor_id), obs_dim=self.obs_dim, act_dim=self.act_dim,
                            batch_transitions=svc.batch_transitions, limits=self.limits, shape=self.shape,
                            arl=cfg.arl, env=cfg.env, provenance=provenance, hardware=self.robot_id is not None)
                 for i in range(self.n_workers)]
        if self.board is None:  # one env: a thread of this process
            self.threads = [threading.Thread(target=self._worker, args=(specs[0],), name="env-0", daemon=True)]
            self.threads[0].start()
        else:  # processes of their own, spawned (this process holds a Zenoh session: never forked)
            self.procs, self.threads = start_children(specs, self.step_gate, self.board, self, self.shape)

    def _worker(self, spec: WorkerSpec) -> None:
        if self.robot_id is not None:
            from services.actor.hardware import HardwareEnv, RobotLink  # pybullet: only on hardware

            hw = HardwareEnv(RobotLink(self.session, self.keys, self.robot_id, self.shared.drops), self.svc.robot,
                             self.cfg.env.kwargs, self.stop, self.say)
            self.hardware_envs.append(hw)
            env: Any = hw
        else:
            env = make_env(self.cfg.env)
        try:
            Worker(spec, env, self.step_gate, _LocalHost(self, self.shared.slots, self.step_gate, self.cfg.seed)).run()
        finally:
            env.close()

    def supervise(self) -> None:
        """Until the workers end: resend what the learners lack, confirm held announcements, pass a stop on."""
        for t in self.threads:
            while t.is_alive():
                t.join(0.05)
                self.take_weights()  # (the env thread takes them itself while it steps)
                self.resend()
                if self.gate.pending():
                    self.confirm_phase()
                if self.stop.is_set():
                    self.step_gate.stop()
                    with self.shared.lock:
                        self.shared.lock.notify_all()
        for i, proc in enumerate(self.procs):
            proc.join(5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)
            if proc.exitcode:
                self.say(f"env worker {i} exited with code {proc.exitcode}")

    # --- the workers' side (ActorSide) ------------------------------------------------------------------
    def take_work(self) -> Job | None:
        shared = self.shared
        while not self.stop.is_set():
            with shared.lock:
                work = shared.take_work(self.stop)
                if work is None:
                    return None
                if not isinstance(work, NeedIds):
                    episode_id = shared.next_episode
                    shared.next_episode += 1
            if isinstance(work, NeedIds):
                if self.fetch_tickets() <= 0:
                    self.stop.wait(0.05)  # not handed out yet (or the announcement ran ahead of it)
                continue
            if isinstance(work, EvalJob):
                return dataclasses.replace(work, episode_id=episode_id)
            (iteration, phase), ticket_id = work
            # the episode is known by its ticket: only this actor has it
            return TrainJob(iteration, phase, episode_id if ticket_id is None else ticket_id)
        return None

    def send_batch(self, batch: TransitionBatch) -> None:
        """Number, encode, publish and retain one worker's batch."""
        role = batch.role
        if role not in self.publishers:
            return  # a random adversary's transitions: no learner keeps them
        with self.send_lock:  # a worker's batch holds at most batch_transitions (its Batcher's capacity)
            payload = encode(dataclasses.replace(batch, seq=self.seq[role]), self.limits)
            self.publishers[role].put(payload)
            self.retain.sent(role, self.seq[role], payload)
            self.seq[role] += 1
            self.shared.batches_sent += 1
            self.shared.transitions_sent += batch.n

    def report(self, payload: bytes) -> None:
        with self.send_lock:
            self.episodes_pub.put(payload)

    def count(self, name: str, n: int = 1) -> None:
        shared = self.shared
        if name.startswith("drop:"):
            shared.drops.add(name.removeprefix("drop:"), n)
            return
        with shared.lock:
            if name == "abandoned":
                shared.episodes_abandoned += n
            elif name == "reported":
                shared.episodes_reported += n
            elif name == "eval":
                shared.eval_episodes += n

    def say(self, text: str) -> None:
        self._say(text)

    # --- leaving ----------------------------------------------------------------------------------------
    def resend(self) -> None:
        """A learner restarted from its checkpoint, or shows batches it never received (lost in transit):
        they go to it again (same seq, same bytes)."""
        again, missing = self.retain.take_pending(), self.retain.take_missing()
        if again or missing:
            with self.send_lock:
                for role, payload in again + missing:
                    self.publishers[role].put(payload)
        if again:
            self.say(f"sent {len(again)} batches again: a learner restarted from its checkpoint")
        if missing:
            self.say(f"resent {len(missing)} batches lost in transit: their learner had not received them "
                     f"{self.svc.resend_after_s:g} s after they were sent")

    def drain(self) -> None:
        """Done: stay until the learners confirm they hold every batch sent (their final checkpoint sets),
        sending again what they show missing -- a batch lost in the last seconds, or what a learner
        restarted at the end lost -- but no longer than done_wait_s (a learner gone for good)."""
        retain, stop, wait_s = self.retain, self.stop, self.svc.done_wait_s
        deadline = time.monotonic() + wait_s
        while retain.held() and not stop.is_set() and time.monotonic() < deadline:
            stop.wait(0.2)
            self.take_weights()  # a full weights queue would hold up Zenoh's thread, learners' statuses too
            self.resend()
        if retain.held():
            self.say(f"leaving with {retain.held()} batches their learners have not confirmed holding"
                     + ("" if stop.is_set() else f" after {wait_s:g} s"))

    def leave(self, tokens: list[Any]) -> None:
        gate, shared = self.step_gate, self.shared
        waits, wait_s = gate.waits
        self.say(f"stopping: {shared.episodes_reported} episodes, {gate.steps} steps, "
                 f"{shared.transitions_sent} transitions sent, {waits} waits for credit ({wait_s:.1f} s), "
                 f"{gate.swaps} weight swaps, dropped {shared.drops.snapshot()}")
        time.sleep(self.svc.linger_s)  # a closing session drops what is still queued: let it go out first
        for token in reversed(tokens):  # the actor token first, then the hardware one
            token.undeclare()


class _LocalHost:
    """The host of a worker thread in this process: the process's own weight slots."""

    def __init__(self, side: ActorNode, slots: dict[str, PolicySlot], gate: StepGate, seed: int) -> None:
        self.side, self.slots, self.gate, self.seed = side, slots, gate, seed
        self.take_work, self.send_batch = side.take_work, side.send_batch
        self.count, self.say = side.count, side.say
        self.limits = side.limits
        for role, slot in slots.items():
            slot.refresh(seed)
            gate.using(0, role, slot.version)

    def report(self, report: EpisodeReport) -> None:
        self.side.report(encode(report, self.limits))
        self.count("eval" if report.is_eval else "reported")

    def refresh(self, role: str) -> None:
        self.side.take_weights()
        slot = self.slots[role]
        if slot.pending is not None and slot.pending.version > slot.version and slot.refresh(self.seed):
            self.gate.using(0, role, slot.version)


def _ready(shared: Shared, roles: list[str]) -> bool:
    for role in roles:
        slot = shared.slots[role]
        slot.refresh(0)
        if slot.policy is None:
            return False
    return shared.phase is not None


def _actor_seed(actor_id: str) -> int:
    """A stable number from the actor id (Python's ``hash`` of a str changes between processes)."""
    h = 0
    for ch in actor_id.encode():
        h = (h * 131 + ch) % (2**31)
    return h
