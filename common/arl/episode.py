"""One ARL episode: the adversary acts ``H_A`` steps from a reset state, then the protagonist ``H_P``.

This is the one place that defines what an episode is; the reference runner and the distributed actor
both call :func:`run_episode`, and only differ in what they do with each transition (``sink``).

Rules, chosen here and documented in ``docs/algorithm.md``:

- Policies act in ``[-1, 1]^d``; :func:`to_env_action` maps that onto the env's box. Transitions store
  the policy-space action.
- The adversary's reward is ``r_A = -V_P(s')`` on every step that does not end the task. The learner
  recomputes it whenever it samples (``V_P`` keeps changing while the data sits in the replay buffer),
  so such a transition reaches the sink with reward 0; the value at collection time goes into the
  episode's ``adversary_return``, for reports. Its last step within ``H_A`` is a truncation
  (bootstrapped): the system goes on, the adversary just stops acting.
- A step of the adversary that ends the task (:func:`adversary_terminal_reward`) ends the episode; the
  protagonist does not act in it. For the adversary it is terminal, with a fixed reward that is never
  relabelled: ``V_P`` means nothing in a state where the protagonist never acts, and bootstrapping from
  it lets extrapolated values pull the adversary into the goal. A *success* (the maze's goal) scores
  as if the protagonist earned the task's success reward ``r`` on each of the ``k`` adversary steps
  left, ``-k * r``: ``V_P <= r`` wherever success pays ``r``, so this is no better than any way of
  going on, and an adversary cannot escape the negative rewards ``-V_P`` ahead by ending the episode.
  A *failure* (a collision in disentangling) scores the task's own penalty ``r``: the adversary pays
  what the crash would cost the protagonist, and is never paid for crashing a robot.
- The protagonist then acts from the adversary's last state with a fresh horizon, through
  ``reset(options={"start": "current"})`` (no physical reset), on the task's own reward.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from common.envs.starts import CURRENT, TRAIN, horizon
from common.roles import ADVERSARY, PROTAGONIST

Policy = Callable[[np.ndarray], np.ndarray]
"""Maps one observation to one action in ``[-1, 1]^act_dim``."""
ValueFn = Callable[[np.ndarray], float]
"""The protagonist's state value ``V_P`` of one observation."""


class Sink(Protocol):
    """Receives each transition as it happens. For the adversary, ``reward`` is what is stored: 0 where
    the learner puts ``-V_P(s')`` when it samples, the fixed terminal reward where the task ended."""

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
    handover: np.ndarray | None = None
    """The state the protagonist started from (where the adversary left it, or the reset state without an
    adversary); where the adversary's step ended the task, the state it ended in."""
    terminated: bool = False
    """The env reported a terminal state on the episode's last step (the adversary's or the protagonist's),
    whichever step that was: reaching the goal on the very last step of the horizon is terminal too."""
    truncated: bool = False
    """The episode was cut by the time limit on its last step: the env said ``truncated``, or the
    protagonist's horizon ran out without a terminal state."""


def adversary_terminal_reward(task_reward: float, success: bool, steps_left: int) -> float:
    """The adversary's fixed reward for a step that ended the task, ``steps_left`` counting this one."""
    return -float(task_reward) * steps_left if success else float(task_reward)


def action_mapper(space: gym.spaces.Box) -> Callable[[np.ndarray], np.ndarray]:
    """The affine, clipping map from ``[-1, 1]^d`` onto the box ``space`` (bounds read once, not per step)."""
    low = space.low.astype(np.float64)
    half_range = 0.5 * (space.high.astype(np.float64) - low)
    dtype = space.dtype

    def to_env(action: np.ndarray) -> np.ndarray:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        return (low + (a + 1.0) * half_range).astype(dtype)

    return to_env


