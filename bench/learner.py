"""Learner throughput: SAC gradient steps per second, ours (common.sac) against stable-baselines3's SAC.

Both learners train on the *same* fixed replay of random Pendulum-v1 transitions (10,000 of them), with
the same networks ([64, 64] ReLU actor and twin critics), batch 256, one gradient step per call, the
temperature tuned automatically and the target critics polyak-updated every step. Each is timed over its
update loop only (sampling from its own replay buffer included), in the same process, in alternating
rounds (the order flips every round) so that load from other processes hits both alike. Ours also
trains the state-value net ``V_P`` in the same step, which SB3 has no counterpart for.

The figure per learner is the median over rounds; the ratio is the median of the per-round ratios.
The LAST line printed is ``learner_vs_sb3: X`` (ours / SB3, at the first thread count given).

    .venv/bin/python bench/learner.py                 # 7 rounds x 1000 steps, 1 torch thread
    .venv/bin/python bench/learner.py --quick         # 3 rounds x 300 steps: under a minute
    .venv/bin/python bench/learner.py --threads 1,2   # also at 2 threads (see docs/benchmarks.md)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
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
    """common.sac: one fused step of critics, actor, temperature and value net."""

    name = "ours"

    def __init__(self, data: dict[str, np.ndarray], seed: int) -> None:
        obs_dim, act_dim = data["obs"].shape[1], data["act"].shape[1]
        self.buffer = ReplayBuffer(obs_dim, act_dim, N_TRANSITIONS, seed)
        self.buffer.add_batch(data["obs"], data["act"], data["rew"], data["next"], data["term"], data["trunc"])
        self.agent = SACAgent(obs_dim, act_dim, SACConfig(hidden=HIDDEN, batch_size=BATCH), seed)

    def run(self, steps: int) -> None:
        for _ in range(steps):
            self.agent.update(self.buffer.sample(BATCH))


class SB3:
    """stable_baselines3.SAC.train(): the library's own gradient-step loop."""

    name = "sb3"

    def __init__(self, data: dict[str, np.ndarray], seed: int) -> None:
        from stable_baselines3 import SAC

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
            device="cpu",
            seed=seed,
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

    def run(self, steps: int) -> None:
        self.model.train(gradient_steps=steps, batch_size=BATCH)


def measure(threads: int, rounds: int, steps: int, data: dict[str, np.ndarray]) -> tuple[float, float, float]:
    """Median updates/s of ours and SB3, and the median per-round ratio, at ``threads`` torch threads."""
    torch.set_num_threads(threads)
    learners = [Ours(data, seed=0), SB3(data, seed=0)]
    for learner in learners:  # warm-up: allocator, lazy init, first-call costs
        learner.run(max(20, steps // 10))
    rates: dict[str, list[float]] = {"ours": [], "sb3": []}
    for r in range(rounds):
        for learner in learners if r % 2 == 0 else learners[::-1]:
            start = time.perf_counter()
            learner.run(steps)
            rates[learner.name].append(steps / (time.perf_counter() - start))
        print(f"  threads={threads} round {r}: ours {rates['ours'][-1]:7.1f}/s  sb3 {rates['sb3'][-1]:7.1f}/s")
    ratios = [o / s for o, s in zip(rates["ours"], rates["sb3"], strict=True)]
    return statistics.median(rates["ours"]), statistics.median(rates["sb3"]), statistics.median(ratios)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="3 rounds x 300 steps (under a minute)")
    parser.add_argument("--rounds", type=int, default=None, help="alternating rounds per learner")
    parser.add_argument("--steps", type=int, default=None, help="gradient steps per round")
    parser.add_argument("--threads", default="1", help="comma-separated torch thread counts (default 1)")
    args = parser.parse_args(argv)
    rounds = args.rounds or (3 if args.quick else 7)
    steps = args.steps or (300 if args.quick else 1000)
    threads = [int(t) for t in args.threads.split(",")]

    print(f"torch {torch.__version__}, batch {BATCH}, hidden {HIDDEN}, {rounds} rounds x {steps} steps")
    data = random_replay(seed=0)
    results = {}
    for t in threads:
        results[t] = measure(t, rounds, steps, data)
    for t, (ours, sb3, ratio) in results.items():
        print(f"threads={t}: ours {ours:.1f} updates/s, sb3 {sb3:.1f} updates/s, ratio {ratio:.2f}")
    print(f"learner_vs_sb3: {results[threads[0]][2]:.2f}")


if __name__ == "__main__":
    main()
