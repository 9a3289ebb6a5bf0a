"""One ARL episode: the adversary acts ``H_A`` steps from a reset state, then the protagonist ``H_P``.

This is the one place that defines what an episode is: :class:`Episode`, a stepper that the distributed
actor's workers and the reference runner step between their own checks (credit, phase, weights);
:func:`run_episode` steps one to its end with given policies (evaluation, tests, demos).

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
from typing import Any, NamedTuple, Protocol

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

    minimum, maximum, asarray, f64 = np.minimum, np.maximum, np.asarray, np.float64

    def to_env(action: np.ndarray) -> np.ndarray:
        a = minimum(maximum(asarray(action, dtype=f64), -1.0), 1.0)  # np.clip's values, without its wrapper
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


class Transition(NamedTuple):
    """One decision of ``role`` and what followed it, as the learner stores it. For the adversary,
    ``reward`` is what is stored: 0 where the learner puts ``-V_P(s')`` when it samples, the fixed
    terminal reward where the task ended."""

    role: str
    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool


class Episode:
    """One ARL episode as a stepper: the caller asks whose turn it is (:attr:`role`, ``None`` once the
    episode is over), decides on :attr:`obs` with that role's policy, and hands the action to
    :meth:`step`, which returns the transition. Whatever the caller does between steps (flow control,
    weight swaps, giving the episode up) is its own business: the episode never calls out, except to
    ``value`` (the adversary's ``-V_P(s')`` for reports, when given).

    The env is reset when the episode is made. With ``adversary_horizon == 0`` (plain SAC, and evaluation)
    the protagonist acts from the start. ``adversary_repeat`` holds each adversary action for that many
    env steps (an extension, see ``docs/algorithm.md``); the adversary's transition then spans them, from
    the state it decided in to the state after the last of them. :attr:`env_returns` sums the env's own
    reward over each role's steps (a report's ``adversary_return`` in ``arl run``).
    """

    def __init__(self, env: gym.Env, adversary_horizon: int = 0, value: ValueFn | None = None,
                 start: Any = TRAIN, seed: int | None = None, adversary_repeat: int = 1,
                 to_env: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        """``to_env`` maps a policy action onto the env's box (default :func:`action_mapper` of its space;
        a caller running many episodes on one env passes its own, made once)."""
        if adversary_repeat < 1:
            raise ValueError(f"adversary_repeat must be at least 1, got {adversary_repeat}")
        space = env.action_space
        assert isinstance(space, gym.spaces.Box)
        self.horizon_p = horizon(env)
        if adversary_horizon > self.horizon_p:
            raise ValueError(f"adversary_horizon {adversary_horizon} exceeds the env's horizon {self.horizon_p}")
        self.env, self.start, self.value = env, start, value
        self.adversary_horizon, self.adversary_repeat = adversary_horizon, adversary_repeat
        self._to_env = to_env if to_env is not None else action_mapper(space)
        obs, _ = env.reset(seed=seed, options={"start": start})
        self.obs: np.ndarray = obs
        """The observation the role whose turn it is decides on."""
        self.role: str | None = ADVERSARY if adversary_horizon > 0 else PROTAGONIST
        """Whose turn it is; ``None`` once the episode is over."""
        self.adversary_steps = 0
        self.protagonist_steps = 0
        self.adversary_return = 0.0
        self.protagonist_return = 0.0
        self.env_returns = {ADVERSARY: 0.0, PROTAGONIST: 0.0}
        self.success = False
        self.ended_by_adversary = False
        self.terminated = False
        """The env reported a terminal state on the episode's last step (see :class:`EpisodeResult`)."""
        self.truncated = False
        """The episode was cut by the time limit on its last step (see :class:`EpisodeResult`)."""
        self.handover: np.ndarray | None = np.array(obs, copy=True) if adversary_horizon == 0 else None

    @property
    def done(self) -> bool:
        return self.role is None

    def step(self, action: np.ndarray) -> Transition:
        """One decision of :attr:`role` (an action in ``[-1, 1]^d``) and the transition it made."""
        if self.role is PROTAGONIST:
            return self._protagonist(action)
        if self.role is ADVERSARY:
            return self._adversary(action)
        raise RuntimeError("the episode is over")

    def _adversary(self, action: np.ndarray) -> Transition:
        action = np.asarray(action, dtype=np.float32)
        h_a, repeat = self.adversary_horizon, self.adversary_repeat
        decisions_left = -(-(h_a - self.adversary_steps) // repeat)  # this one included
        decision_obs = self.obs
        env_action = self._to_env(action)
        env_return = 0.0
        for _ in range(repeat):  # the action is held for up to adversary_repeat env steps
            next_obs, reward, terminated, truncated, info = self.env.step(env_action)
            env_return += float(reward)
            self.adversary_steps += 1
            last = self.adversary_steps == h_a
            if terminated or last:
                break
            if truncated:
                raise RuntimeError("the env truncated during the adversary's steps; its horizon is too short")
        self.env_returns[ADVERSARY] += env_return
        if terminated:
            stored = adversary_terminal_reward(float(reward), bool(info.get("success", False)), decisions_left)
            self.adversary_return += stored
        else:
            stored = 0.0  # -V_P(s') is added by the learner when it samples
            self.adversary_return -= float(self.value(next_obs)) if self.value is not None else 0.0
        self.obs = next_obs
        if terminated:  # the task ended in the adversary's step: the protagonist does not act
            self.role = None
            self.ended_by_adversary = self.terminated = True
            self.handover = np.array(next_obs, copy=True)
        elif last:  # the protagonist takes over where the adversary left the system (no physical reset)
            self.obs, _ = self.env.reset(options={"start": CURRENT})
            self.handover = np.array(self.obs, copy=True)
            self.role = PROTAGONIST
        return Transition(ADVERSARY, decision_obs, action, stored, next_obs, bool(terminated),
                          bool(last and not terminated))

    def _protagonist(self, action: np.ndarray) -> Transition:
        action = np.asarray(action, dtype=np.float32)
        obs = self.obs
        next_obs, reward, terminated, truncated, info = self.env.step(self._to_env(action))
        self.protagonist_steps = steps = self.protagonist_steps + 1
        terminated = bool(terminated)
        out_of_time = steps == self.horizon_p
        self.terminated = terminated
        self.truncated = bool(truncated) or (out_of_time and not terminated)
        truncated = bool(truncated) or out_of_time
        reward = float(reward)
        self.protagonist_return += reward
        self.env_returns[PROTAGONIST] += reward
        if not self.success and info.get("success", False):
            self.success = True
        self.obs = next_obs
        if terminated or truncated:
            self.role = None
        return Transition(PROTAGONIST, obs, action, reward, next_obs, terminated, truncated)

    def result(self) -> EpisodeResult:
        """What the episode did (once it is over)."""
        if self.role is not None:
            raise RuntimeError("the episode is not over")
        return EpisodeResult(self.start, self.adversary_steps, self.protagonist_steps, self.adversary_return,
                             self.protagonist_return, self.success, self.ended_by_adversary, self.handover,
                             terminated=self.terminated, truncated=self.truncated)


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
    """Step one :class:`Episode` to its end with these policies, handing every transition to
    ``sink(role, ...)`` as it happens (see :class:`Episode` for the arguments)."""
    if adversary_repeat < 1:
        raise ValueError(f"adversary_repeat must be at least 1, got {adversary_repeat}")
    if adversary_horizon > horizon(env):
        raise ValueError(f"adversary_horizon {adversary_horizon} exceeds the env's horizon {horizon(env)}")
    if adversary_horizon > 0 and adversary is None:
        raise ValueError("adversary_horizon > 0 needs an adversary policy")
    episode = Episode(env, adversary_horizon, value, start, seed, adversary_repeat)
    policies = {PROTAGONIST: protagonist, ADVERSARY: adversary}
    while (role := episode.role) is not None:
        t = episode.step(policies[role](episode.obs))  # type: ignore[misc]
        if sink is not None:
            sink(*t)
    return episode.result()
