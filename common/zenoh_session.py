"""Zenoh session set-up from config: one dataclass, one function, and the loopback default.

``ZenohConfig`` holds the few settings every deployment touches; anything else (TLS, authentication,
access control, shared memory, queue sizes) comes from a Zenoh config file named by ``config_file``, or
from ``overrides`` (Zenoh config paths to JSON values). Layering, last wins: Zenoh's defaults, then the
file, then the fields of this dataclass (``mode``, ``connect`` and the scouting switches always; the
others unless ``None``), then ``overrides``. So endpoints belong here, not in the file.

Use the session in a ``with`` block (or close it in ``finally``)::

    with open_session(cfg) as session:
        ...

Choices, each with the Zenoh behaviour it rests on:

- Multicast and gossip scouting are off unless asked for: on one host they make sessions find each
  other in ways tests do not control, Docker does not carry multicast, and a cluster joins by
  connecting to the router explicitly.
- With both scouting switches off, ``scouting/delay`` is set to 0: there is nothing to wait for, and a
  router otherwise spends 0.5 s in ``open``.
- A router must be given its ``listen`` endpoints: Zenoh's own default for a router listens on every
  interface (``tcp/[::]:7447``).
- ``connect_timeout_ms``: a client whose router is not up fails at once by Zenoh's default; services
  started together (compose) race their router, so the default here waits 10 s (-1 waits forever).
- ``lease_ms`` defaults to 1000: a frozen process's liveliness token disappears only after the lease
  (Zenoh's default ~10 s), and the coordinator must know within about a second that a process died.
  A killed process's token goes within milliseconds whatever the lease.
- ``max_message_bytes`` bounds what Zenoh reassembles before our codec even sees it (Zenoh's default is
  1 GiB); it defaults to the codec's limit plus room for Zenoh's own headers.
- A Python session opened in ``router`` mode is a router for client and peer sessions: the embedded
  default (:func:`loopback_router_config`) needs no separate ``zenohd``.

And what the services must still do themselves: close every session (each callback subscriber holds a
non-daemon thread: a process that exits without closing hangs), never ``fork`` with a session open
(start processes with ``spawn``), keep subscriber callbacks short (hand off to a queue: a slow
subscriber under ``CongestionControl.BLOCK`` throttles every subscriber, and is disconnected after 5 s),
flush or acknowledge before closing (a closing session drops what is still queued), send
``bytes``, never ``memoryview``, and keep a reference to every ``LivelinessToken`` for as long as it
should live: a token the program drops is undeclared at once (measured with 1.10.2; callback
subscribers, by contrast, keep running when their object is dropped, until the session closes).
"""

from __future__ import annotations

import contextlib
import json
import re
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import zenoh

from common.config import path_is
from common.messages import DEFAULT_LIMITS

ZENOH_HEADROOM: Final = 1 << 20
"""Bytes added to the codec's message limit to make Zenoh's: room for key, attachment and headers."""

_ENDPOINT_RE: Final = re.compile(r"[a-z0-9]+/\S+")


class ZenohSetupError(RuntimeError):
    """Zenoh refused the config or could not open the session (e.g. no router to connect to)."""

    def one_line(self) -> str:
        """The message on one line, for users: without the Rust source location Zenoh appends to its
        errors (`` at /root/.cargo/.../orchestrator.rs:447.``)."""
        return re.sub(r"\s+at \S+?\.rs:\d+\.?", "", " ".join(str(self).split()))


