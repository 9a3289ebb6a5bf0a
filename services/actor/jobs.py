"""Which job an actor runs next, from the coordinator's last announcement: no I/O, no waiting in here.

The same rules for the actor process (:class:`services.actor.loop.Shared`, which waits on them) and the
serial wiring of ``arl train`` (:mod:`services.serial`): in the phase ``"evaluation"`` each start the
actor owes, once per ``eval_round`` (and a hardware actor's own evaluation episodes of the round); in a
training phase an episode per ticket announced, on a ticket id the coordinator gave this very actor
(fetched by a query: :data:`NEED_IDS` says when); none at ``"done"`` (docs/protocol.md section 8).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common.messages import PhaseAnnouncement, Tickets
from services.actor.worker import EvalJob


class NeedIds:
    """What :meth:`Jobs.next_job` returns when the coordinator must be asked for ticket ids."""


NEED_IDS = NeedIds()


class Wait:
    """What :meth:`Jobs.next_job` returns when there is nothing to do until the next announcement."""


WAIT = Wait()

Started = tuple[tuple[int, str], int | None] | EvalJob | NeedIds | None
"""An evaluation start; or the ``(iteration, phase)`` of the training episode to start and its ticket id
(None when free-running); :data:`NEED_IDS`; None at the end."""
Work = Started | Wait
"""What one look gives: :data:`Started`, or :data:`WAIT`."""


@dataclass
class Jobs:
    """What one actor has started and holds, and the announcement its next job follows."""

    actor_id: str
    phase: PhaseAnnouncement | None = None
    started: dict[tuple[int, str], int] = field(default_factory=dict)
    """Training episodes started in the current ``(iteration, phase)``: what tickets are compared with."""
    eval_taken: set[tuple[int, int]] = field(default_factory=set)
    """``(eval_round, start index)`` evaluation episodes started."""
    hardware_eval_episodes: int = 0
    """A hardware actor's own evaluation episodes per round (``robot.eval_episodes``), from the training
    starts in turn: jobs with index ``-1 - i``."""
    ticket_pool: dict[tuple[int, str], list[int]] = field(default_factory=dict)
    """Ticket ids the coordinator gave this actor, not started yet, by ``(iteration, phase)``."""
    ticket_used: set[int] = field(default_factory=set)

    def next_job(self) -> Work:
        """One look at the last announcement: the job to start now (taken: it is not offered again)."""
        p = self.phase
        if p is not None and p.phase in ("evaluation", "done") and p.eval_round > 0:
            # a hardware actor's own evaluation episodes of this round (also when the sim round was over
            # before this look: the final round is followed by "done")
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
            return WAIT
        tag = (p.iteration, p.phase)
        n = self.started.get(tag, 0)
        if p.tickets is None:
            self.started = {tag: n + 1}
            return tag, None
        if n < p.tickets.get(self.actor_id, 0):
            pool = self.ticket_pool.get(tag)
            if not pool:
                return NEED_IDS
            ticket_id = pool.pop()
            self.ticket_used.add(ticket_id)
            self.started = {tag: n + 1}  # only the current phase's count matters
            return tag, ticket_id
        return WAIT

    def add_tickets(self, msg: Tickets) -> int:
        """The coordinator's reply to this actor's tickets query: its ids not seen before go to the pool of
        their ``(iteration, phase)`` (the pools of other phases that are empty are dropped); how many."""
        pool = self.ticket_pool.setdefault((msg.iteration, msg.phase), [])
        fresh = [i for i in msg.ids if i not in self.ticket_used and i not in pool]
        pool.extend(fresh)
        self.ticket_pool = {k: v for k, v in self.ticket_pool.items() if k == (msg.iteration, msg.phase) or v}
        return len(fresh)


__all__ = ["NEED_IDS", "WAIT", "Jobs", "NeedIds", "Started", "Wait", "Work"]
