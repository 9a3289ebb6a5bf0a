"""The actor: runs ARL episodes with the latest policies and sends what it saw. Torch-free on purpose.

One process, one Zenoh session, ``envs_per_actor`` env threads. An episode starts only on a ticket of
the coordinator's (:meth:`Shared.take_work`), and belongs to the ``(iteration, phase)`` of its ticket.
In the phase ``"evaluation"`` the threads run the evaluation starts the coordinator gave this actor
instead: the protagonist alone, deterministic, from ``eval_starts()[i]``, one report each, no
transitions, no credit.
Per episode (``common.arl.episode``): the adversary for ``H_A`` steps from ``mu_R``, then the
protagonist for ``H_P`` steps. Before every step the acting thread (``before_step``):

1. waits while the coordinator's credit does not allow another training step (flow control; it sends
   its unsent transitions first, so the learners can catch up on them);
2. swaps in the newest weights that arrived (never waiting for any);
3. notes the (iteration, phase) announced now: each transition carries it, with the acting version.

Transitions are sent per role in batches (full, at every episode end, when the announced phase changes,
and before waiting). After each finished episode one :class:`EpisodeReport`. When the phase is
``done`` or the process is asked to stop, the episode in progress is abandoned (never reported, so
never counted), everything produced is sent, and the session stays open ``linger_s`` before closing.
"""

from __future__ import annotations

import os
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import zenoh

from common.arl.episode import ADVERSARY, PROTAGONIST, EpisodeResult, explore, random_policy, run_episode
from common.envs.factory import make_env
from common.envs.starts import eval_starts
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
from common.robot_protocol import HardwareUnavailableError
from common.sac.numpy_policy import NumpyPolicy
from common.service_config import run_shape
from common.zenoh_session import open_session
from services.actor.retain import Retain
from services.guard import PhaseGate, network_shapes, weights_fit
from services.runtime import ServiceArgs, env_dims, log, stop_event

SERVICE = "actor"


class StopEpisodeError(Exception):
    """Raised inside a step when the run is over or the process stops: the episode is abandoned."""


class EvaluationStartedError(Exception):
    """Raised inside a training step when the phase is ``"evaluation"`` (free-running, or a ticket
    given up for this actor): the episode is abandoned, and the thread is free for the evaluation."""


@dataclass
class PolicySlot:
    """The newest weights received for one role (set by the subscriber) and the one in use."""

    pending: Weights | None = None
    version: int = -1
    policy: NumpyPolicy | None = None
    swaps: int = 0

    def offer(self, w: Weights) -> None:
        if self.pending is None or w.version > self.pending.version:
            self.pending = w  # a reference swap: atomic under the GIL; the acting thread picks it up

    def refresh(self, seed: int) -> None:
        """Swap in the pending weights if newer (between steps only)."""
        w = self.pending
        if w is not None and w.version > self.version:
            try:
                policy = NumpyPolicy(w.tensors, seed=seed + w.version)
            except ValueError:
                self.version = w.version  # malformed arrays: keep the old policy, do not retry
                return
            self.policy, self.version = policy, w.version
            self.swaps += 1


