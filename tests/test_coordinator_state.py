"""The coordinator's core (:class:`services.coordinator.state.CoordinatorState`) driven directly, in
milliseconds: no Zenoh, no process, time passed in. The scenarios are the ones that once stalled runs
(a liveliness flap, an idle actor holding credit, the last ticket holder below the grant threshold, a
dead actor's tickets, a resume with tickets out) and the liveness of issue #10 (a ticket is a lease; a
phantom member never holds the phase; a stuck learner is named).
"""

from __future__ import annotations

import itertools
import json
import queue
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.config import ConfigError
from common.messages import DropCounter, EpisodeReport, Status, Tickets, Weights
from common.service_config import load_service_config
from services.coordinator.loop import _work_off
from services.coordinator.state import RESUME_SEQ_GAP, CoordinatorState, Decisions, SavedState

SMOKE = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"
LEARNERS = ("learner_protagonist", "learner_adversary")
BIG = 10**6


class Sim:
    """The core and a faithful stand-in for what the loop feeds it: learners' statuses, actors' reports
    (run on the ticket ids an actor gets from :meth:`CoordinatorState.tickets_query`, as an actor does)."""

    def __init__(self, *overrides: str, actors: tuple[str, ...] = ("actor-0", "actor-1")) -> None:
        self.cfg = load_service_config(SMOKE, ["arl.iterations=2", "arl.adversary_episodes=4",
                                               "arl.protagonist_episodes=4", "service.ticket_lease_s=5",
                                               "service.learner_stall_s=10", *overrides])
        ids = itertools.count(1000)
        self.drops = DropCounter()
        self.core = CoordinatorState(self.cfg, self.drops, starts=lambda: [0, 1, 2], ticket_id=lambda: next(ids))
        self.now = 1000.0
        self.logs: list[str] = []
        self.metrics: list[tuple[str, dict[str, Any]]] = []
        self.steps: Counter[str] = Counter()  # each actor's training steps, as it counts them
        self.used: set[int] = set()
        self.episodes = itertools.count()
        self.updates = 0
        self.backlog = 0.0
        self.ingested = BIG
        self.by_actor: dict[str, int] = {}
        self.ran: set[tuple[str, int, int]] = set()  # (actor, eval_round, index) it ran (Sim.run_starts)
        self.feed(self.core.start(self.now))
        for name in self.core.learners:
            self.feed(self.core.member_joined(name, name, self.now))
        self.learners_report()
        self.core.weights_received(self.core.keys.weights("protagonist"), b"", _weights(1))
        for actor in actors:
            self.join(actor)

    def feed(self, d: Decisions | None) -> Decisions | None:
        if d is not None:
            self.logs += d.logs
            self.metrics += d.metrics
        return d

    def join(self, actor: str) -> None:
        self.feed(self.core.member_joined("actor", actor, self.now))

    def leave(self, actor: str) -> None:
        self.feed(self.core.member_left("actor", actor, self.now))

    def learners_report(self) -> None:
        for name in self.core.learners:
            self.feed(self.core.learner_status_received(Status(
                run_id=self.cfg.service.run_id, service=name, process_id=name, time=self.now,
                counters={"ingested": self.ingested, "backlog": self.backlog, "updates": self.updates,
                          "version": 1}, dropped={}, info={"ingested_by_actor": dict(self.by_actor)}), self.now))

    def tick(self, dt: float = 0.05, learners: bool = True) -> None:
        self.now += dt
        if learners:
            self.learners_report()
        self.feed(self.core.tick(self.now))

    def ids(self, actor: str) -> list[int]:
        """The ticket ids the actor holds unfinished (its private query, with its secret)."""
        reply = self.core.tickets_query(self.core.keys.tickets(actor), Tickets(
            run_id=self.cfg.service.run_id, actor_id=actor, secret=f"secret-{actor}", iteration=0,
            phase="adversary", ids=()))
        assert reply is not None
        return [i for i in reply.ids if i not in self.used]

    def episode(self, actor: str, ticket: int | None = None, steps: int = 8) -> None:
        """One finished training episode of ``actor`` on ``ticket`` (its first unused one by default)."""
        if ticket is None:
            ticket = self.ids(actor)[0]
        self.used.add(ticket)
        self.steps[actor] += steps
        iteration, phase, _ = self.core.ticket_view
        self.feed(self.core.report(_report(self.cfg.service.run_id, actor, ticket, iteration, phase,
                                           self.steps[actor]), self.now))

    def evaluate(self, actor: str) -> None:
        active = self.core.active
        if active is None or active.version is None:
            return
        for index in list(active.owed.get(actor, ())):
            r = _report(self.cfg.service.run_id, actor, 10**9 + next(self.episodes), active.iteration,
                        "evaluation", self.steps[actor], index)
            self.feed(self.core.report(r, self.now))

    def run_starts(self, actor: str, lose: bool | set[int] = False) -> int:
        """Run the evaluation starts ``actor`` owes as an actor does: each ``(eval_round, index)`` once
        (it remembers what it ran); ``lose``: their reports (or those of these indices) are lost on the
        way. How many it ran."""
        active = self.core.active
        if active is None or active.version is None:
            return 0
        ran = 0
        for index in list(active.owed.get(actor, ())):
            if (actor, active.number, index) in self.ran:
                continue
            self.ran.add((actor, active.number, index))
            ran += 1
            if not (lose is True or (isinstance(lose, set) and index in lose)):
                r = _report(self.cfg.service.run_id, actor, 10**9 + next(self.episodes), active.iteration,
                            "evaluation", self.steps[actor], index)
                self.feed(self.core.report(r, self.now))
        return ran

    def work(self, actors: tuple[str, ...], max_ticks: int = 2000, **tick: Any) -> int:
        """Let ``actors`` do every ticket and start they get until the run is done; the ticks it took."""
        for n in range(max_ticks):
            if self.core.finished:
                return n
            self.tick(**tick)
            for actor in actors:
                if self.core.active is not None:
                    self.evaluate(actor)
                else:
                    for ticket in self.ids(actor):
                        self.episode(actor, ticket)
        raise AssertionError(f"not done after {max_ticks} ticks: {self.core.status(self.now).counters}")

    def expected(self) -> dict[str, int]:
        arl = self.cfg.arl
        return {f"{i}/{p}": n for i in range(arl.iterations)
                for p, n in (("adversary", arl.adversary_episodes), ("protagonist", arl.protagonist_episodes))}


