"""Steps per second of each environment, and the Disentangle env's overhead over its pybullet calls.

    .venv/bin/python bench/envs.py            # about 20 s
    .venv/bin/python bench/envs.py --quick    # about 5 s

The maze: uniform random actions from the reset distribution, unwrapped and through ``gym.make``.
Disentangle: uniform random actions from the training starts (most episodes end in a collision within
a few steps, as early in training) and the stored escape paths replayed (long, collision-free episodes,
as late in training). Only ``step`` is timed. The overhead ratio is the step time over the time spent
inside pybullet calls during those steps (the env times each block of pybullet calls itself): 1.0
would mean the env adds nothing to pybullet. The last line is ``env_overhead_ratio: X`` (random
actions and escape replays together).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from common.envs import MAZE_ID
from common.envs.disentangle import Disentangle
from common.envs.maze import ContinuousMaze

STARTS = Path(__file__).resolve().parents[1] / "common" / "envs" / "data" / "disentangle_starts.json"


def random_steps(env: gym.Env, steps: int, seed: int = 0) -> float:
    """Seconds spent in ``step`` over ``steps`` uniform random actions (resets not timed)."""
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    actions = rng.uniform(low, high, size=(steps, *env.action_space.shape)).astype(env.action_space.dtype)
    env.reset(seed=seed)
    spent = 0.0
    for a in actions:
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(a)
        spent += time.perf_counter() - t0
        if terminated or truncated:
            env.reset()
    return spent


def escape_steps(env: Disentangle, repeats: int) -> tuple[float, int]:
    """Seconds spent in ``step`` replaying every stored escape path ``repeats`` times, and the step count."""
    data = json.loads(STARTS.read_text())
    spent, count = 0.0, 0
    for _ in range(repeats):
        for start in data["train"] + data["test"]:
            env.reset(options={"start": np.array(start["q"])})
            for a in np.asarray(start["escape"]["actions"], dtype=np.float32):
                t0 = time.perf_counter()
                env.step(a)
                spent += time.perf_counter() - t0
                count += 1
    return spent, count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps (about 5 s)")
    args = parser.parse_args()
    scale = 1 if args.quick else 4

    maze_steps = 50_000 * scale
    bare = random_steps(ContinuousMaze(), maze_steps)
    made = random_steps(gym.make(MAZE_ID), maze_steps)
    print(f"maze, unwrapped:        {maze_steps / bare:10.0f} steps/s  ({1e6 * bare / maze_steps:6.1f} µs a step)")
    print(f"maze, gym.make:         {maze_steps / made:10.0f} steps/s  ({1e6 * made / maze_steps:6.1f} µs a step)")

    env = Disentangle()
    steps = 2_000 * scale
    env.reset_counters()
    spent_random = random_steps(env, steps)
    bullet_random = env.pybullet_seconds
    env.reset_counters()
    spent_escape, escape_count = escape_steps(env, repeats=scale)
    bullet_escape = env.pybullet_seconds
    env.close()
    for name, spent, bullet, n in (("random actions", spent_random, bullet_random, steps),
                                   ("escape replays", spent_escape, bullet_escape, escape_count)):
        print(f"disentangle, {name}: {n / spent:8.0f} steps/s  ({1e6 * spent / n:6.1f} µs a step, "
              f"{1e6 * bullet / n:6.1f} µs in pybullet, overhead {spent / bullet:.2f})")
    overall = (spent_random + spent_escape) / (bullet_random + bullet_escape)
    print(f"env_overhead_ratio: {overall:.2f}")


if __name__ == "__main__":
    main()
