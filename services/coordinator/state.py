"""The coordinator's core: the phase clock, membership, tickets, credits, evaluation rounds, counts, leases.

Plain data and plain methods: no Zenoh, no threads, no clock. Every event comes in as a method call
with the time ``now`` passed in (seconds; :mod:`services.coordinator.loop` passes ``time.time()``, the
clock the learners stamp their status with), and each call returns the :class:`Decisions` it made:
announcements to publish, log and metrics lines, whether to persist the state, an evaluation to write.
The loop (the Zenoh adapter) decodes what arrives, calls the core, and carries the decisions out; the
unit tests (``tests/test_coordinator_state.py``) drive the core directly, in milliseconds.

What it decides (docs/service.md, docs/protocol.md section 8):

- **Counts**: each episode report counts once, in the ``(iteration, phase)`` of its ticket, and only on a
  ticket id given to that very actor (de-duplicated by ``(actor_id, episode_id)``).
- **Tickets**: the admitted actors together never hold more unfinished tickets than the phase still needs
  (``quota - counted``), at most ``envs_per_actor`` each, fewest first; an actor that leaves (or whose
  lease expires) gives its unfinished ones up, and the others get them.
- **Credits**: the actors together may be at most ``max_lag_steps`` training steps ahead of what the
  learners have ingested and paid the updates for; new allowance is shared among the actors holding
  tickets, an actor without one gives back what it has not used, and the credit of actors that died is
  written off.
- **Leases** (issue #10, liveness): a ticket is a lease. An actor that holds tickets (or evaluation starts)
  and shows no progress -- no episode report, no transition of its reaching a learner (the learners'
  per-actor ``ingested_by_actor``) -- for ``ticket_lease_s`` of lease time loses them to the others
  (counted, logged) and gets no new tickets or credit until it shows progress. Lease time runs only while
  the learners are caught up (each present, reporting, and owing no update): while they are behind, an
  actor waiting for credit is waiting for them, not stalling.
- **Learner stalls**: a learner that owes updates (backlog) and whose ``updates`` counter has not advanced
  for ``learner_stall_s`` (or that has sent no status, or left, that long) is named in the status's
  ``notices`` ("waiting for learner_protagonist: no update for 40 s").
- **Evaluation rounds** (:class:`services.coordinator.evaluation.EvalRound`), opened after every
  ``eval.every_iterations`` iterations and at the end.
"""

from __future__ import annotations

import hmac
import secrets
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from common.arl.schedule import PhaseClock
from common.keys import RunKeys
from common.messages import (
    ACTOR_KINDS,
    DropCounter,
    EpisodeReport,
    Phase,
    PhaseAnnouncement,
    StartRepr,
    Status,
    Tickets,
    Weights,
)
from common.roles import ADVERSARY, PROTAGONIST, ClockPhase, learner_service, learners_for
from common.service_config import DONE_WAIT_MAX_S, ServiceRunConfig
from services.coordinator.evaluation import EVALUATION, EvalRound, Evaluation
from services.runtime import counts_from_json

SERVICE = "coordinator"
HANDOVER_TIMEOUT_S = 15.0
"""Longest wait for a learner's final version before evaluating with what is there."""
EXIT_TIMEOUT_S = DONE_WAIT_MAX_S + 10.0
"""Longest wait, once done, for learners and actors to leave (an actor may wait ``service.done_wait_s`` for
its learners to confirm what it sent)."""
PROGRESS_EVERY_S = 1.0
"""Period of the ``progress`` metrics line."""
FRESH_STATUS_S = 1.0
"""A learner whose last status is older than this (or ten status periods) is not known to be caught up."""
MAX_LEASE_STEP_S = 1.0
"""Most lease time one tick adds: a coordinator that was itself frozen saw nobody, so blames nobody."""
RESUME_SEQ_GAP = 1_000_000
"""Added to the saved ``seq`` on resume: more than it announces between two state files (20 Hz for 13 h)."""


@dataclass
class Decisions:
    """What one event made the core decide; the adapter carries it out in this order: logs, metrics,
    announcements (encoded and published), the evaluation (``evaluations.json``), the state file."""

    announcements: list[PhaseAnnouncement] = field(default_factory=list)
    logs: list[str] = field(default_factory=list)
    metrics: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    persist: bool = False
    evaluation: Evaluation | None = None
    """A finished evaluation round (appended to :attr:`CoordinatorState.evaluations` already)."""
    hardware_evaluation: bool = False
    """A hardware actor's evaluation episode came (``hardware_evaluations.json`` to write, docs/robot.md)."""


Instruments = Callable[[tuple[int, Weights] | None, list[tuple[float, ...]]], dict[str, Any]]
"""``(V_P held as (version, weights) or None, hand-overs since the last evaluation) -> instruments``."""


@dataclass
class Totals:
    """The coordinator's running totals of episode reports (persisted; ``summary.json``'s ``episodes``)."""

    received: int = 0
    """Training reports taken (counted or not)."""
    counted: int = 0
    uncounted: int = 0
    """Training reports of a phase that was over, or on a ticket voided meanwhile."""
    duplicates: int = 0
    """Reports of an ``(actor_id, episode_id)`` seen before."""
    steps: int = 0
    adversary_steps: int = 0
    adversary_decisions: int = 0
    """``ceil(adversary_steps / adversary_action_repeat)`` per report: what actors' credits count."""
    eval_episodes: int = 0
    eval_ignored: int = 0
    """Evaluation reports of a start already reported, or of no round."""
    counted_sim: int = 0
    counted_hardware: int = 0
    """Counted episodes by provenance (``actor_kind``)."""

    def count_kind(self, kind: str) -> None:
        setattr(self, f"counted_{kind}", getattr(self, f"counted_{kind}") + 1)