def _weights(version: int) -> Weights:
    return Weights(run_id="smoke", role="protagonist", net="policy", version=version,
                   tensors={"weights.0": np.zeros((2, 2), np.float32)}, meta={})


def _report(run_id: str, actor: str, episode_id: int, iteration: int, phase: str, actor_steps: int,
            start_index: int = -1) -> EpisodeReport:
    is_eval = phase == "evaluation"
    return EpisodeReport(
        run_id=run_id, actor_id=actor, episode_id=episode_id, iteration=iteration, phase=phase,  # type: ignore[arg-type]
        is_eval=is_eval, start="eval" if is_eval else "train", start_index=start_index, protagonist_return=0.0,
        adversary_return=0.0, success=False, terminated=False, adversary_steps=4, protagonist_steps=4,
        adversary_version=0, protagonist_version=1, actor_steps=actor_steps)


def test_a_run_of_two_actors_counts_exactly_every_phase() -> None:
    sim = Sim()
    sim.work(("actor-0", "actor-1"))
    assert dict(sim.core.counts) == sim.expected()
    totals = sim.core.totals
    assert totals.received == totals.counted == 16 and totals.uncounted == 0
    assert len(sim.core.evaluations) == 2  # every_iterations: 1
    assert sim.core.leases_expired == 0
    assert sim.core.exit_code(sim.now) is None  # the learners and actors are still there
    for name in ("actor-0", "actor-1", *sim.core.learners):
        sim.feed(sim.core.member_left("actor" if name.startswith("actor") else name, name, sim.now))
    assert sim.core.exit_code(sim.now) == 0


