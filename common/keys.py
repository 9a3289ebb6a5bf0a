"""Every Zenoh key expression of the system, built in one place, under a run prefix.

All keys of a run live under ``arl/<run_id>/``; a run id is a single key chunk, so the keys of two runs
never intersect, wildcards included (``arl/a/**`` does not match ``arl/ab/...``). Nothing outside this
module writes a key string.

::

    arl/<run>/transitions/<role>/<actor_id>   TransitionBatch, actor -> learner_<role>
    arl/<run>/episodes/<actor_id>             EpisodeReport,   actor -> coordinator
    arl/<run>/phase                           PhaseAnnouncement, coordinator -> everyone (also a queryable)
    arl/<run>/weights/<role>                  Weights (net="policy"), learner_<role> -> actors (also a queryable)
    arl/<run>/value/<role>                    Weights (net="value"), learner_protagonist -> learner_adversary
    arl/<run>/tickets/<actor_id>              Tickets, the coordinator's queryable (an actor asks for its own)
    arl/<run>/status/<service>/<process_id>   Status, queryable (and optionally published)
    arl/<run>/alive/<service>/<process_id>    liveliness token, one per process
    arl/<run>/robot/<robot_id>/state          JointState, robot driver -> its hardware actor (docs/robot.md)
    arl/<run>/robot/<robot_id>/command        JointCommand, hardware actor -> robot driver
    arl/<run>/robot/<robot_id>/driver_status  DriverStatus, robot driver -> everyone
    arl/<run>/robot/<robot_id>/reset          ResetRequest, hardware actor -> robot driver
    arl/<run>/robot/<robot_id>/confirm        ResetConfirm, operator -> robot driver
    arl/<run>/estop/engage                    EStop (engaged), anyone -> every robot driver of the run
    arl/<run>/estop/release                   EStop (released), operator -> every robot driver of the run

The publisher's own id is the last chunk of the transitions and episodes keys: with Zenoh access control
a process can be allowed to publish only under its own id, and a receiver can check that the message's
``actor_id`` matches the key it came on (:meth:`RunKeys.actor_of`).

Ids (run ids, process ids, service names) are one key chunk made of ``[A-Za-z0-9._-]``, 1 to 64
characters, not starting with ``.`` or ``-``: no wildcard (``*``), no ``$`` (Zenoh's reserved
sub-chunk wildcard), no ``/``, ``#``, ``?`` (selector syntax), no ``@`` (Zenoh's reserved chunks), no
whitespace.
"""

from __future__ import annotations

import re
from typing import Final, TypeGuard

from common.roles import ROLES

ROOT: Final = "arl"
"""The first chunk of every key of this system."""

ROBOT_CHANNELS: Final = ("state", "command", "driver_status", "reset", "confirm")
"""The keys of one robot (docs/robot.md)."""

MAX_ID_LEN: Final = 64
"""Longest run id, process id or service name."""

_ID_RE: Final = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,63}")


class InvalidIdError(ValueError):
    """An id that cannot be a key chunk (wildcards, separators, whitespace, empty, too long)."""


def is_valid_id(value: object) -> TypeGuard[str]:
    """Whether ``value`` is a string usable as a run id, process id or service name."""
    return isinstance(value, str) and _ID_RE.fullmatch(value) is not None


