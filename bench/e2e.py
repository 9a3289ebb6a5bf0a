"""End to end: the ASAC maze through ``arl run`` against the same algorithm as a plain stable-baselines3 loop.

Ours is the README's main command, ``arl run configs/maze.yaml`` (4,000 episodes: ``arl.iterations=200``
x (10 adversary + 10 protagonist episodes)), as a subprocess with ``--actors`` actors, both learners,
the coordinator and its router on this machine; its wall time is the command's, start-up and shut-down
included.

Theirs is what a user would write today without arl: one process, two ``stable_baselines3.SAC`` models
(protagonist and adversary) stepped by hand in Algorithm 1's loop, with the run's config: the same env,
``H_A``, the adversary's action repeat, ``K_A``/``K_P`` episodes a phase, iterations, networks, batch
size, learning rates, ``gamma``, ``tau``, initial entropy weight, ``learning_starts`` and updates per
own-phase env step (``model.train(gradient_steps=1)`` after each step of the role whose phase it is),
and the same evaluation rounds (deterministic protagonist from every evaluation start, every
``eval.every_iterations``). The episode itself is :func:`common.arl.episode.run_episode` (its definition
of an ARL episode, with SB3's ``predict`` as the policies), so both sides run the very same episodes;
the adversary's reward is relabelled at sampling, as in arl, with SB3's own soft state value of the
protagonist (``min_i Q_i(s', a') - alpha log pi(a'|s')``, ``a' ~ pi(s')``: SB3's SAC has no ``V_P`` net).
It runs with one torch thread, as each of our learners does (two threads are slower at these sizes:
docs/benchmarks.md).

The LAST line is ``e2e_vs_sb3_loop: X``: the SB3 loop's wall time over ``arl run``'s. The counts (episodes,
updates per role, env steps) and final success rates of both are printed before it: episode lengths
depend on what each protagonist learns, so the updates are equal in rule, not to the unit.

    .venv/bin/python bench/e2e.py                    # 4,000 episodes each (minutes)
    .venv/bin/python bench/e2e.py --iterations 50    # 1,000 episodes each
    .venv/bin/python bench/e2e.py --quick            # 2 iterations, learning from 32 transitions
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.arl.episode import ADVERSARY, PROTAGONIST, explore, random_policy, run_episode  # noqa: E402
from common.arl.evaluate import evaluate  # noqa: E402
from common.arl.schedule import PhaseClock  # noqa: E402
from common.envs.factory import make_env  # noqa: E402
from common.sac.config import SACConfig  # noqa: E402
from common.service_config import ServiceRunConfig, load_service_config  # noqa: E402

CONFIG = ROOT / "configs" / "maze.yaml"
QUICK = ["arl.iterations=2", "eval.every_iterations=0", "protagonist.learning_starts=32",
         "adversary.learning_starts=32"]


def run_ours(config: Path, overrides: list[str], actors: int, out: Path) -> dict[str, Any]:
    """``arl run`` as a user starts it; wall time of the whole command, counts from its metrics."""
    sets = [*overrides, f"service.actors={actors}", "service.router_port=0"]  # 0: a free port
    cmd = [sys.executable, "-m", "common.cli", "run", str(config), "--quiet", "--out", str(out)]
    for s in sets:
        cmd += ["--set", s]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    start, cpu_before = time.perf_counter(), _children_cpu_s()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    cpu = _children_cpu_s() - cpu_before  # every service: arl run waits for each, this process for it
    if proc.returncode != 0:
        raise SystemExit(f"arl run failed ({proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    episodes, steps, updates = 0, {ADVERSARY: 0, PROTAGONIST: 0}, {ADVERSARY: 0, PROTAGONIST: 0}
    with (out / "metrics.jsonl").open() as f:
        for line in f:
            rec = json.loads(line)
            if rec.get("kind") == "episode" and rec.get("counted"):
                episodes += 1
                for role in steps:
                    steps[role] += int(rec[f"{role}_steps"])
            elif rec.get("kind") == "progress":
                for name, learner in rec.get("learners", {}).items():
                    updates[name.removeprefix("learner_")] = int(learner["updates"])
    summary = json.loads((out / "summary.json").read_text())
    return {"wall_s": wall, "cpu_s": cpu, "episodes": episodes, "env_steps": steps, "updates": updates,
            "success": summary["final_success_rate"]}


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


class Role:
    """One role as an SB3 user builds it: a ``stable_baselines3.SAC`` with the role's settings."""

    def __init__(self, env: gym.Env, cfg: SACConfig, seed: int, replay_class: type | None = None) -> None:
        from stable_baselines3 import SAC

        self.cfg = cfg
        self.model = SAC("MlpPolicy", env, learning_rate=cfg.lr, buffer_size=min(cfg.buffer_size, 1_000_000),
                         learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=cfg.tau,
                         gamma=cfg.gamma, train_freq=1, gradient_steps=1,
                         ent_coef=f"auto_{cfg.init_alpha}" if cfg.autotune_alpha else cfg.init_alpha,
                         target_entropy=cfg.resolved_target_entropy(int(np.prod(env.action_space.shape))),
                         policy_kwargs={"net_arch": list(cfg.hidden)}, seed=seed, device="cpu",
                         **({"replay_buffer_class": replay_class} if replay_class is not None else {}))
        self.model._setup_learn(total_timesteps=1)  # the logger that train() writes to
        self.updates = 0
        self.owed = 0.0

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        return self.model.predict(obs, deterministic=deterministic)[0]

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, terminated: bool,
            truncated: bool, learn: bool) -> None:
        rb = self.model.replay_buffer
        assert rb is not None
        rb.add(obs[None], next_obs[None], action[None], np.array([reward]), np.array([terminated or truncated]),
               [{"TimeLimit.truncated": truncated and not terminated}])
        if not learn or rb.size() < self.cfg.learning_starts:
            return
        self.owed += self.cfg.updates_per_step
        if (n := int(self.owed)) > 0:
            self.owed -= n
            self.model.train(gradient_steps=n, batch_size=self.cfg.batch_size)
            self.updates += n


