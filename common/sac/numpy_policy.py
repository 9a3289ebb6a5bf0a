"""Policy and value inference in plain numpy, for actors that run without torch.

**This module must not import torch** (an actor image without torch is smaller and starts on a robot's
own computer). It reads the arrays of ``SACAgent.export_policy()`` / ``SACAgent.export_value()``: for
each layer ``i`` a weight ``weights.{i}`` of shape ``(in, out)`` and a bias ``biases.{i}`` of shape
``(out,)``; a layer computes ``x @ weights.{i} + biases.{i}``, with ReLU between layers and none after
the last.

- policy: the last layer has ``2 * act_dim`` outputs, ``[:act_dim]`` the mean and ``[act_dim:]`` the log
  standard deviation (clipped to ``[LOG_STD_MIN, LOG_STD_MAX]``) of the Gaussian before tanh squashing;
- value ``V_P``: the last layer has one output.

Actions are in ``[-1, 1]^act_dim``; the caller rescales them to the environment's Box.
The math is the same as :mod:`common.sac.networks`, in float32, so both agree to about 1e-6.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

LOG_STD_MIN = -20.0
"""Lower clip of the policy's log standard deviation (as in SB3)."""
LOG_STD_MAX = 2.0
"""Upper clip of the policy's log standard deviation (as in SB3)."""


def mlp_layers(arrays: Mapping[str, np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The ``(weight, bias)`` float32 pairs of ``weights.{i}`` / ``biases.{i}``, checked; ValueError if not."""
    n = 0
    while f"weights.{n}" in arrays:
        n += 1
    if n == 0:
        raise ValueError("missing array 'weights.0'")
    expected = {f"{kind}.{i}" for i in range(n) for kind in ("weights", "biases")}
    problems = [f"missing array {k!r}" for k in sorted(expected - set(arrays))]
    problems += [f"unexpected array {k!r}" for k in sorted(set(arrays) - expected)]
    if problems:
        raise ValueError("; ".join(problems))
    layers: list[tuple[np.ndarray, np.ndarray]] = []
    for i in range(n):
        w = np.ascontiguousarray(arrays[f"weights.{i}"], dtype=np.float32)
        b = np.ascontiguousarray(arrays[f"biases.{i}"], dtype=np.float32)
        if w.ndim != 2 or b.shape != (w.shape[1],) or (layers and layers[-1][0].shape[1] != w.shape[0]):
            raise ValueError(f"layer {i}: inconsistent shapes weights {w.shape}, biases {b.shape}")
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise ValueError(f"layer {i}: values are not all finite")
        layers.append((w, b))
    return layers


def mlp_forward(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
    """``x @ w + b`` per layer, ReLU between layers (bias and ReLU in place: one new array a layer)."""
    for w, b in layers[:-1]:
        x = x @ w
        x += b
        np.maximum(x, 0.0, out=x)
    w, b = layers[-1]
    x = x @ w
    x += b
    return x


def _clip_log_std(log_std: np.ndarray) -> np.ndarray:
    """``np.clip`` to ``[LOG_STD_MIN, LOG_STD_MAX]`` without its Python wrappers (same values, NaN kept)."""
    return np.minimum(np.maximum(log_std, LOG_STD_MIN), LOG_STD_MAX)


def _as_batch(obs: np.ndarray, obs_dim: int) -> np.ndarray:
    x = np.asarray(obs, dtype=np.float32)
    x = x[None] if x.ndim == 1 else x
    if x.ndim != 2 or x.shape[1] != obs_dim:
        raise ValueError(f"expected obs of shape ({obs_dim},) or (n, {obs_dim}), got {np.shape(obs)}")
    return x


class NumpyPolicy:
    """The SAC actor from exported arrays: a tanh-squashed Gaussian over ``[-1, 1]^act_dim``."""

    def __init__(self, arrays: Mapping[str, np.ndarray], seed: int | None = None) -> None:
        """``seed`` seeds the generator that stochastic :meth:`act` uses when given no ``rng``."""
        self.layers = mlp_layers(arrays)
        self.obs_dim = self.layers[0][0].shape[0]
        out = self.layers[-1][0].shape[1]
        if out % 2:
            raise ValueError(f"a policy's last layer has 2 * act_dim outputs, got {out}")
        self.act_dim = out // 2
        self.rng = np.random.default_rng(seed)

    def distribution(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and clipped log-std of the Gaussian before tanh, each ``(n, act_dim)``."""
        out = mlp_forward(self.layers, _as_batch(obs, self.obs_dim))
        mean, log_std = out[:, : self.act_dim], out[:, self.act_dim :]
        return mean, _clip_log_std(log_std)

    def act(
        self,
        obs: np.ndarray,
        deterministic: bool = False,
        rng: np.random.Generator | None = None,
        noise: np.ndarray | None = None,
    ) -> np.ndarray:
        """Actions in ``[-1, 1]`` (float32) for ``obs`` of shape ``(obs_dim,)`` or ``(n, obs_dim)``.

        Deterministic: ``tanh(mean)``. Stochastic: ``tanh(mean + exp(log_std) * noise)`` where ``noise``
        is standard normal, drawn from ``rng`` (default: this policy's own generator) unless given --
        passing the same ``noise`` to ``SACAgent.act`` gives the same actions (the parity test does).
        """
        # An actor calls this once an env step: the deterministic path skips the log-std it does not use.
        with np.errstate(over="ignore", invalid="ignore"):  # see below
            out = mlp_forward(self.layers, _as_batch(obs, self.obs_dim))
            mean = out[:, : self.act_dim]
            if deterministic:
                u = mean
            else:
                if noise is None:
                    noise = (self.rng if rng is None else rng).standard_normal(mean.shape, dtype=np.float32)
                std = np.exp(_clip_log_std(out[:, self.act_dim :]))
                u = mean + std * np.asarray(noise, dtype=np.float32).reshape(mean.shape)
            action = np.tanh(u)
        # Finite weights can still overflow float32 (inf - inf = NaN inside the net): an action the policy
        # cannot say is 0, the middle of the box, so an actor never steps, stores or sends a NaN
        # (bench/fuzz.py's guard/weights found it).
        if not np.isfinite(action).all():
            action = np.nan_to_num(action, nan=0.0)
        return action[0] if np.ndim(obs) == 1 else action


class NumpyValue:
    """The protagonist's state-value net ``V_P`` from exported arrays."""

    def __init__(self, arrays: Mapping[str, np.ndarray]) -> None:
        self.layers = mlp_layers(arrays)
        self.obs_dim = self.layers[0][0].shape[0]
        if self.layers[-1][0].shape[1] != 1:
            raise ValueError(f"a value net has 1 output, got {self.layers[-1][0].shape[1]}")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """``V_P(obs)``: shape ``(n,)`` for ``(n, obs_dim)``, shape ``()`` for one observation."""
        v = mlp_forward(self.layers, _as_batch(obs, self.obs_dim))[:, 0]
        return v.reshape(()) if np.ndim(obs) == 1 else v
