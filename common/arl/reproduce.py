"""``arl reproduce TABLE``: every method x seed of one of the paper's tables, run by the product itself.

Each run is ``arl run`` (the distributed service: router, coordinator, learners, actors; ``--train``:
``arl train``, the single-process reference runner) of one method's config and one seed, in a process
of its own, under ``OUT/<layout>/<method>-seed<N>/`` (maze) or ``OUT/<method>-seed<N>/`` (disentangle).
A run is *finished* when its summary exists (``summary.json`` of ``arl run``, ``results.json`` of
``arl train``; for disentangle also ``trials.json``) and its saved config, the ``service`` section aside,
equals the config this set would run now: re-running a command skips what is finished and reruns
anything else from scratch, so an interrupted set is completed by running the same command again.
At the end (and with ``arl report OUT``, from the saved files alone) ``OUT/report.md`` and its figures
are written (:mod:`common.arl.report`).

Tables (``maze`` = the paper's Table III; ``disentangle`` = its simulation table):

- **maze**: SAC, RA, ASAC10, ASAC100, ASAC1000 (``K_A = K_P`` = 10 / 100 / 1000, ``H_A`` = 100, the same
  total episodes for all), the project's RA-hold control, and every ASAC both with the project's
  default adversary (held actions, ``adversary_action_repeat`` 10) and paper-faithful (``-paper``:
  every extension off, docs/algorithm.md); success and return of the deterministic protagonist from
  every free cell (uniform starts), on each layout the project ships;
- **disentangle**: SAC and ASAC10 with ``H_A`` = 1, 5, 10 at the CPU budget :data:`DISENTANGLE_BUDGET`;
  success over the last 100 training episodes (protagonist phase), and 25 trials of the protagonist's
  stochastic policy from each of the 4 test starts (and from each of the 4 training starts, for the
  per-start bars) after training.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml

from common.checkpoint_set import latest_set
from common.config import ConfigError, to_dict

ROOT = Path(__file__).resolve().parents[2]
"""The repository: the tables' configs are its ``configs/`` (so ``arl reproduce`` runs from any directory)."""

PAPER_ADVERSARY = ("arl.adversary_action_repeat=1", "arl.adversary_epsilon=0.0")
"""The extensions of ``configs/maze.yaml`` turned off: the paper's adversary (docs/algorithm.md)."""

MAZE_LAYOUTS = ("corridor", "rooms", "serpentine")
"""The layouts the project ships (:data:`common.envs.maze.LAYOUTS`; ``corridor`` is the default)."""

MAZE_EPISODES = 4_000
"""The maze's default budget per run (every method the same): the configs' own, docs/results.md's."""

PAPER_MAZE = {"SAC": 0.27, "RA": 0.28, "ASAC10": 0.56, "ASAC100": 0.51, "ASAC1000": 0.59}
"""The paper's Table III success rates (after 10,000 episodes, its own maze), as docs/results.md quotes them."""

DISENTANGLE_BUDGET: dict[str, float] = {"episodes": 2_000, "updates_per_step": 5.0, "demonstrations": 0.1,
                                         "horizon": 200}
"""The disentangling table's CPU budget per run; the paper's: 10,000 episodes x 5 updates per env step.

``horizon``: the env's steps per episode (``env.kwargs.horizon``; the env's default is 100, the paper gives
none). The learnt ways out are slower than the planner's 39-43 steps: at 100 steps, 18-26 % of the test
trials cleared the O and 4-8 % succeeded; at 200, SAC's and ASAC10 ``H_A`` = 1's test success rose 2.3-2.8x
(docs/results.md, *A longer horizon*, 5 seeds each).

``demonstrations``: the share of every protagonist minibatch drawn from the planner's escapes of the 4
training starts (``protagonist.demonstrations.fraction``, an extension: docs/algorithm.md; never the test
starts'). Why (docs/results.md, *Disentangling at CPU scale*, measured 2026-12-15 with
``bench/disentangle_probe.py``): at 5,000 episodes x 1 update per step and at 2,000 x 1, with or without
demonstrations, SAC's success stays at 0-2 %; with demonstrations at 5 updates per step, 2,000 episodes
give SAC and ASAC10 nonzero training and test success (measured first under the old action cost, then
with the settled one; unstable across seeds: the critic overestimates, see there).

Cost, measured 2026-12-15 with the settled action cost, ``arl reproduce disentangle --train --jobs 2
--seeds 0 1 2 3 4`` on the 2-core machine (load average 1.3-3.7): a run took 15-696 s (SAC 224-696, its
episodes growing as it learns to survive), the 20 runs 31 min, trials included (at 100 steps, beside
other jobs: 42 min). Each run's resolved ``config.yaml`` holds the budget."""

