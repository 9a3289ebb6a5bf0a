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
from collections.abc import Callable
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
from common.zenoh_session import open_session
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
    cfg, svc = args.config, args.config.service
    actor_id = args.process_id
    say = log(SERVICE, actor_id)
    stop = stop_event()
    keys = RunKeys(svc.run_id)
    obs_dim, act_dim, _ = env_dims(cfg)
    shape = run_shape(cfg, obs_dim, act_dim)
    # A hardware actor (``--robot ID``, docs/robot.md): one env on the robot, behind the safety layer.
    robot_id: str | None = args.extra.get("robot")
    n_workers = svc.envs_per_actor if robot_id is None else 1
    step_gate = StepGate(n_workers)
    shared = Shared(actor_id, gate=step_gate)
    if robot_id is not None:
        shared.hardware_eval_episodes = svc.robot.eval_episodes
    secret = secrets.token_urlsafe(32)  # binds this actor id at the coordinator: only it gets its ticket ids
    roles_needed: list[str] = list(learners_for(cfg))  # whose weights it waits for, whose transitions it sends
    started = time.time()
    kind = "sim" if robot_id is None else "hardware"
    provenance: dict[str, Any] = {"actor_kind": kind, "robot_id": robot_id or ""}
    hardware_envs: list[Any] = []
    if robot_id is not None and svc.envs_per_actor != 1:
        say(f"a hardware actor steps one robot: envs_per_actor {svc.envs_per_actor} -> 1")

    if (insecure := svc.security_line()) is not None:
        say(insecure)
    gate = PhaseGate(shared.drops)
    nets = network_shapes(cfg, obs_dim, act_dim)
    principal = actor_principal(svc.credentials, actor_id, hardware=robot_id is not None)  # its own, or shared
    if not svc.insecure:
        say(f"authenticates as {principal}")
    # workers in processes of their own read the weights from shared memory, sized for the run's policies
    board = None if n_workers == 1 else WeightBoard(
        65536 + max(4 * sum(int(np.prod(s)) for s in nets[(r, "policy")].values()) for r in (PROTAGONIST, ADVERSARY)))
    # A worker thread holds the GIL between steps: Zenoh's callbacks (weights, phase, status queries) get
    # it within this long (Python's default is 5 ms, two such waits a weight version's propagation).
    sys.setswitchinterval(0.0005)
    with open_session(svc.zenoh_client(args.connect, principal)) as session:
        def on_phase(sample: zenoh.Sample, trusted: bool = False) -> None:
            msg = decode_or_drop(sample.payload.to_bytes(), shape, PhaseAnnouncement, shared.drops)
            if msg is not None and gate.offer(msg, trusted) is not None:
                shared.on_phase(msg)

        def confirm_phase() -> None:
            """Ask the coordinator about announcements held by the gate (``done``, a jump in seq)."""
            replies = []
            for reply in session.get(keys.phase, timeout=1.0):
                if reply.ok is not None:
                    msg = decode_or_drop(reply.ok.payload.to_bytes(), shape, PhaseAnnouncement, shared.drops)
                    if msg is not None:
                        replies.append(msg)
            applied = gate.resolve(replies)
            if applied is not None:
                shared.on_phase(applied)

        def fetch_tickets() -> int:
            """Ask the coordinator (privately: a query with this actor's secret) for its ticket ids; the new
            ones go to the pool of their ``(iteration, phase)``. Returns how many were new, -1 without a reply."""
            ask = encode(Tickets(run_id=svc.run_id, actor_id=actor_id, secret=secret, iteration=0,
                                 phase="adversary", ids=()), shape.limits)
            new = -1
            for reply in session.get(keys.tickets(actor_id), payload=ask, timeout=2.0):
                if reply.ok is None:
                    continue
                msg = decode_or_drop(reply.ok.payload.to_bytes(), shape, Tickets, shared.drops)
                if msg is None or msg.actor_id != actor_id:
                    continue
                new = max(new, 0)
                with shared.lock:
                    new += shared.add_tickets(msg)
            return new

        def on_weights(sample: zenoh.Sample) -> None:
            msg = decode_or_drop(sample.payload.to_bytes(), shape, Weights, shared.drops)
            if msg is None:
                return
            if msg.net != "policy" or str(sample.key_expr) != keys.weights(msg.role):
                shared.drops.add("wrong_key")
            elif not weights_fit(msg, nets):
                shared.drops.add("wrong_shape")  # another architecture: never adopted
            else:
                shared.slots[msg.role].offer(msg)
                if board is not None and not board.post(msg.role, msg.version, sample.payload.to_bytes()):
                    shared.drops.add("too_large")

        def status() -> Status:
            p = shared.phase
            return Status(
                run_id=svc.run_id, service=SERVICE, process_id=actor_id, time=time.time(),
                counters={"steps": step_gate.steps, "episodes": shared.episodes_reported,
                          "episodes_abandoned": shared.episodes_abandoned, "ticket_waits": shared.ticket_waits,
                          "ticket_wait_s": shared.ticket_wait_s, "eval_episodes": shared.eval_episodes,
                          "credit_waits": step_gate.waits[0],
                          "credit_wait_s": step_gate.waits[1], "transitions_sent": shared.transitions_sent,
                          "batches_sent": shared.batches_sent, "batches_retained": retain.held(),
                          "batches_resent": retain.resent, "batches_resent_missing": retain.resent_missing,
                          "retain_overflow": retain.overflow,
                          "learner_restarts_seen": retain.restarts_seen,
                          "weight_swaps": step_gate.swaps,
                          # the version every worker acts with (the oldest in use)
                          "protagonist_version": step_gate.in_use(PROTAGONIST),
                          "adversary_version": step_gate.in_use(ADVERSARY),
                          "uptime_s": time.time() - started,
                          **{f"safety_{k}": v for e in hardware_envs for k, v in e.safety.counts.items()},
                          **{f"stop_{k}": v for e in hardware_envs for k, v in e.stops.items()},
                          **({"safety_commands": sum(e.safety.commands for e in hardware_envs)}
                             if hardware_envs else {})},
                dropped=shared.drops.snapshot(),
                info={"pid": os.getpid(), "phase": p.phase if p else None, "kind": kind, "robot_id": robot_id,
                      "credit": (p.credits or {}).get(actor_id) if p else None})

        def on_status_query(query: zenoh.Query) -> None:
            query.reply(keys.status(SERVICE, actor_id), encode(status(), shape.limits))

        retain = Retain(actor_id, svc.retain_batches, svc.resend_after_s)

        def on_learner_status(sample: zenoh.Sample) -> None:
            msg = decode_or_drop(sample.payload.to_bytes(), shape, Status, shared.drops)
            if msg is None:
                return
            role = msg.service.removeprefix("learner_")  # ids are checked by the decoder
            if (role not in roles_needed or msg.service != learner_service(role)
                    or str(sample.key_expr) != keys.status(msg.service, msg.process_id)):
                shared.drops.add("wrong_key")
                return
            retain.learner_status(role, msg.info, msg.counters)

        session.declare_subscriber(keys.phase, on_phase)
        for role in roles_needed:
            session.declare_subscriber(keys.status_sub(learner_service(role)), on_learner_status)
        session.declare_subscriber(keys.weights_sub(), on_weights)
        session.declare_queryable(keys.status(SERVICE, actor_id), on_status_query)
        publishers = {role: session.declare_publisher(keys.transitions(role, actor_id),
                                                      congestion_control=zenoh.CongestionControl.BLOCK)
                      for role in roles_needed}
        episodes_pub = session.declare_publisher(keys.episodes(actor_id),
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
        # Late join: ask for what is current (the coordinator answers), until there is something to act with.
        # First of all bind this actor id to its secret (its first tickets query): before its liveliness
        # token, and so its credits, show the id to anyone.
        bound = False
        while not stop.is_set() and not (bound and _ready(shared, roles_needed)):
            bound = bound or fetch_tickets() >= 0
            for key in [keys.phase] + [keys.weights(r) for r in roles_needed]:
                for reply in session.get(key, timeout=1.0):
                    if reply.ok is not None:
                        if key == keys.phase:
                            on_phase(reply.ok, trusted=True)  # the coordinator's queryable
                        else:
                            on_weights(reply.ok)
            if not _ready(shared, roles_needed):
                stop.wait(0.2)
        # A hardware actor says so first (the coordinator then gives it only tickets of robot.phases, and
        # no sim evaluation starts); then the actor token that admits it.
        hw_token = (session.liveliness().declare_token(keys.alive("hardware", actor_id))
                    if robot_id is not None else None)
        if hw_token is not None:
            time.sleep(0.2)
        token = session.liveliness().declare_token(keys.alive(SERVICE, actor_id))  # keep the reference
        say(f"ready: phase {shared.phase.phase if shared.phase else None}, versions "
            f"{ {r: shared.slots[r].version for r in roles_needed} }")

        seq = {role: seq_start(started) for role in roles_needed}  # a restart of this id never reuses one
        send_lock = threading.Lock()

        def send_batch(batch: TransitionBatch) -> None:
            """Number, encode, publish and retain one worker's batch."""
            role = batch.role
            if role not in publishers:
                return  # a random adversary's transitions: no learner keeps them
            with send_lock:  # a worker's batch holds at most batch_transitions (its Batcher's capacity)
                payload = encode(dataclasses.replace(batch, seq=seq[role]), shape.limits)
                publishers[role].put(payload)
                retain.sent(role, seq[role], payload)
                seq[role] += 1
                shared.batches_sent += 1
                shared.transitions_sent += batch.n

        def report(payload: bytes) -> None:
            with send_lock:
                episodes_pub.put(payload)

        side = _Side(shared, stop, say, fetch_tickets, send_batch, report, shape.limits)
        specs = [WorkerSpec(index=i, run_id=svc.run_id, actor_id=actor_id, seed=cfg.seed,
                            actor_seed=_actor_seed(actor_id), obs_dim=obs_dim, act_dim=act_dim,
                            batch_transitions=svc.batch_transitions, limits=shape.limits, shape=shape, arl=cfg.arl,
                            env=cfg.env, provenance=provenance, hardware=robot_id is not None)
                 for i in range(n_workers)]
        threads: list[threading.Thread] = []
        procs: list[Any] = []
        if board is None:  # one env: a thread of this process
            def worker() -> None:
                if robot_id is not None:
                    from services.actor.hardware import HardwareEnv, RobotLink  # pybullet: only on hardware

                    hw = HardwareEnv(RobotLink(session, keys, robot_id, shared.drops), svc.robot, cfg.env.kwargs,
                                     stop, say)
                    hardware_envs.append(hw)
                    env: Any = hw
                else:
                    env = make_env(cfg.env)
                try:
                    Worker(specs[0], env, step_gate, _LocalHost(side, shared.slots, step_gate, cfg.seed)).run()
                finally:
                    env.close()

            threads = [threading.Thread(target=worker, name="env-0", daemon=True)]
            threads[0].start()
        else:  # processes of their own, spawned (this process holds a Zenoh session: never forked)
            procs, threads = start_children(specs, step_gate, board, side, shape)

        def resend() -> None:
            """A learner restarted from its checkpoint, or shows batches it never received (lost in transit):
            they go to it again (same seq, same bytes)."""
            again, missing = retain.take_pending(), retain.take_missing()
            if again or missing:
                with send_lock:
                    for role, payload in again + missing:
                        publishers[role].put(payload)
            if again:
                say(f"sent {len(again)} batches again: a learner restarted from its checkpoint")
            if missing:
                say(f"resent {len(missing)} batches lost in transit: their learner had not received them "
                    f"{svc.resend_after_s:g} s after they were sent")

        for t in threads:
            while t.is_alive():
                t.join(0.2)
                resend()
                if gate.pending():
                    confirm_phase()
                if stop.is_set():
                    step_gate.stop()
                    with shared.lock:
                        shared.lock.notify_all()
        for i, proc in enumerate(procs):
            proc.join(5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)
            if proc.exitcode:
                say(f"env worker {i} exited with code {proc.exitcode}")
        # Done: stay until the learners confirm they hold every batch sent (their final checkpoint sets),
        # sending again what they show missing -- a batch lost in the last seconds, or what a learner
        # restarted at the end lost -- but no longer than done_wait_s (a learner gone for good).
        deadline = time.monotonic() + svc.done_wait_s
        while retain.held() and not stop.is_set() and time.monotonic() < deadline:
            stop.wait(0.2)
            resend()
        if retain.held():
            say(f"leaving with {retain.held()} batches their learners have not confirmed holding"
                + ("" if stop.is_set() else f" after {svc.done_wait_s:g} s"))
        waits, wait_s = step_gate.waits
        say(f"stopping: {shared.episodes_reported} episodes, {step_gate.steps} steps, "
            f"{shared.transitions_sent} transitions sent, {waits} waits for credit ({wait_s:.1f} s), "
            f"{step_gate.swaps} weight swaps, dropped {shared.drops.snapshot()}")
        time.sleep(svc.linger_s)  # a closing session drops what is still queued: let it go out first
        token.undeclare()
        if hw_token is not None:
            hw_token.undeclare()
    return 0


class _Side:
    """What this actor process does for its workers (:class:`services.actor.worker.ActorSide`): jobs from
    :meth:`Shared.take_work`, batches and reports out (:func:`run`'s publishers), counts."""

    def __init__(self, shared: Shared, stop: threading.Event, say: Callable[[str], None],
                 fetch_tickets: Callable[[], int], send_batch: Callable[[TransitionBatch], None],
                 report: Callable[[bytes], None], limits: Any) -> None:
        self.shared, self.stop, self._say, self.fetch_tickets = shared, stop, say, fetch_tickets
        self.actor_id = shared.actor_id
        self.limits = limits
        self.send_batch, self.report = send_batch, report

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


class _LocalHost:
    """The host of a worker thread in this process: the process's own weight slots."""

    def __init__(self, side: _Side, slots: dict[str, PolicySlot], gate: StepGate, seed: int) -> None:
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
