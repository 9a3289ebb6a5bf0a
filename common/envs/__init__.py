"""The environments: the paper's two tasks, and the start-distribution API every task exposes.

Importing this package registers ``arl/ContinuousMaze-v0`` and ``arl/Disentangle-v0`` with gymnasium
(gymnasium also finds them through the ``gymnasium.envs`` entry point of this project).
"""

from __future__ import annotations

import gymnasium as gym

MAZE_ID = "arl/ContinuousMaze-v0"
DISENTANGLE_ID = "arl/Disentangle-v0"


def register_envs() -> None:
    """Register the project's environments with gymnasium (idempotent)."""
    # No max_episode_steps: each env keeps its own clock, which reset(start="current") restarts at the
    # ARL hand-over (see common/envs/starts.py). A TimeLimit outside would count the adversary's steps.
    if MAZE_ID not in gym.registry:
        gym.register(MAZE_ID, entry_point="common.envs.maze:ContinuousMaze")
    if DISENTANGLE_ID not in gym.registry:
        gym.register(DISENTANGLE_ID, entry_point="common.envs.disentangle:Disentangle")


register_envs()