def relabelling_buffer(protagonist: Any) -> type:
    """An SB3 replay buffer whose samples carry ``r_A = -V_P(s')`` on non-terminal transitions, ``V_P`` the
    protagonist's soft state value from SB3's actor and critics (as arl relabels at sampling)."""
    from stable_baselines3.common.buffers import ReplayBuffer

    class Relabelled(ReplayBuffer):  # type: ignore[misc]
        def sample(self, batch_size: int, env: Any = None) -> Any:
            batch = super().sample(batch_size, env)
            model = protagonist["model"]
            with torch.no_grad():
                actions, log_prob = model.actor.action_log_prob(batch.next_observations)
                q = torch.cat(model.critic(batch.next_observations, actions), dim=1).min(dim=1, keepdim=True).values
                alpha = model.log_ent_coef.exp() if model.log_ent_coef is not None else model.ent_coef_tensor
                value = q - alpha * log_prob.reshape(-1, 1)
            return batch._replace(rewards=torch.where(batch.dones > 0.5, batch.rewards, -value))

    return Relabelled


def rescaled(env: gym.Env) -> gym.Env:
    """``env`` taking actions in ``[-1, 1]`` (the identity where its box is that already, as the maze's)."""
    box = env.action_space
    assert isinstance(box, gym.spaces.Box)
    ones = np.ones(box.shape, dtype=np.float32)
    return gym.wrappers.RescaleAction(env, -ones, ones)


def run_sb3_loop(cfg: ServiceRunConfig) -> dict[str, Any]:
    """Algorithm 1 on two SB3 SACs in one process (see the module's docstring)."""
    torch.set_num_threads(1)
    arl = cfg.arl
    env, eval_env = (rescaled(make_env(cfg.env)) for _ in range(2))  # SB3 stores actions in [-1, 1]
    act_dim = int(np.prod(env.action_space.shape))
    rng = np.random.default_rng(cfg.seed)
    start, cpu_start = time.perf_counter(), time.process_time()
    roles = {PROTAGONIST: Role(env, cfg.protagonist, cfg.seed)}
    if arl.adversary == "sac":
        holder = {"model": roles[PROTAGONIST].model}
        roles[ADVERSARY] = Role(env, cfg.adversary, cfg.seed + 1, relabelling_buffer(holder))
    clock = PhaseClock(arl.adversary_episodes, arl.protagonist_episodes, arl.iterations)
    adversary = None
    if ADVERSARY in roles:
        adversary = explore(roles[ADVERSARY].act, act_dim, arl.adversary_epsilon, rng)
    elif arl.adversary == "random":
        adversary = random_policy(act_dim, rng)

    def sink(role: str, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray,
             terminated: bool, truncated: bool) -> None:
        if role in roles:
            roles[role].add(obs, action, reward, next_obs, terminated, truncated, learn=role == clock.phase)

    episodes, steps, success = 0, {ADVERSARY: 0, PROTAGONIST: 0}, 0.0
    while not clock.done:
        iteration, phase = clock.iteration, clock.phase
        acting = adversary
        if adversary is not None and arl.random_adversary_episode(phase, rng):
            acting = explore(adversary, act_dim, 1.0, rng)
        result = run_episode(env, roles[PROTAGONIST].act, acting, arl.draw_adversary_horizon(rng), None, sink,
                             seed=int(rng.integers(2**31)), adversary_repeat=arl.adversary_action_repeat)
        episodes += 1
        steps[ADVERSARY] += result.adversary_steps
        steps[PROTAGONIST] += result.protagonist_steps
        if clock.record(iteration, phase) and (clock.done or clock.iteration != iteration):
            every = cfg.eval.every_iterations
            if clock.done or (every and clock.iteration % every == 0):
                success = evaluate(eval_env, lambda o: roles[PROTAGONIST].act(o, deterministic=True))["success_rate"]
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    env.close()
    eval_env.close()
    return {"wall_s": wall, "cpu_s": cpu, "episodes": episodes, "env_steps": steps,
            "updates": {role: r.updates for role, r in roles.items()}, "success": success}


