"""The single-process reference runner of Algorithm 1.

Small on purpose: the product is the distributed service; this runner is what its tests and benchmarks
are measured against, and what ``arl train`` runs. Everything it does goes through the same pieces the
services use: the episode stepper :class:`common.arl.episode.Episode` (stepped here as an actor's worker
steps it), :class:`common.arl.schedule.PhaseClock`, the SAC
agent and replay buffer of :mod:`common.sac`.

Updates follow Algorithm 1: the role whose phase it is does ``updates_per_step`` gradient steps after
each of its own env steps (once its buffer holds ``learning_starts`` transitions); the other role only
collects. The adversary's rewards are relabelled with the protagonist's current ``V_P`` each time a
batch is sampled.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from common.arl.episode import (
    ADVERSARY,
    PROTAGONIST,
    Episode,
    EpisodeResult,
    Policy,
    action_mapper,
    explore,
    random_policy,
)
from common.arl.evaluate import evaluate, write_figures
from common.arl.instruments import cell_graph, evaluation_instruments, rounded, starts_as_states
from common.arl.learner import RoleLearner, role_seed
from common.arl.relabel import relabel_adversary
from common.arl.run_config import EvalConfig, RunConfig, load_run_config

__all__ = ["EvalConfig", "RunConfig", "TrainResult", "load_run_config", "train", "train_from_file"]
from common.arl.schedule import PhaseClock
from common.checkpoint_set import write_set
from common.config import ConfigError, to_dict
from common.envs.factory import make_env
from common.envs.starts import horizon
from common.roles import adversary_acts, learners_for
from common.sac.agent import SACAgent, set_torch_threads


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
    arl = cfg.arl
    if arl.adversary_horizon > horizon(env):
        raise ConfigError([f"arl.adversary_horizon: {arl.adversary_horizon} exceeds the env's horizon "
                           f"{horizon(env)}"])
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    rng = np.random.default_rng(cfg.seed)
    protagonist = RoleLearner(obs_dim, act_dim, cfg.protagonist, seed=role_seed(cfg.seed, PROTAGONIST))
    learners = {PROTAGONIST: protagonist}
    if ADVERSARY in learners_for(cfg):
        learners[ADVERSARY] = RoleLearner(obs_dim, act_dim, cfg.adversary, seed=role_seed(cfg.seed, ADVERSARY),
                                          relabel=lambda batch: relabel_adversary(batch, protagonist.agent.vf))
    clock = PhaseClock(arl.adversary_episodes, arl.protagonist_episodes, arl.iterations)
    to_env = action_mapper(env.action_space)

    def protagonist_act(obs: np.ndarray) -> np.ndarray:
        return protagonist.agent.act(obs, deterministic=False)

    adversary: Policy | None = None
    if ADVERSARY in learners:
        adversary_agent = learners[ADVERSARY].agent

        def adversary_act(obs: np.ndarray) -> np.ndarray:
            return adversary_agent.act(obs, deterministic=False)
        adversary = explore(adversary_act, act_dim, arl.adversary_epsilon, rng)
    elif adversary_acts(cfg):  # it acts and learns nothing: the random adversary (the RA baseline)
        adversary = random_policy(act_dim, rng)

    def value(obs: np.ndarray) -> float:
        return float(protagonist.agent.value(obs[None])[0])

    def adversary_updates() -> int:
        return learners[ADVERSARY].updates if ADVERSARY in learners else 0

    graph = cell_graph(env)
    handovers: list[Any] = []  # hand-over states since the last evaluation

    def instruments(ev: dict[str, Any]) -> dict[str, Any]:
        """V_P (and V_A, alphas, entropies) at the evaluation starts; on a cell graph the adversary's
        optimum and where it handed over (:func:`common.arl.instruments.evaluation_instruments`)."""
        starts = starts_as_states([p["start"] for p in ev["per_start"]], obs_dim)
        out = evaluation_instruments(graph, protagonist.agent.value, starts, handovers, arl.adversary_horizon,
                                     cfg.adversary.gamma)
        for role, learner in learners.items():
            out[f"{role}/alpha"] = float(learner.agent.log_alpha.detach().exp())
            if "entropy" in learner.last_losses:
                out[f"{role}/entropy"] = learner.last_losses["entropy"]
        if ADVERSARY in learners and starts is not None:
            out["value_adversary"] = rounded(learners[ADVERSARY].agent.value(starts))
        handovers.clear()
        return out

    metrics_path = run_dir / "metrics.jsonl"
    evaluations: list[dict[str, Any]] = []
    started = time.perf_counter()
    episode = 0
    env_steps = 0
    with metrics_path.open("w") as metrics:
        while not clock.done:
            iteration, phase = clock.iteration, clock.phase
            acting_adversary = adversary
            if adversary is not None and arl.random_adversary_episode(phase, rng):
                acting_adversary = explore(adversary, act_dim, 1.0, rng)  # uniform decisions this episode
            h_a = arl.draw_adversary_horizon(rng)
            if h_a > 0 and acting_adversary is None:
                raise ValueError("adversary_horizon > 0 needs an adversary policy")
            ep = Episode(env, h_a, value, seed=int(rng.integers(2**31)),
                         adversary_repeat=arl.adversary_action_repeat, to_env=to_env)
            policies = {PROTAGONIST: protagonist_act, ADVERSARY: acting_adversary}
            while (role := ep.role) is not None:
                t = ep.step(policies[role](ep.obs))  # type: ignore[misc]
                learner = learners.get(role)
                if learner is not None:  # a random adversary learns nothing and keeps no data
                    learner.add(t.obs, t.action, t.reward, t.next_obs, t.terminated, t.truncated,
                                learn=role == phase)
            result: EpisodeResult = ep.result()
            episode += 1
            env_steps += result.adversary_steps + result.protagonist_steps
            record = {"kind": "episode", "episode": episode, "iteration": iteration, "phase": phase,
                      "adversary_return": result.adversary_return,
                      "protagonist_return": result.protagonist_return, "success": result.success,
                      "adversary_steps": result.adversary_steps, "protagonist_steps": result.protagonist_steps,
                      "ended_by_adversary": result.ended_by_adversary,
                      "handover": None if result.handover is None else [round(float(x), 4) for x in result.handover],
                      "time_s": time.perf_counter() - started}
            for role, learner in learners.items():
                record[f"updates_{role}"] = learner.updates
                record.update({f"{role}/{k}": v for k, v in learner.last_losses.items()})
            metrics.write(json.dumps(record) + "\n")
            handovers.append(record["handover"])
            iteration_ended = clock.record(iteration, phase) and (clock.done or clock.iteration != iteration)
            if not iteration_ended:
                continue
            every = cfg.eval.every_iterations
            if clock.done or (every and clock.iteration % every == 0):
                ev = evaluate(eval_env, lambda o: protagonist.agent.act(o, deterministic=True))
                ev.update(iteration=clock.iteration, episode=episode, time_s=time.perf_counter() - started)
                ev["instruments"] = instruments(ev)
                evaluations.append(ev)
                metrics.write(json.dumps({"kind": "eval", **{k: v for k, v in ev.items() if k != "per_start"}})
                              + "\n")
                metrics.flush()
                if not quiet:
                    print(f"iteration {clock.iteration:4d}/{arl.iterations}  episodes {episode:6d}  "
                          f"eval success {ev['success_rate']:.2f}  return {ev['mean_return']:+.3f}  "
                          f"updates P {protagonist.updates} A {adversary_updates()}  "
                          f"{time.perf_counter() - started:7.1f} s", flush=True)

    wall = time.perf_counter() - started
    final = evaluations[-1]
    (run_dir / "evaluations.json").write_text(json.dumps(evaluations, indent=1))
    figures = write_figures(eval_env, final, run_dir)
    summary = {"seed": cfg.seed, "adversary": arl.adversary, "adversary_horizon": arl.adversary_horizon,
               "episodes": episode, "env_steps": env_steps, "updates_protagonist": protagonist.updates,
               "updates_adversary": adversary_updates(), "wall_time_s": wall,
               "final_success_rate": final["success_rate"], "final_mean_return": final["mean_return"],
               "figures": figures}
    (run_dir / "results.json").write_text(json.dumps(summary, indent=1))
    # A checkpoint set, as arl run's learners write (common/checkpoint_set.py): for later trials
    write_set(run_dir / "checkpoints" / PROTAGONIST, {"agent.npz": protagonist.agent.save_checkpoint},
              meta={"role": PROTAGONIST, "updates": protagonist.updates})
    if not quiet:
        print(f"done: {episode} episodes, {env_steps} env steps in {wall:.1f} s; final success rate from "
              f"{len(final['per_start'])} test starts {final['success_rate']:.2f}; results in {run_dir}")
    return TrainResult(summary, protagonist.agent, learners[ADVERSARY].agent if ADVERSARY in learners else None)

