"""What the services check themselves, beyond the router's access control (an actor's credentials leak).

Torch-free (the actor imports it). docs/reliability.md lists the checks; each rejection is counted under
its reason in the service's ``status.dropped`` (docs/protocol.md section 7):

- :func:`network_shapes` / :func:`weights_fit`: weights whose tensor names or shapes differ from the run's
  networks are dropped (``wrong_shape``) by every receiver, before anything adopts or caches them;
- :class:`PhaseGate`: which phase announcements a service believes. ``done`` (which makes a service
  exit) and a ``seq`` more than :data:`MAX_SEQ_JUMP` ahead of the one applied (which would make the real
  announcements look old from then on) are believed only once the coordinator's phase queryable confirms
  them; announcements until then are held (``unconfirmed_done`` / ``seq_jump`` when not confirmed);
- :class:`SeqSeen`: a transitions batch whose ``(actor, seq)`` and bytes were already ingested is dropped
  (``duplicate``): a replay does not train twice, and a forged batch that takes a real actor's next
  ``seq`` does not make the real one look like a replay (issue #10 case 7).
"""

from __future__ import annotations

import bisect
import hashlib
import threading
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Final

from common.messages import SEQ_EPOCH_SHIFT, DropCounter, PhaseAnnouncement, Weights

MAX_SEQ_JUMP: Final = 10_000
"""Largest ``seq`` step ahead believed without asking the coordinator (~15 min of 10 Hz heartbeats)."""
MAX_SUSPECTS: Final = 64
"""Announcements held for confirmation at once; more are dropped at once (``seq_jump``)."""
RECEIVED_ACTORS: Final = 1024
"""Most actors (the latest to send) a learner's ``info.received`` lists: an actor absent from a shorter
list has had nothing ingested."""
RECEIVED_RANGES: Final = 16
"""Most holes (ranges of seqs) of one actor's stream ``info.received`` lists (the lowest first)."""


def mlp_shapes(dims: Sequence[int]) -> dict[str, tuple[int, ...]]:
    """Array names and shapes of an exported MLP ``[in, hidden..., out]`` (common/sac/networks.py)."""
    shapes: dict[str, tuple[int, ...]] = {}
    for i in range(len(dims) - 1):
        shapes[f"weights.{i}"] = (int(dims[i]), int(dims[i + 1]))
        shapes[f"biases.{i}"] = (int(dims[i + 1]),)
    return shapes


def network_shapes(cfg: Any, obs_dim: int, act_dim: int) -> dict[tuple[str, str], dict[str, tuple[int, ...]]]:
    """``(role, net) -> {name: shape}`` of the run's networks: policies ``[obs, hidden..., 2 act]`` and
    the protagonist's ``V_P`` ``[obs, hidden..., 1]``, from the run's config."""
    out = {}
    for role, sac in (("protagonist", cfg.protagonist), ("adversary", cfg.adversary)):
        out[(role, "policy")] = mlp_shapes([obs_dim, *sac.hidden, 2 * act_dim])
        out[(role, "value")] = mlp_shapes([obs_dim, *sac.hidden, 1])
    return out


def weights_fit(msg: Weights, expected: Mapping[tuple[str, str], Mapping[str, tuple[int, ...]]]) -> bool:
    """Whether ``msg`` holds exactly the arrays (names and shapes) of the run's ``(role, net)``."""
    want = expected.get((msg.role, msg.net))
    if want is None or set(msg.tensors) != set(want):
        return False
    return all(tuple(msg.tensors[name].shape) == tuple(shape) for name, shape in want.items())


