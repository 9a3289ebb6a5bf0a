"""``python -m services.router --listen tcp/0.0.0.0:7447``: a Zenoh router until SIGINT/SIGTERM.

With ``--until-done --config CONFIG`` (and the run's ``--set`` overrides) it also exits by itself once
the run is over: when it has seen the coordinator announce the phase ``done`` and the coordinator's
liveliness token is gone, it waits (at most :data:`LEAVE_TIMEOUT_S`) for the other processes of the
run to leave too, then closes. That is what lets ``docker compose up`` return at the end of a run: the
coordinator exits after the learners and actors, and the router after the coordinator.

``--zenoh-config FILE`` is a Zenoh JSON5 config file applied first (TLS certificates and the like; see
docs/deploy.md); the listen endpoints always come from ``--listen``.

Security (docs/reliability.md): with ``--config``, the router admits only the principals of the run's
``service.credentials`` folder (``--credentials DIR`` overrides it), each by user and password, and
enforces the run's access-control list (:mod:`common.credentials`); a config without credentials is
refused unless it says ``service.insecure: true``, which runs open and says so in one line. Without
``--config`` (a bare router, e.g. for tests of the transport) it runs open, and says so too.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import zenoh

from common.keys import RunKeys
from common.messages import DropCounter, PhaseAnnouncement, RunShape, decode_or_drop
from common.zenoh_session import ZenohConfig, open_session
from services.runtime import exit_on_setup_error, service_logger, stop_event

TICK_S = 0.1
LEAVE_TIMEOUT_S = 10.0
"""Once the coordinator has gone after ``done``: longest wait for the run's other processes to leave."""
DONE_TIMEOUT_S = 180.0
"""Longest wait, after ``done`` was announced, for the coordinator to leave (it waits up to ~65 s for
the others, then evaluates and writes its figures); after that the router exits anyway."""
GRACE_S = 0.5
"""Kept open after the last process left: their sessions close cleanly on an open link."""


class RunWatch:
    """What the router knows of one run: whether ``done`` was announced, and who holds a token."""

    def __init__(self, keys: RunKeys, shape: RunShape) -> None:
        self.keys, self.shape = keys, shape
        self.drops = DropCounter()
        self.lock = threading.Lock()
        self.done_at: float | None = None  # monotonic time the first `done` announcement arrived
        self.alive: set[tuple[str, str]] = set()

    def on_phase(self, sample: zenoh.Sample) -> None:
        msg = decode_or_drop(sample.payload.to_bytes(), self.shape, PhaseAnnouncement, self.drops)
        if msg is not None and msg.phase == "done":
            with self.lock:
                self.done_at = self.done_at or time.monotonic()

    def on_alive(self, sample: zenoh.Sample) -> None:
        try:
            member = self.keys.parse_alive(sample.key_expr)
        except ValueError:
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(member)
            else:
                self.alive.discard(member)

    def members(self) -> tuple[float | None, set[tuple[str, str]]]:
        with self.lock:
            return self.done_at, set(self.alive)


def wait_until_done(watch: RunWatch, stop: threading.Event) -> str:
    """Block until the run is over (or ``stop``); returns why it returned."""
    gone_at: float | None = None
    while not stop.wait(TICK_S):
        done_at, alive = watch.members()
        if done_at is None:
            continue
        now = time.monotonic()
        coordinator_alive = any(service == "coordinator" for service, _ in alive)
        if coordinator_alive:
            if now - done_at > DONE_TIMEOUT_S:
                return f"the coordinator is still there {DONE_TIMEOUT_S:.0f} s after the run ended; exiting anyway"
            continue
        gone_at = gone_at or now
        if not alive:
            stop.wait(GRACE_S)
            return "the run is done and every process has left"
        if now - gone_at > LEAVE_TIMEOUT_S:
            return f"the run is done; still connected after {LEAVE_TIMEOUT_S:.0f} s: {sorted(alive)}"
    return "stopped by a signal"


def main() -> int:
    p = argparse.ArgumentParser(prog="python -m services.router", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh JSON5 config file for the router (TLS, authentication, access control)")
    p.add_argument("--until-done", action="store_true",
                   help="exit once the run of --config is over (the coordinator announced done and left)")
    p.add_argument("--config", default=None, help="the run's YAML config (needed by --until-done: its run id)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, as the services do")
    p.add_argument("--credentials", default=None, metavar="DIR",
                   help="the run's credentials folder (default: the config's service.credentials)")
    args = p.parse_args()
    if args.until_done and not args.config:
        p.error("--until-done needs --config (the run to wait for)")
    if args.credentials and not args.config:
        p.error("--credentials needs --config (the access-control list is the run's)")
    watch = None
    overrides: dict[str, object] = {}
    security = "OPEN: no --config, so no authentication and no access control; any client can join"
    if args.config:
        from common.credentials import CredentialsError, router_overrides
        from common.service_config import load_service_config  # the run's id: checked before listening

        cfg = load_service_config(args.config, args.set)
        keys = RunKeys(cfg.service.run_id)
        if args.until_done:
            watch = RunWatch(keys, RunShape(keys.run_id, 1, 1, cfg.service.limits))  # no arrays: dims do not matter
        credentials = args.credentials or cfg.service.credentials
        if cfg.service.insecure:
            security = str(cfg.service.security_line())
        elif credentials is None:
            print("router: service.credentials is not set: give a folder made by `arl credentials DIR` "
                  "(--credentials DIR), or set service.insecure: true for the open mode", file=sys.stderr)
            return 2
        else:
            try:
                overrides = router_overrides(credentials, keys.run_id)
            except CredentialsError as exc:
                print(f"router: {exc}", file=sys.stderr)
                return 2
            security = f"users and passwords of {credentials}, access control for run {keys.run_id!r}"
    stop = stop_event()
    zc = ZenohConfig(mode="router", connect=[], listen=args.listen, config_file=args.zenoh_config,
                     overrides=overrides)
    with open_session(zc) as session:
        say = service_logger("router", "router", fmt="%(message)s").info  # its lines as they always were
        say(f"router listening on {', '.join(args.listen)}")
        say(f"router: {security}")
        if watch is None:
            stop.wait()
            return 0
        session.declare_subscriber(watch.keys.phase, watch.on_phase)
        session.liveliness().declare_subscriber(watch.keys.alive_sub(), watch.on_alive, history=True)
        say(f"router: waiting for run {watch.keys.run_id!r} to finish")
        why = wait_until_done(watch, stop)
        say(f"router: {why}; closing")
    return 0


if __name__ == "__main__":
    sys.exit(exit_on_setup_error("router", main))
