"""``arl run CONFIG``: the whole system on one machine; ``arl status RUN``: ask a running run where it is.

``arl run`` starts a Zenoh router on 127.0.0.1 and every service as its own process
(``python -m services.<name>``, i.e. a fresh interpreter: nothing is forked from a process that holds
a session), each logging to ``RUN_DIR/logs/<id>.log``. It shows the coordinator's progress, and on
Ctrl-C (or SIGTERM) stops every service with SIGTERM -- each flushes, checkpoints and closes its
session -- then SIGKILL for any that has not exited after :data:`STOP_TIMEOUT_S`, then the router, so
no process outlives it. The run directory holds the resolved config, the logs, ``metrics.jsonl``,
checkpoints, evaluations, figures and ``summary.json``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import yaml

from common.config import to_dict
from common.credentials import make_credentials
from common.keys import RunKeys
from common.messages import RunShape, Status, decode_as
from common.roles import learner_service, learners_for
from common.service_config import ServiceRunConfig, load_service_config
from common.zenoh_session import endpoint, open_session
from services.progress import RunProgress, summary_table
from services.runtime import PARENT_PID_ENV

STOP_TIMEOUT_S = 15.0
"""How long a service may take to stop cleanly before it is killed."""
ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Child:
    name: str
    process: subprocess.Popen[bytes]
    log: IO[bytes]
    module: str = ""
    argv: tuple[str, ...] = ()
    restarts: int = 0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


def _start(name: str, module: str, argv: list[str], logs: Path, mode: str = "wb") -> Child:
    log = (logs / f"{name}.log").open(mode)
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    # PARENT_PID_ENV: the service stops (SIGTERM) when this launcher dies, even by SIGKILL.
    env = {**os.environ, "PYTHONPATH": path, "PYTHONUNBUFFERED": "1", PARENT_PID_ENV: str(os.getpid())}
    # A new session: the terminal's Ctrl-C reaches only this launcher, which stops the services in order.
    process = subprocess.Popen([sys.executable, "-m", module, *argv], stdout=log, stderr=subprocess.STDOUT,
                               cwd=os.getcwd(), env=env, start_new_session=True)
    return Child(name, process, log, module, tuple(argv))


def _restart(child: Child, logs: Path) -> None:
    """Start a service that died again, in place, its log appended to (it resumes from its own files)."""
    child.log.close()
    again = _start(child.name, child.module, list(child.argv), logs, mode="ab")
    child.process, child.log, child.restarts = again.process, again.log, child.restarts + 1


def _crashed(child: Child) -> bool:
    return child.process.poll() is not None and child.process.returncode != 0


def _stop(children: list[Child], timeout_s: float = STOP_TIMEOUT_S) -> None:
    for c in children:
        if c.process.poll() is None:
            c.process.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for c in children:
        try:
            c.process.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.process.kill()
            c.process.wait(timeout=5)


def query_status(session: Any, keys: RunKeys, service: str | None = None, timeout_s: float = 1.0) -> list[Status]:
    """Every status reply under ``status/<service>/*`` (all services when None)."""
    out = []
    shape = RunShape(keys.run_id, 1, 1)  # status messages carry no arrays: the dims do not matter
    for reply in session.get(keys.status_sub(service), timeout=timeout_s):
        if reply.ok is not None:
            with contextlib.suppress(ValueError):  # a malformed reply is skipped
                out.append(decode_as(reply.ok.payload.to_bytes(), shape, Status))
    return out


def _progress_line(st: Status, notice: str | None = None) -> str:
    c, i = st.counters, st.info
    ev = i.get("last_eval") or {}
    eval_text = f"{ev.get('success_rate', 0):.2f} (it {ev.get('iteration')})" if ev else "-"
    learners = i.get("learners", {})
    backlog = sum(v.get("backlog", 0) for v in learners.values())
    notice = notice or "  ".join(i.get("notices") or ())  # what the run waits for that it should not
    return (f"iteration {int(c['iteration'])}/{i['iterations']} "
            f"{i['phase']:<11} episodes {int(c['episodes_in_phase'])}/{int(c['quota'])}  "
            f"actors {int(c['actors'])}  {c['transitions_per_s']:7.0f} transitions/s  "
            f"{c['updates_per_s']:6.0f} updates/s  staleness {c['staleness_mean']:.1f}  "
            f"backlog {backlog:.0f}  eval {eval_text}" + (f"  {notice}" if notice else ""))


def metric_restart(run_dir: Path, child: Child, code: int | None) -> None:
    """A restart is a line of the launcher's own ``restarts.jsonl`` (the run's metrics are the coordinator's)."""
    with (run_dir / "restarts.jsonl").open("a") as f:
        f.write(json.dumps({"time": time.time(), "service": child.name, "exit_code": code,
                            "restart": child.restarts}) + "\n")


def run(config: str | Path, overrides: list[str] | tuple[str, ...] = (), out: str | Path | None = None,
        quiet: bool = False) -> int:
    """Run the whole system until the coordinator finishes (or Ctrl-C); 0 when the run completed."""
    cfg = load_service_config(config, overrides)
    svc = cfg.service
    run_dir = Path(out) if out else Path("runs") / svc.run_id
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    port = svc.router_port or _free_port()
    ep = endpoint("127.0.0.1", port)
    svc.router_port, svc.zenoh.connect = port, [ep]
    actor_ids = [f"actor-{i}" for i in range(svc.actors)]
    hardware_ids = [f"hw-actor-{i}" for i in range(svc.robot.hardware_actors)]
    if not svc.insecure and svc.credentials is None:
        # Fresh credentials for every start of the run (files 0600): each service is its role at the router,
        # each actor its own principal (it may publish only under its own id).
        svc.credentials = str(make_credentials(run_dir / "credentials", actors=actor_ids,
                                               hardware_actors=hardware_ids).resolve())
    resolved = run_dir / "config.yaml"
    resolved.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    say = (lambda text: None) if quiet else (lambda text: print(text, flush=True))

    if (insecure := svc.security_line()) is not None:
        print(f"arl run: {insecure}", file=sys.stderr, flush=True)  # even with --quiet
    children: list[Child] = []
    progress: RunProgress | None = None
    started = time.monotonic()
    router = _start("router", "services.router", ["--listen", ep, "--config", str(resolved)], logs)
    interrupted = False

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    # Set SIGINT too: a shell that starts a command in the background (and CI may) leaves SIGINT
    # ignored, and Python then installs no KeyboardInterrupt handler of its own.
    previous = signal.signal(signal.SIGTERM, on_term)
    previous_int = signal.signal(signal.SIGINT, on_term)
    try:
        if not _wait_port(port, 15.0):
            raise RuntimeError(f"the Zenoh router did not come up on {ep}; see {logs / 'router.log'}")
        common_args = ["--config", str(resolved), "--connect", ep, "--run-dir", str(run_dir)]
        for role in learners_for(cfg):
            name = learner_service(role)
            children.append(_start(name, f"services.{name}", [*common_args, "--id", name], logs))
        children.append(_start("coordinator", "services.coordinator", [*common_args, "--id", "coordinator"], logs))
        for actor_id in actor_ids:
            children.append(_start(actor_id, "services.actor", [*common_args, "--id", actor_id], logs))
        robot = svc.robot  # docs/robot.md: the simulated robot, and a hardware actor stepping it
        if robot.hardware_actors and robot.simulate:
            children.append(_start("robot", "services.robot_sim", [*common_args, "--id", robot.robot_id], logs))
        for actor_id in hardware_ids:
            children.append(_start(actor_id, "services.actor",
                                   [*common_args, "--id", actor_id, "--robot", robot.robot_id], logs))
        say(f"arl run: {len(children)} services on {ep}, run id {svc.run_id!r}, files in {run_dir}")
        progress = RunProgress(cfg.arl.iterations * (cfg.arl.adversary_episodes + cfg.arl.protagonist_episodes),
                               quiet=quiet)
        coordinator = next(c for c in children if c.name == "coordinator")
        reported: set[str] = set()
        with open_session(svc.zenoh_client([ep], "observer")) as session:
            keys = RunKeys(svc.run_id)
            last_line = 0.0
            while True:
                # The supervisor: a service that died before the run finished starts again (at most
                # service.max_restarts times each) and resumes from its checkpoint or state file.
                for c in children:
                    if c.name in reported or c.process.poll() is None:
                        continue
                    finished = c is not coordinator and coordinator.process.poll() is not None
                    if _crashed(c) and c.restarts < svc.max_restarts and not finished:
                        code = c.process.returncode
                        _restart(c, logs)
                        progress.note(f"  {c.name} exited with {code}: started again ({c.restarts}/{svc.max_restarts})")
                        metric_restart(run_dir, c, code)
                    elif c is not coordinator:
                        reported.add(c.name)
                        progress.note(f"  {c.name} exited with {c.process.returncode}")
                if coordinator.process.poll() is not None:
                    break
                if not quiet and time.monotonic() - last_line > 1.0:
                    last_line = time.monotonic()
                    for st in query_status(session, keys, "coordinator", timeout_s=0.5):
                        progress.update(st, _progress_line(st))
                time.sleep(0.1)
        progress.close()
        # The coordinator has finished: the others have left (or are about to).
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while time.monotonic() < deadline and any(c.process.poll() is None for c in children if c.name != "robot"):
            time.sleep(0.1)
    except KeyboardInterrupt:
        interrupted = True
        if progress is not None:
            progress.close()
        say("arl run: stopping every service ...")
    finally:
        if progress is not None:
            progress.close()
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
        _stop(children)
        _stop([router])
        for c in [*children, router]:
            c.log.close()
    codes = {c.name: c.process.returncode for c in children}
    summary_path = run_dir / "summary.json"
    if summary_path.is_file() and not interrupted:
        summary = json.loads(summary_path.read_text())
        say(summary_table(summary, run_dir, time.monotonic() - started, codes))
    else:
        say(f"arl run: {'interrupted' if interrupted else 'ended without a summary'}; exit codes {codes}")
    if interrupted:
        return 130
    return 0 if summary_path.is_file() and codes.get("coordinator") == 0 else 1


def status(target: str | Path, connect: list[str] | None = None, as_json: bool = False,
           overrides: list[str] | tuple[str, ...] = (), credentials: str | None = None) -> int:
    """``arl status``: print every process's status of the run in ``target`` (run dir or its config), whose
    config is read with ``overrides`` (``KEY=VALUE``, as ``arl run`` takes them) applied, as the read-only
    ``observer`` (``credentials`` overrides the config's folder)."""
    path = Path(target)
    cfg: ServiceRunConfig = load_service_config(path / "config.yaml" if path.is_dir() else path, overrides)
    if credentials is not None:
        cfg.service.credentials = credentials
    zc = cfg.service.zenoh_client(connect, "observer")
    zc.connect_timeout_ms = 2000
    with open_session(zc) as session:
        statuses = query_status(session, RunKeys(cfg.service.run_id))
    if not statuses:
        print(f"no process of run {cfg.service.run_id!r} answered at {', '.join(zc.connect)}")
        return 1
    for st in sorted(statuses, key=lambda s: (s.service, s.process_id)):
        if as_json:
            print(json.dumps({"service": st.service, "process_id": st.process_id, "counters": dict(st.counters),
                              "dropped": dict(st.dropped), "info": dict(st.info)}))
            continue
        if st.service == "coordinator":
            print(_progress_line(st))
        counters = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in st.counters.items())
        print(f"{st.service:<20} {st.process_id:<24} {counters}; dropped {dict(st.dropped) or 0}")
    return 0
