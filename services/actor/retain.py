"""What an actor keeps of what it sent, until its learner's checkpoint holds it (no I/O in here).

A learner killed at any moment resumes from its last checkpoint set (``common.checkpoint_set``): what it
had ingested after that set is gone with it. Each actor therefore keeps, per role, the encoded batches
it sent (at most ``service.retain_batches``) and drops them once the learner says they are durable:
every learner's status carries ``info.incarnation`` (random, new at each start) and ``info.durable``
(actor id -> the last batch seq its newest checkpoint set holds). When the incarnation changes -- the
learner restarted -- the actor sends again every batch it still holds above that watermark: the learner
gets each transition exactly once (a copy it had already is a ``duplicate`` by ``(actor, seq)``, which
the set also holds).

A batch lost in transit with no learner restart (a router outage, a partition) is found the same way:
the status's ``info.received`` says, per actor, the highest seq the learner ingested (``top``) and the
holes below it (``missing``, ranges). A batch held ``service.resend_after_s`` after it was last sent,
that is in a hole with a later seq ingested than any sent before its last copy (one actor's batches
arrive in the order sent, so that copy was lost, not queued) -- or above ``top`` while the learner's inbox
is empty (``counters.queue`` 0: it is not waiting there) -- is sent again, at most once per
``resend_after_s``. A learner without replay
checkpoints has no ``durable``: its ``received`` watermark (every seq up to it ingested) trims instead.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from services.guard import RECEIVED_ACTORS

SCANS_PER_BOUND = 10
"""How often per ``resend_after_s`` the kept batches are looked at for resending (so one goes again at
most a tenth of the bound late)."""


@dataclass
class Kept:
    seq: int
    payload: bytes
    sent_at: float
    """When it was last sent (the clock of :class:`Retain`)."""
    mark: int
    """The highest seq of its role sent when it was last sent: the learner ingests one actor's batches in
    the order they were sent, so once it has ingested a seq above ``mark`` this copy was lost (not queued)."""


def _count(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


class Retain:
    """Sent batches per role, their learners' last incarnation, and what is to be sent again."""

    def __init__(self, actor_id: str, capacity: int, resend_after_s: float = 0.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.actor_id = actor_id
        self.capacity = capacity
        self.resend_after_s = resend_after_s
        """0: a batch is sent again only after its learner restarted."""
        self.clock = clock
        self.lock = threading.Lock()
        self.kept: dict[str, deque[Kept]] = {}
        self.durable: dict[str, int] = {}
        self.incarnation: dict[str, str] = {}
        self.scanned: dict[str, float] = {}  # per role, when kept batches were last looked at for resending
        self.pending: list[tuple[str, bytes]] = []
        self.missing: list[tuple[str, bytes]] = []
        self.overflow = 0
        """Batches pushed out before their learner's checkpoint held them (lost if that learner dies)."""
        self.resent = 0
        """Batches sent again after a learner restart."""
        self.resent_missing = 0
        """Batches sent again because their learner had not received them (lost in transit)."""
        self.restarts_seen = 0

    def sent(self, role: str, seq: int, payload: bytes) -> None:
        if self.capacity == 0:
            return
        with self.lock:
            kept = self.kept.setdefault(role, deque())
            if seq <= self.durable.get(role, -1):
                return  # already in the learner's checkpoint (a resend of an old one)
            kept.append(Kept(seq, payload, self.clock(), max(seq, kept[-1].mark if kept else seq)))
            while len(kept) > self.capacity:
                kept.popleft()
                self.overflow += 1

    def learner_status(self, role: str, info: Mapping[str, Any], counters: Mapping[str, Any] | None = None) -> None:
        """Read one status of ``role``'s learner: trim what is durable, after a restart queue the rest, and
        queue what it shows as not received for longer than ``resend_after_s``."""
        incarnation = info.get("incarnation")
        durable_map = info.get("durable")
        received = _received(info.get("received"), self.actor_id)
        if durable_map is None and received is not None:  # no replay checkpoints: what it holds is all
            durable_map = {self.actor_id: received[1]}
        if not isinstance(incarnation, str) or not isinstance(durable_map, Mapping):
            return  # a learner that does not say what it ingested: nothing to trim or resend
        durable = durable_map.get(self.actor_id, -1)
        if not _count(durable):
            return
        with self.lock:
            kept = self.kept.setdefault(role, deque())
            self.durable[role] = durable
            while kept and kept[0].seq <= durable:
                kept.popleft()
            before = self.incarnation.get(role)
            self.incarnation[role] = incarnation
            now = self.clock()
            last = kept[-1].mark if kept else -1
            if before is not None and before != incarnation:
                self.restarts_seen += 1
                self.pending.extend((role, k.payload) for k in kept)
                for k in kept:
                    k.sent_at, k.mark = now, last
            elif (self.resend_after_s > 0 and received is not None
                  and now - self.scanned.get(role, -float("inf")) >= self.resend_after_s / SCANS_PER_BOUND):
                self.scanned[role] = now  # (statuses come at 10-20 Hz: a scan of every kept batch each is waste)
                idle = counters is not None and counters.get("queue") == 0
                for k in kept:
                    if now - k.sent_at >= self.resend_after_s and _lost(k, received, idle):
                        self.missing.append((role, k.payload))
                        k.sent_at, k.mark = now, last

    def take_pending(self) -> list[tuple[str, bytes]]:
        """Batches to send again because their learner restarted."""
        with self.lock:
            out, self.pending = self.pending, []
            self.resent += len(out)
            return out

    def take_missing(self) -> list[tuple[str, bytes]]:
        """Batches to send again because their learner shows it never received them."""
        with self.lock:
            out, self.missing = self.missing, []
            self.resent_missing += len(out)
            return out

    def held(self) -> int:
        with self.lock:
            return sum(len(k) for k in self.kept.values())


Received = tuple[int, int, list[tuple[int, int]]]
"""``top``, the watermark (every seq up to it ingested), and the holes listed above it."""


def _received(received: Any, actor_id: str) -> Received | None:
    """This actor's entry of a learner's ``info.received`` (docs/protocol.md section 9); None when it says
    nothing sure (absent, malformed, or absent from a list that may have been cut)."""
    if not isinstance(received, Mapping):
        return None
    entry = received.get(actor_id)
    if entry is None:
        return (-1, -1, []) if len(received) < RECEIVED_ACTORS else None  # nothing of it ingested
    if not isinstance(entry, Mapping):
        return None
    top: Any = entry.get("top")
    flat: Any = entry.get("missing")
    if not _count(top) or not isinstance(flat, (list, tuple)) or len(flat) % 2 or not all(_count(s) for s in flat):
        return None
    ranges = [(int(flat[i]), int(flat[i + 1])) for i in range(0, len(flat), 2)]
    if any(lo > hi or hi >= top for lo, hi in ranges) or any(
            a[1] >= b[0] for a, b in itertools.pairwise(ranges)):
        return None
    return top, ranges[0][0] - 1 if ranges else top, ranges


def _lost(k: Kept, received: Received, idle: bool) -> bool:
    """Whether the learner shows it has not ingested ``k`` and no copy of it is on its way: in a hole, with a
    seq sent after its last copy ingested (batches of one actor arrive in the order sent) or nothing waiting
    in its inbox; or above its newest while nothing waits in its inbox. One below ``top`` in no listed
    hole was ingested, or is in a hole the list had no room for (listed once the lower ones are filled)."""
    top, watermark, ranges = received
    if k.seq <= watermark:
        return False
    if k.seq > top:
        return idle
    return (top > k.mark or idle) and any(lo <= k.seq <= hi for lo, hi in ranges)