@dataclass
class Shared:
    """State shared by the env threads and the subscribers of one actor process."""

    actor_id: str
    lock: threading.Condition = field(default_factory=threading.Condition)
    phase: PhaseAnnouncement | None = None
    steps: int = 0
    """Training steps taken (both roles), what credits are compared with."""
    episodes_reported: int = 0
    episodes_abandoned: int = 0
    next_episode: int = 0
    started: dict[tuple[int, str], int] = field(default_factory=dict)
    """Training episodes started in the current ``(iteration, phase)``: what tickets are compared with."""
    eval_taken: set[tuple[int, int]] = field(default_factory=set)
    """``(eval_round, start index)`` evaluation episodes this process has started."""
    eval_episodes: int = 0
    hardware_eval_episodes: int = 0
    """A hardware actor's own evaluation episodes per round (``robot.eval_episodes``), from the training
    starts in turn: jobs with index ``-1 - i``."""
    ticket_pool: dict[tuple[int, str], list[int]] = field(default_factory=dict)
    """Ticket ids the coordinator gave this actor, not started yet, by ``(iteration, phase)``."""
    ticket_used: set[int] = field(default_factory=set)
    ticket_waits: int = 0
    ticket_wait_s: float = 0.0
    waits: int = 0
    wait_s: float = 0.0
    transitions_sent: int = 0
    batches_sent: int = 0
    slots: dict[str, PolicySlot] = field(default_factory=lambda: {PROTAGONIST: PolicySlot(), ADVERSARY: PolicySlot()})
    drops: DropCounter = field(default_factory=DropCounter)

    def on_phase(self, msg: PhaseAnnouncement) -> None:
        with self.lock:
            if self.phase is None or msg.seq > self.phase.seq:
                self.phase = msg
                self.lock.notify_all()

    def take_work(self, stop: threading.Event) -> tuple[tuple[int, str], int | None] | EvalJob | NeedIds | None:
        """Wait (lock held) for an evaluation start or a ticket: the job, or the ``(iteration, phase)`` of
        the training episode to start and its ticket id (None when free-running); :data:`NEED_IDS` when
        a ticket is announced whose id this actor has not fetched yet; None at the end."""
        t0 = time.monotonic()
        waited = False
        try:
            while not stop.is_set():
                p = self.phase
                if p is not None and p.phase in ("evaluation", "done") and p.eval_round > 0:
                    # a hardware actor's own evaluation episodes of this round (also when the sim round
                    # was over before this thread looked: the final round is followed by "done")
                    for i in range(self.hardware_eval_episodes):
                        if (p.eval_round, -1 - i) not in self.eval_taken:
                            self.eval_taken.add((p.eval_round, -1 - i))
                            return EvalJob(p.eval_round, p.eval_version, p.iteration, -1 - i)
                if p is None or p.phase == "done":
                    return None
                if p.phase == "evaluation":
                    for index in (p.eval_starts or {}).get(self.actor_id, ()):
                        if (p.eval_round, index) not in self.eval_taken:
                            self.eval_taken.add((p.eval_round, index))
                            return EvalJob(p.eval_round, p.eval_version, p.iteration, index)
                    waited = True
                    self.lock.wait(0.1)
                    continue
                tag = (p.iteration, p.phase)
                n = self.started.get(tag, 0)
                if p.tickets is None:
                    self.started = {tag: n + 1}
                    return tag, None
                if n < p.tickets.get(self.actor_id, 0):
                    pool = self.ticket_pool.get(tag)
                    if not pool:
                        return NEED_IDS  # fetched outside the lock, then asked again
                    ticket_id = pool.pop()
                    self.ticket_used.add(ticket_id)
                    self.started = {tag: n + 1}  # only the current phase's count matters
                    return tag, ticket_id
                waited = True
                self.lock.wait(0.1)
            return None
        finally:
            if waited:
                self.ticket_waits += 1
                self.ticket_wait_s += time.monotonic() - t0

    def allowed(self) -> bool:
        """Whether one more training step is within the credit (call with the lock held)."""
        p = self.phase
        if p is None or p.phase == "done":
            return False
        if p.credits is None:
            return True
        return self.steps < p.credits.get(self.actor_id, 0)


class NeedIds:
    """What :meth:`Shared.take_work` returns when the coordinator must be asked for ticket ids."""


NEED_IDS = NeedIds()


@dataclass(frozen=True)
class EvalJob:
    """One evaluation start to run: ``eval_starts()[index]`` with protagonist ``version``."""

    round: int
    version: int
    iteration: int
    index: int