def validate_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a valid id, else raise :class:`InvalidIdError` naming ``what``."""
    if not is_valid_id(value):
        raise InvalidIdError(
            f"invalid {what} {value!r}: expected 1-{MAX_ID_LEN} characters of [A-Za-z0-9._-], "
            "not starting with '.' or '-'"
        )
    return value


def validate_role(role: object) -> str:
    """Return ``role`` if it is one of :data:`ROLES`, else raise :class:`ValueError`."""
    if role not in ROLES:
        raise ValueError(f"invalid role {role!r}: expected one of {list(ROLES)}")
    return role


class RunKeys:
    """The key expressions of one run. Build once per process: ``keys = RunKeys(run_id)``.

    Methods without a wildcard give concrete keys to publish, reply or declare tokens on; the
    ``*_sub`` methods give the wildcard expressions to subscribe or query with.
    """

    __slots__ = ("prefix", "run_id")

    def __init__(self, run_id: str) -> None:
        self.run_id: str = validate_id(run_id, "run id")
        self.prefix: str = f"{ROOT}/{run_id}"

    def __repr__(self) -> str:
        return f"RunKeys({self.run_id!r})"

    @property
    def everything(self) -> str:
        """Every key of this run (``arl/<run>/**``): for recorders and debugging tools."""
        return f"{self.prefix}/**"

    # --- data plane -------------------------------------------------------------------------------
    def transitions(self, role: str, actor_id: str) -> str:
        """Where actor ``actor_id`` publishes its ``role`` transition batches."""
        return f"{self.prefix}/transitions/{validate_role(role)}/{validate_id(actor_id, 'actor id')}"

    def transitions_sub(self, role: str) -> str:
        """Every actor's ``role`` transition batches (the learner of that role subscribes here)."""
        return f"{self.prefix}/transitions/{validate_role(role)}/*"

    def episodes(self, actor_id: str) -> str:
        """Where actor ``actor_id`` publishes one :class:`EpisodeReport` per finished episode."""
        return f"{self.prefix}/episodes/{validate_id(actor_id, 'actor id')}"

    def episodes_sub(self) -> str:
        """Every actor's episode reports (the coordinator subscribes here)."""
        return f"{self.prefix}/episodes/*"

    # --- control plane ----------------------------------------------------------------------------
    @property
    def phase(self) -> str:
        """The coordinator's phase announcements; its queryable on the same key returns the latest."""
        return f"{self.prefix}/phase"

    def weights(self, role: str) -> str:
        """The policy weights of ``role``; the coordinator's queryable on the same key returns the
        current ones to a process that joins late."""
        return f"{self.prefix}/weights/{validate_role(role)}"

    def weights_sub(self) -> str:
        """The policy weights of both roles (what an actor subscribes to)."""
        return f"{self.prefix}/weights/*"

    def value(self, role: str = "protagonist") -> str:
        """The value net of ``role`` (``V_P`` for the protagonist, read by the adversary learner)."""
        return f"{self.prefix}/value/{validate_role(role)}"

    def tickets(self, actor_id: str) -> str:
        """Where actor ``actor_id`` asks the coordinator (a query carrying its secret) for its ticket ids."""
        return f"{self.prefix}/tickets/{validate_id(actor_id, 'actor id')}"

    def tickets_sub(self) -> str:
        """Every actor's tickets key (the coordinator's queryable)."""
        return f"{self.prefix}/tickets/*"

    # --- robots (docs/robot.md) ---------------------------------------------------------------------
    def robot(self, robot_id: str, channel: str) -> str:
        """One of a robot's channels (:data:`ROBOT_CHANNELS`): ``state``, ``command``, ``driver_status``,
        ``reset`` or ``confirm``."""
        if channel not in ROBOT_CHANNELS:
            raise ValueError(f"invalid robot channel {channel!r}: expected one of {list(ROBOT_CHANNELS)}")
        return f"{self.prefix}/robot/{validate_id(robot_id, 'robot id')}/{channel}"

    def robot_sub(self, channel: str) -> str:
        """That channel of every robot of the run."""
        if channel not in ROBOT_CHANNELS:
            raise ValueError(f"invalid robot channel {channel!r}: expected one of {list(ROBOT_CHANNELS)}")
        return f"{self.prefix}/robot/*/{channel}"

    @property
    def estop_engage(self) -> str:
        """Where any tool engages the run's emergency stop (every driver of the run latches it)."""
        return f"{self.prefix}/estop/engage"

    @property
    def estop_release(self) -> str:
        """Where the operator (only) releases a latched emergency stop."""
        return f"{self.prefix}/estop/release"

    # --- observability ----------------------------------------------------------------------------
    def status(self, service: str, process_id: str) -> str:
        """A process's status queryable (it replies with a :class:`Status` on exactly this key)."""
        return f"{self.prefix}/status/{validate_id(service, 'service')}/{validate_id(process_id, 'process id')}"

    def status_sub(self, service: str | None = None) -> str:
        """Every process's status (or only ``service``'s), to query or subscribe with."""
        if service is None:
            return f"{self.prefix}/status/**"
        return f"{self.prefix}/status/{validate_id(service, 'service')}/*"

    def alive(self, service: str, process_id: str) -> str:
        """The liveliness token a process declares for as long as it runs."""
        return f"{self.prefix}/alive/{validate_id(service, 'service')}/{validate_id(process_id, 'process id')}"

    def alive_sub(self, service: str | None = None) -> str:
        """Every process's liveliness token (or only ``service``'s)."""
        if service is None:
            return f"{self.prefix}/alive/**"
        return f"{self.prefix}/alive/{validate_id(service, 'service')}/*"

    # --- parsing received keys ----------------------------------------------------------------------
    def parse_alive(self, key: object) -> tuple[str, str]:
        """``(service, process_id)`` of a liveliness key of this run (a ``str`` or ``zenoh.KeyExpr``);
        :class:`ValueError` otherwise."""
        chunks = self._chunks(key, "alive", 2)
        return chunks[0], chunks[1]

    def actor_of(self, key: object) -> str:
        """The actor id a transitions or episodes key (``str`` or ``zenoh.KeyExpr``) of this run names;
        :class:`ValueError` otherwise.

        A receiver compares it with the message's ``actor_id`` to catch a process publishing under
        another's name.
        """
        prefix = f"{self.prefix}/"
        text = str(key)
        rest = text[len(prefix):].split("/") if text.startswith(prefix) else []
        if len(rest) == 3 and rest[0] == "transitions" and rest[1] in ROLES and is_valid_id(rest[2]):
            return rest[2]
        if len(rest) == 2 and rest[0] == "episodes" and is_valid_id(rest[1]):
            return rest[1]
        raise ValueError(f"{key!r} is not a transitions or episodes key of run {self.run_id!r}")

    def _chunks(self, key: object, section: str, n: int) -> list[str]:
        prefix = f"{self.prefix}/{section}/"
        text = str(key)
        if text.startswith(prefix):
            chunks = text[len(prefix):].split("/")
            if len(chunks) == n and all(is_valid_id(c) for c in chunks):
                return chunks
        raise ValueError(f"{key!r} is not an {section} key of run {self.run_id!r}")
