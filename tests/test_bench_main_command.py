"""bench/main_command.py runs the real ``arl run`` (router, learners, coordinator, 2 actors) on the smoke
config and prints, per run, its wall time, the learners' updates, the time between two episodes of an
actor and the final success, and the median wall time last (no timing asserted)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(300)
def test_the_main_command_benchmark_prints_its_runs_and_the_median_wall_time() -> None:
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "main_command.py"), "--config",
                           str(ROOT / "configs" / "smoke.yaml"), "--runs", "1"], cwd=ROOT,
                          capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 2, proc.stdout
    row = json.loads(lines[0])
    assert row["run"] == 0 and row["wall_s"] > 0
    assert row["protagonist_updates"] > 0 and row["adversary_updates"] > 0  # both learned (learning_starts 32)
    assert 0 < row["episode_interval_ms"] < 10_000  # actor-0 ran at least two episodes of one phase
    assert 0.0 <= row["final_success"] <= 1.0  # the smoke config evaluates every iteration
    m = re.fullmatch(r"main_command_wall_s: (\d+\.\d)", lines[-1])
    assert m and float(m.group(1)) == row["wall_s"], lines[-1]
