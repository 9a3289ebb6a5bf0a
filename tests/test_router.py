"""``python -m services.router --until-done``: the router exits by itself once the run is over.

Real processes, real Zenoh on 127.0.0.1 (multicast off). The first test plays the coordinator from the
test's own client session (a liveliness token and phase announcements), so it checks each condition
one at a time in a few seconds; the second runs the real services against the router.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from common.keys import RunKeys
from common.messages import PhaseAnnouncement, encode
from common.zenoh_session import loopback_client_config, open_session
from tests.conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


def _router(port: int, *extra: str) -> subprocess.Popen[str]:
    args = [sys.executable, "-m", "services.router", "--listen", f"tcp/127.0.0.1:{port}", *extra]
    return subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _announce(session: zenoh.Session, keys: RunKeys, seq: int, phase: str) -> None:
    """Publish a phase announcement as the coordinator would. The router reads only ``phase``: every
    other field gets a plain value (None where allowed, else 0), so this follows additions to the schema."""
    given = {"run_id": keys.run_id, "seq": seq, "iteration": 0, "iterations": 1, "phase": phase, "quota": 4}
    rest = {f.name: None if "None" in str(f.type) else 0 for f in dataclasses.fields(PhaseAnnouncement)
            if f.name not in given}
    msg = PhaseAnnouncement(**given, **rest)  # type: ignore[arg-type]
    session.put(keys.phase, encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)


def _still_running(proc: subprocess.Popen[str], for_s: float) -> bool:
    deadline = time.monotonic() + for_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return True


def _listening(port: int, within_s: float) -> bool:
    """The router accepts TCP connections on ``port`` (it listens only once its signal handlers are set)."""
    import socket

    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


def _stop(proc: subprocess.Popen[str]) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    return out


def test_router_until_done_waits_for_done_then_for_the_coordinator_then_for_the_rest() -> None:
    port = free_port()
    keys = RunKeys("router-test")
    # Open mode: this test's one session plays the coordinator and an actor (the access-control matrix
    # that would forbid that is tests/test_security.py's).
    router = _router(port, "--until-done", "--config", str(SMOKE), "--set", f"service.run_id={keys.run_id}",
                     "--set", "service.insecure=true")
    try:
        client = loopback_client_config(port)
        with open_session(client) as session:
            coordinator = session.liveliness().declare_token(keys.alive("coordinator", "coordinator"))
            actor = session.liveliness().declare_token(keys.alive("actor", "actor-0"))
            _announce(session, keys, 0, "protagonist")
            other_run = RunKeys("another-run")
            _announce(session, other_run, 0, "done")  # another run's end is not this one's
            coordinator.undeclare()  # a coordinator that dies mid-run is restarted, the router stays
            assert _still_running(router, 1.5), router.communicate()[0]

            coordinator = session.liveliness().declare_token(keys.alive("coordinator", "coordinator"))
            _announce(session, keys, 1, "done")
            assert _still_running(router, 1.5), router.communicate()[0]  # the coordinator is still there
            coordinator.undeclare()
            assert _still_running(router, 1.0), router.communicate()[0]  # an actor is still there
            t0 = time.monotonic()
            actor.undeclare()
            router.wait(timeout=10)
            took = time.monotonic() - t0
    finally:
        out = _stop(router)
    assert router.returncode == 0, out
    assert "every process has left" in out, out
    assert took < 3.0, took


def test_router_until_done_gives_up_waiting_for_stragglers() -> None:
    from services.router.__main__ import LEAVE_TIMEOUT_S

    port = free_port()
    keys = RunKeys("router-test-2")
    router = _router(port, "--until-done", "--config", str(SMOKE), "--set", f"service.run_id={keys.run_id}",
                     "--set", "service.insecure=true")  # open mode, as above
    try:
        with open_session(loopback_client_config(port)) as session:
            token = session.liveliness().declare_token(keys.alive("actor", "stuck"))
            _announce(session, keys, 0, "done")  # done, no coordinator (gone already): only the actor left
            router.wait(timeout=LEAVE_TIMEOUT_S + 10)
            token.undeclare()
    finally:
        out = _stop(router)
    assert router.returncode == 0, out
    assert "still connected after" in out and "stuck" in out, out


def test_router_without_until_done_runs_until_sigterm_and_until_done_needs_a_config() -> None:
    port = free_port()
    router = _router(port)
    try:
        assert _listening(port, 60) and _still_running(router, 1.0)  # a loaded machine may take a while to start it
    finally:
        out = _stop(router)
    assert router.returncode == 0 and "router listening on" in out, out
    bad = subprocess.run([sys.executable, "-m", "services.router", "--listen", f"tcp/127.0.0.1:{port}",
                          "--until-done"], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--until-done needs --config" in bad.stderr


@pytest.mark.slow
def test_the_services_finish_a_run_and_the_router_exits_after_them(tmp_path: Path) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    from common.credentials import make_credentials

    creds = make_credentials(tmp_path / "credentials")  # secure, as compose runs it: credentials from files
    secure = ["--set", f"service.credentials={creds}"]
    router = _router(port, "--until-done", "--config", str(SMOKE), *secure)
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        time.sleep(0.5)
        for name, module in (("learner_protagonist", "learner_protagonist"),
                             ("learner_adversary", "learner_adversary"), ("coordinator", "coordinator"),
                             ("actor-0", "actor"), ("actor-1", "actor")):
            log = (tmp_path / f"{name}.log").open("wb")
            procs[name] = subprocess.Popen(
                [sys.executable, "-m", f"services.{module}", "--config", str(SMOKE), "--connect", ep,
                 "--run-dir", str(tmp_path / "run"), "--id", name, *secure],
                cwd=ROOT, env=_env(), stdout=log, stderr=subprocess.STDOUT)
        router.wait(timeout=240)
        codes = {name: p.wait(timeout=30) for name, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        out = _stop(router)
    assert router.returncode == 0 and "every process has left" in out, out
    assert codes == {name: 0 for name in procs}, codes
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["done"] and summary["counts"] == {"0/adversary": 4, "0/protagonist": 4,
                                                      "1/adversary": 4, "1/protagonist": 4}