class PhaseGate:
    """The phase announcement a service goes by, and the ones waiting for the coordinator's word.

    :meth:`offer` an announcement from the subscriber: it returns it when it is to be applied now (the
    next one, by ``seq``), or None (old, or held as suspect). The service's loop, when :meth:`pending`,
    asks the coordinator's phase queryable (``get``) and passes the replies to :meth:`resolve`: they are
    believed (the queryable is the coordinator's alone under access control), and a held announcement
    that they do not confirm is dropped and counted.
    """

    def __init__(self, drops: DropCounter) -> None:
        self.drops = drops
        self.lock = threading.Lock()
        self.current: PhaseAnnouncement | None = None
        self.suspects: list[PhaseAnnouncement] = []

    def offer(self, msg: PhaseAnnouncement, trusted: bool = False) -> PhaseAnnouncement | None:
        with self.lock:
            cur = self.current
            if cur is not None and msg.seq <= cur.seq:
                return None  # older than what is applied (a lost race or a repeat): ignored, as always
            if not trusted and (cur is None or msg.phase == "done" or msg.seq - cur.seq > MAX_SEQ_JUMP):
                if len(self.suspects) >= MAX_SUSPECTS:
                    self.drops.add(_reason(msg))
                else:
                    self.suspects.append(msg)
                return None
            self.current = msg
            return msg

    def pending(self) -> bool:
        with self.lock:
            return bool(self.suspects)

    def resolve(self, replies: Iterable[PhaseAnnouncement]) -> PhaseAnnouncement | None:
        """Apply the newest of the coordinator's ``replies`` (trusted), then what was held: one it
        confirms (``seq`` at most its own; a ``done`` only by a ``done``) or supersedes is settled, one
        that came after it is applied as usual, anything else (a ``done`` or a jump it does not confirm)
        is dropped and counted. No reply (no coordinator yet): held for the next try. Returns the
        announcement now applied when it changed, else None."""
        with self.lock:
            suspects, self.suspects = self.suspects, []
        best = max(replies, key=lambda m: m.seq, default=None)
        if best is None:
            with self.lock:
                self.suspects = (suspects + self.suspects)[-MAX_SUSPECTS:]
            return None
        before = self.current
        self.offer(best, trusted=True)
        for s in sorted(suspects, key=lambda m: m.seq):
            if s.seq <= best.seq and (s.phase != "done" or best.phase == "done"):
                continue
            if s.phase == "done" or s.seq - _seq(self.current) > MAX_SEQ_JUMP:
                self.drops.add(_reason(s))
                continue
            self.offer(s)
        return self.current if self.current is not before else None

    @property
    def phase(self) -> str | None:
        cur = self.current
        return cur.phase if cur is not None else None


def _seq(msg: PhaseAnnouncement | None) -> int:
    return -1 if msg is None else msg.seq


def _reason(msg: PhaseAnnouncement) -> str:
    return "unconfirmed_done" if msg.phase == "done" else "seq_jump"


