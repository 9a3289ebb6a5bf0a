"""Replay buffer: preallocated, bounded, uniform sampling; terminated and truncated kept apart.

All fields of a transition live in one row of one float32 table
``[obs | actions | next_obs | reward | terminated | truncated]``, so :meth:`ReplayBuffer.sample` is a
single ``index_select`` (one gather instead of six) that returns views into the gathered rows. The table
is a numpy array that a torch tensor shares without copying.

``next_obs`` is stored per transition (not recovered from the next row), so a sampled batch can be
relabelled: the adversary learner replaces ``rewards`` by ``-V_P(next_obs)`` with
``batch._replace(rewards=...)`` before :meth:`SACAgent.update`.

Checkpoints (:meth:`save` / :meth:`load`) are ``.npz`` files of named arrays, written atomically and read
with ``allow_pickle=False``.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from common.sac.arrays import load_npz, save_npz
from common.sac.config import derive_seed

FORMAT_VERSION = 1


class Batch(NamedTuple):
    """A minibatch of transitions as float32 tensors (``terminated`` / ``truncated`` are 0.0 or 1.0)."""

    obs: torch.Tensor
    """``(n, obs_dim)``"""
    actions: torch.Tensor
    """``(n, act_dim)``, in ``[-1, 1]`` (the policy's scale, before any rescaling to the env's Box)"""
    rewards: torch.Tensor
    """``(n,)``"""
    next_obs: torch.Tensor
    """``(n, obs_dim)``"""
    terminated: torch.Tensor
    """``(n,)``: 1.0 where ``next_obs`` is a terminal state (no bootstrapping)"""
    truncated: torch.Tensor
    """``(n,)``: 1.0 where the episode was cut after this step (still bootstrapped)"""


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions; the oldest are overwritten once it is full."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, seed: int) -> None:
        if obs_dim < 1 or act_dim < 1 or capacity < 1:
            raise ValueError(f"need obs_dim, act_dim, capacity >= 1, got {obs_dim}, {act_dim}, {capacity}")
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.capacity = capacity
        o, a = obs_dim, act_dim
        self._obs = slice(0, o)
        self._act = slice(o, o + a)
        self._next = slice(o + a, 2 * o + a)
        self._rew, self._term, self._trunc = 2 * o + a, 2 * o + a + 1, 2 * o + a + 2
        self._split = [o, a, o, 3]
        self._data = np.zeros((capacity, 2 * o + a + 3), dtype=np.float32)
        self._table = torch.from_numpy(self._data)  # shares memory with self._data
        self._pos = 0  # next row to write
        self._size = 0
        self._generator = torch.Generator().manual_seed(derive_seed(seed, "replay"))

    def __len__(self) -> int:
        return self._size

    @property
    def pos(self) -> int:
        """Row the next transition goes to."""
        return self._pos

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> None:
        """Add one transition."""
        self.add_batch(
            np.asarray(obs)[None],
            np.asarray(action)[None],
            np.asarray([reward]),
            np.asarray(next_obs)[None],
            np.asarray([terminated]),
            np.asarray([truncated]),
        )

    def add_batch(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """Add ``n`` transitions: ``obs``, ``next_obs`` ``(n, obs_dim)``; ``actions`` ``(n, act_dim)``; rest ``(n,)``.

        Wraps around at capacity; if ``n > capacity`` only the last ``capacity`` transitions are kept.
        Raises ``ValueError`` on wrong shapes (values are assumed validated at the network boundary).
        """
        n = len(rewards)
        expected = {
            "obs": (obs, (n, self.obs_dim)),
            "actions": (actions, (n, self.act_dim)),
            "rewards": (rewards, (n,)),
            "next_obs": (next_obs, (n, self.obs_dim)),
            "terminated": (terminated, (n,)),
            "truncated": (truncated, (n,)),
        }
        problems = [
            f"{name}: shape {np.shape(value)}, expected {shape}"
            for name, (value, shape) in expected.items()
            if np.shape(value) != shape
        ]
        if problems:
            raise ValueError("; ".join(problems))
        if n == 0:
            return
        if n > self.capacity:
            cut = n - self.capacity
            obs, actions, rewards = obs[cut:], actions[cut:], rewards[cut:]
            next_obs, terminated, truncated = next_obs[cut:], terminated[cut:], truncated[cut:]
            self._pos = (self._pos + cut) % self.capacity
            n = self.capacity
        rows = np.empty((n, self._data.shape[1]), dtype=np.float32)
        rows[:, self._obs] = obs
        rows[:, self._act] = actions
        rows[:, self._next] = next_obs
        rows[:, self._rew] = rewards
        rows[:, self._term] = terminated
        rows[:, self._trunc] = truncated
        first = min(n, self.capacity - self._pos)
        self._data[self._pos : self._pos + first] = rows[:first]
        if first < n:
            self._data[: n - first] = rows[first:]
        self._pos = (self._pos + n) % self.capacity
        self._size = min(self._size + n, self.capacity)

    def sample(self, batch_size: int) -> Batch:
        """``batch_size`` transitions drawn uniformly with replacement (float32 tensors, host memory)."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(self._size, (batch_size,), generator=self._generator)
        return self._batch(self._table.index_select(0, idx))

    def _batch(self, rows: torch.Tensor) -> Batch:
        # two view ops instead of six slices
        obs, actions, next_obs, flags = rows.split(self._split, dim=1)
        rewards, terminated, truncated = flags.unbind(1)
        return Batch(obs, actions, rewards, next_obs, terminated, truncated)

    def arrays(self) -> dict[str, np.ndarray]:
        """The stored transitions (first ``len(self)`` rows, storage order) and the buffer's state, as arrays."""
        d = self._data[: self._size]
        return {
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "shape": np.array([self.obs_dim, self.act_dim, self.capacity], dtype=np.int64),
            "pos": np.array(self._pos, dtype=np.int64),
            "obs": d[:, self._obs],
            "actions": d[:, self._act],
            "rewards": d[:, self._rew],
            "next_obs": d[:, self._next],
            "terminated": d[:, self._term].astype(bool),
            "truncated": d[:, self._trunc].astype(bool),
            "rng_state": self._generator.get_state().numpy(),
        }

    def save(self, path: str | Path) -> None:
        """Write the buffer, its write position and its sampling RNG to ``path`` (``.npz``, atomic)."""
        save_npz(path, self.arrays())

    @classmethod
    def load(cls, path: str | Path) -> ReplayBuffer:
        """Restore a buffer written by :meth:`save`: same contents, position and sampling sequence."""
        data = load_npz(path)
        missing = {"format_version", "shape", "pos", "obs", "actions", "rewards", "next_obs",
                   "terminated", "truncated", "rng_state"} - set(data)  # fmt: skip
        if missing:
            raise ValueError(f"{path}: not a replay buffer file, missing {sorted(missing)}")
        if int(data["format_version"]) != FORMAT_VERSION:
            raise ValueError(f"{path}: replay format {int(data['format_version'])}, expected {FORMAT_VERSION}")
        obs_dim, act_dim, capacity = (int(v) for v in data["shape"])
        size, pos = len(data["rewards"]), int(data["pos"])
        if size > capacity or not 0 <= pos < capacity or (size < capacity and pos != size % capacity):
            raise ValueError(f"{path}: inconsistent size {size}, pos {pos}, capacity {capacity}")
        buf = cls(obs_dim, act_dim, capacity, seed=0)
        buf.add_batch(data["obs"], data["actions"], data["rewards"], data["next_obs"],
                      data["terminated"], data["truncated"])  # fmt: skip
        buf._pos = pos
        buf._generator.set_state(torch.from_numpy(np.ascontiguousarray(data["rng_state"], dtype=np.uint8)))
        return buf
