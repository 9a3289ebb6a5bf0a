"""The maze experiment of docs/results.md: SAC vs RA vs ASAC, several seeds each, from uniform starts.

    .venv/bin/python scripts/maze_experiment.py --seeds 0 1 2 3 4 --jobs 2 --out runs/maze-experiment
    .venv/bin/python scripts/maze_experiment.py --layout rooms --seeds 0 1 2 --out runs/maze-rooms
    .venv/bin/python scripts/maze_experiment.py --service --seeds 0 1 2 --jobs 1 --out runs/maze-service

Each run is ``arl train`` of one method's config with one seed (a process of its own), or with
``--service`` ``arl run`` (the distributed service: router, coordinator, learners, actors). Methods
(``--methods``; every one gets the same total number of episodes):

- ``SAC``: no adversary (``configs/maze-sac.yaml``);
- ``RA``: the paper's random adversary, uniform at every step (``configs/maze-ra.yaml``);
- ``RA-hold``: a random adversary that holds each action for ``adversary_action_repeat`` steps, as the
  project's default adversary does: the control for what holding alone buys;
- ``ASAC``: the project's default adversary (``configs/maze.yaml``);
- ``ASAC-paper``: the paper-faithful adversary (``configs/maze.yaml`` with every extension off).

A finished run (its ``results.json`` exists) is not run again: re-running the same command completes a
partly done set. The table printed at the end (and written to OUT/summary.md) gives, per method, the
final success rate and mean return of the deterministic protagonist from the centre of every free cell,
mean ± standard error over seeds, per seed, and the wall-clock time of each run; OUT/curves.png has the
learning curves and each run directory its own figures (``arl report``).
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

PAPER = ["arl.adversary_action_repeat=1", "arl.adversary_epsilon=0.0"]
"""The extensions of ``configs/maze.yaml`` turned off (docs/algorithm.md)."""

METHODS: dict[str, tuple[str, list[str]]] = {
    "SAC": ("configs/maze-sac.yaml", []),
    "RA": ("configs/maze-ra.yaml", []),
    "RA-hold": ("configs/maze-ra.yaml", ["arl.adversary_action_repeat=10"]),
    "ASAC": ("configs/maze.yaml", []),
    "ASAC-paper": ("configs/maze.yaml", PAPER),
}
DEFAULT_METHODS = ["SAC", "RA", "RA-hold", "ASAC"]


def _one(job: tuple[str, str, int, str, list[str], bool]) -> tuple[str, int, dict]:
    method, config, seed, out, overrides, service = job
    run_dir = Path(out) / f"{method.lower()}-seed{seed}"
    done = run_dir / ("summary.json" if service else "results.json")
    if done.exists():
        summary = json.loads(done.read_text())
        if service:
            summary = _service_summary(summary, float(summary.get("wall_time_s", float("nan"))))
        print(f"{method} seed {seed}: done before, success {summary['final_success_rate']:.3f}", flush=True)
        return method, seed, summary
    if service:
        summary = _service_run(config, run_dir, seed, overrides, run_id=f"{method.lower()}-seed{seed}")
    else:
        from common.arl.report import run_figures
        from common.arl.runner import train_from_file

        summary = train_from_file(config, out=run_dir, seed=seed, overrides=overrides, quiet=True)
        run_figures(run_dir)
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
    return _service_summary(json.loads((run_dir / "summary.json").read_text()), time.monotonic() - t0)


def _service_summary(summary: dict, wall: float) -> dict:
    if isinstance(summary.get("episodes"), dict):
        summary["episodes_received"] = summary["episodes"]["received"]
        summary["episodes"] = summary["episodes"]["counted"]
    summary.setdefault("wall_time_s", wall)
    return summary


def _mean_se(values: list[float]) -> str:
    a = np.asarray(values, dtype=np.float64)
    se = a.std(ddof=1) / np.sqrt(len(a)) if len(a) > 1 else float("nan")
    return f"{a.mean():.3f} ± {se:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--jobs", type=int, default=2, help="runs at once (one process each)")
    parser.add_argument("--out", default="runs/maze-experiment")
    parser.add_argument("--methods", nargs="+", default=DEFAULT_METHODS, choices=list(METHODS))
    parser.add_argument("--layout", default=None, help="a named maze layout (corridor, rooms, serpentine)")
    parser.add_argument("--service", action="store_true", help="run each with arl run, not arl train")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a config override applied to every run (repeatable)")
    args = parser.parse_args()
    common = ([f"env.kwargs.layout={args.layout}"] if args.layout else []) + args.set
    jobs = [(m, METHODS[m][0], s, args.out, [*METHODS[m][1], *common], args.service)
            for m in args.methods for s in args.seeds]
    # spawn: each run builds its own torch and envs; nothing is shared with this process
    with mp.get_context("spawn").Pool(args.jobs, maxtasksperchild=1) as pool:
        results = pool.map(_one, jobs, chunksize=1)
    lines = ["| method | success rate (uniform starts) | mean return | per seed (success) | episodes "
             "| wall time per run (s) |", "|---|---|---|---|---:|---|"]
    for method in args.methods:
        runs = [r for m, _, r in results if m == method]
        times = ", ".join(f"{r['wall_time_s']:.0f}" for r in runs)
        per_seed = ", ".join(f"{r['final_success_rate']:.3f}" for r in runs)
        lines.append(f"| {method} | {_mean_se([r['final_success_rate'] for r in runs])} | "
                     f"{_mean_se([r['final_mean_return'] for r in runs])} | {per_seed} | {runs[0]['episodes']} "
                     f"| {times} |")
    table = "\n".join(lines)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "summary.md").write_text(table + "\n")
    (Path(args.out) / "summary.json").write_text(json.dumps(
        [{"method": m, "seed": s, **r} for m, s, r in results], indent=1))
    if not args.service:
        from common.arl.report import set_curves

        set_curves(args.out)
    print(table)


if __name__ == "__main__":
    main()
