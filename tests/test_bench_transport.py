"""bench/transport.py --quick still runs against today's services (it broke once, unnoticed, when runs became
secure by default and actors began to bind their id with a tickets query)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_transport_benchmark_runs_quick_and_prints_its_figures() -> None:
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "transport.py"), "--quick"], cwd=ROOT,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert re.fullmatch(r"transitions_per_s: \d+", lines[-1]) and int(lines[-1].split()[1]) > 0, lines[-1]
    steps = re.search(r"actor: ([\d,]+) steps/s per actor", proc.stdout)
    assert steps and int(steps.group(1).replace(",", "")) > 0, proc.stdout
    assert re.search(r"median [\d.]+ ms, p99 [\d.]+ ms, max [\d.]+ ms over 30 versions", proc.stdout), proc.stdout