def test_a_liveliness_flap_gives_up_the_tickets_and_keeps_the_credit() -> None:
    sim = Sim()
    sim.tick()
    sim.tick()  # tickets first, then credit for their holders
    held = sim.ids("actor-0")
    assert held and sim.core.credits["actor-0"] > 0
    granted = sim.core.credits["actor-0"]
    sim.leave("actor-0")
    assert "actor-0" not in sim.core.credits and sim.core.credits_dead == granted
    sim.join("actor-0")  # back: the same process, its steps went on
    assert sim.core.credits["actor-0"] == granted and sim.core.credits_dead == 0 and sim.core.written_off == 0
    assert sim.core.outstanding("actor-0") == 0  # its tickets were given up ...
    sim.tick()
    assert held[0] not in sim.ids("actor-0")  # ... and it is not asked to run them
    sim.episode("actor-0", held[0])  # its report from before the flap: received, not counted
    assert sim.core.totals.uncounted == 1 and sim.core.totals.counted == 0
    sim.work(("actor-0", "actor-1"))
    assert dict(sim.core.counts) == sim.expected()


def test_a_report_gets_its_actor_the_next_ticket_and_credit_at_once() -> None:
    """No tick between an actor's episodes: the report that frees its ticket announces its next one, with
    the credit to step it (it waited for two ticks before, ~44 ms of the ~48 ms between two episodes of
    one actor in `arl run configs/maze.yaml`)."""
    sim = Sim("service.max_lag_steps=64")  # 4 episodes a phase: one ticket each, two still to give
    sim.ingested = 0
    sim.tick()
    first = sim.ids("actor-0")
    assert len(first) == 1 and sim.core.credits["actor-0"] > 0
    sim.ingested = 8  # its steps reached the learners
    announced = sim.core.seq
    sim.episode("actor-0", steps=8)
    assert sim.core.seq == announced + 1  # announced by the report itself
    nxt = sim.ids("actor-0")
    assert len(nxt) == 1 and nxt != first
    assert sim.core.credits["actor-0"] > sim.steps["actor-0"]  # credit for the new ticket's steps, too
    assert sum(sim.core.credits.values()) <= sim.ingested + 64
    sim.work(("actor-0", "actor-1"))
    assert dict(sim.core.counts) == sim.expected()


def test_the_report_that_ends_a_phase_gets_the_next_phases_tickets_and_credit_at_once() -> None:
    """The same at a phase change (400 of them in `arl run configs/maze.yaml`): the new phase's tickets,
    and credit beyond the steps each holder has taken, in the announcement of the report that ends the
    phase (the credit used to wait for the next tick)."""
    sim = Sim("service.max_lag_steps=64", "arl.adversary_episodes=2")
    sim.ingested = 0  # the pool is max_lag_steps: 32 each
    sim.tick()
    sim.episode("actor-0", steps=32)  # all of its credit
    sim.ingested = 64  # the learners took its steps and actor-1's
    sim.learners_report()
    seq = sim.core.seq
    sim.episode("actor-1", steps=32)  # the adversary phase ends here
    assert sim.core.clock.phase == "protagonist" and sim.core.seq == seq + 1
    for actor in ("actor-0", "actor-1"):
        assert sim.core.outstanding(actor) == 1
        assert sim.core.credits[actor] > sim.steps[actor]  # it may step its new ticket now
    assert sum(sim.core.credits.values()) <= 2 * sim.ingested + 64  # what the two learners took, + the lag
    sim.work(("actor-0", "actor-1"))
    assert dict(sim.core.counts) == sim.expected()


ROBOT = ("service.robot.hardware_actors=1", "service.robot.phases=[protagonist]", "service.robot.join_timeout_s=30")


def _to_phase(sim: Sim, phase: str, actor: str = "actor-0") -> None:
    """Let ``actor`` run its tickets until the clock is at ``phase``."""
    for _ in range(200):
        if sim.core.clock.phase == phase:
            return
        sim.tick()
        for ticket in sim.ids(actor):
            sim.episode(actor, ticket)
    raise AssertionError(f"never reached {phase}: {sim.core.status(sim.now).counters}")