class LoadSampler:
    """The machine's 1-minute load average, sampled every few seconds while the block runs ("min-max")."""

    def __init__(self, every_s: float = 5.0) -> None:
        self.every_s, self.samples = every_s, [os.getloadavg()[0]]
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(self.every_s):
            self.samples.append(os.getloadavg()[0])

    def __enter__(self) -> LoadSampler:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()
        self.samples.append(os.getloadavg()[0])

    def __str__(self) -> str:
        return f"{min(self.samples):.1f}-{max(self.samples):.1f}"


def describe(name: str, r: dict[str, Any]) -> str:
    updates = ", ".join(f"{role} {n}" for role, n in sorted(r["updates"].items()))
    steps = ", ".join(f"{role} {n}" for role, n in sorted(r["env_steps"].items()))
    return (f"{name}: {r['wall_s']:.1f} s ({r['cpu_s']:.1f} CPU s), {r['episodes']} episodes, "
            f"env steps ({steps}), updates ({updates}), final success {r['success']:.2f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--config", type=Path, default=CONFIG)
    parser.add_argument("--iterations", type=int, default=None, help="arl.iterations (default: the config's, 200)")
    parser.add_argument("--actors", type=int, default=2, help="arl run's actors (default 2)")
    parser.add_argument("--quick", action="store_true", help="2 iterations, learning from 32 transitions")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override (both)")
    args = parser.parse_args(argv)
    overrides = [*(QUICK if args.quick else []), *args.set]
    if args.iterations is not None:
        overrides.append(f"arl.iterations={args.iterations}")
    cfg = load_service_config(args.config, overrides)  # the same config for both (arl run re-reads it)
    print(f"{' '.join([args.config.name, *overrides])}: {cfg.arl.total_episodes} episodes, "
          f"{args.actors} actors", flush=True)
    with tempfile.TemporaryDirectory(prefix="arl-e2e-") as tmp, LoadSampler() as load:
        ours = run_ours(args.config, overrides, args.actors, Path(tmp) / "run")
    print(describe("arl run", ours) + f"; load average {load}", flush=True)
    with LoadSampler() as load:
        theirs = run_sb3_loop(cfg)
    print(describe("sb3 loop", theirs) + f"; load average {load}", flush=True)
    # On a busy machine the 7 processes of arl run get a larger share of the cores than the loop's one:
    # the CPU seconds say what each did, the wall times what a user waits.
    print(f"sb3 loop CPU s / arl run CPU s: {theirs['cpu_s'] / ours['cpu_s']:.2f}")
    # Episode lengths follow what each protagonist (and adversary) learns, so the update counts differ:
    # wall time per gradient step (both roles together) compares the two at equal work.
    per_update = {name: r["wall_s"] / max(1, sum(r["updates"].values())) for name, r in (("ours", ours),
                                                                                         ("theirs", theirs))}
    print(f"sb3 loop / arl run, wall time per update: {per_update['theirs'] / per_update['ours']:.2f}")
    print(f"e2e_vs_sb3_loop: {theirs['wall_s'] / ours['wall_s']:.2f}")


if __name__ == "__main__":
    main()
