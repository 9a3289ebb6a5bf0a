"""Liveness (issue #10 item 3) against a running ``arl run``: real processes, real Zenoh on 127.0.0.1.

- a **phantom member**: a raw Zenoh session with an actor's credentials declares an actor's liveliness
  token and never does any work. Its tickets are a lease: they go to the real actors once it runs out,
  the phantom gets no more, and the run completes with exact counts in bounded time (before the lease,
  the phase waited for as long as the token lived);
- a **stopped learner**: the protagonist learner is paused with SIGSTOP for longer than
  ``learner_stall_s``; ``arl status`` names it ("waiting for learner_protagonist: no update for ..."),
  then SIGCONT, and the run completes.

Every loop is bounded; every session is closed; processes are signalled by PID only.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.keys import RunKeys
from common.service_config import ServiceConfig, load_service_config
from common.zenoh_session import open_session
from services.launch import query_status
from tests.test_attacks import _wait_counting
from tests.test_service import ROOT, SMOKE, _env, check_complete_run, metrics


def _launch(out: Path, *overrides: str) -> subprocess.Popen[str]:
    args = [sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(out), "--quiet"]
    for item in overrides:
        args += ["--set", item]
    return subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(launcher: subprocess.Popen[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    try:
        text, _ = launcher.communicate(timeout=timeout_s)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            launcher.wait(timeout=30)
    return subprocess.CompletedProcess(launcher.args, launcher.returncode, text, "")


@pytest.mark.slow
def test_a_phantom_liveliness_token_does_not_hold_the_run(tmp_path: Path) -> None:
    launcher = _launch(tmp_path, "arl.iterations=6", "service.ticket_lease_s=3")
    t0 = time.monotonic()
    try:
        _wait_counting(tmp_path, launcher, at_least=1)
        cfg = load_service_config(tmp_path / "config.yaml")
        keys = RunKeys(cfg.service.run_id)
        svc = ServiceConfig(run_id=keys.run_id, credentials=cfg.service.credentials)
        # An actor's credentials, a token, and nothing else: no tickets query, no transition, no report.
        with open_session(svc.zenoh_client(cfg.service.zenoh.connect, "actor")) as phantom:
            token = phantom.liveliness().declare_token(keys.alive("actor", "phantom"))
            proc = _finish(launcher, timeout_s=150)  # the token lives until the run is over
            token.undeclare()
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(timeout=10)
    took = time.monotonic() - t0
    check_complete_run(tmp_path, proc)  # exact counts, every episode received was counted
    joined = [m for m in metrics(tmp_path) if m["kind"] == "membership" and m["process_id"] == "phantom"]
    assert joined and joined[0]["event"] == "join"  # it was admitted ...
    expired = [m for m in metrics(tmp_path) if m["kind"] == "lease" and m["event"] == "expired"]
    assert [m["actor_id"] for m in expired] == ["phantom"]  # ... lost its lease once, and nobody else did
    assert expired[0]["tickets"] + expired[0]["eval_starts"] >= 1
    episodes = [m for m in metrics(tmp_path) if m["kind"] == "episode"]
    assert not [m for m in episodes if m["actor_id"] == "phantom"]
    log = (tmp_path / "logs" / "coordinator.log").read_text()
    assert "lease expired: actor phantom" in log
    print(f"run with a phantom member: {took:.1f} s, {len(episodes)} episodes")


@pytest.mark.slow
def test_a_stopped_learner_is_named_and_the_run_completes_after_it_resumes(tmp_path: Path) -> None:
    launcher = _launch(tmp_path, "arl.iterations=6", "service.learner_stall_s=2")
    stopped = None
    seen = ""
    try:
        _wait_counting(tmp_path, launcher, at_least=4)
        cfg = load_service_config(tmp_path / "config.yaml")
        keys = RunKeys(cfg.service.run_id)
        with open_session(cfg.service.zenoh_client(None, "observer")) as session:
            learners = query_status(session, keys, "learner_protagonist", timeout_s=2.0)
        assert learners, "no protagonist learner answered"
        stopped = int(learners[0].info["pid"])
        os.kill(stopped, signal.SIGSTOP)
        t_stop = time.monotonic()
        deadline = t_stop + 40
        while time.monotonic() < deadline:
            status = subprocess.run([sys.executable, "-m", "common.cli", "status", str(tmp_path)], cwd=ROOT,
                                    env=_env(), capture_output=True, text=True, timeout=60)
            seen = status.stdout
            if "waiting for learner_protagonist: no update for" in seen:
                break
            time.sleep(0.5)
        named_after = time.monotonic() - t_stop
        os.kill(stopped, signal.SIGCONT)
        stopped = None
        assert "waiting for learner_protagonist: no update for" in seen, seen
        proc = _finish(launcher, timeout_s=150)
    finally:
        if stopped is not None:
            os.kill(stopped, signal.SIGCONT)
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(timeout=10)
    # Transitions sent while its session was gone are lost (seq gaps), as in a router restart.
    check_complete_run(tmp_path, proc, lossless=False)
    assert not [m for m in metrics(tmp_path) if m["kind"] == "lease"]  # the actors waited: not their fault
    print(f"stopped learner named by arl status after {named_after:.1f} s")