def test_the_robots_phases_wait_for_the_hardware_actor_the_config_declares() -> None:
    """A simulated actor runs the adversary phase (the robot takes none), but no protagonist ticket is
    issued until the declared hardware actor is admitted; then both get tickets. Without the wait, a fast
    simulated actor ran every phase before the robot was up (~3 s) and the robot took no episode."""
    sim = Sim(*ROBOT, actors=("actor-0",))
    _to_phase(sim, "protagonist")
    for _ in range(5):
        sim.tick()
    assert sim.core.outstanding("actor-0") == 0 and sim.core.clock.episodes_in_phase == 0
    assert any("waiting for the robot: 0 of 1" in n for n in sim.core.notices(sim.now))
    sim.feed(sim.core.member_joined("hardware", "hw-actor-0", sim.now))  # its marker, before its token
    sim.tick()
    assert sim.core.outstanding("actor-0") == 0  # a marker alone is not an admitted actor
    sim.join("hw-actor-0")
    sim.tick()
    assert sim.core.outstanding("hw-actor-0") == 1 and sim.core.outstanding("actor-0") == 1
    assert any("robot: 1 hardware actor(s) here" in line for line in sim.logs)
    assert not sim.core.notices(sim.now)
    sim.work(("actor-0", "hw-actor-0"))
    assert dict(sim.core.counts) == sim.expected()


def test_without_its_hardware_actor_the_robots_phases_go_on_after_the_join_timeout() -> None:
    sim = Sim(*ROBOT, actors=("actor-0",))
    _to_phase(sim, "protagonist")
    while sim.now < 1000.0 + 29.0:
        sim.tick(dt=1.0)
        assert sim.core.outstanding("actor-0") == 0
    sim.tick(dt=1.5)
    assert sim.core.outstanding("actor-0") == 1
    assert any("0 of 1 hardware actor(s) after 30 s" in line for line in sim.logs)
    sim.work(("actor-0",))
    assert dict(sim.core.counts) == sim.expected()


def test_an_idle_actor_gives_back_the_credit_the_last_ticket_holder_needs() -> None:
    """The stall once seen: an actor with no ticket held credit, and the actor with the phase's last
    ticket waited below the grant threshold for good. Two episodes a phase: the second is actor-1's, so
    actor-0 has no ticket to get after its one."""
    sim = Sim("service.max_lag_steps=64", "arl.adversary_episodes=2")
    sim.ingested = 0  # the learners have ingested nothing yet: the pool is max_lag_steps
    sim.tick()
    sim.tick()
    assert sim.core.credits == {"actor-0": 32, "actor-1": 32}
    sim.episode("actor-0", steps=1)  # done with 1 step of its 32: idle, the phase has no ticket left for it
    assert sim.core.outstanding("actor-0") == 0
    sim.tick()
    # Its unused credit went back to the pool, and to the actor that holds a ticket: without that, the
    # pool would be empty (64 of 64 given) and actor-1 would wait at 32 for as long as actor-0 idles.
    assert sim.core.credits == {"actor-0": 1, "actor-1": 32 + (64 - 1 - 32)}
    assert sum(sim.core.credits.values()) <= sim.ingested + 64
    sim.work(("actor-0", "actor-1"))
    assert dict(sim.core.counts) == sim.expected()


def test_a_dead_actors_tickets_go_to_the_others_and_its_unused_credit_is_written_off() -> None:
    sim = Sim("service.envs_per_actor=2", "arl.adversary_episodes=8", actors=("actor-0", "actor-1", "actor-2"))
    sim.tick()
    sim.tick()
    sim.episode("actor-2")
    sim.tick()
    granted, used = sim.core.credits["actor-2"], sim.steps["actor-2"]
    assert sim.core.outstanding("actor-2") == 2
    sim.leave("actor-2")  # killed mid-episode
    assert sim.core.written_off == granted - used and sim.core.credits_dead == granted
    for t in sim.ids("actor-0"):
        sim.episode("actor-0", t)
    sim.tick()
    out = {a: sim.core.outstanding(a) for a in ("actor-0", "actor-1")}
    assert out == {"actor-0": 2, "actor-1": 2}  # actor-0 took up actor-2's
    assert sum(out.values()) + sim.core.clock.episodes_in_phase == 7  # never more out than the phase needs
    sim.work(("actor-0", "actor-1"))
    assert dict(sim.core.counts) == sim.expected() and sim.core.totals.uncounted == 0


