"""SAC networks: tanh-squashed Gaussian actor, twin Q critics, and the state-value net ``V_P``.

All are ReLU MLPs with the hidden widths of :attr:`SACConfig.hidden`, stored as plain weight and bias
tensors with the layout ``y = x @ weights[i] + biases[i]`` (weights ``(in, out)``: no transpose at run
time), ReLU between layers and none after the last. Parameter names (``weights.{i}``, ``biases.{i}``)
are the keys of the exported arrays, which :mod:`common.sac.numpy_policy` reads.

- :class:`Actor` -- ``obs -> [mean, log_std]`` (the last layer has ``2 * act_dim`` outputs) of a diagonal
  Gaussian; actions are ``tanh(mean + std * noise)`` in ``[-1, 1]^act_dim`` (callers rescale to the env's
  Box). The noise is an argument, so the torch and numpy policies can be compared on the same draw.
- :class:`TwinQ` -- both critics ``qf1``, ``qf2`` in one module with *stacked* weights: index 0 of
  every parameter is ``qf1``, index 1 is ``qf2``; one batched matmul (``torch.baddbmm``) evaluates both.
- :class:`ValueNet` -- ``V_P(s)``.

**Why an explicit value network.** SAC-v2 has no V network: the soft value is implied by the critics,
``V(s) = E_{a~pi}[min(Q1, Q2)(s, a) - alpha log pi(a|s)]``. ARL needs ``V_P`` in *another* process --
the adversary learner rewards its transitions with ``r_A = -V_P(s')`` -- and there it must be one small
deterministic net that can be evaluated without the critics, the actor and sampling. So the agent also
trains ``vf`` (as SAC-v1 did): each update regresses ``V_P(s)`` onto a one-sample estimate of that soft
value. The critics' targets still come from the target critics (SAC-v2), so ``vf`` never feeds back
into learning; it only summarises it.

**Why not ``nn.Linear``.** At these sizes (``[64, 64]``, batch 256) an update is a few hundred tiny ops
and the overhead per op is most of the time; the forward passes below call ``torch.addmm`` /
``torch.baddbmm`` on tensors cached in lists, skipping ``Module.__call__`` and the weight transpose of
``F.linear`` (see ``docs/benchmarks.md``).

**Two ways to differentiate.** ``mlp`` / ``forward`` / ``Actor.sample`` are ordinary autograd code: the
reference, used by ``SACAgent.losses`` (the ``fast: false`` path) and the tests. The fast path runs the
``*_saving`` forward passes and the hand-written vector-Jacobian products ``backward``,
``TwinQ.action_grad`` and ``Actor.sample_backward``, all under ``torch.no_grad()`` (the caller's; they do
not enter it themselves, it costs microseconds): an autograd-recorded op costs several times a plain one
here (graph nodes, saved tensors, the engine), and the hand-written backward also skips work autograd
cannot know is unneeded. ``tests/test_sac.py`` checks both give the same gradients.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from common.sac.numpy_policy import LOG_STD_MAX, LOG_STD_MIN

_LOG2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class SampleSaved(NamedTuple):
    """What :meth:`Actor.sample_backward` needs from :meth:`Actor.sample_saving`."""

    inputs: list[torch.Tensor]
    """every layer's input (see ``forward_saving``)"""
    raw_log_std: torch.Tensor
    """log-std before the clip"""
    log_std: torch.Tensor
    """log-std after the clip"""
    scaled_noise: torch.Tensor
    """``std * noise``"""
    action: torch.Tensor
    """``tanh(u)``"""


# relu_backward(grad, output, 0.0) = grad * (output > 0) in one kernel: the one autograd's ReLU backward uses
# (a bool mask and a multiply are two ops and several times slower here).
_relu_backward = torch.ops.aten.threshold_backward.default


def init_uniform_(tensor: torch.Tensor, fan_in: int, generator: torch.Generator) -> None:
    """PyTorch's default ``nn.Linear`` init, ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``, drawn from ``generator``."""
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        tensor.uniform_(-bound, bound, generator=generator)


