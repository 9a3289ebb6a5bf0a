"""docs/protocol.md is enough to write an actor: ``tests/conformance_actor.py``, written from that page
alone (raw zenoh, msgpack and numpy; it imports nothing of this project, which the test checks), joins a
real ``arl run`` beside one of the project's actors, with the run's actor credentials as a user would.
Its episodes must be counted, and the run must complete with exact counts.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
ACTOR = ROOT / "tests" / "conformance_actor.py"
SMOKE = ROOT / "configs" / "smoke.yaml"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_for(path: Path, port: int, timeout_s: float, run: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert run.poll() is None, "arl run exited before its router came up"
        if path.is_file():
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    return
        time.sleep(0.1)
    raise AssertionError(f"no router on {port} or no {path} after {timeout_s} s")


def test_an_actor_written_from_the_protocol_doc_joins_a_run_and_its_episodes_count(tmp_path: Path) -> None:
    port = free_port()
    run_dir = tmp_path / "run"
    run_id = f"conformance-{os.getpid()}"
    overrides = [f"service.router_port={port}", f"service.run_id={run_id}", "service.actors=1",
                 "arl.adversary_action_repeat=2"]  # held adversary actions: one transition per decision
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.Popen([sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(run_dir), "--quiet",
                            *[arg for o in overrides for arg in ("--set", o)]],
                           cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    actor = None
    try:
        _wait_for(run_dir / "credentials" / "actor.password", port, 60, run)
        # What a user reads: the resolved config (endpoint, credentials folder, H_A, repeat, the env).
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
        kwargs = cfg["env"]["kwargs"]
        actor_env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        actor = subprocess.Popen(
            [sys.executable, "-I", str(ACTOR), "--connect", cfg["service"]["zenoh"]["connect"][0],
             "--run-id", cfg["service"]["run_id"], "--credentials", cfg["service"]["credentials"],
             "--actor-id", "doc-actor", "--adversary-horizon", str(cfg["arl"]["adversary_horizon"]),
             "--repeat", str(cfg["arl"]["adversary_action_repeat"]), "--horizon", str(kwargs["horizon"]),
             "--layout", json.dumps(kwargs["layout"])],
            cwd=tmp_path, env=actor_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        run_out, _ = run.communicate(timeout=420)
        actor_out, actor_err = actor.communicate(timeout=60)
    finally:
        for p in (run, actor):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert run.returncode == 0, run_out.decode()[-3000:]
    assert actor.returncode == 0, actor_err.decode()[-3000:]
    result = json.loads(actor_out.decode().strip().splitlines()[-1])
    assert result["project_modules"] == [], "the conformance actor must import nothing of the project"
    assert result["episodes"], f"the doc's actor ran no episode: {result}"

    # Exact counts: every phase ran its quota, nothing uncounted, nothing counted twice.
    summary = json.loads((run_dir / "summary.json").read_text())
    quota = {f"{i}/{p}": 4 for i in range(2) for p in ("adversary", "protagonist")}
    assert summary["counts"] == quota
    assert summary["episodes"]["counted"] == 16 and summary["episodes"]["uncounted"] == 0
    assert summary["episodes"]["duplicates"] == 0

    metrics = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    mine = [m for m in metrics if m["kind"] == "episode" and m["actor_id"] == "doc-actor"]
    assert sorted(m["episode_id"] for m in mine) == sorted(result["episodes"])  # every report arrived
    assert all(m["counted"] for m in mine), mine  # and counted
    assert sum(m["kind"] == "episode" and m["counted"] for m in metrics) == 16
    for m in mine:  # the held adversary: 4 env steps (H_A) unless the task ended
        assert m["adversary_steps"] <= 4 and m["adversary_steps"] + m["protagonist_steps"] >= 1
    # Its evaluation starts were recorded too (the rounds waited for them).
    evals = json.loads((run_dir / "evaluations.json").read_text())
    assert len(evals) == 2 and all(len(ev["per_start"]) == 7 for ev in evals)
    assert sum(ev["actors"].get("doc-actor", 0) for ev in evals) == result["eval_episodes"] > 0