def test_a_resume_with_tickets_out_runs_exactly_the_rest_of_the_phase() -> None:
    sim = Sim("service.envs_per_actor=2")
    sim.tick()
    sim.episode("actor-0")  # one counted; the other tickets are out when it stops
    assert sim.core.totals.counted == 1 and sum(sim.core.outstanding(a) for a in sim.core.credits) == 3
    saved = sim.core.snapshot()
    again = Sim("service.envs_per_actor=2")
    again.core.resume(saved, [])
    assert again.core.clock.episodes_in_phase == 1 and again.core.seq == saved["seq"] + 1 + RESUME_SEQ_GAP
    again.tick()
    assert sum(again.core.outstanding(a) for a in again.core.credits) == 3  # quota - counted, no more
    again.work(("actor-0", "actor-1"))
    assert dict(again.core.counts) == again.expected()
    assert again.core.totals.counted == 16 and again.core.totals.uncounted == 0


# --- liveness: a ticket is a lease ------------------------------------------------------------------------

def test_a_lease_that_runs_out_gives_the_tickets_to_others_with_exact_counts() -> None:
    sim = Sim("service.envs_per_actor=4")
    sim.tick()
    stuck = sim.core.outstanding("actor-1")
    assert stuck == 2  # fewest first: 2 each
    for t in sim.ids("actor-0"):
        sim.episode("actor-0", t)
    for _ in range(int(5 / 0.05) - 2):  # just under the lease: nothing happens
        sim.tick()
    assert sim.core.leases_expired == 0 and sim.core.outstanding("actor-1") == stuck
    for _ in range(4):
        sim.tick()
    assert sim.core.leases_expired == 1 and sim.core.tickets_expired == stuck
    assert "actor-1" in sim.core.suspended and sim.core.outstanding("actor-1") == 0
    assert sim.core.outstanding("actor-0") == stuck  # the others got them
    assert any("lease expired: actor actor-1 held 2 tickets" in line for line in sim.logs)
    assert [m for m in sim.metrics if m[0] == "lease" and m[1]["event"] == "expired"]
    status = sim.core.status(sim.now)
    assert status.counters["leases_expired"] == 1 and status.counters["tickets_expired"] == 2
    assert status.info["suspended"] == ["actor-1"]
    sim.work(("actor-0",))
    assert dict(sim.core.counts) == sim.expected() and sim.core.totals.uncounted == 0
    assert sim.core.issued.get("actor-1", 0) == 0  # suspended: never another ticket


def test_a_phantom_member_never_holds_the_phase() -> None:
    """A liveliness token with no process behind it: it loses its tickets and evaluation starts once its
    lease runs out, and gets none again; the run completes, counts exact, in bounded time."""
    sim = Sim(actors=("actor-0", "phantom"))
    ticks = sim.work(("actor-0",))
    assert dict(sim.core.counts) == sim.expected() and sim.core.totals.uncounted == 0
    assert sim.core.leases_expired == 1 and sim.core.tickets_expired == 1 and "phantom" in sim.core.suspended
    assert sim.core.credits["phantom"] == 0  # nothing held back from the pool
    assert ticks * 0.05 < 5 + 5  # one lease, once: never again, in any phase or evaluation
    reports = [m for m in sim.metrics if m[0] == "eval"]
    assert all("phantom" not in m[1]["actors"] for m in reports)
    for name in ("actor-0", *sim.core.learners):  # everyone real leaves; the phantom's token stays
        sim.feed(sim.core.member_left("actor" if name == "actor-0" else name, name, sim.now))
    assert sim.core.exit_code(sim.now) == 0  # not waited for