class Batcher:
    """The unsent transitions of one role of one env thread."""

    def __init__(self, role: str, obs_dim: int, act_dim: int) -> None:
        self.role = role
        self.rows: list[tuple[Any, ...]] = []
        self.tag: tuple[int, str] | None = None
        self.obs_dim, self.act_dim = obs_dim, act_dim

    def batch(self, run_id: str, actor_id: str, seq: int, **provenance: str) -> TransitionBatch:
        cols = list(zip(*self.rows, strict=True))
        assert self.tag is not None
        return TransitionBatch(
            run_id=run_id, role=self.role, actor_id=actor_id, seq=seq,  # type: ignore[arg-type]
            iteration=self.tag[0], phase=self.tag[1],  # type: ignore[arg-type]
            episode_ids=np.array(cols[0], dtype=np.int64), policy_versions=np.array(cols[1], dtype=np.int64),
            obs=np.array(cols[2], dtype=np.float32).reshape(-1, self.obs_dim),
            actions=np.array(cols[3], dtype=np.float32).reshape(-1, self.act_dim),
            rewards=np.array(cols[4], dtype=np.float32),
            next_obs=np.array(cols[5], dtype=np.float32).reshape(-1, self.obs_dim),
            terminated=np.array(cols[6], dtype=bool), truncated=np.array(cols[7], dtype=bool),
            **provenance)  # type: ignore[arg-type]


