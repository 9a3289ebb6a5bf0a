"""``arl demo``: step both of the paper's environments with random actions and write pictures of them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.arl.episode import random_policy, run_episode
from common.envs import DISENTANGLE_ID, MAZE_ID
from common.envs.factory import EnvConfig, make_env
from common.envs.render import write_png
from common.envs.starts import EVAL, TRAIN


def demo(out: str | Path = "runs/demo", episodes: int = 3, seed: int = 0) -> None:
    """Run ``episodes`` random episodes per env from each start distribution; save a picture of each start."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for env_id in (MAZE_ID, DISENTANGLE_ID):
        env = make_env(EnvConfig(id=env_id), render_mode="rgb_array")
        try:
            act_dim = int(np.prod(env.action_space.shape or ()))
            policy = random_policy(act_dim, rng)
            name = env_id.split("/")[1].split("-")[0].lower()
            for start in (TRAIN, EVAL):
                steps = 0
                successes = 0
                for i in range(episodes):
                    result = run_episode(env, policy, start=start, seed=int(rng.integers(2**31)))
                    steps += result.protagonist_steps
                    successes += int(result.success)
                    if i == 0:
                        env.reset(seed=seed, options={"start": start})
                        path = out / f"{name}-{start}.png"
                        write_png(path, np.asarray(env.render()))
                print(f"{env_id:24s} start={start:5s}  {episodes} random episodes, {steps:4d} steps, "
                      f"{successes} solved; picture: {out / f'{name}-{start}.png'}")
        finally:
            env.close()