def to_env_action(action: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    """Map a policy action in ``[-1, 1]^d`` onto the box ``space`` (affine; clipped)."""
    return action_mapper(space)(action)


def random_policy(act_dim: int, rng: np.random.Generator) -> Policy:
    """The RA baseline's adversary: uniform over ``[-1, 1]^act_dim``."""
    return lambda _obs: rng.uniform(-1.0, 1.0, size=act_dim).astype(np.float32)


def explore(policy: Policy, act_dim: int, epsilon: float, rng: np.random.Generator) -> Policy:
    """``policy``, except that with probability ``epsilon`` a decision is uniform over ``[-1, 1]^act_dim``
    (the adversary's ``adversary_epsilon``, an extension: see ``docs/algorithm.md``). ``policy`` is called
    every time, so what it does besides choosing (flow control, weight swaps) still happens."""
    if epsilon <= 0.0:
        return policy

    def act(obs: np.ndarray) -> np.ndarray:
        action = policy(obs)
        if rng.random() < epsilon:
            return rng.uniform(-1.0, 1.0, size=act_dim).astype(np.float32)
        return action

    return act


def run_episode(
    env: gym.Env,
    protagonist: Policy,
    adversary: Policy | None = None,
    adversary_horizon: int = 0,
    value: ValueFn | None = None,
    sink: Sink | None = None,
    start: Any = TRAIN,
    seed: int | None = None,
    adversary_repeat: int = 1,
) -> EpisodeResult:
    """Run one ARL episode and hand every transition to ``sink(role, ...)`` as it happens.

    With ``adversary_horizon == 0`` (plain SAC, and evaluation) the protagonist acts from the start.
    ``value`` gives the adversary's reward ``-V_P(s')`` at collection time (0 when not given).
    ``adversary_repeat`` holds each adversary action for that many env steps (an extension, see
    ``docs/algorithm.md``); the adversary's transition then spans them, from the state it decided in to
    the state after the last of them.
    """
    if adversary_repeat < 1:
        raise ValueError(f"adversary_repeat must be at least 1, got {adversary_repeat}")
    space = env.action_space
    assert isinstance(space, gym.spaces.Box)
    to_env = action_mapper(space)
    H_P = horizon(env)
    if adversary_horizon > H_P:
        raise ValueError(f"adversary_horizon {adversary_horizon} exceeds the env's horizon {H_P}")
    if adversary_horizon > 0 and adversary is None:
        raise ValueError("adversary_horizon > 0 needs an adversary policy")

    obs, _ = env.reset(seed=seed, options={"start": start})
    adv_return = 0.0
    adv_steps = 0
    while adv_steps < adversary_horizon:
        assert adversary is not None
        decisions_left = -(-(adversary_horizon - adv_steps) // adversary_repeat)  # this one included
        decision_obs = obs
        action = np.asarray(adversary(obs), dtype=np.float32)
        env_action = to_env(action)
        for _ in range(adversary_repeat):  # the action is held for up to adversary_repeat env steps
            next_obs, reward, terminated, truncated, info = env.step(env_action)
            adv_steps += 1
            last = adv_steps == adversary_horizon
            if terminated or last:
                break
            if truncated:
                raise RuntimeError("the env truncated during the adversary's steps; its horizon is too short")
            obs = next_obs
        if terminated:
            stored = adversary_terminal_reward(float(reward), bool(info.get("success", False)), decisions_left)
            adv_return += stored
        else:
            stored = 0.0  # -V_P(s') is added by the learner when it samples
            adv_return -= float(value(next_obs)) if value is not None else 0.0
        if sink is not None:
            sink(ADVERSARY, decision_obs, action, stored, next_obs, bool(terminated), bool(last and not terminated))
        obs = next_obs
        if terminated:
            return EpisodeResult(start, adv_steps, 0, adv_return, 0.0, False, True, np.array(obs, copy=True),
                                 terminated=True, truncated=False)

    if adversary_horizon > 0:
        obs, _ = env.reset(options={"start": CURRENT})
    handover = np.array(obs, copy=True)
    ret = 0.0
    steps = 0
    success = False
    ended_terminal = ended_by_time = False
    for _ in range(H_P):
        action = np.asarray(protagonist(obs), dtype=np.float32)
        next_obs, reward, terminated, truncated, info = env.step(to_env(action))
        steps += 1
        ended_terminal = bool(terminated)
        ended_by_time = bool(truncated) or (steps == H_P and not terminated)
        truncated = bool(truncated) or steps == H_P
        ret += float(reward)
        success = success or bool(info.get("success", False))
        if sink is not None:
            sink(PROTAGONIST, obs, action, float(reward), next_obs, bool(terminated), bool(truncated))
        obs = next_obs
        if terminated or truncated:
            break
    return EpisodeResult(start, adv_steps, steps, adv_return, ret, success, False, handover,
                         terminated=ended_terminal, truncated=ended_by_time)
