"""A learner's core: replay, owed updates, versions, ingest and de-duplication, checkpoint-set decisions.

Plain data and plain methods: no Zenoh, no threads, no clock. Every event comes in as a method call with
the time ``now`` passed in (``time.time()`` seconds, the clock a status is stamped with), and
:meth:`LearnerCore.work` returns the :class:`Turn` it decided: weights to publish, a checkpoint set to
write, a status to publish, whether the learner's work is over. :mod:`services.learner_loop` is the Zenoh
adapter (receive -> core -> publish); ``tests/test_learner_core.py`` drives the core in milliseconds.

What it decides (docs/service.md):

1. **Ingest** every batch of every phase into the replay buffer: from admitted actors only (named in a
   credit by the coordinator: ``not_admitted``), each batch once (:class:`services.guard.SeqSeen`, by
   actor, seq and bytes: ``duplicate``), not too stale (``service.max_staleness_versions``: ``stale``).
2. **Owe**: each transition collected in this role's phase (its ``phase`` tag) owes ``updates_per_step``
   gradient steps by the one rule of :class:`common.arl.learner.RoleLearner` (``arl train``'s), so the
   updates-per-transition ratio is a setting and does not depend on how many actors send; each turn
   pays at most :data:`UPDATES_PER_TURN` of them, so ingesting stays prompt while a backlog is paid. The
   adversary samples with its rewards relabelled by the newest ``V_P`` received
   (:func:`common.arl.relabel.relabel_adversary`); until one has arrived it owes but does not update.
3. **Versions**: a new version every ``weights_every_updates`` updates, and once more when nothing is owed
   any more and the role's phase is over (the hand-over of the final version); the same version again
   every :data:`REPUBLISH_S` for whoever joined since. A restarted learner goes on above every version
   the run holds (:meth:`LearnerCore.run_holds`): receivers ignore a version they have seen.
4. **Checkpoint sets** (:mod:`common.checkpoint_set`: weights, optimiser, replay, counters and the
   batches seen per actor, of one moment) every ``checkpoint_every_updates`` and at exit; the status's
   ``durable`` is what the newest set holds (per actor, the last batch seq with every one before it), what
   actors' retain buffers trim against and resend above (services/actor/retain.py).
5. **Done** when the phase clock says ``done``, nothing is owed, nothing is queued, and no transition came
   for :data:`DRAIN_S` -- or, while an actor's stream has a hole (a batch lost in transit, which the actor
   sends again ``service.resend_after_s`` after it sent it), for :meth:`LearnerCore.drain_s`.
"""

from __future__ import annotations

import json
import secrets
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.arl.demonstrations import for_config as demonstrations_for
from common.arl.learner import RoleLearner, role_seed
from common.arl.relabel import relabel_adversary
from common.checkpoint_set import latest_set, write_set
from common.messages import DropCounter, PhaseAnnouncement, Status, TransitionBatch, Weights
from common.roles import DONE, PROTAGONIST, learner_service
from common.sac.networks import value_net_from_arrays
from common.sac.replay import Batch, ReplayBuffer
from common.service_config import ServiceRunConfig
from services.guard import SeqSeen, network_shapes, weights_fit
from services.runtime import counts_from_json, write_json_atomic

UPDATES_PER_TURN = 8
"""Gradient steps between two looks at the queue: ingesting stays prompt while a backlog is paid."""
REPUBLISH_S = 1.0
"""A learner that has not published for this long sends its current weights again (same version)."""
MAX_ACTORS_SHOWN = 1024
"""Most actors (the latest to send) whose ingested count the status carries (``ingested_by_actor``)."""
DRAIN_S = 1.0
"""After ``done``: how long without a transition before the learner's work is over."""
RESTARTED_DRAIN_S = 5.0
"""... and at least this long after the learner started: one restarted in a run's last seconds (or after
its end) waits for the actors, which stay at ``done`` until it confirms it holds what they sent
(``service.done_wait_s``), to send it again what its checkpoint set lacked."""
STALENESS_KEPT = 1000
"""Transitions whose staleness (versions behind, at ingest) the status's mean and max are over."""
RATE_WINDOW_S = 2.0
"""The window of the status's rates (``updates_per_s``, ``ingest_per_s``)."""


