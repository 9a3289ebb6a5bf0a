"""What an actor keeps of what it sent, until its learner's checkpoint holds it (no I/O in here).

A learner killed at any moment resumes from its last checkpoint set (``common.checkpoint_set``): what it
had ingested after that set is gone with it. Each actor therefore keeps, per role, the encoded batches
it sent (at most ``service.retain_batches``) and drops them once the learner says they are durable:
every learner's status carries ``info.incarnation`` (random, new at each start) and ``info.durable``
(actor id -> the last batch seq its newest checkpoint set holds). When the incarnation changes -- the
learner restarted -- the actor sends again every batch it still holds above that watermark: the learner
gets each transition exactly once (a copy it had already is a ``duplicate`` by ``(actor, seq)``, which
the set also holds).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Mapping
from typing import Any


class Retain:
    """Sent batches per role, their learners' last incarnation, and what is to be sent again."""

    def __init__(self, actor_id: str, capacity: int) -> None:
        self.actor_id = actor_id
        self.capacity = capacity
        self.lock = threading.Lock()
        self.kept: dict[str, deque[tuple[int, bytes]]] = {}
        self.durable: dict[str, int] = {}
        self.incarnation: dict[str, str] = {}
        self.pending: list[tuple[str, bytes]] = []
        self.overflow = 0
        """Batches pushed out before their learner's checkpoint held them (lost if that learner dies)."""
        self.resent = 0
        self.restarts_seen = 0

    def sent(self, role: str, seq: int, payload: bytes) -> None:
        if self.capacity == 0:
            return
        with self.lock:
            kept = self.kept.setdefault(role, deque())
            if seq <= self.durable.get(role, -1):
                return  # already in the learner's checkpoint (a resend of an old one)
            kept.append((seq, payload))
            while len(kept) > self.capacity:
                kept.popleft()
                self.overflow += 1

    def learner_status(self, role: str, info: Mapping[str, Any]) -> None:
        """Read one status of ``role``'s learner: trim what is durable, and after a restart queue the rest."""
        incarnation = info.get("incarnation")
        durable_map = info.get("durable")
        if not isinstance(incarnation, str) or not isinstance(durable_map, Mapping):
            return  # a learner that does not checkpoint what it ingested: nothing to trim or resend
        durable = durable_map.get(self.actor_id, -1)
        if not isinstance(durable, int) or isinstance(durable, bool):
            return
        with self.lock:
            kept = self.kept.setdefault(role, deque())
            self.durable[role] = durable
            while kept and kept[0][0] <= durable:
                kept.popleft()
            before = self.incarnation.get(role)
            self.incarnation[role] = incarnation
            if before is not None and before != incarnation:
                self.restarts_seen += 1
                self.pending.extend((role, payload) for _, payload in kept)

    def take_pending(self) -> list[tuple[str, bytes]]:
        with self.lock:
            out, self.pending = self.pending, []
            self.resent += len(out)
            return out

    def held(self) -> int:
        with self.lock:
            return sum(len(k) for k in self.kept.values())