@dataclass
class HardwareEval:
    """A hardware actor's evaluation episode, from the robot's reset distribution (docs/robot.md): kept apart
    from the sim rounds, one entry of ``hardware_evaluations.json`` (:meth:`to_json`: its keys in this order)
    and a ``hardware_eval_episode`` metrics line."""

    actor_id: str
    robot_id: str
    start: StartRepr
    iteration: int
    success: bool
    protagonist_return: float
    protagonist_version: int
    stop_reason: str
    time: float
    """When its report came (the coordinator's clock)."""

    def to_json(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> HardwareEval:
        start = data["start"]
        return cls(**{**{f.name: data[f.name] for f in fields(cls)},
                      "start": tuple(start) if isinstance(start, list) else start})


@dataclass
class SavedRound:
    """The evaluation round under way when the state was saved (its results are not saved: it runs again)."""

    number: int
    iteration: int
    final: bool


@dataclass
class SavedState:
    """``coordinator_state.json``, where a restarted coordinator takes the run up (:meth:`to_json`, key for
    key as the file has it; :meth:`from_json`). Small: it is written at every count."""

    iteration: int
    phase: ClockPhase
    episodes_in_phase: int
    """The phase clock."""
    counts: dict[str, int]
    """``"iteration/phase"`` -> episodes counted."""
    totals: Totals
    seq: int
    """The last announcement's."""
    issued: dict[str, int] = field(default_factory=dict)
    reported: dict[str, int] = field(default_factory=dict)
    """Tickets of the current phase issued to each actor, and its episodes counted on them."""
    eval_rounds: int = 0
    active: SavedRound | None = None

    def to_json(self) -> dict[str, Any]:
        return {"clock": {"iteration": self.iteration, "phase": self.phase,
                          "episodes_in_phase": self.episodes_in_phase},
                "counts": self.counts, "totals": asdict(self.totals), "seq": self.seq,
                "tickets": {"issued": self.issued, "reported": self.reported},
                "eval": {"rounds": self.eval_rounds, "active": None if self.active is None else asdict(self.active)}}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> SavedState:
        """A state file as :meth:`to_json` wrote it (one without ``tickets`` or ``eval``: none out, no round)."""
        clock, tickets, ev = data["clock"], data.get("tickets", {}), data.get("eval", {})
        was = ev.get("active")
        return cls(iteration=clock["iteration"], phase=clock["phase"], episodes_in_phase=clock["episodes_in_phase"],
                   counts=dict(data["counts"]), totals=counts_from_json(Totals, data["totals"]), seq=int(data["seq"]),
                   issued={actor: int(n) for actor, n in tickets.get("issued", {}).items()},
                   reported=dict(tickets.get("reported", {})), eval_rounds=int(ev.get("rounds", 0)),
                   active=None if was is None else SavedRound(int(was["number"]), int(was["iteration"]),
                                                              bool(was["final"])))


def _counter(st: Status | None, name: str) -> float:
    if st is None:
        return 0.0
    return float(st.counters.get(name, 0))


class CoordinatorState:
    """The coordinator's whole state and every decision it takes; see the module's docstring."""

    def __init__(self, cfg: ServiceRunConfig, drops: DropCounter, starts: Callable[[], list[Any]],
                 instruments: Instruments | None = None, process_id: str = SERVICE,
                 info: Mapping[str, Any] | None = None, ticket_id: Callable[[], int] | None = None) -> None:
        """``starts()``: the env's evaluation starts (a fresh list per round); ``instruments``: what an
        evaluation records beside its results (``arl train``'s function, from ``V_P``); ``info``: fixed
        entries of the status's ``info`` (the process's pid, the run directory); ``ticket_id``: the
        source of ticket ids (62 random bits)."""
        self.cfg, self.svc, self.arl = cfg, cfg.service, cfg.arl
        self.keys = RunKeys(cfg.service.run_id)
        self.drops = drops
        self.starts = starts
        self.measure = instruments
        self.process_id = process_id
        self.info = dict(info or {})
        self.new_ticket_id = ticket_id or (lambda: secrets.randbits(62))
        self.learners = [learner_service(role) for role in learners_for(cfg)]  # the learner services
        arl = cfg.arl
        # --- the clock, counts and tickets (persisted) ---------------------------------------------------
        self.clock = PhaseClock(arl.adversary_episodes, arl.protagonist_episodes, arl.iterations)
        self.counts: Counter[str] = Counter()  # "iteration/phase" -> episodes counted
        self.totals = Totals()
        self.seq = 0
        self.evaluations: list[Evaluation] = []
        self.last_eval: Evaluation | None = None
        self.eval_rounds = 0
        self.active: EvalRound | None = None  # the evaluation round being run, if any
        self.opened_at = 0.0  # when the active round was opened
        # Tickets of the current (iteration, phase): issued to each actor, and its episodes counted.
        self.issued: dict[str, int] = {}
        self.reported: Counter[str] = Counter()
        # The ids of the unfinished tickets of each actor (an episode counts only with one of its own
        # actor's), and every id each actor was given in this process's life.
        self.ticket_ids: dict[str, list[int]] = {}
        self.voided: Counter[str] = Counter()  # tickets of the current phase given up (flap, lease)
        self.ticket_history: dict[str, set[int]] = {}
        self.bound: dict[str, str] = {}  # actor id -> the secret it bound its id with (first tickets query)
        self.ticket_view: tuple[int, str, dict[str, tuple[int, ...]]] = (0, ADVERSARY, {})
        self.handovers: list[tuple[float, ...]] = []  # of the counted training episodes since the last evaluation
        # --- membership and flow control -----------------------------------------------------------------
        self.live: dict[str, set[str]] = {}  # service -> process ids
        self.credits: dict[str, int] = {}  # live, admitted actors
        self.credits_dead = 0  # credit granted to actors that are gone
        self.written_off = 0  # credit of gone actors that they never used
        self.gone: dict[str, tuple[int, int]] = {}  # actors that left: (credit granted, of it written off)
        self.last_report_steps: dict[str, int] = {}
        self.seen: set[tuple[str, int]] = set()
        self.learner_status: dict[str, Status] = {}
        self.weights: dict[str, tuple[int, bytes, Weights]] = {}  # key -> (version, raw bytes, decoded)
        self.hardware: set[str] = set()  # actors on a robot (alive/hardware/<id>, docs/robot.md)
        self.hardware_evals: list[HardwareEval] = []  # their evaluation episodes, apart from the sim rounds
        # Until when the robot's phases wait for the hardware actors the config declares (None: they do not)
        self.robot_wait_until: float | None = None
        # --- liveness ------------------------------------------------------------------------------------
        self.idle: dict[str, float] = {}  # actor -> lease time held without progress
        self.holding: set[str] = set()  # actors that held work at the last tick
        self.suspended: set[str] = set()  # actors whose lease expired: no tickets, no credit, until progress
        self.worked: set[str] = set()  # actors that showed progress at least once
        self.leases_expired = 0
        self.tickets_expired = 0
        self.eval_starts_expired = 0
        self.ingested_by: dict[tuple[str, str], int] = {}  # (learner, actor) -> transitions, from its status
        self.learner_progress_at: dict[str, float] = {}  # when each learner last updated or owed nothing
        self.learner_status_at: dict[str, float] = {}  # when its last status arrived
        self.last_tick: float | None = None
        self.next_announce = 0.0
        self.next_progress = 0.0
        self.done_since: float | None = None
        self._out = Decisions()

    # --- persistence ---------------------------------------------------------------------------------------

    def resume(self, data: Mapping[str, Any], evaluations: list[Evaluation]) -> Decisions:
        """Take up a run where ``coordinator_state.json`` (``data``: :class:`SavedState`) and
        ``evaluations.json`` left it."""
        saved = SavedState.from_json(data)
        self.clock.iteration, self.clock.phase, self.clock.episodes_in_phase = (
            saved.iteration, saved.phase, saved.episodes_in_phase)
        self.counts.update(saved.counts)
        self.totals = saved.totals
        # Past every seq it announced: heartbeats after the last state file are not in it, and receivers
        # ignore a seq at or below the one they applied (a restart alone, with the others still running,
        # went unheard until its seq caught up). A jump this large is confirmed at its phase queryable.
        self.seq = saved.seq + 1 + RESUME_SEQ_GAP
        self.evaluations = list(evaluations)
        self.last_eval = self.evaluations[-1] if self.evaluations else None
        # Tickets out when it stopped are void: their episodes may never come (arl run restarts every
        # process, under the same ids); one that does come is dropped (``no_ticket``: the ids are not kept).
        # But an actor still running (the coordinator restarted alone) counts the tickets it started in this
        # phase against the announced ``issued``: that count resumes above anything it can have started
        # (``envs_per_actor`` at once), so every ticket issued from now on is one it has not started (else it
        # took a new ticket for one it had, and the phase waited for it for good: seen, a SIGKILL mid-phase).
        self.reported.update(saved.reported)
        for actor in set(self.reported) | set(saved.issued):
            issued = max(saved.issued.get(actor, 0), self.reported[actor] + self.svc.envs_per_actor)
            self.issued[actor] = issued
            self.voided[actor] = issued - self.reported[actor]
        self.eval_rounds = saved.eval_rounds
        was = saved.active
        if was is not None:  # a round cut short: run it again, from scratch, under the next number
            self.active = EvalRound(was.number, was.iteration, was.final, self.starts())
            self._again(self.active, "the coordinator restarted (its results were not saved)")
        self._log(f"resumed: iteration {self.clock.iteration}, phase {self.clock.phase}, "
                  f"{self.totals.counted} episodes counted")
        return self._take()

    def snapshot(self) -> dict[str, Any]:
        """What ``coordinator_state.json`` holds (:class:`SavedState`, as JSON)."""
        a = self.active
        return SavedState(iteration=self.clock.iteration, phase=self.clock.phase,
                          episodes_in_phase=self.clock.episodes_in_phase, counts=dict(self.counts), totals=self.totals,
                          seq=self.seq, issued=self.issued, reported=dict(self.reported), eval_rounds=self.eval_rounds,
                          active=None if a is None else SavedRound(a.number, a.iteration, a.final)).to_json()

    # --- events ----------------------------------------------------------------------------------------------

    def start(self, now: float) -> Decisions:
        """The first announcement (and the final round of a run that ended without one)."""
        self._log(f"ready: {self.arl.iterations} iterations of {self.arl.adversary_episodes} + "
                  f"{self.arl.protagonist_episodes} episodes")
        if self.clock.done and not self.evaluations and self.active is None:
            self._open_eval(now, force=True)
        robot = self.svc.robot
        if robot.hardware_actors and robot.join_timeout_s > 0 and not self.clock.done:
            self.robot_wait_until = now + robot.join_timeout_s
            self._log(f"waiting up to {robot.join_timeout_s:g} s for {robot.hardware_actors} hardware actor(s) "
                      f"before the phases {', '.join(robot.phases)}")
        self._announce(now)
        return self._take()

    def member_joined(self, service: str, process_id: str, now: float) -> Decisions:
        if service == "hardware":  # a marker beside an actor's token: that actor steps a robot
            self.hardware.add(process_id)
            return self._take()
        self.live.setdefault(service, set()).add(process_id)
        if service == "actor" and process_id in self.gone:
            # Back after a liveliness flap (its session reconnected; seen when a starved machine let a
            # lease run out): the same process, whose step count went on. Undo the write-off, or its
            # credit would restart below its steps and stall it for good.
            granted, unused = self.gone.pop(process_id)
            self.credits[process_id] = granted
            self.credits_dead -= granted
            self.written_off -= unused
            # Its unfinished tickets are given up: a report it put while its link was down is lost for
            # good, and the phase would wait for it forever (seen: a router restart). One that does
            # arrive is received, not counted; the phase runs a replacement.
            self._void(process_id)
            self.idle[process_id] = 0.0
        elif service == "actor" and process_id not in self.credits:
            self.credits[process_id] = 0
            self.idle[process_id] = 0.0
        self._log(f"joined: {service} {process_id}")
        self._metric("membership", event="join", service=service, process_id=process_id)
        return self._take()

    def member_left(self, service: str, process_id: str, now: float) -> Decisions:
        if service == "hardware":
            self.hardware.discard(process_id)
            return self._take()
        self.live.get(service, set()).discard(process_id)
        if service == "actor" and process_id in self.credits:
            granted = self.credits.pop(process_id)
            unused = max(0, granted - self.last_report_steps.get(process_id, 0))
            self.gone[process_id] = (granted, unused)
            self.credits_dead += granted
            self.written_off += unused
            self.idle.pop(process_id, None)
        self._log(f"left: {service} {process_id}")
        self._metric("membership", event="leave", service=service, process_id=process_id)
        if service in self.learners and not self.live.get(service):
            self.learner_status.pop(service, None)  # its last status is not current any more
        return self._take()

    def report(self, r: EpisodeReport, now: float) -> Decisions:
        """One episode report (decoded, its key checked): count it or not; announces a phase change."""
        if r.actor_id not in self.credits and r.actor_id not in self.gone:
            self.drops.add("not_admitted")  # no actor of this run (never seen alive): nothing it says counts
            return self._take()
        if (r.actor_id, r.episode_id) in self.seen:
            self.totals.duplicates += 1
            return self._take()
        if r.is_eval and r.actor_id in self.hardware:  # on a robot, from the reset distribution: apart
            self.hardware_evals.append(HardwareEval(
                actor_id=r.actor_id, robot_id=r.robot_id, start=r.start, iteration=r.iteration, success=r.success,
                protagonist_return=r.protagonist_return, protagonist_version=r.protagonist_version,
                stop_reason=r.stop_reason, time=now))
            self._out.hardware_evaluation = True
            self._metric("hardware_eval_episode", **self.hardware_evals[-1].to_json())
            self._progress(r.actor_id)
            self.seen.add((r.actor_id, r.episode_id))
            return self._take()
        active = self.active
        if r.is_eval and active is not None and r.start_index not in active.owed.get(r.actor_id, ()):
            self.drops.add("not_owed")  # an evaluation start this actor was not given (or no more)
            self._progress(r.actor_id)  # but work of its: a start that took longer than its lease
            return self._take()
        if (not r.is_eval and not self.svc.free_running
                and r.episode_id not in self.ticket_history.get(r.actor_id, ())):
            self.drops.add("no_ticket")  # a training episode runs on a ticket id given to that very actor
            return self._take()
        self.seen.add((r.actor_id, r.episode_id))
        self.last_report_steps[r.actor_id] = max(self.last_report_steps.get(r.actor_id, 0), r.actor_steps)
        self._progress(r.actor_id)
        if r.is_eval:
            self.totals.eval_episodes += 1
            if active is not None and active.record(r):
                self._metric("eval_episode", actor_id=r.actor_id, episode_id=r.episode_id, round=active.number,
                             start_index=r.start_index, protagonist_return=r.protagonist_return,
                             success=r.success, protagonist_steps=r.protagonist_steps,
                             protagonist_version=r.protagonist_version)
            else:
                self.totals.eval_ignored += 1
            return self._take()
        clock, arl = self.clock, self.arl
        self.totals.received += 1
        self.totals.steps += r.adversary_steps + r.protagonist_steps
        self.totals.adversary_steps += r.adversary_steps
        self.totals.adversary_decisions += -(-r.adversary_steps // arl.adversary_action_repeat)
        counted = not clock.done and r.iteration == clock.iteration and r.phase == clock.phase
        if counted and not self.svc.free_running:
            mine = self.ticket_ids.get(r.actor_id, [])
            counted = r.episode_id in mine  # one of this phase's, not yet counted
            if counted:
                mine.remove(r.episode_id)
        if counted:
            self.counts[f"{r.iteration}/{r.phase}"] += 1
            self.totals.counted += 1
            self.totals.count_kind(r.actor_kind)
            self.reported[r.actor_id] += 1
        else:
            self.totals.uncounted += 1
        self._metric("episode", actor_id=r.actor_id, episode_id=r.episode_id, iteration=r.iteration,
                     phase=r.phase, counted=counted, protagonist_return=r.protagonist_return,
                     adversary_return=r.adversary_return, success=r.success,
                     adversary_steps=r.adversary_steps, protagonist_steps=r.protagonist_steps,
                     adversary_version=r.adversary_version, protagonist_version=r.protagonist_version,
                     handover=list(r.handover), actor_kind=r.actor_kind, robot_id=r.robot_id,
                     stop_reason=r.stop_reason)
        if counted:
            self.handovers.append(r.handover)
        if counted and clock.record(r.iteration, r.phase):
            self.issued.clear()  # tickets are per (iteration, phase)
            self.reported.clear()
            self.ticket_ids.clear()
            self.voided.clear()
            ended = f"{r.iteration}/{r.phase}"
            self._metric("phase", iteration=clock.iteration, phase=clock.phase, versions=self.versions(),
                         ended=ended, ended_episodes=self.counts[ended])
            self._log(f"phase -> iteration {clock.iteration}, {clock.phase}; {ended} ended with "
                      f"{self.counts[ended]} episodes")
            if clock.done or (clock.phase == ADVERSARY or arl.adversary_episodes == 0):
                self._open_eval(now)
            self._issue_tickets()  # none while evaluating
            self._grant()  # and the credit to step them (as below)
            self._announce(now)  # at once: actors tag their next steps with the new phase
        elif counted and (self._issue_tickets() | self._grant()):
            # The actor's next ticket of the phase, and the credit to step it, at once: waiting for the tick
            # (tickets, then credit at the tick after) was ~44 ms of the ~48 ms between two episodes of one
            # actor in `arl run configs/maze.yaml` (an episode's own steps: ~4 ms).
            self._announce(now)
        # At every count (a restart resumes from it); an uncounted report's totals and metrics line go
        # with the next state file (a resume truncates the lines after it). A state file (and its fsync)
        # per report was 3.6 ms of the 3.7 ms an uncounted report cost (decoded, counted, its metrics
        # line: 0.05 ms), so a coordinator flooded by free-running actors fell behind them.
        self._out.persist = counted
        return self._take()

    def learner_status_received(self, msg: Status, now: float) -> Decisions:
        """A learner's status: flow control reads it, stalls are told from it, and so is its
        actors' progress (``info["ingested_by_actor"]``: transitions it ingested from each)."""
        name = msg.service
        before = self.learner_status.get(name)
        if (before is None or _counter(msg, "backlog") < 1 or _counter(msg, "updates") != _counter(before, "updates")
                or name not in self.learner_progress_at):
            self.learner_progress_at[name] = now
        self.learner_status[name] = msg
        self.learner_status_at[name] = now
        by_actor = msg.info.get("ingested_by_actor")
        if isinstance(by_actor, Mapping):
            for actor, n in by_actor.items():
                if not isinstance(n, int) or isinstance(n, bool):
                    continue
                if self.ingested_by.get((name, actor)) != n:
                    self.ingested_by[(name, actor)] = n
                    if actor in self.credits:
                        self._progress(actor)
        return self._take()

    def weights_received(self, key: str, data: bytes, msg: Weights) -> None:
        """Weights (decoded, their key and shapes checked): the newest of each key is held and served."""
        held = self.weights.get(key)
        if held is None or msg.version > held[0]:
            self.weights[key] = (msg.version, data, msg)

    def tickets_query(self, key: str, msg: Tickets) -> Tickets | None:
        """An actor asks for its ticket ids, with its secret; the reply, or None (dropped, counted)."""
        if key != self.keys.tickets(msg.actor_id) or not msg.secret:
            self.drops.add("wrong_sender")
            return None
        secret = self.bound.setdefault(msg.actor_id, msg.secret)  # the first one binds the id
        if not hmac.compare_digest(secret, msg.secret):
            self.drops.add("wrong_secret")
            return None
        iteration, phase, ids = self.ticket_view
        return Tickets(run_id=self.svc.run_id, actor_id=msg.actor_id, secret="", iteration=iteration,
                       phase=phase, ids=ids.get(msg.actor_id, ()))  # type: ignore[arg-type]

    def tick(self, now: float) -> Decisions:
        """Periodic work: credits, tickets, leases, the evaluation round, the heartbeat, the progress line."""
        dt = 0.0 if self.last_tick is None else min(MAX_LEASE_STEP_S, max(0.0, now - self.last_tick))
        self.last_tick = now
        for name in self.learners:
            self.learner_progress_at.setdefault(name, now)
        expired = self._leases(dt, now)
        expired |= self._readmit()
        self._end_robot_wait(now)
        # tickets first: an actor given one now is a holder for the grant (else its credit is cut back
        # to what it used, and it waits for the next tick's grant before its first step)
        if self._issue_tickets() | self._grant() or expired or now >= self.next_announce:
            self._announce(now)
        self._run_eval(now)
        if now >= self.next_progress:
            self.next_progress = now + PROGRESS_EVERY_S
            self._metric("progress", iteration=self.clock.iteration,
                         phase=EVALUATION if self.active else self.clock.phase,
                         episodes_in_phase=self.clock.episodes_in_phase, transitions_per_s=self.transitions_per_s(),
                         updates_per_s=self.updates_per_s(), actors=len(self.live.get("actor", ())),
                         versions=self.versions(),
                         learners={n: dict(s.counters) for n, s in self.learner_status.items()},
                         **{f"counted_{k}": getattr(self.totals, f"counted_{k}") for k in ACTOR_KINDS})
        return self._take()

    def exit_code(self, now: float) -> int | None:
        """Once the run is done: 0 when every other process has left, 1 when some are still there after
        :data:`EXIT_TIMEOUT_S`, None while waiting (or not done). An actor whose lease expired, or that
        never did any work (a liveliness token with no process behind it), is not waited for."""
        if not self.finished:
            return None
        self.done_since = self.done_since or now
        ignored = {a for a in self.live.get("actor", ()) if a in self.suspended or a not in self.worked}
        others = [s for s, ids in self.live.items()
                  if ids - (ignored if s == "actor" else set()) and s not in (SERVICE, "robot")]  # robots stay up
        if not others:
            return 0
        if now - self.done_since > EXIT_TIMEOUT_S + 5:
            self._log(f"still there after the run ended: {others}; exiting anyway")
            return 1
        return None

    def announce(self, now: float) -> Decisions:
        """An announcement now (the last one, when the coordinator stops)."""
        self._announce(now)
        return self._take()

    def take(self) -> Decisions:
        """Decisions made outside an event method (e.g. the log line of :meth:`exit_code`)."""
        return self._take()

    @property
    def finished(self) -> bool:
        return self.clock.done and self.active is None

    # --- what the status and announcements say -------------------------------------------------------------

    def versions(self) -> dict[str, int]:
        def v(key: str) -> int:
            return self.weights[key][0] if key in self.weights else 0
        return {"adversary": v(self.keys.weights(ADVERSARY)), "protagonist": v(self.keys.weights(PROTAGONIST)),
                "value": v(self.keys.value(PROTAGONIST))}

    def outstanding(self, actor: str) -> int:
        return max(0, self.issued.get(actor, 0) - self.reported[actor] - self.voided[actor])

    def transitions_per_s(self) -> float:
        return sum(_counter(st, "ingest_per_s") for st in self.learner_status.values())

    def updates_per_s(self) -> float:
        return sum(_counter(st, "updates_per_s") for st in self.learner_status.values())

    def notices(self, now: float) -> list[str]:
        """What the run waits for that it should not: each learner that owes updates and has not made any
        (or sent no status, or is gone) for ``learner_stall_s``."""
        if self.clock.done:
            return []
        out = []
        if self.robot_wait_until is not None:
            robot = self.svc.robot
            out.append(f"waiting for the robot: {self._hardware_here()} of "
                       f"{robot.hardware_actors} hardware actor(s) here, {self.robot_wait_until - now:.0f} s "
                       f"left (robot.join_timeout_s)")
        for name in self.learners:
            since = self.learner_progress_at.get(name)
            if since is None or now - since < self.svc.learner_stall_s:
                continue
            if not self.live.get(name):
                why = " (not connected)"
            elif now - self.learner_status_at.get(name, since) >= self.svc.learner_stall_s:
                why = " (no status)"
            else:
                why = ""
            out.append(f"waiting for {name}: no update for {now - since:.0f} s{why}")
        return out

    def status(self, now: float) -> Status:
        clock = self.clock
        p = self.learner_status.get(learner_service(PROTAGONIST))
        a = self.learner_status.get(learner_service(ADVERSARY))
        last = self.last_eval
        return Status(
            run_id=self.svc.run_id, service=SERVICE, process_id=self.process_id, time=now,
            counters={"iteration": clock.iteration, "episodes_in_phase": clock.episodes_in_phase,
                      "quota": clock.quota, "seq": self.seq,
                      **{f"episodes_{k}": v for k, v in asdict(self.totals).items()},
                      "actors": len(self.live.get("actor", ())), "transitions_per_s": self.transitions_per_s(),
                      "tickets_out": sum(self.outstanding(x) for x in self.credits),
                      "updates_per_s": self.updates_per_s(), "credit_pool": sum(self.credits.values()),
                      "staleness_mean": _counter(p, "staleness_mean") if clock.phase != ADVERSARY
                      else _counter(a, "staleness_mean"),
                      "leases_expired": self.leases_expired, "tickets_expired": self.tickets_expired,
                      "eval_starts_expired": self.eval_starts_expired},
            dropped=self.drops.snapshot(),
            info={**self.info, "phase": EVALUATION if self.active else clock.phase, "iterations": self.arl.iterations,
                  "counts": dict(self.counts), "versions": self.versions(),
                  "members": {s: sorted(ids) for s, ids in self.live.items()},
                  "learners": {name: {"updates": _counter(st, "updates"), "ingested": _counter(st, "ingested"),
                                      "backlog": _counter(st, "backlog"), "dropped": dict(st.dropped)}
                               for name, st in self.learner_status.items()},
                  "last_eval": None if last is None else {k: v for k, v in last.to_json().items()
                                                          if k != "per_start"},
                  "suspended": sorted(self.suspended)[:64], "notices": self.notices(now)})

    # --- the decisions ---------------------------------------------------------------------------------------

    def _eligible(self) -> list[str]:
        """The admitted actors that may get tickets, credit and evaluation starts."""
        return [a for a in self.credits if a not in self.suspended]

    def _issue_tickets(self) -> bool:
        """Hand out what the phase still needs to the eligible actors, fewest unfinished first; True if any."""
        eligible = self._eligible()
        if self.svc.free_running or self.clock.done or not eligible or self.active is not None:
            return False
        clock = self.clock
        if self.robot_wait_until is not None and clock.phase in self.svc.robot.phases:
            return False  # the robot's phases wait for its hardware actors (robot.join_timeout_s at most)
        free = clock.quota - clock.episodes_in_phase - sum(self.outstanding(a) for a in self.credits)
        given = False
        while free > 0:
            open_ = [a for a in eligible if self.outstanding(a) < self.svc.envs_per_actor
                     and (a not in self.hardware or clock.phase in self.svc.robot.phases)]
            if not open_:
                break
            actor = min(open_, key=lambda a: (self.outstanding(a), self.issued.get(a, 0), a))
            self.issued[actor] = self.issued.get(actor, 0) + 1
            ticket_id = self.new_ticket_id()
            self.ticket_ids.setdefault(actor, []).append(ticket_id)
            self.ticket_history.setdefault(actor, set()).add(ticket_id)
            free -= 1
            given = True
            self._out.persist = True  # the state file holds every ticket issued (see resume)
        return given

    def _hardware_here(self) -> int:
        """Admitted hardware actors: a ``hardware`` marker and an actor token."""
        return len(self.hardware & self.credits.keys())

    def _end_robot_wait(self, now: float) -> None:
        """At the tick: the robot's phases wait for the hardware actors the config declares until as many
        are admitted, or ``robot.join_timeout_s`` after the start. Once over, the wait does not come back (a
        hardware actor that leaves later is not waited for)."""
        if self.robot_wait_until is None:
            return
        robot = self.svc.robot
        here = self._hardware_here()
        if here >= robot.hardware_actors:
            self._log(f"robot: {here} hardware actor(s) here; the phases {', '.join(robot.phases)} go on")
        elif now >= self.robot_wait_until:
            self._log(f"robot: {here} of {robot.hardware_actors} hardware actor(s) after "
                      f"{robot.join_timeout_s:g} s (robot.join_timeout_s); the simulated actors run the "
                      f"phases {', '.join(robot.phases)} alone")
        else:
            return
        self.robot_wait_until = None

    def _learners_ready(self) -> bool:
        return all(self.live.get(n) for n in self.learners) and all(n in self.learner_status for n in self.learners)

    def _grant(self) -> bool:
        """Share new allowance among the actors that hold tickets: total credit <= what the learners
        finished + lag. An actor without an unfinished ticket takes no training step, so the credit it
        has not used goes back to the pool (else it could hold what the actor with the last ticket of
        a phase needs: seen, a run that stalled for good)."""
        svc, credits = self.svc, self.credits
        if svc.free_running or not credits or not self._learners_ready():
            return False
        changed = False
        for actor in credits:
            steps = self.last_report_steps.get(actor, 0)
            if self.outstanding(actor) == 0 and credits[actor] > steps:
                credits[actor] = steps  # idle: what it took is all reported (a credit may go down)
                changed = True
        holders = [a for a in credits if self.outstanding(a) > 0]
        done_steps = 0.0
        for name in self.learners:
            st = self.learner_status[name]
            done_steps += _counter(st, "ingested") - _counter(st, "backlog")
        if learner_service(ADVERSARY) not in self.learners:  # a random adversary's steps are not sent anywhere
            done_steps += self.totals.adversary_decisions  # an actor's credit counts policy decisions
        pool = int(done_steps) + svc.max_lag_steps + self.written_off - self.credits_dead - sum(credits.values())
        if not holders:
            return changed
        share = pool // len(holders)
        if share < max(1, svc.max_lag_steps // (8 * len(holders))):
            return changed
        for actor in holders:
            credits[actor] += share
        return True

    def _void(self, actor: str) -> int:
        """Give up the actor's unfinished tickets of this phase (they go to others); how many."""
        n = self.outstanding(actor)
        self.voided[actor] += n
        self.ticket_ids.pop(actor, None)
        return n

    def _progress(self, actor: str) -> None:
        """The actor did some work: its lease starts again, and it is eligible again if it was not."""
        self.idle[actor] = 0.0
        self.worked.add(actor)
        if actor in self.suspended:
            self.suspended.discard(actor)
            self._log(f"back: actor {actor} shows progress again; it gets tickets and credit again")
            self._metric("lease", event="back", actor_id=actor)

    def _caught_up(self, now: float) -> bool:
        """Every learner present, reporting (a recent status) and owing nothing."""
        fresh = max(FRESH_STATUS_S, 10 * self.svc.status_every_s)
        for name in self.learners:
            st = self.learner_status.get(name)
            if (st is None or not self.live.get(name) or _counter(st, "backlog") >= 1
                    or now - self.learner_status_at.get(name, now) > fresh):
                return False
        return True

    def _leases(self, dt: float, now: float) -> bool:
        """Lease time for the actors that hold work; expire the leases run out. True if any expired."""
        active = self.active
        holding = [a for a in self.credits if a not in self.suspended and (
            self.outstanding(a) > 0 or (active is not None and active.version is not None and active.owed.get(a)))]
        for actor in holding:
            if actor not in self.holding:
                self.idle[actor] = 0.0  # a lease starts when work is given, not before
        self.holding = set(holding)
        if not holding or dt <= 0 or not self._caught_up(now):
            return False
        expired = False
        starts_before = self.eval_starts_expired
        for actor in holding:
            self.idle[actor] = self.idle.get(actor, 0.0) + dt
            if self.idle[actor] < self._lease_s(actor):
                continue
            tickets = self._void(actor)
            starts = len(active.owed.pop(actor, [])) if active is not None else 0
            self.suspended.add(actor)
            self.idle[actor] = 0.0
            self.leases_expired += 1
            self.tickets_expired += tickets
            self.eval_starts_expired += starts
            self._log(f"lease expired: actor {actor} held {tickets} tickets and {starts} evaluation starts with "
                      f"no progress for {self._lease_s(actor):g} s; they go to others, and it gets no "
                      f"more until it shows progress")
            self._metric("lease", event="expired", actor_id=actor, tickets=tickets, eval_starts=starts)
            expired = True
        if active is not None and self.eval_starts_expired > starts_before:
            self._again(active, "evaluation starts were taken back at a lease's end")
        if expired:
            self._issue_tickets()
        return expired

    def _readmit(self) -> bool:
        """Every admitted actor is suspended and the run still has work: nobody else can take it, so they
        all get work again (a lone actor whose report was lost in a link flap would otherwise wait for
        good). One that is really stuck loses it again at its next lease's end; a new actor is preferred
        as soon as there is one. True if any came back."""
        if not self.credits or self.finished or any(a not in self.suspended for a in self.credits):
            return False
        for actor in sorted(self.credits):
            self.suspended.discard(actor)
            self.idle[actor] = 0.0
            self._metric("lease", event="readmitted", actor_id=actor)
        self._log(f"no other actor to take the work: {', '.join(sorted(self.credits))} get it again")
        return True

    def _again(self, active: EvalRound, why: str) -> None:
        """Announce ``active`` under the next round number, keeping its results: an actor runs each start
        once per ``eval_round`` (it remembers what it ran, docs/protocol.md section 8), so starts whose
        reports never came are run again by whoever owes them now."""
        self.eval_rounds += 1
        self._log(f"evaluation round {active.number} goes on as round {self.eval_rounds} "
                  f"({len(active.results)} of {len(active.starts)} starts done): {why}")
        active.number = self.eval_rounds

    def _lease_s(self, actor: str) -> float:
        """How long an actor may hold work without progress: a robot's also waits for its resets, which
        an operator may take up to ``robot.reset_timeout_s`` to confirm (docs/robot.md)."""
        return self.svc.ticket_lease_s + (self.svc.robot.reset_timeout_s if actor in self.hardware else 0.0)

    def _open_eval(self, now: float, force: bool = False) -> None:
        """Open a round after every ``eval.every_iterations`` iterations, and at the end."""
        every = self.cfg.eval.every_iterations
        clock = self.clock
        if force or clock.done or (every and clock.iteration % every == 0):
            self.eval_rounds += 1
            self.active = EvalRound(self.eval_rounds, clock.iteration, clock.done, self.starts())
            self.opened_at = now

    def _instruments(self) -> dict[str, Any]:
        """The evaluation's instruments from the ``V_P`` held (docs/algorithm.md) and each learner's alpha
        and entropy from its last status; the adversary's own ``V_A`` is not sent to the coordinator."""
        held = self.weights.get(self.keys.value(PROTAGONIST))
        if held is None or self.measure is None:
            self.handovers.clear()
            return {}
        out = self.measure((held[0], held[2]), list(self.handovers))
        out["value_version"] = held[0]
        for name in self.learners:  # each learner's last entropy weight and entropy, from its status
            st = self.learner_status.get(name)
            losses = st.info.get("losses", {}) if st is not None else {}
            role = name.removeprefix("learner_")
            for key in ("alpha", "entropy"):
                if isinstance(losses.get(key), (int, float)):
                    out[f"{role}/{key}"] = float(losses[key])
        self.handovers.clear()
        return out

    def _handed_over(self) -> bool:
        """The protagonist learner owes nothing and the coordinator holds the version it reports."""
        st = self.learner_status.get(learner_service(PROTAGONIST))
        if st is None:
            return not self.live.get(learner_service(PROTAGONIST))  # gone: what we hold is final
        return (st.time > self.opened_at and _counter(st, "backlog") < 1
                and self.versions()["protagonist"] >= _counter(st, "version"))

    def _run_eval(self, now: float) -> None:
        """Fix the round's version once handed over, keep its starts shared out, close it when complete."""
        active = self.active
        if active is None:
            return
        changed = False
        if active.version is None:
            if not (self._handed_over() or now - self.opened_at > HANDOVER_TIMEOUT_S):
                return
            if self.keys.weights(PROTAGONIST) not in self.weights:
                return
            active.version = self.weights[self.keys.weights(PROTAGONIST)][0]
            changed = True
        changed |= active.assign(sorted(a for a in self._eligible() if a not in self.hardware))  # sim actors
        if active.complete:
            ev = active.summary()
            ev.time = now
            ev.episode = self.totals.counted  # exact: nobody trains while a round runs
            ev.instruments = self._instruments()
            self.evaluations.append(ev)
            self._out.evaluation = ev
            self.last_eval = ev
            self._metric("eval", **{k: v for k, v in ev.to_json().items() if k not in ("per_start", "kind")})
            self._log(f"eval after iteration {ev.iteration}: success {ev.success_rate:.2f}, "
                      f"return {ev.mean_return:+.3f} (protagonist v{ev.protagonist_version}, "
                      f"by {len(ev.actors)} actors)")
            self.active = None
            self._out.persist = True
            self._issue_tickets()
            changed = True
        if changed:
            self._announce(now)

    def _announce(self, now: float) -> None:
        clock, arl, svc = self.clock, self.arl, self.svc
        # First what the tickets queryable answers: an actor asks as soon as it sees its tickets.
        self.ticket_view = (min(clock.iteration, arl.iterations - 1), clock.phase if not clock.done else "done",
                            {a: tuple(ids) for a, ids in self.ticket_ids.items() if ids})
        v = self.versions()
        active, last = self.active, self.last_eval
        phase: Phase
        if active is not None:
            phase, iteration = "evaluation", active.iteration
            quota, counted = len(active.starts), len(active.results)
        else:
            phase, quota, counted = clock.phase, clock.quota, clock.episodes_in_phase
            iteration = min(clock.iteration, arl.iterations - 1) if clock.done else clock.iteration
        self._out.announcements.append(PhaseAnnouncement(
            run_id=svc.run_id, seq=self.seq, iteration=iteration, iterations=arl.iterations, phase=phase,
            quota=quota, counted=counted, adversary_version=v["adversary"],
            protagonist_version=v["protagonist"], value_version=v["value"],
            credits=None if svc.free_running else dict(self.credits),
            tickets=None if svc.free_running else dict(self.issued),
            eval_round=active.number if active else self.eval_rounds,
            eval_version=(active.version or 0) if active else (last.protagonist_version or 0) if last else 0,
            eval_starts=active.announced() if active else None))
        self.seq += 1
        self.next_announce = now + svc.status_every_s

    def _log(self, text: str) -> None:
        self._out.logs.append(text)

    def _metric(self, kind: str, **fields: Any) -> None:
        self._out.metrics.append((kind, fields))

    def _take(self) -> Decisions:
        out, self._out = self._out, Decisions()
        return out


__all__ = ["EXIT_TIMEOUT_S", "HANDOVER_TIMEOUT_S", "CoordinatorState", "Decisions", "Evaluation", "HardwareEval",
           "SavedRound", "SavedState", "Totals"]
