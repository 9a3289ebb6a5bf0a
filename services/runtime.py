"""What every service process shares: its command line, stop signals, its env's dims, atomic JSON files.

Each ``services/<name>/__main__.py`` parses :func:`service_args` and calls its ``run(args)``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

from common.atomic import atomic_write
from common.envs.factory import make_env
from common.envs.starts import horizon
from common.service_config import ServiceRunConfig, load_service_config
from common.zenoh_session import ZenohSetupError


@dataclass
class ServiceArgs:
    """One service process: the run's config, where its files go, and how it joins Zenoh."""

    config: ServiceRunConfig
    run_dir: Path
    connect: list[str] | None = None
    """Zenoh endpoints to connect to (None: the config's ``service.zenoh.connect``)."""
    process_id: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def parser(service: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m services.{service}", description=description)
    p.add_argument("--config", required=True, help="the run's YAML config (e.g. configs/smoke.yaml)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint of the router, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--run-dir", default=None, help="where checkpoints and metrics go (default runs/<run_id>)")
    p.add_argument("--id", default=None, help="this process's id (default: <service>-<host>-<pid>)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    return p


def service_args(service: str, args: argparse.Namespace) -> ServiceArgs:
    cfg = load_service_config(args.config, args.set)
    run_dir = Path(args.run_dir) if args.run_dir else Path("runs") / cfg.service.run_id
    return ServiceArgs(cfg, run_dir, args.connect, args.id or default_process_id(service, os.getpid()))


def exit_on_setup_error(service: str, main: Callable[[], int]) -> int:
    """``main()``, or 1 with one line on stderr where Zenoh could not be set up (no router at the
    endpoint, a port already taken, a bad Zenoh config), 2 where the config or the credentials are wrong:
    deployment errors, not bugs, so no traceback."""
    from common.config import ConfigError
    from common.credentials import CredentialsError

    try:
        return main()
    except ZenohSetupError as exc:
        print(f"{service}: {exc.one_line()}", file=sys.stderr, flush=True)
        return 1
    except (ConfigError, CredentialsError) as exc:
        print(f"{service}: {' '.join(str(exc).split())}", file=sys.stderr, flush=True)
        return 2


def default_process_id(service: str, pid: int) -> str:
    """``<service>-<host>-<pid>-<start>``: the start time (clock ticks since boot, from ``/proc``) keeps it
    unique when a container restarts with the same host name and pid, whose episode ids start again at
    0 (the coordinator de-duplicates episodes by process id and episode id). The healthcheck derives
    the same id from the service's pid."""
    start = ""
    with contextlib.suppress(OSError, IndexError, ValueError):
        stat = Path(f"/proc/{pid}/stat").read_text()
        start = "-" + stat[stat.rindex(")") + 2:].split()[19]  # field 22, after the command name
    return f"{service}-{os.uname().nodename.split('.')[0]}-{pid}{start}"[:64]


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM: services stop cleanly (flush, checkpoint, close the session)."""
    stop = threading.Event()
    # The handler only writes a byte; a thread sets the event. ``stop.set()`` in the handler itself can
    # deadlock: the handler runs in the main thread, which may be inside ``stop.wait()`` holding the
    # event's lock at that moment (seen: a router that never exited after SIGTERM).
    read_fd, write_fd = os.pipe()

    def relay() -> None:
        os.read(read_fd, 1)
        stop.set()
        # A watchdog: a service that has not exited this long after the signal (a Zenoh session whose
        # close hung, seen once for a router after its launcher was SIGKILLed) exits hard, so no orphan
        # survives. arl run gives services STOP_TIMEOUT_S (15 s) before its own SIGKILL anyway.
        time.sleep(STOP_WATCHDOG_S)
        print(f"did not stop within {STOP_WATCHDOG_S:.0f} s of the signal; exiting", file=sys.stderr, flush=True)
        os._exit(128 + int(signal.SIGTERM))

    threading.Thread(target=relay, name="stop-signal", daemon=True).start()

    def handler(signum: int, frame: object) -> None:
        os.write(write_fd, b"x")

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    _stop_with_parent(stop)
    return stop


STOP_WATCHDOG_S = 30.0
"""Longest a service takes to stop after SIGINT/SIGTERM before it exits hard."""

PARENT_PID_ENV = "ARL_PARENT_PID"
"""Set by ``arl run`` for its services: the pid of the launcher whose death must stop them."""


def _stop_with_parent(stop: threading.Event) -> None:
    """Under ``arl run``: ask Linux for SIGTERM when the launcher dies, however it dies (SIGKILL too)."""
    parent = os.environ.get(PARENT_PID_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != int(parent):  # it died before the request was in place
        stop.set()


def env_dims(cfg: ServiceRunConfig) -> tuple[int, int, int]:
    """``(obs_dim, act_dim, horizon)`` of the run's env (built once, closed)."""
    env = make_env(cfg.env)
    try:
        obs_space, act_space = env.observation_space, env.action_space
        assert obs_space.shape is not None and act_space.shape is not None
        obs_dim = int(max(1, int(_prod(obs_space.shape))))
        act_dim = int(max(1, int(_prod(act_space.shape))))
        return obs_dim, act_dim, horizon(env)
    finally:
        env.close()


def _prod(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= int(d)
    return n


def write_json_atomic(path: Path, data: Any, indent: int | None = 1) -> None:
    """Write JSON to ``path`` through a temporary file and a rename: readers never see half a file."""
    atomic_write(path, lambda f: json.dump(data, f, indent=indent), binary=False)


class Every:
    """True once every ``period_s`` (monotonic clock): periodic work inside one loop."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.next = 0.0

    def __call__(self) -> bool:
        now = time.monotonic()
        if now < self.next:
            return False
        self.next = now + self.period_s
        return True


class Rate:
    """A count's rate per second over the last window (for status counters)."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self.points: list[tuple[float, float]] = []

    def __call__(self, count: float) -> float:
        now = time.monotonic()
        self.points.append((now, count))
        while len(self.points) > 2 and self.points[0][0] < now - self.window_s:
            self.points.pop(0)
        (t0, c0), (t1, c1) = self.points[0], self.points[-1]
        return (c1 - c0) / (t1 - t0) if t1 > t0 else 0.0


LOG_DATEFMT = "%H:%M:%S"


def service_logger(service: str, process_id: str, fmt: str | None = None) -> logging.Logger:
    """The process's logger (stdlib :mod:`logging`, ``arl.<service>``): one line a record on stdout, written
    at once, ``HH:MM:SS <process_id>: text`` unless ``fmt`` says otherwise (``arl run`` sends a service's
    stdout to ``RUN_DIR/logs/<id>.log``; tests read those lines). Calling it again replaces the handler."""
    logger = logging.getLogger(f"arl.{service}")
    logger.setLevel(logging.INFO)
    logger.propagate = False
    for old in list(logger.handlers):
        logger.removeHandler(old)
    handler = logging.StreamHandler(sys.stdout)  # flushed after every record
    handler.setFormatter(logging.Formatter(fmt or f"%(asctime)s {process_id.replace('%', '%%')}: %(message)s",
                                           LOG_DATEFMT))
    logger.addHandler(handler)
    return logger


def log(service: str, process_id: str) -> Callable[[str], None]:
    """The info level of :func:`service_logger`: what a service's loop calls ``say``."""
    return service_logger(service, process_id).info


C = TypeVar("C")


def counts_from_json(cls: type[C], data: Any) -> C:
    """A dataclass of integer counts from its saved JSON (a state file, a checkpoint): the fields it has
    now, each as an int; a key it no longer has is ignored, a field the file lacks keeps its default."""
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    return cls(**{k: int(v) for k, v in data.items() if k in known})
