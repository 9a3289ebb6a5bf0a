"""Build an environment from its config, inside the process that uses it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from common.envs import register_envs
from common.envs.starts import SeededStarts


@dataclass
class EnvConfig:
    """Which task to run.

    ``id`` is a gymnasium id; ``kwargs`` go to its constructor (each of our envs validates its own and
    rejects unknown keys). For a task that is not one of ours, ``horizon``, ``train_seeds`` and
    ``eval_seeds`` give it the start API (see :class:`common.envs.starts.SeededStarts`).
    """

    id: str = "arl/ContinuousMaze-v0"
    kwargs: dict[str, Any] = field(default_factory=dict)
    horizon: int | None = None
    train_seeds: list[int] = field(default_factory=list)
    eval_seeds: list[int] = field(default_factory=list)

    def validate(self) -> list[str]:
        errors = []
        if not self.id.startswith("arl/"):
            if self.horizon is None or self.horizon < 1:
                errors.append("horizon: a task that is not one of arl/* needs a horizon of at least 1")
            if not self.train_seeds:
                errors.append("train_seeds: a task that is not one of arl/* needs its reset seeds")
            if not self.eval_seeds:
                errors.append("eval_seeds: a task that is not one of arl/* needs its test seeds")
        elif self.horizon is not None or self.train_seeds or self.eval_seeds:
            errors.append("horizon/train_seeds/eval_seeds: only for tasks that are not arl/*; "
                          "set an arl task's starts in its kwargs")
        return errors


def make_env(cfg: EnvConfig, render_mode: str | None = None) -> gym.Env:
    """A fresh env with the start API of :mod:`common.envs.starts`."""
    register_envs()
    kwargs = dict(cfg.kwargs)
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    env = gym.make(cfg.id, **kwargs)
    if not cfg.id.startswith("arl/"):
        assert cfg.horizon is not None
        env = SeededStarts(env, cfg.horizon, cfg.train_seeds, cfg.eval_seeds)
    return env
