"""The README's main command, timed: ``python bench/main_command.py [--runs N] [--config C] [--set K=V]``.

Runs ``arl run CONFIG --quiet`` (default ``configs/maze.yaml``: the README's main command) ``--runs`` times
one after the other, each into a fresh temporary run directory, and prints one JSON line per run: its wall
time (the command's, start-up and shut-down included), the updates each learner made (from its log's
last line), the median time between two training episodes of ``actor-0`` within a phase (from the
episode lines of ``metrics.jsonl``: what an actor waits between episodes shows here) and the final
evaluation's success rate. One wall time of this command also measures how long the protagonist's
episodes were (one update per protagonist step: 47,000 to 106,000 protagonist updates in runs of the same
code, docs/benchmarks.md), so compare runs at equal work, or alternate two checkouts.

The LAST line is ``main_command_wall_s: X``, the median wall time of the runs.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def episode_interval_s(metrics: list[dict[str, Any]], actor: str = "actor-0") -> float:
    """The median time between two counted training episodes of ``actor`` in the same (iteration, phase)."""
    eps = [m for m in metrics if m["kind"] == "episode" and m["actor_id"] == actor and m["counted"]]
    gaps = [b["time"] - a["time"] for a, b in itertools.pairwise(eps)
            if (a["iteration"], a["phase"]) == (b["iteration"], b["phase"])]
    return statistics.median(gaps) if gaps else float("nan")


def updates(log: Path) -> int:
    """The updates a learner made, from its ``stopping: ... N updates`` line."""
    found = re.findall(r"stopping: .* (\d+) updates", log.read_text())
    if not found:
        raise RuntimeError(f"{log}: no 'stopping' line")
    return int(found[-1])


def one_run(config: Path, overrides: list[str], out: Path) -> dict[str, Any]:
    args = [sys.executable, "-m", "common.cli", "run", str(config), "--out", str(out), "--quiet"]
    for item in overrides:
        args += ["--set", item]
    t0 = time.perf_counter()
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"arl run exited with {proc.returncode}: {proc.stdout[-2000:]}{proc.stderr[-2000:]}")
    metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    evals = [m for m in metrics if m["kind"] == "eval"]
    logs = out / "logs"
    return {"wall_s": round(wall, 1),
            "protagonist_updates": updates(logs / "learner_protagonist.log"),
            "adversary_updates": updates(logs / "learner_adversary.log") if (logs / "learner_adversary.log").exists()
            else 0,
            "episode_interval_ms": round(1e3 * episode_interval_s(metrics), 1),
            "final_success": round(evals[-1]["success_rate"], 3) if evals else None,
            "load_average": round(os.getloadavg()[0], 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "maze.yaml")
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override")
    args = p.parse_args()
    walls = []
    with tempfile.TemporaryDirectory(prefix="arl-main-") as tmp:
        for i in range(args.runs):
            row = one_run(args.config, args.set, Path(tmp) / f"run-{i}")
            walls.append(row["wall_s"])
            print(json.dumps({"run": i, **row}), flush=True)
    print(f"main_command_wall_s: {statistics.median(walls):.1f}")


if __name__ == "__main__":
    main()
