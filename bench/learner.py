"""Learner throughput: SAC gradient steps per second, ours (common.sac) against stable-baselines3's SAC.

Both learners train on the *same* fixed replay of random Pendulum-v1 transitions (10,000 of them), with
the same networks ([64, 64] ReLU actor and twin critics), batch 256, the temperature tuned automatically
and the target critics polyak-updated every step. Each is timed over its update loop only (sampling from
its own replay buffer included), in the same process, in alternating rounds (the order flips every
round) so that load from other processes hits both alike. Ours also trains the state-value net ``V_P``
in the same step, which SB3 has no counterpart for.

Two settings, as a learner service runs them: 1 gradient step a call (``updates_per_step: 1``) and 5
(the paper's disentangling setting): SB3 through ``train(gradient_steps=5)``, ours through
``update(buffer.sample(5 * 256), n_updates=5)``. sbx (SB3 on JAX) joins when it is importable (the
optional ``bench`` extra). "ours" is the default config (``sac.fast_impl: cpp``, or ``script`` where the C++
op cannot be built: then its name says so); ``--script``, ``--eager`` (the previous default), ``--plain``
(the autograd reference) and ``--compile`` add our other update paths to the same rounds.

The figure per learner is the median over rounds; a ratio is the median of the per-round ratios. The
LAST two lines are ``learner_vs_sb3: X`` (1 step a call) and ``learner_vs_sb3_utd5: X`` (5 a call), at
the first thread count given.

    .venv/bin/python bench/learner.py                 # 7 rounds x 1000 steps, 1 torch thread
    .venv/bin/python bench/learner.py --quick         # 3 rounds x 300 steps: under a minute
    .venv/bin/python bench/learner.py --threads 1,2   # also at 2 threads (see docs/benchmarks.md)
    .venv/bin/python bench/learner.py --quick --script --eager --plain   # also our other update paths
    .venv/bin/python bench/learner.py --quick --cpu-time   # rounds timed in process CPU time (busy machines)
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.sac.agent import SACAgent
from common.sac.config import SACConfig
from common.sac.replay import ReplayBuffer

HIDDEN = [64, 64]
BATCH = 256
N_TRANSITIONS = 10_000


def random_replay(seed: int) -> dict[str, np.ndarray]:
    """Random-action Pendulum-v1 transitions; actions scaled to [-1, 1] as both learners store them."""
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(seed)
    high = env.action_space.high  # type: ignore[attr-defined]
    data: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "act", "rew", "next", "term", "trunc")}
    obs, _ = env.reset(seed=seed)
    for _ in range(N_TRANSITIONS):
        act = rng.uniform(-1.0, 1.0, size=high.shape).astype(np.float32)
        next_obs, rew, term, trunc, _ = env.step(act * high)
        for k, v in zip(data, (obs, act, rew, next_obs, term, trunc), strict=True):
            data[k].append(np.asarray(v))
        obs = env.reset()[0] if term or trunc else next_obs
    return {k: np.stack(v) for k, v in data.items()}


class Ours:
    """common.sac: one fused step of critics, actor, temperature and value net (or the autograd reference)."""

    def __init__(
        self, data: dict[str, np.ndarray], seed: int, fast: bool = True, compile: bool = False, impl: str | None = None
    ) -> None:
        obs_dim, act_dim = data["obs"].shape[1], data["act"].shape[1]
        self.name = "ours" + ("" if fast else "_plain") + ("_compiled" if compile else f"_{impl}" if impl else "")
        self.buffer = ReplayBuffer(obs_dim, act_dim, N_TRANSITIONS, seed)
        self.buffer.add_batch(data["obs"], data["act"], data["rew"], data["next"], data["term"], data["trunc"])
        cfg = SACConfig(hidden=HIDDEN, batch_size=BATCH, fast=fast, compile=compile)
        if compile:
            cfg.fast_impl = "eager"
        elif impl:
            cfg.fast_impl = impl  # type: ignore[assignment]
        self.agent = SACAgent(obs_dim, act_dim, cfg, seed)
        self.agent.update(self.buffer.sample(BATCH))  # builds / loads the fast path's function
        if cfg.fast and cfg.fast_impl == "cpp" and not self.agent.native:
            self.name += "(fell back to script)"

    def run(self, steps: int, per_call: int) -> None:
        for _ in range(steps // per_call):
            self.agent.update(self.buffer.sample(BATCH * per_call), n_updates=per_call)


class SB3:
    """stable_baselines3.SAC.train(): the library's own gradient-step loop."""

    name = "sb3"
    library = "stable_baselines3"

    def __init__(self, data: dict[str, np.ndarray], seed: int) -> None:
        SAC = importlib.import_module(self.library).SAC
        env = gym.make("Pendulum-v1")
        self.model = SAC(
            "MlpPolicy",
            env,
            policy_kwargs={"net_arch": HIDDEN},
            batch_size=BATCH,
            buffer_size=N_TRANSITIONS,
            learning_starts=0,
            train_freq=1,
            gradient_steps=1,
            seed=seed,
            **self.extra_kwargs(),
        )
        rb = self.model.replay_buffer
        assert rb is not None
        for i in range(N_TRANSITIONS):
            rb.add(
                data["obs"][i : i + 1],
                data["next"][i : i + 1],
                data["act"][i : i + 1],
                data["rew"][i : i + 1],
                data["term"][i : i + 1],
                [{"TimeLimit.truncated": bool(data["trunc"][i])}],
            )
        self.model._setup_learn(total_timesteps=1)  # creates the logger train() writes to

    def extra_kwargs(self) -> dict[str, object]:
        return {"device": "cpu"}

    def run(self, steps: int, per_call: int) -> None:
        for _ in range(steps // per_call):
            self.model.train(gradient_steps=per_call, batch_size=BATCH)


class SBX(SB3):
    """sbx.SAC.train(): SB3's SAC on JAX, its gradient steps in one jit-compiled loop (optional)."""

    name = "sbx"
    library = "sbx"

    def __init__(self, data: dict[str, np.ndarray], seed: int) -> None:
        # one XLA thread, as torch gets one; read when jax initialises its CPU backend
        os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
        super().__init__(data, seed)

    def extra_kwargs(self) -> dict[str, object]:
        return {}


def measure(
    threads: int,
    rounds: int,
    steps: int,
    per_call: int,
    data: dict[str, np.ndarray],
    extra: list[str],
    clock: Callable[[], float] = time.perf_counter,
) -> dict[str, tuple[float, float]]:
    """Median updates/s of each learner and its median per-round ratio to SB3, at ``threads`` torch threads.

    ``clock`` times each round: wall time (``time.perf_counter``), or with ``--cpu-time`` the CPU time of
    this process, all its threads (``time.process_time``; not this thread's alone: JAX runs sbx's steps on
    a thread of its own; the learners run one at a time). On a shared, oversubscribed machine it leaves
    out the time other processes ran instead of this one; caches and a shared core still slow it down."""
    torch.set_num_threads(threads)
    learners: list[Ours | SB3] = [Ours(data, seed=0), SB3(data, seed=0)]
    if "plain" in extra:
        learners.append(Ours(data, seed=0, fast=False))
    for impl in ("cpp", "script", "eager"):
        if impl in extra:
            learners.append(Ours(data, seed=0, impl=impl))
    if "compile" in extra:
        learners.append(Ours(data, seed=0, compile=True))
    if "sbx" in extra:
        learners.append(SBX(data, seed=0))
    for learner in learners:  # warm-up: allocator, lazy init, compilation, first-call costs
        learner.run(max(20, steps // 10) // per_call * per_call, per_call)
    rates: dict[str, list[float]] = {learner.name: [] for learner in learners}
    for r in range(rounds):
        for learner in learners if r % 2 == 0 else learners[::-1]:
            start = clock()
            learner.run(steps, per_call)
            rates[learner.name].append(steps / (clock() - start))
        line = "  ".join(f"{name} {values[-1]:7.1f}/s" for name, values in rates.items())
        print(f"  threads={threads} steps/call={per_call} round {r}: {line}", flush=True)
    return {
        name: (statistics.median(values), statistics.median(v / s for v, s in zip(values, rates["sb3"], strict=True)))
        for name, values in rates.items()
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="3 rounds x 300 steps (under a minute)")
    parser.add_argument("--rounds", type=int, default=None, help="alternating rounds per learner")
    parser.add_argument("--steps", type=int, default=None, help="gradient steps per round (a multiple of 5)")
    parser.add_argument("--threads", default="1", help="comma-separated torch thread counts (default 1)")
    parser.add_argument("--cpu-time", action="store_true", help="time rounds in process CPU time, not wall time")
    parser.add_argument("--plain", action="store_true", help="also our autograd reference path (sac.fast: false)")
    parser.add_argument("--cpp", action="store_true", help="also our C++ fast path (sac.fast_impl: cpp)")
    parser.add_argument("--script", action="store_true", help="also our TorchScript fast path (sac.fast_impl: script)")
    parser.add_argument("--eager", action="store_true", help="also our eager fast path (sac.fast_impl: eager)")
    parser.add_argument("--compile", action="store_true", help="also our eager fast path compiled (sac.compile: true)")
    args = parser.parse_args(argv)
    rounds = args.rounds or (3 if args.quick else 7)
    steps = args.steps or (300 if args.quick else 1000)
    threads = [int(t) for t in args.threads.split(",")]
    extra = [name for name in ("plain", "cpp", "script", "eager", "compile") if getattr(args, name)]
    if importlib.util.find_spec("sbx") is not None:
        extra.append("sbx")
    else:
        print("sbx is not importable (optional `bench` extra): not measured")

    print(f"torch {torch.__version__}, batch {BATCH}, hidden {HIDDEN}, {rounds} rounds x {steps} steps")
    data = random_replay(seed=0)
    clock = time.process_time if args.cpu_time else time.perf_counter
    print(f"rates from {'process CPU' if args.cpu_time else 'wall'} time")
    results = {(t, k): measure(t, rounds, steps, k, data, extra, clock) for t in threads for k in (1, 5)}
    for (t, k), result in results.items():
        line = ", ".join(f"{name} {rate:.1f}/s ({ratio:.2f}x)" for name, (rate, ratio) in result.items())
        print(f"threads={t} steps/call={k}: {line}")
    print(f"learner_vs_sb3: {results[threads[0], 1]['ours'][1]:.2f}")
    print(f"learner_vs_sb3_utd5: {results[threads[0], 5]['ours'][1]:.2f}")


if __name__ == "__main__":
    main()