def test_a_member_that_stops_in_an_evaluation_loses_its_starts() -> None:
    sim = Sim("arl.iterations=1")
    while sim.core.active is None or sim.core.active.version is None:  # both work through the training
        sim.tick()
        for actor in ("actor-0", "actor-1"):
            for t in sim.ids(actor):
                sim.episode(actor, t)
    assert sim.core.active.owed == {"actor-0": [0, 2], "actor-1": [1]}
    while not sim.core.finished:  # then actor-1 never runs its start
        sim.tick()
        sim.evaluate("actor-0")
        assert sim.now < 1100
    assert sim.core.eval_starts_expired == 1 and sim.core.tickets_expired == 0
    assert sim.core.evaluations[-1].actors == {"actor-0": 3}


def test_lease_time_does_not_run_while_the_learners_are_behind() -> None:
    """An actor waiting for credit waits for the learners: no lease runs out meanwhile."""
    sim = Sim()
    sim.backlog = 500.0
    sim.tick()
    for _ in range(400):  # 20 s of a learner that owes but updates (slowly)
        sim.updates += 1
        sim.tick()
    assert sim.core.leases_expired == 0 and sim.core.outstanding("actor-0") and sim.core.outstanding("actor-1")
    sim.backlog = 0.0
    for _ in range(int(5 / 0.05) + 2):
        sim.tick()
    assert sim.core.leases_expired == 2  # caught up, and still nobody works: both leases run out


def test_transitions_reaching_a_learner_are_progress_and_bring_a_suspended_actor_back() -> None:
    sim = Sim()
    sim.tick()
    for i in range(300):  # 15 s: actor-1 sends transitions (a long episode), actor-0 nothing
        sim.by_actor["actor-1"] = 10 * (i + 1)
        sim.tick()
    assert sim.core.suspended == {"actor-0"}  # transitions are progress: actor-1 keeps its lease
    sim.by_actor["actor-0"] = 5  # actor-0's flushed transitions arrive: it is back
    sim.tick()
    assert sim.core.suspended == set() and any("back: actor actor-0" in line for line in sim.logs)
    sim.work(("actor-0", "actor-1"))
    assert dict(sim.core.counts) == sim.expected()


def test_a_learner_that_owes_updates_and_makes_none_is_named() -> None:
    sim = Sim()
    sim.backlog = 50.0
    for _ in range(100):  # 5 s of updates: fine
        sim.updates += 1
        sim.tick()
    assert sim.core.notices(sim.now) == []
    for _ in range(int(10 / 0.05) + 1):  # then 10 s without one
        sim.tick()
    notices = sim.core.notices(sim.now)
    assert len(notices) == 2 and notices[0].startswith("waiting for learner_protagonist: no update for 10 s")
    assert sim.core.status(sim.now).info["notices"] == notices
    sim.updates += 1
    sim.tick()
    assert sim.core.notices(sim.now) == []
    sim.backlog = 0.0  # idle and owing nothing: never a notice
    for _ in range(400):
        sim.tick()
    assert sim.core.notices(sim.now) == []


def test_a_silent_or_gone_learner_is_named() -> None:
    sim = Sim()
    sim.tick()
    for _ in range(int(10 / 0.05) + 1):
        sim.tick(learners=False)  # no status from either: frozen
    assert sim.core.notices(sim.now)[0] == "waiting for learner_protagonist: no update for 10 s (no status)"
    sim.feed(sim.core.member_left("learner_protagonist", "learner_protagonist", sim.now))
    assert sim.core.notices(sim.now)[0].endswith("(not connected)")
    assert sim.core.leases_expired == 0  # the actors wait for the learner: not their fault


