"""``python -m services.healthcheck``: is the arl service in this container working? (exit 0 yes, 1 no)

The images' ``HEALTHCHECK``. It finds the service process in its own process namespace (the one started
as ``python -m services.<name> ...``), reads that process's command line, and asks the process itself:

- a router: its listen port accepts a TCP connection (``tcp/`` and ``tls/`` endpoints; a wildcard
  address is checked on 127.0.0.1);
- any other service: its own Zenoh status queryable answers (``status/<service>/<process_id>``),
  asked through the router it is connected to, with the process's own config (so a Zenoh config file
  with TLS or credentials is used as the service uses it). That proves the process's Zenoh session, the
  router and the process's loop (its queryable replies from the loop's state) all work.

It prints one line saying why, which ``docker inspect`` shows under ``State.Health``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import sys
from pathlib import Path

SERVICES = ("actor", "coordinator", "learner_adversary", "learner_protagonist", "router")


def find_service(proc: Path = Path("/proc")) -> tuple[int, str, list[str]] | None:
    """``(pid, service, argv after the module)`` of the first ``python -m services.<name>`` process."""
    me = os.getpid()
    for entry in sorted(proc.iterdir(), key=lambda p: int(p.name) if p.name.isdigit() else 0):
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        try:
            argv = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if not os.path.basename(argv[0]).startswith("python"):
            continue  # e.g. the init (`docker run --init`) whose command line holds the service's
        for i, arg in enumerate(argv[:-1]):
            if arg == "-m" and argv[i + 1].startswith("services."):
                name = argv[i + 1].removeprefix("services.")
                if name in SERVICES:
                    return int(entry.name), name, [a for a in argv[i + 2:] if a]
    return None


def check_router(argv: list[str], timeout_s: float) -> tuple[bool, str]:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--listen", action="append", default=[])
    known, _ = p.parse_known_args(argv)
    if not known.listen:
        return False, "the router has no --listen endpoint"
    for ep in known.listen:
        proto, _, address = ep.partition("/")
        host, _, port = address.rpartition(":")
        host = host.strip("[]")
        if proto not in ("tcp", "tls") or not port.isdigit():
            continue
        host = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(host, host)
        try:
            with socket.create_connection((host, int(port)), timeout=timeout_s):
                pass
        except OSError as exc:
            return False, f"router endpoint {ep}: {exc}"
    return True, f"router accepts connections on {', '.join(known.listen)}"


def check_service(pid: int, service: str, argv: list[str], timeout_s: float) -> tuple[bool, str]:
    from common.keys import RunKeys
    from common.messages import RunShape, Status, decode_as
    from common.zenoh_session import open_session
    from services.runtime import default_process_id, parser

    args, _ = parser(service, "").parse_known_args(argv)
    from common.service_config import load_service_config

    cfg = load_service_config(args.config, args.set)
    process_id = args.id or default_process_id(service, pid)  # as the service made it
    keys = RunKeys(cfg.service.run_id)
    zc = cfg.service.zenoh_client(args.connect, service)
    zc.connect_timeout_ms = int(timeout_s * 1000)
    shape = RunShape(keys.run_id, 1, 1, cfg.service.limits)  # status messages carry no arrays
    with open_session(zc) as session:
        for reply in session.get(keys.status(service, process_id), timeout=timeout_s):
            if reply.ok is not None:
                with contextlib.suppress(ValueError):
                    decode_as(reply.ok.payload.to_bytes(), shape, Status)
                    return True, f"{service} {process_id} answers its status queryable"
    return False, f"{service} {process_id} did not answer on {keys.status(service, process_id)} within {timeout_s} s"


def main() -> int:
    p = argparse.ArgumentParser(prog="python -m services.healthcheck", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for an answer (default 5)")
    args = p.parse_args()
    found = find_service()
    if found is None:
        print("unhealthy: no 'python -m services.<name>' process in this container")
        return 1
    pid, service, argv = found
    try:
        if service == "router":
            ok, why = check_router(argv, args.timeout)
        else:
            ok, why = check_service(pid, service, argv, args.timeout)
    except Exception as exc:  # a health check reports, it never raises
        ok, why = False, f"{type(exc).__name__}: {exc}"
    print(("healthy: " if ok else "unhealthy: ") + why)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