@dataclass
class Counters:
    """The learner's counts, checkpointed (``learner.json``'s ``counters``) and in every status."""

    ingested: int = 0
    """Transitions ingested (stale ones too: flow control counts them as done)."""
    ingested_own_phase: int = 0
    learned_transitions: int = 0
    """Transitions that owed updates (collected in the role's phase, once the buffer held ``learning_starts``)."""
    updates: int = 0
    version: int = 0
    value_version: int = 0
    batches: int = 0
    """Batches stored in the replay buffer."""
    seq_gaps: int = 0
    """Batch seqs not seen below the newest seen (lost in transit; a resent one fills its gap)."""



@dataclass
class Turn:
    """What one call decided; the adapter carries it out in this order: weights, checkpoint, status, logs."""

    logs: list[str] = field(default_factory=list)
    weights: list[Weights] = field(default_factory=list)
    """To publish: the policy on ``weights/<role>``, the protagonist's ``V_P`` on ``value/protagonist``."""
    checkpoint: bool = False
    """Write a checkpoint set now (:func:`save_set`)."""
    status: bool = False
    """Publish the status (:meth:`LearnerCore.status`, taken after the checkpoint: its ``durable`` is the new set's)."""
    finished: bool = False
    """The learner's work is over: write the last set (:meth:`LearnerCore.stop`) and leave."""


@dataclass
class Snapshot:
    """One moment of the learner, for a checkpoint set: ``learner.json`` and the set's meta."""

    learner: dict[str, Any]
    meta: dict[str, Any]
    watermarks: dict[str, int]


class _Rate:
    """A count's rate per second over the last :data:`RATE_WINDOW_S` (time passed in)."""

    def __init__(self) -> None:
        self.points: deque[tuple[float, float]] = deque()

    def __call__(self, now: float, count: float) -> float:
        self.points.append((now, count))
        while len(self.points) > 2 and self.points[0][0] < now - RATE_WINDOW_S:
            self.points.popleft()
        (t0, c0), (t1, c1) = self.points[0], self.points[-1]
        return (c1 - c0) / (t1 - t0) if t1 > t0 else 0.0


