"""One ARL episode: the adversary acts ``H_A`` steps from a reset state, then the protagonist ``H_P``.

This is the one place that defines what an episode is; the reference runner and the distributed actor
both call :func:`run_episode`, and only differ in what they do with each transition (``sink``).

Rules, chosen here and documented in ``docs/algorithm.md``:

- Policies act in ``[-1, 1]^d``; :func:`to_env_action` maps that onto the env's box. Transitions store
  the policy-space action.
- The adversary's reward is ``r_A = -V_P(s') + c``. The learner recomputes ``-V_P(s')`` whenever it
  samples (``V_P`` keeps changing while the data sits in the replay buffer), so the transition handed to
  the sink carries only ``c`` (:func:`adversary_stored_reward`); the full reward at collection time goes
  into the episode's ``adversary_return``, for reports. ``c`` is 0, except when the adversary's step
  ends the task in failure (a terminal step without success: a collision in disentangling): then ``c``
  is that step's task reward, so the adversary pays what the crash would cost the protagonist and is never paid for it.
- The adversary's transitions are never terminal for the adversary: its MDP has a fixed horizon, and
  a task terminal it reaches (the maze's goal, a collision) ends the episode but is stored as a
  truncation (bootstrapped). Were it terminal, ending the episode early would be a way to escape the
  negative rewards ``-V_P`` of the states that follow, and an adversary learns within a few updates
  to drive into the goal. Its last step within ``H_A`` is a truncation too.
- When the adversary's step reaches a task terminal, the protagonist does not act in that episode.
- The protagonist then acts from the adversary's last state with a fresh horizon, through
  ``reset(options={"start": "current"})`` (no physical reset), on the task's own reward.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, Protocol

import gymnasium as gym
import numpy as np

from common.envs.starts import CURRENT, TRAIN, horizon

ADVERSARY: Final = "adversary"
PROTAGONIST: Final = "protagonist"

Policy = Callable[[np.ndarray], np.ndarray]
"""Maps one observation to one action in ``[-1, 1]^act_dim``."""
ValueFn = Callable[[np.ndarray], float]
"""The protagonist's state value ``V_P`` of one observation."""


class Sink(Protocol):
    """Receives each transition as it happens. For the adversary, ``reward`` is the part ``c`` that is
    stored (:func:`adversary_stored_reward`); the learner adds ``-V_P(s')`` when it samples."""

    def __call__(self, role: str, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray,
                 terminated: bool, truncated: bool) -> None: ...


@dataclass
class EpisodeResult:
    """What one episode did; ``start`` is what the env was reset with."""

    start: Any
    adversary_steps: int
    protagonist_steps: int
    adversary_return: float
    protagonist_return: float
    success: bool
    ended_by_adversary: bool


def adversary_stored_reward(task_reward: float, terminated: bool, success: bool) -> float:
    """The part ``c`` of the adversary's reward ``-V_P(s') + c`` that travels with its transition."""
    return float(task_reward) if terminated and not success else 0.0


def to_env_action(action: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    """Map a policy action in ``[-1, 1]^d`` onto the box ``space`` (affine; clipped)."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    return (low + (a + 1.0) * 0.5 * (high - low)).astype(space.dtype)


def random_policy(act_dim: int, rng: np.random.Generator) -> Policy:
    """The RA baseline's adversary: uniform over ``[-1, 1]^act_dim``."""
    return lambda _obs: rng.uniform(-1.0, 1.0, size=act_dim).astype(np.float32)


def run_episode(
    env: gym.Env,
    protagonist: Policy,
    adversary: Policy | None = None,
    adversary_horizon: int = 0,
    value: ValueFn | None = None,
    sink: Sink | None = None,
    start: Any = TRAIN,
    seed: int | None = None,
) -> EpisodeResult:
    """Run one ARL episode and hand every transition to ``sink(role, ...)`` as it happens.

    With ``adversary_horizon == 0`` (plain SAC, and evaluation) the protagonist acts from the start.
    ``value`` gives the adversary's reward ``-V_P(s')`` at collection time (0 when not given).
    """
    space = env.action_space
    assert isinstance(space, gym.spaces.Box)
    H_P = horizon(env)
    if adversary_horizon > H_P:
        raise ValueError(f"adversary_horizon {adversary_horizon} exceeds the env's horizon {H_P}")
    if adversary_horizon > 0 and adversary is None:
        raise ValueError("adversary_horizon > 0 needs an adversary policy")

    obs, _ = env.reset(seed=seed, options={"start": start})
    adv_return = 0.0
    adv_steps = 0
    for t in range(adversary_horizon):
        assert adversary is not None
        action = np.asarray(adversary(obs), dtype=np.float32)
        next_obs, reward, terminated, truncated, info = env.step(to_env_action(action, space))
        adv_steps += 1
        extra = adversary_stored_reward(float(reward), bool(terminated), bool(info.get("success", False)))
        adv_reward = extra - (float(value(next_obs)) if value is not None else 0.0)
        adv_return += adv_reward
        ends = bool(terminated) or t == adversary_horizon - 1
        if sink is not None:
            sink(ADVERSARY, obs, action, extra, next_obs, False, ends)
        obs = next_obs
        if terminated:
            return EpisodeResult(start, adv_steps, 0, adv_return, 0.0, False, True)
        if truncated and not ends:
            raise RuntimeError("the env truncated during the adversary's steps; its horizon is too short")

    if adversary_horizon > 0:
        obs, _ = env.reset(options={"start": CURRENT})
    ret = 0.0
    steps = 0
    success = False
    for _ in range(H_P):
        action = np.asarray(protagonist(obs), dtype=np.float32)
        next_obs, reward, terminated, truncated, info = env.step(to_env_action(action, space))
        steps += 1
        truncated = bool(truncated) or steps == H_P
        ret += float(reward)
        success = success or bool(info.get("success", False))
        if sink is not None:
            sink(PROTAGONIST, obs, action, float(reward), next_obs, bool(terminated), bool(truncated))
        obs = next_obs
        if terminated or truncated:
            break
    return EpisodeResult(start, adv_steps, steps, adv_return, ret, success, False)