@dataclass
class ZenohConfig:
    """How a process joins the Zenoh network."""

    mode: Literal["peer", "client", "router"] = "client"
    """``client`` connects to a router (the default deployment); ``peer`` meshes with other peers;
    ``router`` routes for the others (the coordinator's process in the embedded default)."""
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Endpoints to connect to (``tcp/host:port``, ``tls/host:port`` ...). Empty: connect to nothing."""
    listen: list[str] | None = None
    """Endpoints to listen on; ``None``: Zenoh's default for a peer (a random port on every interface),
    required for a router. Empty: listen on nothing."""
    multicast_scouting: bool = False
    """Find routers and peers by UDP multicast (off: connect explicitly)."""
    gossip_scouting: bool = False
    """Learn about peers from the peers one is connected to (off)."""
    config_file: str | None = None
    """A Zenoh JSON5 config file applied first: TLS, authentication, access control, everything else."""
    connect_timeout_ms: int | None = 10_000
    """How long opening waits to connect (-1: forever; 0: fail at once; ``None``: Zenoh's default)."""
    lease_ms: int | None = 1000
    """Link lease: how soon a frozen peer is declared dead (its liveliness tokens vanish)."""
    max_message_bytes: int | None = DEFAULT_LIMITS.max_message_bytes + ZENOH_HEADROOM
    """Largest message Zenoh accepts on a link; larger ones are dropped by Zenoh itself."""
    shared_memory: bool | None = None
    """Shared-memory transport between processes of one host (``None``: Zenoh's default, on)."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Zenoh config path -> JSON value, applied last (e.g. ``{"transport/link/tx/queue/
    congestion_control/block/wait_before_close": 10000000}``)."""

    def validate(self) -> list[str]:
        problems = []
        if self.mode not in ("peer", "client", "router"):
            problems.append(f"mode: must be one of peer, client, router, got {self.mode!r}")
        for name in ("connect", "listen"):
            for i, ep in enumerate(getattr(self, name) or []):
                if not isinstance(ep, str) or _ENDPOINT_RE.fullmatch(ep) is None:
                    problems.append(f"{name}[{i}]: expected an endpoint like tcp/127.0.0.1:7447, got {ep!r}")
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            problems.append("connect: a client needs an endpoint to connect to (or multicast_scouting)")
        if self.mode == "router" and self.listen is None:
            problems.append("listen: a router needs explicit endpoints (Zenoh would listen on every interface)")
        if self.config_file is not None and not path_is("file", self.config_file):
            problems.append(f"config_file: no such file {self.config_file!r}")
        if self.connect_timeout_ms is not None and self.connect_timeout_ms < -1:
            problems.append("connect_timeout_ms: must be -1 (forever), 0 or positive")
        if self.lease_ms is not None and self.lease_ms < 10:
            problems.append("lease_ms: must be at least 10")
        if self.max_message_bytes is not None and self.max_message_bytes < 1024:
            problems.append("max_message_bytes: must be at least 1024")
        for key in self.overrides:
            if not isinstance(key, str) or not key or key.startswith("/"):
                problems.append(f"overrides: invalid Zenoh config path {key!r}")
        return problems


def endpoint(host: str, port: int, protocol: str = "tcp") -> str:
    """``tcp/127.0.0.1:7447``; an IPv6 host gets its brackets (``tcp/[::1]:7447``)."""
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"{protocol}/{host}:{port}"


def to_zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """The ``zenoh.Config`` for ``cfg`` (see the module docstring for the layering)."""
    problems = cfg.validate()
    if problems:
        raise ZenohSetupError("invalid Zenoh config:\n  " + "\n  ".join(problems))
    try:
        zc = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    except zenoh.ZError as exc:
        raise ZenohSetupError(f"cannot read Zenoh config file {cfg.config_file!r}: {exc}") from exc
    settings: list[tuple[str, Any]] = [
        ("mode", cfg.mode),
        ("connect/endpoints", list(cfg.connect)),
        ("scouting/multicast/enabled", cfg.multicast_scouting),
        ("scouting/gossip/enabled", cfg.gossip_scouting),
    ]
    if not cfg.multicast_scouting and not cfg.gossip_scouting:
        # With no scouting there is nothing to wait for; Zenoh would still wait (a router 0.5 s) on open.
        settings.append(("scouting/delay", 0))
    if cfg.listen is not None:
        settings.append(("listen/endpoints", list(cfg.listen)))
    if cfg.connect_timeout_ms is not None:
        settings.append(("connect/timeout_ms", cfg.connect_timeout_ms))
    if cfg.lease_ms is not None:
        settings.append(("transport/link/tx/lease", cfg.lease_ms))
    if cfg.max_message_bytes is not None:
        settings.append(("transport/link/rx/max_message_size", cfg.max_message_bytes))
    if cfg.shared_memory is not None:
        settings.append(("transport/shared_memory/enabled", cfg.shared_memory))
    settings += cfg.overrides.items()
    for key, value in settings:
        try:
            zc.insert_json5(key, json.dumps(value))
        except (zenoh.ZError, TypeError, ValueError) as exc:
            raise ZenohSetupError(f"Zenoh config {key} = {value!r}: {exc}") from exc
    return zc


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open a Zenoh session for ``cfg``. Use it in ``with`` (or close it in ``finally``)."""
    zenoh.try_init_log_from_env()  # RUST_LOG=debug etc. shows Zenoh's own logs
    zc = to_zenoh_config(cfg)
    try:
        return zenoh.open(zc)
    except zenoh.ZError as exc:
        where = ", ".join(cfg.connect) if cfg.mode == "client" else ", ".join(cfg.listen or [])
        raise ZenohSetupError(f"cannot open a Zenoh {cfg.mode} session ({where}): {exc}") from exc


@contextlib.contextmanager
def session_scope(cfg: ZenohConfig) -> Iterator[zenoh.Session]:
    """:func:`open_session` for a ``with`` block whose close tolerates Zenoh's close timeout ("close
    operation timed out", seen under a hostile flood after an actor had finished its work): the block's
    work is done by then, so it is one line on stderr, not a traceback and a failed exit."""
    session = open_session(cfg)
    try:
        yield session
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:
            print(f"zenoh: closing the session: {exc}", file=sys.stderr, flush=True)


def loopback_router_config(port: int, **changes: Any) -> ZenohConfig:
    """A router on ``127.0.0.1:port`` only, connecting to nothing, no scouting: the embedded default."""
    return ZenohConfig(mode="router", connect=[], listen=[endpoint("127.0.0.1", port)], **changes)


def loopback_client_config(port: int, **changes: Any) -> ZenohConfig:
    """A client of the router on ``127.0.0.1:port``."""
    return ZenohConfig(mode="client", connect=[endpoint("127.0.0.1", port)], **changes)


def open_loopback_router(port: int, **changes: Any) -> zenoh.Session:
    """Open :func:`loopback_router_config` (use in ``with``)."""
    return open_session(loopback_router_config(port, **changes))


def wait_matching(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Wait until some subscriber matches ``publisher`` (declarations reach the router asynchronously,
    so a put right after connecting may have no one to go to); ``False`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        status: Any = publisher.matching_status  # a MatchingStatus object in 1.10.2 (the stub says bool)
        if bool(getattr(status, "matching", status)):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.002)
