"""``arl train``: Algorithm 1 in one process, as the serial wiring of the service's own cores.

The coordinator's, the learners' and the actor's cores (:class:`services.coordinator.state.CoordinatorState`,
:class:`services.learner_core.LearnerCore`, :class:`services.actor.worker.Worker`) run in one thread, wired
by the in-memory bus of :mod:`services.serial` in place of Zenoh: the same phase clock, tickets, credits,
owed-update rule, evaluation rounds and episode worker as ``arl run``, not a second implementation.
This module is what ``arl train`` adds: the run directory's files (``metrics.jsonl``, ``evaluations.json``,
``results.json``, the figures and the protagonist's checkpoint set), written from the episode reports
and evaluation rounds the wiring hands it.

Updates follow Algorithm 1: the role whose phase it is does ``updates_per_step`` gradient steps after
each of its own env steps (once its buffer holds ``learning_starts`` transitions, by the rule of
:class:`common.arl.learner.RoleLearner`); the other role only collects. The actor acts with each
learner's current weights. The adversary's rewards are relabelled with the protagonist's ``V_P`` each
time a batch is sampled.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from common.arl.evaluate import write_figures
from common.arl.instruments import cell_graph, evaluation_instruments, rounded, starts_as_states
from common.arl.run_config import EvalConfig, RunConfig, load_run_config
from common.checkpoint_set import write_set
from common.config import ConfigError, to_dict
from common.envs.factory import make_env
from common.envs.starts import eval_starts, horizon
from common.messages import EpisodeReport, Weights
from common.roles import ADVERSARY, PROTAGONIST
from common.sac.agent import SACAgent, set_torch_threads

__all__ = ["EvalConfig", "RunConfig", "TrainResult", "load_run_config", "train", "train_from_file"]

EVAL_KEYS = ("kind", "starts", "success_rate", "mean_return", "per_start")
"""What an entry of ``evaluations.json`` takes from the coordinator's round (beside iteration, episode,
time and instruments)."""


def train_from_file(config: str | Path, out: str | Path | None = None, seed: int | None = None,
                    overrides: list[str] | tuple[str, ...] = (), quiet: bool = False) -> dict[str, Any]:
    """``arl train``: load the config, train, and return the summary (also in ``OUT/results.json``).

    A ``service`` section (``arl run``'s deployment settings) is checked and otherwise ignored, so the
    same file runs in one process and as the distributed service."""
    from common.service_config import ServiceRunConfig

    cfg: RunConfig = load_run_config(config, overrides, cls=ServiceRunConfig)
    if seed is not None:
        cfg.seed = seed
    run_dir = Path(out) if out else Path("runs") / f"{Path(config).stem}-seed{cfg.seed}"
    return train(cfg, run_dir, quiet=quiet).summary


@dataclass
class TrainResult:
    """What :func:`train` leaves besides its files: the summary and the trained agents."""

    summary: dict[str, Any]
    protagonist: SACAgent
    adversary: SACAgent | None


def train(cfg: RunConfig, run_dir: Path, quiet: bool = False) -> TrainResult:
    """Run Algorithm 1 to the end; write metrics, evaluations, figures and a summary into ``run_dir``."""
    set_torch_threads(1)  # at these sizes a second thread only adds synchronisation (docs/benchmarks.md)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    env = make_env(cfg.env)
    eval_env = make_env(cfg.env, render_mode="rgb_array")
    try:
        return _train(cfg, run_dir, env, eval_env, quiet)
    finally:
        env.close()
        eval_env.close()


def _train(cfg: RunConfig, run_dir: Path, env: Any, eval_env: Any, quiet: bool) -> TrainResult:
    from common.service_config import ServiceRunConfig
    from services.serial import SerialRun

    arl = cfg.arl
    if arl.adversary_horizon > horizon(env):
        raise ConfigError([f"arl.adversary_horizon: {arl.adversary_horizon} exceeds the env's horizon "
                           f"{horizon(env)}"])
    if not isinstance(cfg, ServiceRunConfig):  # the service's settings at their defaults
        cfg = ServiceRunConfig(**{f.name: getattr(cfg, f.name) for f in fields(cfg)})
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    graph = cell_graph(env)
    states = starts_as_states(list(eval_starts(env)), obs_dim)

    def instruments(held: tuple[int, Weights] | None, handovers: list[tuple[float, ...]]) -> dict[str, Any]:
        """V_P (and V_A, alphas, entropies) at the evaluation starts, from the live agents; on a cell graph
        the adversary's optimum and where it handed over (:func:`common.arl.instruments.evaluation_instruments`)."""
        learners = {role: core.learner for role, core in run.learners.items()}
        out = evaluation_instruments(graph, learners[PROTAGONIST].agent.value, states, handovers,
                                     arl.adversary_horizon, cfg.adversary.gamma)
        for role, learner in learners.items():
            out[f"{role}/alpha"] = float(learner.agent.log_alpha.detach().exp())
            if "entropy" in learner.last_losses:
                out[f"{role}/entropy"] = learner.last_losses["entropy"]
        if ADVERSARY in learners and states is not None:
            out["value_adversary"] = rounded(learners[ADVERSARY].agent.value(states))
        return out

    evaluations: list[dict[str, Any]] = []
    started = time.perf_counter()
    totals = {"episodes": 0, "env_steps": 0}
    metrics = (run_dir / "metrics.jsonl").open("w")

    def updates(role: str) -> int:
        return run.learners[role].learner.updates if role in run.learners else 0

    def on_episode(r: EpisodeReport) -> None:
        totals["episodes"] += 1
        totals["env_steps"] += r.adversary_steps + r.protagonist_steps
        record = {"kind": "episode", "episode": totals["episodes"], "iteration": r.iteration, "phase": r.phase,
                  "adversary_return": r.adversary_return, "protagonist_return": r.protagonist_return,
                  "success": r.success, "adversary_steps": r.adversary_steps,
                  "protagonist_steps": r.protagonist_steps,
                  "ended_by_adversary": r.terminated and r.protagonist_steps == 0,
                  "handover": [round(x, 4) for x in r.handover] if r.handover else None,
                  "time_s": time.perf_counter() - started}
        for role, core in run.learners.items():
            record[f"updates_{role}"] = core.learner.updates
            record.update({f"{role}/{k}": v for k, v in core.learner.last_losses.items()})
        metrics.write(json.dumps(record) + "\n")

    def on_evaluation(round_: dict[str, Any]) -> None:
        ev = {k: round_[k] for k in EVAL_KEYS}
        ev.update(iteration=round_["iteration"], episode=round_["episode"], time_s=time.perf_counter() - started,
                  instruments={k: v for k, v in round_["instruments"].items() if k != "value_version"})
        evaluations.append(ev)
        metrics.write(json.dumps({"kind": "eval", **{k: v for k, v in ev.items() if k != "per_start"}}) + "\n")
        metrics.flush()
        if not quiet:
            print(f"iteration {ev['iteration']:4d}/{arl.iterations}  episodes {totals['episodes']:6d}  "
                  f"eval success {ev['success_rate']:.2f}  return {ev['mean_return']:+.3f}  "
                  f"updates P {updates(PROTAGONIST)} A {updates(ADVERSARY)}  "
                  f"{time.perf_counter() - started:7.1f} s", flush=True)

    run = SerialRun(cfg, env, obs_dim, act_dim, on_episode, on_evaluation, instruments)
    with metrics:
        run.run()
    wall = time.perf_counter() - started
    final = evaluations[-1]
    (run_dir / "evaluations.json").write_text(json.dumps(evaluations, indent=1))
    figures = write_figures(eval_env, final, run_dir)
    episodes, env_steps = totals["episodes"], totals["env_steps"]
    summary = {"seed": cfg.seed, "adversary": arl.adversary, "adversary_horizon": arl.adversary_horizon,
               "episodes": episodes, "env_steps": env_steps, "updates_protagonist": updates(PROTAGONIST),
               "updates_adversary": updates(ADVERSARY), "wall_time_s": wall,
               "final_success_rate": final["success_rate"], "final_mean_return": final["mean_return"],
               "figures": figures}
    (run_dir / "results.json").write_text(json.dumps(summary, indent=1))
    protagonist = run.learners[PROTAGONIST].learner.agent
    # A checkpoint set, as arl run's learners write (common/checkpoint_set.py): for later trials
    write_set(run_dir / "checkpoints" / PROTAGONIST, {"agent.npz": protagonist.save_checkpoint},
              meta={"role": PROTAGONIST, "updates": updates(PROTAGONIST)})
    if not quiet:
        print(f"done: {episodes} episodes, {env_steps} env steps in {wall:.1f} s; final success rate from "
              f"{len(final['per_start'])} test starts {final['success_rate']:.2f}; results in {run_dir}")
    return TrainResult(summary, protagonist, run.learners[ADVERSARY].learner.agent if ADVERSARY in run.learners
                       else None)