def run(args: ServiceArgs) -> int:
    """The actor process: connect, then run episodes in ``envs_per_actor`` threads until the run is done."""
    cfg, svc = args.config, args.config.service
    actor_id = args.process_id
    say = log(SERVICE, actor_id)
    stop = stop_event()
    keys = RunKeys(svc.run_id)
    obs_dim, act_dim, _ = env_dims(cfg)
    shape = run_shape(cfg, obs_dim, act_dim)
    shared = Shared(actor_id)
    if args.extra.get("robot") is not None:
        shared.hardware_eval_episodes = svc.robot.eval_episodes
    secret = secrets.token_urlsafe(32)  # binds this actor id at the coordinator: only it gets its ticket ids
    learning_adversary = cfg.arl.adversary == "sac"
    roles_needed = [PROTAGONIST] + ([ADVERSARY] if learning_adversary else [])
    started = time.time()
    # A hardware actor (``--robot ID``, docs/robot.md): one env on the robot, behind the safety layer.
    robot_id: str | None = args.extra.get("robot")
    kind = "sim" if robot_id is None else "hardware"
    provenance: dict[str, Any] = {"actor_kind": kind, "robot_id": robot_id or ""}
    hardware_envs: list[Any] = []
    if robot_id is not None and svc.envs_per_actor != 1:
        say(f"a hardware actor steps one robot: envs_per_actor {svc.envs_per_actor} -> 1")

    if (insecure := svc.security_line()) is not None:
        say(insecure)
    gate = PhaseGate(shared.drops)
    nets = network_shapes(cfg, obs_dim, act_dim)
    principal = SERVICE if robot_id is None else "hardware_actor"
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
                    pool = shared.ticket_pool.setdefault((msg.iteration, msg.phase), [])
                    fresh = [i for i in msg.ids if i not in shared.ticket_used and i not in pool]
                    pool.extend(fresh)
                    shared.ticket_pool = {k: v for k, v in shared.ticket_pool.items()
                                          if k == (msg.iteration, msg.phase) or v}
                    new += len(fresh)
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

        def status() -> Status:
            p = shared.phase
            return Status(
                run_id=svc.run_id, service=SERVICE, process_id=actor_id, time=time.time(),
                counters={"steps": shared.steps, "episodes": shared.episodes_reported,
                          "episodes_abandoned": shared.episodes_abandoned, "ticket_waits": shared.ticket_waits,
                          "ticket_wait_s": shared.ticket_wait_s, "eval_episodes": shared.eval_episodes,
                          "credit_waits": shared.waits,
                          "credit_wait_s": shared.wait_s, "transitions_sent": shared.transitions_sent,
                          "batches_sent": shared.batches_sent, "batches_retained": retain.held(),
                          "batches_resent": retain.resent, "batches_resent_missing": retain.resent_missing,
                          "retain_overflow": retain.overflow,
                          "learner_restarts_seen": retain.restarts_seen,
                          "weight_swaps": sum(s.swaps for s in shared.slots.values()),
                          "protagonist_version": shared.slots[PROTAGONIST].version,
                          "adversary_version": shared.slots[ADVERSARY].version,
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
            if (role not in roles_needed or msg.service != f"learner_{role}"
                    or str(sample.key_expr) != keys.status(msg.service, msg.process_id)):
                shared.drops.add("wrong_key")
                return
            retain.learner_status(role, msg.info, msg.counters)

        session.declare_subscriber(keys.phase, on_phase)
        for role in roles_needed:
            session.declare_subscriber(keys.status_sub(f"learner_{role}"), on_learner_status)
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

        def send(batcher: Batcher) -> None:
            if not batcher.rows or batcher.role not in publishers:
                batcher.rows.clear()
                return
            with send_lock:
                for i in range(0, len(batcher.rows), svc.batch_transitions):
                    part = Batcher(batcher.role, obs_dim, act_dim)
                    part.rows, part.tag = batcher.rows[i:i + svc.batch_transitions], batcher.tag
                    payload = encode(part.batch(svc.run_id, actor_id, seq[batcher.role], **provenance),
                                     shape.limits)
                    publishers[batcher.role].put(payload)
                    retain.sent(batcher.role, seq[batcher.role], payload)
                    seq[batcher.role] += 1
                    shared.batches_sent += 1
                    shared.transitions_sent += len(part.rows)
            batcher.rows.clear()

        def worker(index: int) -> None:
            if robot_id is not None:
                from services.actor.hardware import HardwareEnv, RobotLink  # pybullet: only on hardware

                hw = HardwareEnv(RobotLink(session, keys, robot_id, shared.drops), svc.robot, cfg.env.kwargs,
                                 stop, say)
                hardware_envs.append(hw)
                env = RewardTap(hw)
            else:
                env = RewardTap(make_env(cfg.env))
            rng = np.random.default_rng([cfg.seed, _actor_seed(actor_id), index])
            random_adversary = random_policy(act_dim, rng) if cfg.arl.adversary == "random" else None
            batchers = {role: Batcher(role, obs_dim, act_dim) for role in (PROTAGONIST, ADVERSARY)}
            current: dict[str, Any] = {}

            def flush_all() -> None:
                for b in batchers.values():
                    send(b)

            def before_step(role: str) -> tuple[int, str]:
                """Flow control, weight swap and the phase tag of the step about to be taken."""
                with shared.lock:
                    if not shared.allowed() and not stop.is_set():
                        shared.waits += 1
                        t0 = time.monotonic()
                        shared.lock.release()
                        try:
                            flush_all()  # what the credit paid for goes out before waiting for more
                        finally:
                            shared.lock.acquire()
                        while not shared.allowed() and not stop.is_set() and not _done(shared):
                            shared.lock.wait(0.1)
                        shared.wait_s += time.monotonic() - t0
                    p = shared.phase
                    if stop.is_set() or p is None or p.phase == "done":
                        raise StopEpisodeError
                    if p.phase == "evaluation":
                        raise EvaluationStartedError
                    shared.steps += 1
                    tag = (p.iteration, p.phase)
                if robot_id is None:  # on hardware, weights change only between episodes
                    shared.slots[role].refresh(cfg.seed)
                env.role = role
                current["tag"] = tag
                return tag

            def acting(role: str) -> Any:
                def act(obs: np.ndarray) -> np.ndarray:
                    before_step(role)
                    if role == ADVERSARY and random_adversary is not None:
                        current["version"] = 0
                        return random_adversary(obs)
                    slot = shared.slots[role]
                    current["version"] = slot.version
                    assert slot.policy is not None
                    return slot.policy.act(obs, rng=rng)
                return act

            def sink(role: str, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray,
                     terminated: bool, truncated: bool) -> None:
                b = batchers[role]
                if not (np.all(np.isfinite(action)) and np.all(np.isfinite(obs)) and np.all(np.isfinite(next_obs))):
                    shared.drops.add("non_finite_transition")  # refused by the safety layer; never sent
                    return
                tag = current["tag"]
                if b.tag != tag:
                    send(b)  # a batch holds one (iteration, phase)
                    b.tag = tag
                b.rows.append((current["episode"], current["version"], obs, action, reward, next_obs,
                               terminated, truncated))
                if len(b.rows) >= svc.batch_transitions:
                    send(b)
                current["last_version"][role] = current["version"]

            def evaluate_start(job: EvalJob, episode_id: int) -> None:
                """One deterministic protagonist episode from an evaluation start, and its report."""
                slot = shared.slots[PROTAGONIST]
                deadline = time.monotonic() + 30.0
                slot.refresh(cfg.seed)
                while slot.version < job.version and not stop.is_set() and time.monotonic() < deadline:
                    time.sleep(0.01)  # the version under evaluation is on its way (announced first)
                    slot.refresh(cfg.seed)
                policy = slot.policy
                assert policy is not None
                if job.index >= 0:
                    start, name, start_index = eval_starts(env)[job.index], "eval", job.index
                else:  # a hardware actor's own: the reset distribution, the training starts in turn
                    train = env.get_wrapper_attr("train_starts")()
                    k = (-1 - job.index) % len(train)
                    start, name, start_index = train[k], f"train/{k}", -1
                try:
                    result = run_episode(env, lambda obs: policy.act(obs, deterministic=True), start=start)
                except HardwareUnavailableError as exc:
                    say(f"evaluation episode {episode_id} abandoned: {exc}")
                    return
                report = EpisodeReport(
                    run_id=svc.run_id, actor_id=actor_id, episode_id=episode_id, iteration=job.iteration,
                    phase="evaluation", is_eval=True, start=name, start_index=start_index,
                    protagonist_return=result.protagonist_return, adversary_return=0.0, success=result.success,
                    terminated=result.terminated, adversary_steps=0,
                    protagonist_steps=result.protagonist_steps, adversary_version=0,
                    protagonist_version=slot.version, actor_steps=shared.steps, handover=_handover(result),
                    **provenance, stop_reason=getattr(env.unwrapped, "stop_reason", ""))
                with send_lock:
                    episodes_pub.put(encode(report, shape.limits))
                with shared.lock:
                    shared.eval_episodes += 1

            protagonist = acting(PROTAGONIST)
            adversary = acting(ADVERSARY) if cfg.arl.adversary != "none" and robot_id is None else None
            if adversary is not None:
                adversary = explore(adversary, act_dim, cfg.arl.adversary_epsilon, rng)
            try:
                while not stop.is_set():
                    with shared.lock:
                        work = shared.take_work(stop)
                        if work is None:
                            break
                        if not isinstance(work, NeedIds):
                            episode_id = shared.next_episode
                            shared.next_episode += 1
                    if isinstance(work, NeedIds):
                        if fetch_tickets() <= 0:
                            stop.wait(0.05)  # not handed out yet (or the announcement ran ahead of it)
                        continue
                    if isinstance(work, EvalJob):
                        evaluate_start(work, episode_id)
                        continue
                    ticket, ticket_id = work
                    if ticket_id is not None:
                        episode_id = ticket_id  # the episode is known by its ticket: only this actor has it
                    current.clear()
                    current.update(episode=episode_id, episode_tag=ticket,
                                   last_version={PROTAGONIST: 0, ADVERSARY: 0})
                    env.returns = {PROTAGONIST: 0.0, ADVERSARY: 0.0}
                    if robot_id is not None:  # the episode's weights: the newest now, kept to its end
                        for slot in shared.slots.values():
                            slot.refresh(cfg.seed)
                    try:
                        acting_adversary = adversary
                        if adversary is not None and cfg.arl.random_adversary_episode(ticket[1], rng):
                            acting_adversary = explore(adversary, act_dim, 1.0, rng)  # uniform this episode
                        h_a = cfg.arl.draw_adversary_horizon(rng) if acting_adversary is not None else 0
                        result = run_episode(env, protagonist, acting_adversary, h_a,
                                             None, sink,
                                             seed=int(rng.integers(2**31)),
                                             adversary_repeat=cfg.arl.adversary_action_repeat)
                    except StopEpisodeError:
                        with shared.lock:
                            shared.episodes_abandoned += 1
                        break
                    except HardwareUnavailableError as exc:
                        say(f"episode {episode_id} abandoned: {exc}")
                        with shared.lock:
                            shared.episodes_abandoned += 1
                        flush_all()
                        if stop.is_set():
                            break
                        continue
                    except EvaluationStartedError:
                        with shared.lock:
                            shared.episodes_abandoned += 1
                        flush_all()
                        continue
                    flush_all()  # transitions go no later than the end of their episode
                    iteration, phase = current["episode_tag"]
                    with shared.lock:
                        total_steps = shared.steps
                    report = EpisodeReport(
                        run_id=svc.run_id, actor_id=actor_id, episode_id=episode_id, iteration=iteration,
                        phase=phase, is_eval=False, start="train", start_index=-1,
                        protagonist_return=result.protagonist_return, adversary_return=env.returns[ADVERSARY],
                        success=result.success, terminated=result.terminated,
                        adversary_steps=result.adversary_steps, protagonist_steps=result.protagonist_steps,
                        adversary_version=current["last_version"][ADVERSARY],
                        protagonist_version=current["last_version"][PROTAGONIST],
                        actor_steps=total_steps, handover=_handover(result),
                        **provenance, stop_reason=getattr(env.unwrapped, "stop_reason", ""))
                    with send_lock:
                        episodes_pub.put(encode(report, shape.limits))
                    with shared.lock:
                        shared.episodes_reported += 1
            finally:
                flush_all()  # whatever was produced goes out, even from an abandoned episode
                env.close()

        threads = [threading.Thread(target=worker, args=(i,), name=f"env-{i}", daemon=True)
                   for i in range(svc.envs_per_actor if robot_id is None else 1)]
        for t in threads:
            t.start()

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
                    with shared.lock:
                        shared.lock.notify_all()
        say(f"stopping: {shared.episodes_reported} episodes, {shared.steps} steps, "
            f"{shared.transitions_sent} transitions sent, {shared.waits} waits for credit ({shared.wait_s:.1f} s), "
            f"{sum(s.swaps for s in shared.slots.values())} weight swaps, dropped {shared.drops.snapshot()}")
        time.sleep(svc.linger_s)  # a closing session drops what is still queued: let it go out first
        token.undeclare()
        if hw_token is not None:
            hw_token.undeclare()
    return 0


class RewardTap(gym.Wrapper):
    """Sums the env's own reward per role: the report's ``adversary_return`` is the task reward over the
    adversary's steps (its training reward ``-V_P`` is its learner's to compute)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.role = PROTAGONIST
        self.returns = {PROTAGONIST: 0.0, ADVERSARY: 0.0}

    def step(self, action: Any) -> Any:
        out = self.env.step(action)
        self.returns[self.role] += float(out[1])
        return out


def _handover(result: EpisodeResult) -> tuple[float, ...]:
    """The report's hand-over state: where the protagonist took over (or the adversary ended the task)."""
    return () if result.handover is None else tuple(float(x) for x in np.asarray(result.handover).ravel())


def _done(shared: Shared) -> bool:
    return shared.phase is not None and shared.phase.phase == "done"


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