class _Layers(nn.Module):
    """Weights ``weights.{i}`` and biases ``biases.{i}`` of a ReLU MLP ``dims[0] -> ... -> dims[-1]``.

    ``stack`` > 0 gives every parameter a leading dimension of that size (independent networks evaluated
    together); each slice is initialised like its own ``nn.Linear``.
    """

    def __init__(self, dims: Sequence[int], generator: torch.Generator, stack: int = 0) -> None:
        super().__init__()
        self.dims = list(dims)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        lead = (stack,) if stack else ()
        for a, b in itertools.pairwise(dims):
            w = torch.empty(*lead, a, b)
            bias = torch.empty(*lead, 1, b) if stack else torch.empty(b)
            for k in range(max(stack, 1)):
                init_uniform_(w[k] if stack else w, a, generator)
                init_uniform_(bias[k] if stack else bias, a, generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(bias))
        self._cache_params()

    def _cache_params(self) -> None:
        # Call again after the parameters' storage changes (SACAgent makes them views of flat buffers).
        # Plain lists of (weight, bias): iterating a ParameterList on every call is measurably slower.
        # The detached aliases share storage with the parameters, so they follow every in-place update.
        self.params: list[tuple[torch.Tensor, torch.Tensor]] = list(zip(self.weights, self.biases, strict=True))
        self.params_detached = [(w.detach(), b.detach()) for w, b in self.params]
        self.weights_t = [w.detach().mT for w, _ in self.params]  # transposed views, for backward

    def _apply(self, fn: Any, *args: Any, **kwargs: Any) -> Any:  # .to(), .cuda(), ...: refresh the cache
        out = super()._apply(fn, *args, **kwargs)
        self._cache_params()
        return out

    def mlp(self, x: torch.Tensor) -> torch.Tensor:
        """The MLP on ``x`` of shape ``(n, dims[0])`` (unstacked layers only), differentiable."""
        last = len(self.params) - 1
        for i, (w, b) in enumerate(self.params):
            x = torch.addmm(b, x, w)
            if i < last:
                x = x.relu_()  # in place: addmm does not need its output for backward
        return x

    def forward_saving(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The MLP on ``x`` (``(n, in)``, or ``(stack, n, in)`` for stacked layers); call under ``no_grad``.

        Returns the output and every layer's input (``x``, then the post-ReLU activations), which is all
        :meth:`backward` needs.
        """
        inputs = [x]
        last = len(self.params) - 1
        for i, (w, b) in enumerate(self.params):
            x = torch.addmm(b, x, w) if w.dim() == 2 else torch.baddbmm(b, x, w)
            if i < last:
                x = x.relu_()
                inputs.append(x)
        return x, inputs

    def backward(
        self, inputs: list[torch.Tensor], grad_out: torch.Tensor, weight_rows: int | None = None
    ) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Vector-Jacobian product of :meth:`forward_saving`: gradients for a loss with ``dL/d out = grad_out``.

        ``grad_out`` may cover only the first ``m`` rows of the forward batch (the others have zero
        gradient). Parameter gradients use only the first ``weight_rows`` of those rows (default all): the
        rest still propagate, for their input gradient. Returns the parameter gradients in parameter order
        (``weights.*`` then ``biases.*``) and ``dL/dz0``, the gradient at the first layer's output before its
        ReLU (``dL/dx = dL/dz0 @ weights.0^T``).
        """
        m = grad_out.shape[-2]
        k = m if weight_rows is None else weight_rows
        stacked = grad_out.dim() == 3
        matmul = torch.bmm if stacked else torch.mm
        g = grad_out
        grad_w: list[torch.Tensor] = []
        grad_b: list[torch.Tensor] = []
        for i in range(len(self.params) - 1, -1, -1):
            x = inputs[i]
            if x.shape[-2] != m:
                x = x.narrow(-2, 0, m)
            gk, xk = (g, x) if k == m else (g.narrow(-2, 0, k), x.narrow(-2, 0, k))
            grad_w.append(matmul(xk.mT, gk))  # dL/dW = x^T g
            grad_b.append(gk.sum(1, keepdim=True) if stacked else gk.sum(0))
            if i > 0:  # through the layer (g W^T), then through the ReLU that produced x
                g = _relu_backward(matmul(g, self.weights_t[i]), x, 0.0)
        return grad_w[::-1] + grad_b[::-1], g


class Actor(_Layers):
    """Tanh-squashed diagonal Gaussian policy; the last layer outputs ``[mean, log_std]`` (``2 * act_dim``)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], generator: torch.Generator) -> None:
        super().__init__([obs_dim, *hidden, 2 * act_dim], generator)
        self.obs_dim = obs_dim
        self.act_dim = act_dim

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-std (clamped to ``[LOG_STD_MIN, LOG_STD_MAX]``) before tanh, each ``(n, act_dim)``."""
        mean, log_std = self.mlp(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action ``tanh(mean + std * noise)`` and its log-probability ``(n,)``, differentiable.

        ``noise`` is standard normal of shape ``(n, act_dim)``. With ``u = mean + std * noise``,
        ``log pi(a|s) = log N(u; mean, std) - sum log(1 - tanh(u)^2)``. The tanh correction uses the
        exact, stable identity ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))`` (no epsilon), and
        since ``(u - mean) / std == noise`` the Gaussian term is ``-noise^2/2 - log_std - log(2 pi)/2``.
        """
        mean, log_std = self.distribution(obs)
        u = torch.addcmul(mean, log_std.exp(), noise)
        return torch.tanh(u), self._log_prob(u, log_std, noise)

    def _log_prob(self, u: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        # Terms that depend on the noise only are constants of the graph.
        const = noise.square().sum(-1).mul_(-0.5).sub_(self.act_dim * (_HALF_LOG_2PI + 2.0 * _LOG2))
        # sum(-log_std - log(1 - tanh(u)^2)) = 2 * sum((u + softplus(-2u)) - log_std / 2) - 2 log 2 * act_dim
        half = torch.sub(u + F.softplus(-2.0 * u), log_std, alpha=0.5).sum(-1)
        return torch.add(const, half, alpha=2.0)

    def sample_saving(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, SampleSaved]:
        """:meth:`sample` plus what :meth:`sample_backward` needs; call under ``no_grad``."""
        out, inputs = self.forward_saving(obs)
        mean, raw_log_std = out.chunk(2, dim=-1)
        log_std = raw_log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        scaled_noise = log_std.exp().mul_(noise)  # std * noise = u - mean
        u = mean + scaled_noise
        action = torch.tanh(u)
        saved = SampleSaved(inputs, raw_log_std, log_std, scaled_noise, action)
        return action, self._log_prob(u, log_std, noise), saved

    def sample_backward(
        self, saved: SampleSaved, grad_action: torch.Tensor, grad_log_prob: torch.Tensor | float
    ) -> list[torch.Tensor]:
        """Parameter gradients for ``dL/d action = grad_action`` and ``dL/d log_prob = grad_log_prob``.

        ``grad_log_prob`` is ``(m,)`` or one number for every row. The gradients may cover only the first
        ``m`` rows of the sampled batch. With ``a = tanh(u)``:
        ``da/du = 1 - a^2``; ``d log_prob/du = 2 tanh(u) = 2a`` (derivative of ``2 (u + softplus(-2u))``);
        ``u = mean + exp(log_std) * noise``, so ``du/d mean = 1``, ``du/d log_std = std * noise``; and
        ``d log_prob/d log_std = -1`` directly. The clip passes gradient where ``min <= log_std <= max``.
        """
        m = grad_action.shape[0]
        inputs, raw_log_std, log_std, scaled_noise, action = saved
        if action.shape[0] != m:  # gradients for the first m rows only
            raw_log_std, log_std, scaled_noise, action = (t[:m] for t in (raw_log_std, log_std, scaled_noise, action))
        g_lp = grad_log_prob.unsqueeze(-1) if isinstance(grad_log_prob, torch.Tensor) else grad_log_prob
        # g_u = grad_action * (1 - a^2) + 2 a g_lp = grad_action - a * (a * grad_action - 2 g_lp)
        g_u = grad_action - action * torch.sub(action * grad_action, g_lp, alpha=2.0)
        # g_log_std = g_u * std * noise - g_lp, zero where the clip was active (raw != clipped)
        g_log_std = (g_u * scaled_noise).sub_(g_lp).mul_(raw_log_std == log_std)
        grads, _ = self.backward(inputs, torch.cat([g_u, g_log_std], dim=-1))
        return grads


class ValueNet(_Layers):
    """State-value net ``V_P(s)``; ``forward`` returns shape ``(n,)``."""

    def __init__(self, obs_dim: int, hidden: Sequence[int], generator: torch.Generator) -> None:
        super().__init__([obs_dim, *hidden, 1], generator)
        self.obs_dim = obs_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mlp(obs).squeeze(-1)


class TwinQ(_Layers):
    """``n_critics`` Q networks ``Q(s, a)`` with stacked parameters, evaluated by one batched matmul.

    ``weights.{i}`` has shape ``(n_critics, in_i, out_i)`` and ``biases.{i}`` ``(n_critics, 1, out_i)``;
    slice ``[0]`` is ``qf1``, ``[1]`` is ``qf2``.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: Sequence[int], generator: torch.Generator, n_critics: int = 2
    ) -> None:
        super().__init__([obs_dim + act_dim, *hidden, 1], generator, stack=n_critics)
        self.n_critics = n_critics

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """Q values of shape ``(n_critics, n)``.

        ``detach_params=True`` evaluates with the parameters detached: gradients flow into ``actions``
        (the actor loss) but never into the critics, so all losses can share one backward pass.
        """
        x = torch.cat([obs, actions], dim=-1)
        x = x.expand(self.n_critics, *x.shape)  # a view: every critic reads the same rows
        last = len(self.params) - 1
        for i, (w, b) in enumerate(self.params_detached if detach_params else self.params):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = x.relu_()
        return x.squeeze(-1)

    def q_saving(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Q values ``(n_critics, n)`` and the inputs :meth:`backward` needs; call under ``no_grad``."""
        x = torch.cat([obs, actions], dim=-1)
        out, inputs = self.forward_saving(x.expand(self.n_critics, *x.shape))
        return out.squeeze(-1), inputs

    def action_grad(self, grad_z0: torch.Tensor, obs_dim: int) -> torch.Tensor:
        """``dL/d actions`` ``(n, act_dim)`` from ``backward``'s ``dL/dz0`` ``(n_critics, n, h)``, over all critics."""
        return torch.bmm(grad_z0, self.weights_t[0][:, :, obs_dim:]).sum(0)


def module_arrays(module: nn.Module) -> dict[str, np.ndarray]:
    """A module's parameters as contiguous float32 numpy copies, keyed by parameter name."""
    return {k: v.detach().to("cpu", torch.float32).numpy().copy() for k, v in module.state_dict().items()}


def load_module_arrays(module: nn.Module, arrays: Mapping[str, np.ndarray]) -> None:
    """Copy exported arrays into ``module`` (exact key set and shapes, finite values) or raise ValueError."""
    own = module.state_dict()
    problems = [f"missing array {k!r}" for k in sorted(set(own) - set(arrays))]
    problems += [f"unexpected array {k!r}" for k in sorted(set(arrays) - set(own))]
    for k in sorted(set(own) & set(arrays)):
        value = np.asarray(arrays[k])
        if tuple(value.shape) != tuple(own[k].shape):
            problems.append(f"{k}: shape {tuple(value.shape)}, expected {tuple(own[k].shape)}")
        elif not np.isfinite(value).all():
            problems.append(f"{k}: values are not all finite")
    if problems:
        raise ValueError("; ".join(problems))
    with torch.no_grad():
        for k, t in own.items():
            t.copy_(torch.as_tensor(np.asarray(arrays[k], dtype=np.float32)))


def _dims_from_arrays(arrays: Mapping[str, np.ndarray]) -> list[int]:
    """``[in, hidden..., out]`` of exported ``weights.{i}`` arrays (unstacked)."""
    if "weights.0" not in arrays:
        raise ValueError("missing array 'weights.0'")
    dims = [int(np.shape(arrays["weights.0"])[0])]
    i = 0
    while f"weights.{i}" in arrays:
        shape = np.shape(arrays[f"weights.{i}"])
        if len(shape) != 2:
            raise ValueError(f"weights.{i}: expected a 2-d array, got shape {shape}")
        dims.append(int(shape[1]))
        i += 1
    return dims


def value_net_from_arrays(arrays: Mapping[str, np.ndarray]) -> ValueNet:
    """A frozen ``V_P`` (no grad) from :meth:`SACAgent.export_value` arrays; raises ValueError if malformed.

    This is what the adversary learner holds to compute ``r_A = -V_P(s')`` in torch, batched.
    """
    dims = _dims_from_arrays(arrays)
    if dims[-1] != 1:
        raise ValueError(f"a value net has 1 output, these arrays have {dims[-1]}")
    net = ValueNet(dims[0], dims[1:-1], torch.Generator().manual_seed(0))
    load_module_arrays(net, arrays)
    net.requires_grad_(False)
    return net