class LearnerCore:
    """One role's learner state and every decision it takes; see the module's docstring."""

    def __init__(self, cfg: ServiceRunConfig, role: str, obs_dim: int, act_dim: int, drops: DropCounter,
                 process_id: str | None = None, info: Mapping[str, Any] | None = None,
                 incarnation: str | None = None) -> None:
        """``info``: fixed entries of the status's ``info`` (the process's pid); ``incarnation``: new at
        every start (actors see a restart by it), 64 random bits by default."""
        self.cfg, self.svc, self.role = cfg, cfg.service, role
        self.service = learner_service(role)
        self.process_id = process_id or self.service
        self.drops = drops
        self.info = dict(info or {})
        self.incarnation = incarnation or secrets.token_hex(8)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.sac = cfg.protagonist if role == PROTAGONIST else cfg.adversary
        # demonstrations (an extension, off unless the config sets them): played through the task's env here
        self.learner = RoleLearner(obs_dim, act_dim, self.sac, role_seed(cfg.seed, role),
                                   relabel=None if role == PROTAGONIST else self._relabel,
                                   demonstrations=demonstrations_for(cfg, role))
        self.nets = network_shapes(cfg, obs_dim, act_dim)
        self.counters = Counters()
        self.replays = SeqSeen()
        self.by_actor: dict[str, int] = {}  # transitions ingested from each actor (the newest last)
        self.durable: dict[str, int] = {}  # per actor: what the newest checkpoint set holds (SeqSeen.watermarks)
        self.admitted: set[str] = set()  # actors named in the coordinator's credits (ever): the only ones ingested
        self.phase: PhaseAnnouncement | None = None
        self.value: Weights | None = None  # the newest V_P received (the adversary's)
        self.value_net: Any = None  # ... and as a torch net, once built
        self.value_net_version = -1
        self.staleness: deque[int] = deque(maxlen=STALENESS_KEPT)
        self.rates = {"updates": 0.0, "ingest": 0.0}  # as of the last status published
        self._update_rate, self._ingest_rate = _Rate(), _Rate()
        self.since_publish = 0
        self.since_checkpoint = 0
        self.last_ingest = 0.0
        self.started_at = -float("inf")  # (start() sets it)
        self.next_republish = 0.0
        self.next_status = 0.0

    # --- events -----------------------------------------------------------------------------------------

    def sender_ok(self, msg: TransitionBatch, key_actor: str | None) -> bool:
        """A batch of this role, on its own actor's key (``wrong_sender`` otherwise). Reads no state."""
        if msg.role != self.role or key_actor != msg.actor_id:
            self.drops.add("wrong_sender")
            return False
        return True

    def phase_applied(self, msg: PhaseAnnouncement) -> None:
        """The announcement the phase gate applied (services/guard.py ``PhaseGate``)."""
        self.phase = msg
        self.admitted.update(msg.credits or ())  # whom the coordinator has given credit: the actors it admitted

    def value_received(self, msg: Weights) -> None:
        """A ``V_P`` on ``value/protagonist`` (the adversary's relabelling)."""
        if msg.net != "value" or msg.role != PROTAGONIST:
            self.drops.add("wrong_key")
        elif not weights_fit(msg, self.nets):
            self.drops.add("wrong_shape")
        elif self.value is None or msg.version > self.value.version:
            self.value = msg

    def run_holds(self, held: Weights) -> str | None:
        """Late join: the run (the coordinator) holds version ``held`` of this role's policy. A restarted
        learner goes on above every version it published before. Returns a log line when it moved."""
        if held.role != self.role or held.net != "policy" or held.version < self.counters.version:
            return None
        self.counters.version = held.version + 1
        return f"the run already has version {held.version} of {self.role}: going on from {held.version + 1}"

    def ingest(self, batch: TransitionBatch, data: bytes, now: float) -> bool:
        """One batch (``data``: its bytes, which tell a replay). Returns whether its rows were stored."""
        c = self.counters
        if self.phase is not None and self.phase.credits is not None and batch.actor_id not in self.admitted:
            self.drops.add("not_admitted")  # no credit was ever given to it: not an actor of this run
            return False
        if not self.replays.first_time(batch.actor_id, batch.seq, data):
            self.drops.add("duplicate")  # this very batch was ingested already (a replay)
            return False
        c.ingested += batch.n  # stale ones too: flow control counts them as done
        self.by_actor[batch.actor_id] = self.by_actor.pop(batch.actor_id, 0) + batch.n  # (the newest last)
        self.last_ingest = now
        max_stale = self.svc.max_staleness_versions
        if max_stale and c.version - int(batch.policy_versions.min()) > max_stale:
            self.drops.add("stale")
            return False
        c.seq_gaps = self.replays.holes()  # a batch lost in transit (a resent one fills it)
        own = batch.phase == self.role
        learnable = self.learner.store(batch.obs, batch.actions, batch.rewards, batch.next_obs,
                                       batch.terminated, batch.truncated, learn=own)
        c.batches += 1
        self.staleness.extend((c.version - batch.policy_versions).tolist())
        if own:
            c.ingested_own_phase += batch.n
            c.learned_transitions += learnable
        return True

    # --- decisions --------------------------------------------------------------------------------------

    def start(self, now: float) -> Turn:
        """The loop begins: publish the current version (0, or the resumed one, or above the run's)."""
        self.last_ingest = now
        self.started_at = now
        self.next_republish = now + REPUBLISH_S
        return Turn(logs=[f"ready: obs_dim {self.obs_dim}, act_dim {self.act_dim}, "
                          f"updates_per_step {self.sac.updates_per_step}"], weights=self._weights())

    def idle(self) -> bool:
        """Nothing owed: the loop may wait for the next batch."""
        return self.learner.owed < 1.0

    def work(self, now: float, queued: int) -> Turn:
        """One turn after an ingest: pay a few owed updates, then what is due (``queued``: messages waiting)."""
        turn = Turn()
        c, svc = self.counters, self.svc
        self._adopt_value()
        can_update = self.role == PROTAGONIST or self.value_net is not None
        n = self.learner.pay(UPDATES_PER_TURN) if can_update else 0
        c.updates = self.learner.updates
        self.since_publish += n
        self.since_checkpoint += n
        phase = self.phase
        my_phase_over = phase is not None and phase.phase != self.role
        if self.since_publish >= svc.weights_every_updates or (self.since_publish and self.idle() and my_phase_over):
            c.version += 1
            turn.weights = self._weights()
            self.since_publish = 0
            self.next_republish = now + REPUBLISH_S
        elif now >= self.next_republish:
            turn.weights = self._weights()  # the same version again: whoever joined (or restarted) since gets it
            self.next_republish = now + REPUBLISH_S
        if self.since_checkpoint >= svc.checkpoint_every_updates:
            turn.checkpoint = True
            self.since_checkpoint = 0
        if now >= self.next_status:
            self.next_status = now + svc.status_every_s
            self.rates = {"updates": self._update_rate(now, c.updates), "ingest": self._ingest_rate(now, c.ingested)}
            turn.status = True
        turn.finished = (phase is not None and phase.phase == DONE and self.idle() and queued == 0
                         and now - self.last_ingest > self.drain_s() and now - self.started_at > RESTARTED_DRAIN_S)
        return turn

    def drain_s(self) -> float:
        """After ``done``, how long without a transition before the work is over: :data:`DRAIN_S`, or while a
        batch is missing below an actor's newest, long enough for that actor to send it again. It does so
        ``resend_after_s`` after it last sent it (looking a tenth of that late at most, on a status that
        comes within ``status_every_s`` < ``resend_after_s``): at most 2 x ``resend_after_s`` after the
        newer batch that showed the hole arrived. Without it a batch lost in a router outage in the run's
        last seconds was missing from the final checkpoint set (seen once in CI: ``seq_gaps`` 1)."""
        resend = self.svc.resend_after_s
        if resend > 0 and self.replays.open_holes():
            return 2 * resend + DRAIN_S
        return DRAIN_S

    def stop(self) -> Turn:
        """The loop ends (done, or a signal): the last checkpoint set and status, and a summary line."""
        c = self.counters
        return Turn(logs=[f"stopping: {c.ingested} transitions ingested, {c.updates} updates, version {c.version}, "
                          f"dropped {self.drops.snapshot()}"], checkpoint=True, status=True)

    def status(self, now: float, queued: int) -> Status:
        """The status (answered to queries at any moment, before the first turn too)."""
        st = self.staleness
        return Status(run_id=self.svc.run_id, service=self.service, process_id=self.process_id, time=now,
                      counters={**asdict(self.counters), "backlog": self.learner.owed / self.sac.updates_per_step,
                                "queue": queued, "buffer": len(self.learner.buffer),
                                "updates_per_s": self.rates["updates"], "ingest_per_s": self.rates["ingest"],
                                "staleness_mean": float(np.mean(st)) if st else 0.0,
                                "staleness_max": int(max(st)) if st else 0},
                      dropped=self.drops.snapshot(),
                      info={**self.info, "role": self.role, "phase": None if self.phase is None else self.phase.phase,
                            "losses": dict(self.learner.last_losses),
                            "ingested_by_actor": dict(list(self.by_actor.items())[-MAX_ACTORS_SHOWN:]),
                            "incarnation": self.incarnation,
                            # per actor, the last batch seq its newest checkpoint set holds (with every
                            # one before it): actors keep what is above it, and send it again when the
                            # incarnation changes (services/actor/retain.py)
                            **({"durable": dict(self.durable)} if self.svc.checkpoint_replay else {}),
                            # per actor, its newest seq and the holes below it: actors send again a
                            # batch lost in transit (services/actor/retain.py)
                            "received": self.replays.received()})

    # --- checkpoint sets --------------------------------------------------------------------------------

    def snapshot(self, now: float) -> Snapshot:
        """What a checkpoint set of this moment holds besides the agent and the replay."""
        c = self.counters
        learner = {"counters": asdict(c), "owed": self.learner.owed, "time": now, "seen": self.replays.to_json(),
                   "by_actor": dict(self.by_actor)}
        return Snapshot(learner, {"role": self.role, "updates": c.updates, "version": c.version,
                                  "ingested": c.ingested}, self.replays.watermarks())

    def checkpointed(self, snap: Snapshot) -> None:
        """The set of ``snap`` is written (switched to): its watermarks are durable."""
        self.durable = dict(snap.watermarks)

    def restore(self, saved: Mapping[str, Any], buffer: ReplayBuffer | None, where: str) -> str:
        """Resume from a checkpoint set's ``learner.json`` (and its replay, where it holds one); the agent is
        loaded by the caller. Returns the log line."""
        self.counters = counts_from_json(Counters, saved["counters"])
        self.learner.owed = float(saved["owed"])
        self.learner.updates = self.counters.updates
        if buffer is not None:
            self.learner.buffer = buffer
        self.replays = SeqSeen.from_json(saved.get("seen", {}))
        self.by_actor = {str(k): int(v) for k, v in saved.get("by_actor", {}).items()}
        self.durable = self.replays.watermarks()
        return f"resumed from {where}: {self.counters.updates} updates, version {self.counters.version}"

    # --- inside -----------------------------------------------------------------------------------------

    def _weights(self) -> list[Weights]:
        c = self.counters
        out = [Weights(run_id=self.svc.run_id, role=self.role, net="policy", version=c.version,  # type: ignore[arg-type]
                       tensors=self.learner.agent.export_policy(), meta={"activation": "relu", "squash": "tanh"})]
        if self.role == PROTAGONIST:
            c.value_version = c.version
            out.append(Weights(run_id=self.svc.run_id, role=self.role, net="value",  # type: ignore[arg-type]
                               version=c.value_version, tensors=self.learner.agent.export_value(),
                               meta={"activation": "relu"}))
        return out

    def _adopt_value(self) -> None:
        """The adversary: build the newest ``V_P`` received as a net (``bad_value_net`` when it cannot be)."""
        value = self.value
        if value is None or value.version == self.value_net_version:
            return
        self.value_net_version = value.version
        try:
            # the decoded arrays are read-only views of the message: torch wants its own copy
            self.value_net = value_net_from_arrays({k: np.array(v) for k, v in value.tensors.items()})
            self.counters.value_version = value.version
        except ValueError:
            self.drops.add("bad_value_net")

    def _relabel(self, batch: Batch) -> Batch:
        return relabel_adversary(batch, self.value_net)


