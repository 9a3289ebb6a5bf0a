"""The maze experiment of docs/results.md: SAC vs RA vs ASAC, several seeds each, from uniform starts.

    .venv/bin/python scripts/maze_experiment.py --seeds 0 1 2 --jobs 2 --out runs/maze-experiment
    .venv/bin/python scripts/maze_experiment.py --service --seeds 0 1 2 --jobs 1 --out runs/maze-service

Each run is ``arl train`` of one config with one seed (a process of its own), or with ``--service``
``arl run`` (the distributed service: router, coordinator, learners, actors); the table printed at the
end (and written to OUT/summary.md) gives, per method, the final success rate and mean return of the
deterministic protagonist from the centre of every free cell, mean ± standard error over seeds, and
the wall-clock time of each run.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

METHODS = {"SAC": "configs/maze-sac.yaml", "RA": "configs/maze-ra.yaml", "ASAC": "configs/maze.yaml"}


def _one(job: tuple[str, str, int, str, list[str], bool]) -> tuple[str, int, dict]:
    method, config, seed, out, overrides, service = job
    run_dir = Path(out) / f"{method.lower()}-seed{seed}"
    if service:
        summary = _service_run(config, run_dir, seed, overrides, run_id=f"{method.lower()}-seed{seed}")
    else:
        from common.arl.runner import train_from_file

        summary = train_from_file(config, out=run_dir, seed=seed, overrides=overrides, quiet=True)
    print(f"{method} seed {seed}: success {summary['final_success_rate']:.3f} in {summary['wall_time_s']:.0f} s",
          flush=True)
    return method, seed, summary


def _service_run(config: str, run_dir: Path, seed: int, overrides: list[str], run_id: str) -> dict:
    """``arl run`` in a process of its own (own router port and run id, so runs can overlap)."""
    sets = [f"seed={seed}", f"service.run_id={run_id}", "service.router_port=0", *overrides]
    cmd = [sys.executable, "-m", "common.cli", "run", config, "--out", str(run_dir), "--quiet"]
    for item in sets:
        cmd += ["--set", item]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}")
    summary = json.loads((run_dir / "summary.json").read_text())
    received = summary["episodes"]["received"]
    summary["wall_time_s"] = time.monotonic() - t0
    summary["episodes"] = summary["episodes"]["counted"]
    summary["episodes_received"] = received
    return summary


def _mean_se(values: list[float]) -> str:
    a = np.asarray(values, dtype=np.float64)
    se = a.std(ddof=1) / np.sqrt(len(a)) if len(a) > 1 else float("nan")
    return f"{a.mean():.3f} ± {se:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=2, help="runs at once (one process each)")
    parser.add_argument("--out", default="runs/maze-experiment")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--service", action="store_true", help="run each with arl run, not arl train")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a config override applied to every run (repeatable)")
    args = parser.parse_args()
    jobs = [(m, METHODS[m], s, args.out, args.set, args.service) for m in args.methods for s in args.seeds]
    # spawn: each run builds its own torch and envs; nothing is shared with this process
    with mp.get_context("spawn").Pool(args.jobs, maxtasksperchild=1) as pool:
        results = pool.map(_one, jobs, chunksize=1)
    lines = ["| method | success rate (uniform starts) | mean return | episodes | wall time per run (s) |",
             "|---|---|---|---:|---|"]
    for method in args.methods:
        runs = [r for m, _, r in results if m == method]
        times = ", ".join(f"{r['wall_time_s']:.0f}" for r in runs)
        lines.append(f"| {method} | {_mean_se([r['final_success_rate'] for r in runs])} | "
                     f"{_mean_se([r['final_mean_return'] for r in runs])} | {runs[0]['episodes']} | {times} |")
    table = "\n".join(lines)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "summary.md").write_text(table + "\n")
    (Path(args.out) / "summary.json").write_text(json.dumps(
        [{"method": m, "seed": s, **r} for m, s, r in results], indent=1))
    print(table)


if __name__ == "__main__":
    main()
