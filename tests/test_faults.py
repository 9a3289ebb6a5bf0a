"""Faults that are not attacks: a learner SIGKILLed mid-run is restarted by `arl run` and loses nothing."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from common.checkpoint_set import latest_set
from common.keys import RunKeys
from common.sac.arrays import load_npz
from common.service_config import load_service_config
from common.zenoh_session import open_session
from services.launch import query_status
from tests.test_service import (
    ROOT,
    RUN_TIMEOUT_S,
    SMOKE,
    _env,
    check_complete_run,
    learner_counters,
    metrics,
    transitions_sent,
)


def test_a_learner_killed_mid_phase_is_restarted_and_its_replay_holds_every_transition_once(tmp_path: Path) -> None:
    args = [sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(tmp_path), "--quiet",
            "--set", "arl.iterations=4", "--set", "arl.adversary_episodes=10", "--set", "arl.protagonist_episodes=10",
            "--set", "service.max_lag_steps=48", "--set", "service.checkpoint_every_updates=60"]
    launcher = subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = None
    try:
        deadline = time.monotonic() + 90
        while not (tmp_path / "config.yaml").is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        cfg = yaml.safe_load((tmp_path / "config.yaml").read_text())
        keys = RunKeys(cfg["service"]["run_id"])
        observer = load_service_config(tmp_path / "config.yaml").service.zenoh_client(None, "observer")
        with open_session(observer) as session:
            # Killed once a checkpoint set exists and more has been ingested since: that part is what
            # would be lost without the actors' retain buffers.
            while killed is None and time.monotonic() < deadline:
                found = latest_set(tmp_path / "checkpoints" / "protagonist")
                for st in query_status(session, keys, "learner_protagonist", timeout_s=0.5):
                    if found is not None and st.counters["ingested"] > found.meta.get("ingested", 0) + 40 \
                            and st.counters["ingested"] > 200:
                        os.kill(int(st.info["pid"]), signal.SIGKILL)
                        killed = st
                time.sleep(0.05)
        assert killed is not None, "the protagonist learner never got going"
        out, _ = launcher.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            launcher.wait(timeout=30)
    summary = check_complete_run(tmp_path, subprocess.CompletedProcess(args, launcher.returncode, out, ""))
    assert summary["episodes"]["duplicates"] == 0
    restarts = [json.loads(line) for line in (tmp_path / "restarts.jsonl").read_text().splitlines()]
    assert [(r["service"], r["exit_code"]) for r in restarts] == [("learner_protagonist", -signal.SIGKILL)]
    left = [m for m in metrics(tmp_path) if m["kind"] == "membership" and m["service"] == "learner_protagonist"]
    events = [m["event"] for m in left]
    assert events[:3] == ["join", "leave", "join"], events  # the restart is in the run's metrics
    # Exactly once: every transition any actor sent is in its learner's replay, none twice.
    sent = {"protagonist": 0, "adversary": 0}
    resent = 0
    for log in (tmp_path / "logs").glob("actor-*.log"):
        text = log.read_text()
        resent += sum(int(n) for n in re.findall(r"sent (\d+) batches again", text))
    assert resent > 0, "no actor sent anything again: the kill lost nothing to recover"
    for role in sent:
        counters = learner_counters(tmp_path, role)
        found = latest_set(tmp_path / "checkpoints" / role)
        assert found is not None
        replay = load_npz(found.file("replay.npz"))
        rows = np.concatenate([replay["obs"], replay["actions"], replay["next_obs"]], axis=1)
        assert len(np.unique(rows, axis=0)) == len(rows), f"{role}: a transition is in the replay twice"
        assert len(rows) == counters["ingested"], role
        assert counters["seq_gaps"] == 0, role
        sent[role] = len(rows)
    assert sum(sent.values()) == transitions_sent(tmp_path)
