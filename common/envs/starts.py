"""Start distributions as part of the environment API.

ARL needs three kinds of start, and the actor and the evaluator must never special-case a task to get
them. Every environment this project trains exposes them the same way, through gymnasium's own
``reset(seed=..., options=...)``:

``options={"start": "train"}`` (the default)
    a state drawn from the reset distribution ``mu_R`` (the maze: one cell near the goal; disentangle:
    the 4 training starts).
``options={"start": "eval"}``
    a state drawn from the test distribution (the maze: uniform over every free cell but the goal;
    disentangle: the 4 test starts).
``options={"start": "current"}``
    keep the physical state and restart the episode clock. This is the ARL hand-over: the adversary
    acts ``H_A`` steps, then the protagonist gets a fresh horizon of ``H_P`` steps from wherever the
    adversary left the system, without a reset.
``options={"start": <explicit start>}``
    an explicit start state, as one of the items that ``eval_starts()`` returns (evaluation grids).

and two methods, reached through wrappers with ``env.get_wrapper_attr(name)``:

``eval_starts() -> list``
    a finite, deterministic list of explicit starts that covers the test distribution (the maze: the
    centre of every free cell but the goal; disentangle: the 4 test starts). Evaluation runs one episode from each.
``horizon: int``
    the number of steps of one episode from a start (``H_P``); the env truncates after it.

Steps report ``info["success"]`` (bool): whether the task was solved on that step.

Any other gymnasium task with a box action space gets the same API from :class:`SeededStarts`, whose
start distributions are sets of reset seeds given in config (a gymnasium env can in general only be
placed in a state through its own ``reset``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Final

import gymnasium as gym
import numpy as np

TRAIN: Final = "train"
EVAL: Final = "eval"
CURRENT: Final = "current"
NAMED_STARTS: Final = (TRAIN, EVAL, CURRENT)


def start_from_options(options: dict[str, Any] | None) -> Any:
    """The ``start`` an env's ``reset`` was asked for (``"train"`` when none was given)."""
    if not options:
        return TRAIN
    unknown = set(options) - {"start"}
    if unknown:
        raise ValueError(f"unknown reset options {sorted(unknown)}; the only option is 'start'")
    return options.get("start", TRAIN)


def eval_starts(env: gym.Env) -> list[Any]:
    """The env's finite list of evaluation starts, through any wrappers."""
    return list(env.get_wrapper_attr("eval_starts")())


def horizon(env: gym.Env) -> int:
    """The env's episode length ``H_P``, through any wrappers."""
    return int(env.get_wrapper_attr("horizon"))


class SeededStarts(gym.Wrapper):
    """Gives any gymnasium env with a box action space the start API of this module.

    The reset distribution ``mu_R`` is the env's own reset under one of ``train_seeds``; the test
    distribution is its reset under one of ``eval_seeds``; an explicit start is an integer seed. The
    wrapper owns the episode clock (``horizon`` steps, then truncation), so any ``TimeLimit`` inside is
    removed, and ``"current"`` restarts the clock without touching the inner env.
    """

    def __init__(self, env: gym.Env, horizon: int, train_seeds: Sequence[int], eval_seeds: Sequence[int]):
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"ARL needs a box action space, this env has {env.action_space}")
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1, got {horizon}")
        if not train_seeds or not eval_seeds:
            raise ValueError("train_seeds and eval_seeds must each name at least one seed")
        inner = env
        while isinstance(inner, gym.Wrapper):
            if isinstance(inner, gym.wrappers.TimeLimit):
                env = inner.env  # drop the time limit and what was wrapped around it: we keep time
                break
            inner = inner.env
        super().__init__(env)
        self.horizon = int(horizon)
        self.train_seeds = [int(s) for s in train_seeds]
        self.eval_seeds = [int(s) for s in eval_seeds]
        self._t = 0
        self._rng = np.random.default_rng()
        self._last: tuple[Any, dict[str, Any]] | None = None

    def eval_starts(self) -> list[int]:
        return list(self.eval_seeds)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        start = start_from_options(options)
        self._t = 0
        if isinstance(start, str) and start == CURRENT:
            if self._last is None:
                raise RuntimeError("reset(start='current') before any reset")
            return self._last
        if isinstance(start, str) and start == TRAIN:
            env_seed = int(self._rng.choice(self.train_seeds))
        elif isinstance(start, str) and start == EVAL:
            env_seed = int(self._rng.choice(self.eval_seeds))
        elif isinstance(start, (int, np.integer)) and not isinstance(start, bool):
            env_seed = int(start)
        else:
            raise ValueError(f"unknown start {start!r}: expected one of {NAMED_STARTS} or an integer seed")
        obs, info = self.env.reset(seed=env_seed)
        self._last = (obs, info)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        info = dict(info)
        info.setdefault("success", bool(info.get("is_success", False)))
        truncated = bool(truncated) or self._t >= self.horizon
        self._last = (obs, info)
        return obs, reward, terminated, truncated, info
