"""One role's learner: its SAC agent and replay buffer, trained at a fixed number of updates per transition.

The reference runner keeps one per role, and the learner services will too. ``updates_per_step`` is a
setting, not an accident: each transition stored while the role is learning owes that many gradient
steps (fractions carry over), and they are taken as soon as the buffer holds ``learning_starts``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.sac.agent import SACAgent
from common.sac.config import SACConfig
from common.sac.replay import Batch, ReplayBuffer


class RoleLearner:
    """``agent`` + ``buffer``; ``relabel`` rewrites each sampled batch (the adversary's ``-V_P(s')``)."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig, seed: int,
                 relabel: Callable[[Batch], Batch] | None = None) -> None:
        self.cfg = cfg
        self.agent = SACAgent(obs_dim, act_dim, cfg, seed=seed)
        self.buffer = ReplayBuffer(obs_dim, act_dim, cfg.buffer_size, seed=seed)
        self.relabel = relabel
        self.updates = 0
        self.owed = 0.0
        self.last_losses: dict[str, float] = {}

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray,
            terminated: bool, truncated: bool, learn: bool) -> int:
        """Store one transition; when ``learn``, take the gradient steps it owes. Returns steps taken."""
        self.buffer.add(obs, action, reward, next_obs, terminated, truncated)
        if not learn or len(self.buffer) < self.cfg.learning_starts:
            return 0
        self.owed += self.cfg.updates_per_step
        done = int(self.owed)
        if done:  # one call: the batches of all owed updates sampled (and relabelled) at once
            self.owed -= done
            batch = self.buffer.sample(done * self.cfg.batch_size)
            if self.relabel is not None:
                batch = self.relabel(batch)
            self.last_losses = self.agent.update(batch, n_updates=done)
        self.updates += done
        return done