def test_the_lease_and_stall_settings_are_validated(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(SMOKE.read_text())
    with pytest.raises(ConfigError, match="ticket_lease_s: must be positive"):
        load_service_config(bad, ["service.ticket_lease_s=0"])
    with pytest.raises(ConfigError, match="learner_stall_s: must be positive"):
        load_service_config(bad, ["service.learner_stall_s=-1"])



def test_a_late_evaluation_report_is_progress() -> None:
    """An evaluation start that took longer than the lease: its report is not owed any more, but it is work."""
    sim = Sim("arl.iterations=1")
    while sim.core.active is None or sim.core.active.version is None:
        sim.tick()
        for actor in ("actor-0", "actor-1"):
            for t in sim.ids(actor):
                sim.episode(actor, t)
    owed = list(sim.core.active.owed["actor-1"])
    while "actor-1" not in sim.core.suspended:  # actor-0 runs its starts, actor-1 is slow with its one
        sim.tick()
        sim.evaluate("actor-0")
    assert sim.core.active.owed.get("actor-1", []) == []
    r = _report(sim.cfg.service.run_id, "actor-1", 10**9, sim.core.active.iteration, "evaluation", 0, owed[0])
    sim.feed(sim.core.report(r, sim.now))
    assert sim.drops["not_owed"] == 1 and "actor-1" not in sim.core.suspended


def test_a_flood_of_stale_reports_is_worked_off_in_turns_and_writes_no_state_file_per_report() -> None:
    """Free-running actors flood the coordinator (about 1,000 reports/s measured, most of a phase that
    has ended). Drained whole under the core's lock, such a backlog held the lock for tens of seconds:
    no tick, and the callbacks waiting for the lock stalled the coordinator's Zenoh session until its
    link's lease expired, losing the evaluation reports in flight (the run waited for them for good).
    The loop works a backlog off in turns (at least one report each, then the tick), and only a counted
    report asks for the state file and its fsync."""
    sim = Sim("service.max_lag_steps=0")
    assert sim.core.svc.free_running and (sim.core.clock.iteration, sim.core.clock.phase) == (0, "adversary")
    backlog: queue.Queue[EpisodeReport] = queue.Queue()
    for i in range(500):  # episodes of a phase the clock is not in: received, not counted
        backlog.put(_report(sim.cfg.service.run_id, "actor-0", i, 0, "protagonist", 8 * (i + 1)))
    persists: list[bool] = []

    def handle(r: EpisodeReport) -> None:
        persists.append(sim.feed(sim.core.report(r, sim.now)).persist)  # type: ignore[union-attr]

    assert _work_off(backlog, handle, budget_s=0.0) is True  # one report, then the tick: the rest waits
    assert len(persists) == 1 and backlog.qsize() == 499
    assert _work_off(backlog, handle, budget_s=60.0) is False  # a long enough turn works off all of it
    assert len(persists) == 500 and not any(persists)
    assert sim.core.totals.uncounted == 500 and sim.core.totals.counted == 0
    assert _work_off(queue.Queue(), handle, budget_s=0.0) is False  # nothing queued: nothing done
    handle(_report(sim.cfg.service.run_id, "actor-0", 500, 0, "adversary", 4008))
    assert persists[-1] is True and sim.core.totals.counted == 1  # a count is persisted at once


# --- a lost report, a round cut short: the work is given again (issue #10) ----------------------------------

def _until_evaluating(sim: Sim) -> None:
    while sim.core.active is None or sim.core.active.version is None:
        sim.tick()
        for actor in list(sim.core.credits):
            for t in sim.ids(actor):
                sim.episode(actor, t)
        assert sim.now < 1100


def test_a_lone_actor_whose_report_was_lost_gets_its_work_again() -> None:
    """Its only ticket's report is lost (a link flap): its lease runs out and, with no other actor to take
    the ticket, it gets a new one instead of waiting for good; the phase completes, counts exact."""
    sim = Sim(actors=("actor-0",))
    sim.tick()
    sim.tick()
    lost = sim.ids("actor-0")[0]
    sim.used.add(lost)  # it ran the episode; the report never arrived
    sim.steps["actor-0"] += 8
    for _ in range(int(5 / 0.05) + 4):  # the lease runs out
        sim.tick()
    assert sim.core.leases_expired == 1 and sim.core.tickets_expired == 1
    assert sim.core.suspended == set() and sim.core.outstanding("actor-0") == 1
    assert sim.ids("actor-0") and lost not in sim.ids("actor-0")  # a new ticket id, not the lost one
    assert any("no other actor" in line for line in sim.logs)
    sim.work(("actor-0",))
    assert dict(sim.core.counts) == sim.expected() and sim.core.totals.uncounted == 0


def test_evaluation_reports_lost_by_every_actor_are_run_again_under_a_new_round_number() -> None:
    """Both actors ran their starts and the reports of all but one were lost: neither runs a start twice in
    one ``eval_round``, so the starts taken back at the leases' end are announced again under a new number
    (the same actors get them: nobody else is there), and the round completes with the result it kept."""
    sim = Sim("arl.iterations=1")
    _until_evaluating(sim)
    number = sim.core.active.number
    assert sim.core.active.owed == {"actor-0": [0, 2], "actor-1": [1]}
    assert sim.run_starts("actor-0", lose={2}) == 2 and sim.run_starts("actor-1", lose=True) == 1
    sim.tick()
    while sim.core.eval_starts_expired == 0:
        assert sim.run_starts("actor-0") + sim.run_starts("actor-1") == 0  # they ran theirs: nothing to do
        assert sim.now < 1100
        sim.tick()
    assert sim.core.eval_starts_expired == 2 and sim.core.leases_expired == 2
    active = sim.core.active
    assert active is not None and active.number == number + 1 and list(active.results) == [0]
    assert sim.core.suspended == set()  # nobody else could take the starts
    while not sim.core.finished:
        sim.tick()
        sim.run_starts("actor-0")
        sim.run_starts("actor-1")
        assert sim.now < 1100, "the round waits for good for reports that were lost"
    ev = sim.core.evaluations[-1]
    assert ev.round == number + 1 and len(ev.per_start) == 3 and sum(ev.actors.values()) == 3


def test_a_lone_actor_whose_evaluation_report_was_lost_runs_its_start_again() -> None:
    sim = Sim("arl.iterations=1", actors=("actor-0",))
    _until_evaluating(sim)
    assert sim.run_starts("actor-0", lose=True) == 3
    while not sim.core.finished:
        sim.tick()
        sim.run_starts("actor-0")
        assert sim.now < 1100, "the round waits for good for reports that were lost"
    assert sim.core.evaluations[-1].actors == {"actor-0": 3} and sim.core.eval_starts_expired == 3
    assert sim.core.evaluations[-1].round == 2


def test_a_round_cut_short_by_a_coordinator_restart_runs_again_under_a_new_number() -> None:
    """The actors are still running and remember which starts of the round they ran; the resumed round
    (its results were not in the state file) is announced under the next number, so they run them again."""
    sim = Sim("arl.iterations=1")
    _until_evaluating(sim)
    number = sim.core.active.number
    sim.run_starts("actor-0")
    saved = sim.core.snapshot()
    again = Sim("arl.iterations=1")
    again.ran = sim.ran  # the same actors, still running
    again.core.resume(saved, [])
    assert again.core.active is not None and again.core.active.number == number + 1
    again.core.weights_received(again.core.keys.weights("protagonist"), b"", _weights(1))
    while not again.core.finished:
        again.tick()
        again.run_starts("actor-0")
        again.run_starts("actor-1")
        assert again.now < 1100, "the resumed round waits for good for starts the actors had run"
    assert again.core.evaluations[-1].round == number + 1
    assert again.core.snapshot()["eval"]["rounds"] == number + 1  # the next round opens above it


def test_the_state_file_reads_back_the_same_and_an_older_one_without_tickets_resumes() -> None:
    """``coordinator_state.json`` (:class:`SavedState`): its keys as the file has always had them, read back
    and written again byte for byte; a file from before tickets and rounds were saved resumes with none."""
    sim = Sim("arl.iterations=1")
    _until_evaluating(sim)
    saved = sim.core.snapshot()
    assert list(saved) == ["clock", "counts", "totals", "seq", "tickets", "eval"]
    assert list(saved["clock"]) == ["iteration", "phase", "episodes_in_phase"]
    assert saved["eval"]["active"] == {"number": 1, "iteration": 1, "final": True}
    text = json.dumps(saved)
    assert json.dumps(SavedState.from_json(json.loads(text)).to_json()) == text
    older = {k: v for k, v in json.loads(text).items() if k not in ("tickets", "eval")}
    again = Sim("arl.iterations=1")
    again.core.resume(older, [])
    assert again.core.active is None and again.core.eval_rounds == 0 and dict(again.core.issued) == {}
    assert again.core.totals == sim.core.totals and again.core.clock.done