def save_set(core: LearnerCore, ckpt_dir: Path, now: float) -> None:
    """Write one checkpoint set of ``core`` (agent, ``learner.json``, and the replay where the run keeps it)."""
    snap = core.snapshot(now)
    writers: dict[str, Callable[[Path], None]] = {
        "agent.npz": core.learner.agent.save_checkpoint,
        "learner.json": lambda path: write_json_atomic(path, snap.learner)}
    if core.svc.checkpoint_replay:
        writers["replay.npz"] = core.learner.buffer.save
    write_set(ckpt_dir, writers, meta=snap.meta)
    core.checkpointed(snap)


def load_set(core: LearnerCore, ckpt_dir: Path) -> str | None:
    """Resume ``core`` from the newest intact set under ``ckpt_dir``, all of it; the log line, or None."""
    found = latest_set(ckpt_dir)
    if found is None:
        return None
    core.learner.agent.load_checkpoint(found.file("agent.npz"))
    buffer = ReplayBuffer.load(found.file("replay.npz")) if found.has("replay.npz") else None
    return core.restore(json.loads(found.file("learner.json").read_text()), buffer, str(found.path))


__all__ = ["DRAIN_S", "REPUBLISH_S", "RESTARTED_DRAIN_S", "UPDATES_PER_TURN", "Counters", "LearnerCore", "Snapshot",
           "Turn", "load_set", "save_set"]
