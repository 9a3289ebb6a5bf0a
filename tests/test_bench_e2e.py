"""bench/e2e.py --quick runs end to end: a real ``arl run`` (router, learners, coordinator, 2 actors) and the
stable-baselines3 loop on the same config, and prints their counts and the ratio last (no timing asserted)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(900)
def test_the_end_to_end_benchmark_runs_quick_and_prints_its_ratio() -> None:
    pytest.importorskip("stable_baselines3")
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "e2e.py"), "--quick"], cwd=ROOT,
                          capture_output=True, text=True, timeout=840)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert re.fullmatch(r"e2e_vs_sb3_loop: \d+\.\d\d", lines[-1]) and float(lines[-1].split()[1]) > 0, lines[-1]
    for name in ("arl run", "sb3 loop"):  # both ran all 40 episodes (2 iterations x (10 + 10)) and learned
        m = re.search(rf"^{name}: [\d.]+ s \([\d.]+ CPU s\), 40 episodes, "
                      r"env steps \(adversary (\d+), protagonist (\d+)\), "
                      r"updates \(adversary \d+, protagonist (\d+)\), final success [\d.]+; "
                      r"load average [\d.]+-[\d.]+$", proc.stdout, re.M)
        assert m, proc.stdout
        adversary_steps, protagonist_steps, protagonist_updates = map(int, m.groups())
        assert adversary_steps > 0 and protagonist_steps > 0
        assert protagonist_updates > 0, proc.stdout  # learning_starts 32 is reached in the quick run (256 was not once)