PAPER_DISENTANGLE = {"SAC": (0.905, 0.170), "ASAC10-H1": (0.881, 0.397), "ASAC10-H5": (0.800, 0.226)}
"""The paper's simulated disentangling table: success on the training set and on the test set (10 runs,
10,000 episodes each; it ran ASAC10 with ``H_A`` = 1, 5 and 20, not 10)."""

DISENTANGLE_SEEDS = (0, 1)
TRIALS = 25
"""Trials per start after training (disentangle), as the paper's test table."""


class UsageError(ValueError):
    """A bad argument of ``arl reproduce`` (``arl`` prints it in one line)."""


@dataclass(frozen=True)
class Method:
    """One row of a table: a config, overrides, and its phase lengths ``K_A``/``K_P``."""

    name: str
    config: str
    overrides: tuple[str, ...] = ()
    adversary_episodes: int = 0
    protagonist_episodes: int = 20
    paper: float | None = None
    note: str = ""

    def plan(self, episodes: int, evaluations: int) -> tuple[list[str], dict[str, int]]:
        """The overrides that give this method ``episodes`` episodes (as near as whole iterations allow)
        with about ``evaluations`` evaluations, and the phase lengths used. ``K`` is capped at half the
        budget (a budget too small for ``K_A = K_P = 1000`` runs one iteration of half each)."""
        ka, kp = self.adversary_episodes, self.protagonist_episodes
        if ka + kp > episodes:
            ka, kp = (episodes // 2, episodes - episodes // 2) if ka else (0, episodes)
        if kp < 1:
            raise UsageError(f"--episodes: {episodes} is too few for {self.name}")
        iterations = max(1, episodes // (ka + kp))
        every = max(1, iterations // max(1, evaluations))
        sets = [*self.overrides, f"arl.adversary_episodes={ka}", f"arl.protagonist_episodes={kp}",
                f"arl.iterations={iterations}", f"eval.every_iterations={every}"]
        return sets, {"K_A": ka, "K_P": kp, "N": iterations, "episodes": iterations * (ka + kp)}


def _asac(k: int, paper_adversary: bool) -> Method:
    name = f"ASAC{k}" + ("-paper" if paper_adversary else "")
    return Method(name, "configs/maze.yaml", PAPER_ADVERSARY if paper_adversary else (), k, k,
                  paper=PAPER_MAZE.get(f"ASAC{k}"),
                  note="paper adversary" if paper_adversary else "held actions (10)")


MAZE_METHODS: tuple[Method, ...] = (
    Method("SAC", "configs/maze-sac.yaml", paper=PAPER_MAZE["SAC"], note="no adversary"),
    Method("RA", "configs/maze-ra.yaml", paper=PAPER_MAZE["RA"], note="uniform random adversary"),
    Method("RA-hold", "configs/maze-ra.yaml", ("arl.adversary_action_repeat=10",), note="random, held actions (10)"),
    *(_asac(k, False) for k in (10, 100, 1000)),
    *(_asac(k, True) for k in (10, 100, 1000)),
)

DISENTANGLE_METHODS: tuple[Method, ...] = (
    Method("SAC", "configs/disentangle-sac.yaml", note="H_A = 0"),
    *(Method(f"ASAC10-H{h}", "configs/disentangle.yaml", (f"arl.adversary_horizon={h}",), 10, 10, note=f"H_A = {h}")
      for h in (1, 5, 10)),
)

TABLES = {"maze": MAZE_METHODS, "disentangle": DISENTANGLE_METHODS}


@dataclass
class Planned:
    """One run of the set."""

    method: Method
    seed: int
    layout: str | None
    directory: Path
    overrides: list[str]
    shape: dict[str, int]
    train: bool
    trials: bool

    @property
    def label(self) -> str:
        return f"{self.layout + ' ' if self.layout else ''}{self.method.name} seed {self.seed}"

    @property
    def run_id(self) -> str:
        return "-".join(p for p in ("repro", self.layout, self.method.name.lower(), f"seed{self.seed}") if p)

    @property
    def summary_file(self) -> Path:
        return self.directory / ("results.json" if self.train else "summary.json")


@dataclass
class SetSpec:
    """What ``OUT/reproduce.json`` records: enough for ``arl report OUT`` to rebuild the report."""

    table: str
    seeds: list[int]
    episodes: int
    methods: list[str]
    layouts: list[str | None]
    train: bool
    extra: list[str] = field(default_factory=list)

    def runs(self, out: Path) -> list[Planned]:
        by_name = {m.name: m for m in TABLES[self.table]}
        planned = []
        for layout in self.layouts:
            for name in self.methods:
                method = by_name[name]
                sets, shape = method.plan(self.episodes, 20 if self.table == "maze" else 5)
                if self.table == "disentangle":
                    sets += [f"protagonist.updates_per_step={DISENTANGLE_BUDGET['updates_per_step']}",
                             f"adversary.updates_per_step={DISENTANGLE_BUDGET['updates_per_step']}",
                             f"protagonist.demonstrations.fraction={DISENTANGLE_BUDGET['demonstrations']}",
                             f"env.kwargs.horizon={int(DISENTANGLE_BUDGET['horizon'])}"]
                sets += [f"env.kwargs.layout={layout}"] if layout else []
                for seed in self.seeds:
                    where = out / layout / f"{name}-seed{seed}" if layout else out / f"{name}-seed{seed}"
                    planned.append(Planned(method, seed, layout, where, [*sets, *self.extra, f"seed={seed}"],
                                           shape, self.train, self.table == "disentangle"))
        return planned


def _config_without_service(data: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in data.items() if k != "service"}


def _resolved(path: Path, overrides: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """A config file with its overrides, resolved by today's schema (the ``service`` section aside), as its
    YAML reads back."""
    from common.service_config import load_service_config

    return _config_without_service(yaml.safe_load(yaml.safe_dump(to_dict(
        load_service_config(path, overrides)), sort_keys=False)))


def wanted_config(run: Planned) -> dict[str, Any]:
    """The resolved config (the ``service`` section aside) this run would have."""
    return _resolved(ROOT / run.method.config, run.overrides)


def finished(run: Planned) -> bool:
    """Its summary exists and its saved config, resolved by today's schema, is the one it would run now (a
    setting added since, at its default, leaves a finished run finished; a saved config today's schema
    refuses, e.g. one with a key since removed, is not)."""
    saved = run.directory / "config.yaml"
    if not run.summary_file.is_file() or not saved.is_file():
        return False
    if run.trials and not (run.directory / "trials.json").is_file():
        return False
    try:
        return _resolved(saved) == wanted_config(run)
    except ConfigError:
        return False


def execute(run: Planned) -> float:
    """Run it from scratch in a process of its own; returns its wall time (also in ``reproduce.json``)."""
    if run.directory.exists():
        shutil.rmtree(run.directory)  # a run not finished, or of another config: from scratch
    run.directory.mkdir(parents=True)
    if run.train:
        cmd = [sys.executable, "-m", "common.cli", "train", str(ROOT / run.method.config), "--out", str(run.directory),
               "--quiet"]
        sets = run.overrides
    else:
        cmd = [sys.executable, "-m", "common.cli", "run", str(ROOT / run.method.config), "--out", str(run.directory),
               "--quiet"]
        sets = [*run.overrides, f"service.run_id={run.run_id}", "service.router_port=0"]
    for item in sets:
        cmd += ["--set", item]
    started = time.monotonic()
    with (run.directory / "reproduce.log").open("w") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT)
    wall = time.monotonic() - started
    if proc.returncode != 0 or not run.summary_file.is_file():
        raise RuntimeError(f"{run.label}: `{' '.join(cmd)}` failed with {proc.returncode}; "
                           f"see {run.directory / 'reproduce.log'}")
    if run.trials:
        trials(run.directory)
    (run.directory / "reproduce.json").write_text(json.dumps(
        {"method": run.method.name, "seed": run.seed, "layout": run.layout, "mode": "train" if run.train else "run",
         "config": run.method.config, "overrides": run.overrides, "shape": run.shape, "wall_time_s": wall,
         "command": cmd}, indent=1))
    return wall


def trials(run_dir: Path, n: int = TRIALS) -> dict[str, Any]:
    """``n`` episodes of the trained protagonist's stochastic policy from each test and training start
    (a deterministic policy from a fixed start would repeat one episode); written to ``trials.json``: per
    start the successes (S 0.5 m from O) and the episodes that *cleared* the O (the S got farther than
    :func:`~common.envs.disentangle.clear_distance`, where the two cannot touch: disentangled, whether or
    not it then got to 0.5 m within the horizon)."""
    from common.arl.episode import run_episode
    from common.envs.disentangle import clear_distance
    from common.envs.factory import make_env
    from common.sac.agent import SACAgent, set_torch_threads
    from common.service_config import load_service_config

    set_torch_threads(1)
    cfg = load_service_config(run_dir / "config.yaml", [])
    env = make_env(cfg.env)
    try:
        obs_dim = int(np.prod(env.observation_space.shape or ()))
        act_dim = int(np.prod(env.action_space.shape or ()))
        agent = SACAgent(obs_dim, act_dim, cfg.protagonist, seed=cfg.seed)
        found = latest_set(run_dir / "checkpoints" / "protagonist")
        if found is None:
            raise ValueError(f"{run_dir}: no protagonist checkpoint to run the trials with")
        agent.load_checkpoint(found.file("agent.npz"))
        starts = {"test": env.get_wrapper_attr("eval_starts")(), "train": env.get_wrapper_attr("train_starts")()}
        clear = clear_distance()
        out: dict[str, Any] = {"trials": n, "policy": "stochastic", "clear_distance": round(clear, 4)}
        farthest = _Farthest(env)
        for kind, points in starts.items():
            out[kind] = []
            for k, start in enumerate(points):
                wins = cleared = 0
                for t in range(n):
                    wins += run_episode(farthest, lambda o: agent.act(o, deterministic=False), start=start,
                                        seed=1000 * k + t).success
                    cleared += farthest.distance > clear
                out[kind].append({"start": k, "successes": int(wins), "success_rate": wins / n,
                                  "cleared": int(cleared), "cleared_rate": cleared / n})
    finally:
        env.close()
    (run_dir / "trials.json").write_text(json.dumps(out, indent=1))
    return out


class _Farthest(gym.Wrapper):
    """The largest ``info["distance"]`` of the episode under way (from its reset on)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.distance = 0.0

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        self.distance = float(info.get("distance", 0.0))
        return obs, info

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.distance = max(self.distance, float(info.get("distance", 0.0)))
        return obs, reward, terminated, truncated, info


def reproduce(table: str, out: str | Path, seeds: list[int] | None = None, episodes: int | None = None,
              jobs: int = 1, train: bool = False, layouts: list[str] | None = None,
              methods: list[str] | None = None, extra: list[str] | None = None, quiet: bool = False) -> int:
    """Run (or complete) the set; write its report; 0 when every run finished."""
    from common.arl.report import set_report

    if table not in TABLES:
        raise UsageError(f"TABLE: {table!r} is not one of {', '.join(TABLES)}")
    names = [m.name for m in TABLES[table]]
    unknown = [m for m in methods or () if m not in names]
    if unknown:
        raise UsageError(f"--methods: {', '.join(unknown)} not in the {table} table ({', '.join(names)})")
    if table == "maze":
        bad = [x for x in layouts or () if x not in MAZE_LAYOUTS]
        if bad:
            raise UsageError(f"--layout: {', '.join(bad)} not one of {', '.join(MAZE_LAYOUTS)}")
    elif layouts:
        raise UsageError("--layout: only the maze table has layouts")
    spec = SetSpec(table=table,
                   seeds=list(seeds if seeds is not None else (range(5) if table == "maze" else DISENTANGLE_SEEDS)),
                   episodes=int(episodes or (MAZE_EPISODES if table == "maze" else DISENTANGLE_BUDGET["episodes"])),
                   methods=list(methods or names),
                   layouts=list(layouts or MAZE_LAYOUTS) if table == "maze" else [None],
                   train=train, extra=list(extra or ()))
    out = Path(out)
    runs = spec.runs(out)
    for run in runs:
        wanted_config(run)  # every config checked before anything starts
    out.mkdir(parents=True, exist_ok=True)
    (out / "reproduce.json").write_text(json.dumps(spec.__dict__, indent=1))
    todo = [r for r in runs if not finished(r)]
    progress = SetProgress(len(runs), len(runs) - len(todo), quiet)
    failures: list[str] = []
    pool = ThreadPoolExecutor(max(1, jobs))
    try:
        with progress:
            futures = {pool.submit(_tracked, progress, run): run for run in todo}
            for future in as_completed(futures):
                run = futures[future]
                try:
                    wall = future.result()
                    progress.done(f"{run.label}: {_result_line(run)} in {wall:.0f} s")
                except RuntimeError as exc:
                    failures.append(str(exc))
                    progress.done(f"{run.label}: FAILED")
    except KeyboardInterrupt:
        # Ctrl-C reached the runs too (one process group): they stop cleanly; start none of the others.
        # The same command later reruns the unfinished ones.
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    report = set_report(out)
    say = (lambda text: None) if quiet else print
    say(f"arl reproduce {table}: {len(runs) - len(failures)}/{len(runs)} runs finished "
        f"({len(runs) - len(todo)} before); report in {report}")
    for text in failures:
        print(f"arl reproduce: {text}", file=sys.stderr)
    return 1 if failures else 0


def _tracked(progress: SetProgress, run: Planned) -> float:
    progress.started(run.label)
    try:
        return execute(run)
    finally:
        progress.stopped(run.label)


def _result_line(run: Planned) -> str:
    summary = json.loads(run.summary_file.read_text())
    return f"success {summary['final_success_rate']:.3f}, return {summary['final_mean_return']:+.3f}"


class SetProgress:
    """A bar over the whole set when stdout is a terminal (rich), one line per finished run otherwise."""

    def __init__(self, total: int, already: int, quiet: bool) -> None:
        self.quiet = quiet
        self.total, self.count = total, already
        self.running: list[str] = []
        self.lock = threading.Lock()
        self.bar: Any = None
        if not quiet and sys.stdout.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn("[bold]reproduce"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.description}"))
            self.task = self.bar.add_task("", total=total, completed=already)

    def __enter__(self) -> SetProgress:
        if self.bar is not None:
            self.bar.start()
        elif not self.quiet and self.count:
            print(f"{self.count}/{self.total} runs finished before: skipped", flush=True)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.stop()

    def _describe(self) -> None:
        if self.bar is not None:
            self.bar.update(self.task, description="running: " + ", ".join(self.running))

    def started(self, label: str) -> None:
        with self.lock:
            self.running.append(label)
            self._describe()

    def stopped(self, label: str) -> None:
        with self.lock:
            self.running.remove(label)
            self._describe()

    def done(self, line: str) -> None:
        with self.lock:
            self.count += 1
            if self.bar is not None:
                self.bar.console.print(line)
                self.bar.update(self.task, completed=self.count)
            elif not self.quiet:
                print(f"[{self.count}/{self.total}] {line}", flush=True)


def load_set(out: Path) -> tuple[SetSpec, list[Planned]]:
    """The set recorded in ``OUT/reproduce.json`` and its runs."""
    spec = SetSpec(**json.loads((out / "reproduce.json").read_text()))
    return spec, spec.runs(out)


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and standard error (``nan`` for one value)."""
    a = np.asarray(values, dtype=np.float64)
    se = float(a.std(ddof=1) / np.sqrt(len(a))) if len(a) > 1 else float("nan")
    return float(a.mean()), se