class SeqSeen:
    """Transitions batches already ingested, by ``(actor_id, seq)`` and a digest of their bytes (the role is
    the learner's own).

    A replay is the same bytes again. Keyed by ``(actor_id, seq)`` alone, a batch forged under a real
    actor's id at a ``seq`` it had not used yet (an actor's leaked credentials can publish under any
    actor id) made that actor's real batch of the same ``seq`` a "duplicate": the learner stopped
    ingesting the actor, the credit pool lost what it sent, and the run stalled for good (reproduced:
    issue #10 case 7, tests/test_attacks.py).

    Each actor process is a stream of its own, its epoch (``seq >> SEQ_EPOCH_SHIFT``, messages.seq_start):
    :meth:`holes`, :meth:`watermarks` and :meth:`received` are per stream, so an actor restarted under the
    same id starts a new one instead of looking like a replay of the old. Each stream keeps its holes as
    sorted ranges (``[lo, hi]``, inclusive), split as seqs fill them: what :meth:`received` reports, so an
    actor can send a batch lost in transit again (services/actor/retain.py). The whole record is
    checkpointed with the learner (:meth:`to_json`), so a batch an actor sends again after a learner
    restart is still a duplicate if the checkpoint holds it.
    """

    def __init__(self) -> None:
        self.seen: dict[str, dict[int, set[bytes]]] = {}
        self._top: dict[tuple[str, int], int] = {}
        self._gaps: dict[tuple[str, int], list[list[int]]] = {}  # per stream, its holes as sorted ranges
        self._newest: dict[str, int] = {}  # per actor, its newest epoch; the actor with the latest new seq last
        self._holes = 0  # kept as seqs arrive: read per ingested batch, so no scan

    def first_time(self, actor_id: str, seq: int, data: bytes) -> bool:
        return self._add(actor_id, seq, hashlib.blake2b(data, digest_size=16).digest())

    def _add(self, actor_id: str, seq: int, digest: bytes) -> bool:
        by_seq = self.seen.setdefault(actor_id, {})
        digests = by_seq.setdefault(seq, set())
        if digest in digests:
            return False
        if not digests:  # a seq seen for the first time (whatever its bytes): the stream's counts
            epoch = seq >> SEQ_EPOCH_SHIFT
            stream = (actor_id, epoch)
            top = self._top.get(stream, (epoch << SEQ_EPOCH_SHIFT) - 1)
            gaps = self._gaps.setdefault(stream, [])
            if seq > top:  # new holes below it (one range), if it skipped any
                self._holes += seq - top - 1
                if seq > top + 1:
                    gaps.append([top + 1, seq - 1])
                self._top[stream] = seq
            else:  # it fills one hole: shrink, split or drop its range
                self._holes -= 1
                i = bisect.bisect_right(gaps, seq, key=lambda g: g[0]) - 1
                lo, hi = gaps[i]
                if lo == hi:
                    del gaps[i]
                elif seq == lo:
                    gaps[i] = [lo + 1, hi]
                elif seq == hi:
                    gaps[i] = [lo, hi - 1]
                else:
                    gaps[i:i + 1] = [[lo, seq - 1], [seq + 1, hi]]
            newest = max(epoch, self._newest.pop(actor_id, epoch))
            self._newest[actor_id] = newest  # (moved last: the latest to send a new seq)
        digests.add(digest)
        return True

    def holes(self) -> int:
        """Seqs not (yet) seen below the newest one seen, over all streams: lost in transit, or still to come."""
        return self._holes

    def open_holes(self) -> bool:
        """Whether an actor's newest stream has a seq not (yet) seen below its newest one: a batch lost in
        transit that its actor, still running, may send again (an older stream's actor is gone)."""
        return any(self._gaps.get(stream) for stream in list(self._newest.items()))

    def watermarks(self) -> dict[str, int]:
        """Per actor, in its newest stream, the highest seq with every seq of the stream up to it seen
        (one below the stream's first seq when not even that one was)."""
        out = {}
        for actor, epoch in list(self._newest.items()):
            stream = (actor, epoch)
            gaps = self._gaps.get(stream, [])
            out[actor] = gaps[0][0] - 1 if gaps else self._top[stream]
        return out

    def received(self, max_actors: int = RECEIVED_ACTORS, max_ranges: int = RECEIVED_RANGES
                 ) -> dict[str, dict[str, Any]]:
        """What a learner's status says it holds (``info.received``, docs/protocol.md section 9): per actor
        (the ``max_actors`` latest to send a new seq), in its newest stream, the highest seq seen
        (``top``) and its first ``max_ranges`` holes as a flat list ``[lo, hi, lo, hi, ...]``
        (``missing``). Safe to call from another thread than the one that adds (it reads copies)."""
        out: dict[str, dict[str, Any]] = {}
        for actor, epoch in list(self._newest.items())[-max_actors:]:
            stream = (actor, epoch)
            gaps = list(self._gaps.get(stream, ()))[:max_ranges]
            out[actor] = {"top": self._top[stream], "missing": [s for g in gaps for s in tuple(g)]}
        return out

    def to_json(self) -> dict[str, dict[str, list[str]]]:
        """What a learner checkpoints: per actor, per seq, the hex digests of the batches ingested."""
        return {actor: {str(seq): sorted(d.hex() for d in digests) for seq, digests in by_seq.items()}
                for actor, by_seq in self.seen.items()}

    @classmethod
    def from_json(cls, data: Any) -> SeqSeen:
        seen = cls()
        if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
            raise ValueError("checkpointed seen batches: a mapping of actor id to {seq: [digest, ...]}")
        for actor, by_seq in data.items():
            for seq, digests in by_seq.items():
                for digest in digests:
                    seen._add(str(actor), int(seq), bytes.fromhex(digest))
        return seen
