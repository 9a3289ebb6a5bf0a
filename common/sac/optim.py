"""Adam over a fixed list of tensors with a lean step: one multi-tensor kernel, no per-step Python loop.

``torch.optim.Adam(fused=True)`` runs the same kernel, but its ``step()`` re-groups the parameters by
device and dtype and checks every option on each call; at SAC's sizes that Python work costs about as
much as the whole rest of an optimiser step (``docs/benchmarks.md``). :class:`Adam` prepares the lists
once and calls ``torch._fused_adam_`` directly. Where that kernel is missing (other builds or versions)
it falls back to the textbook single-tensor update, which ``tests/test_sac.py`` checks against
``torch.optim.Adam`` as well.

Semantics are those of ``torch.optim.Adam`` without weight decay or amsgrad: per parameter a ``step``
count and the moments ``exp_avg``, ``exp_avg_sq``; parameters whose ``grad`` is None are skipped.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np
import torch

HAS_FUSED_KERNEL = hasattr(torch, "_fused_adam_")


class Adam:
    """Adam on ``params`` (each a leaf tensor that receives ``.grad``)."""

    def __init__(
        self,
        params: Iterable[torch.Tensor],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        fused: bool | None = None,
    ) -> None:
        """``fused=None`` uses the fused kernel when this torch build has it."""
        self.params = list(params)
        self.lr = float(lr)
        self.beta1, self.beta2 = (float(b) for b in betas)
        self.eps = float(eps)
        self.fused = HAS_FUSED_KERNEL if fused is None else fused
        if self.fused and not HAS_FUSED_KERNEL:
            raise RuntimeError("this torch build has no fused Adam kernel")
        self.exp_avgs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        # float32 step counters on the parameters' device, as torch.optim keeps them
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]

    def zero_grad(self) -> None:
        """Drop the gradients (``set_to_none``): the next backward writes fresh ones."""
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self, grads: list[torch.Tensor] | None = None) -> None:
        """One Adam step: with ``grads`` (one per parameter, in order) on all, else on those with ``.grad``."""
        if grads is not None:
            if len(grads) != len(self.params):
                raise ValueError(f"{len(grads)} gradients for {len(self.params)} parameters")
            params, m, v, steps = self.params, self.exp_avgs, self.exp_avg_sqs, self.steps
        else:
            idx = [i for i, p in enumerate(self.params) if p.grad is not None]
            if not idx:
                return
            params = [self.params[i] for i in idx]
            m, v, steps = ([xs[i] for i in idx] for xs in (self.exp_avgs, self.exp_avg_sqs, self.steps))
            grads = [p.grad for p in params if p.grad is not None]
        if self.fused:
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(
                params, grads, m, v, [], steps,
                lr=self.lr, beta1=self.beta1, beta2=self.beta2, weight_decay=0.0, eps=self.eps,
                amsgrad=False, maximize=False,
            )  # fmt: skip
            return
        for p, g, m_i, v_i, s in zip(params, grads, m, v, steps, strict=True):
            s += 1
            t = float(s)
            m_i.lerp_(g, 1.0 - self.beta1)
            v_i.mul_(self.beta2).addcmul_(g, g, value=1.0 - self.beta2)
            bias1 = 1.0 - self.beta1**t
            bias2_sqrt = math.sqrt(1.0 - self.beta2**t)
            denom = (v_i.sqrt() / bias2_sqrt).add_(self.eps)
            p.addcdiv_(m_i, denom, value=-self.lr / bias1)

    def state_arrays(self, names: list[str]) -> dict[str, np.ndarray]:
        """``{f"{state}/{name}": array}`` for ``state`` in ``step``, ``exp_avg``, ``exp_avg_sq``."""
        if len(names) != len(self.params):
            raise ValueError(f"{len(names)} names for {len(self.params)} parameters")
        out: dict[str, np.ndarray] = {}
        for kind, tensors in (("step", self.steps), ("exp_avg", self.exp_avgs), ("exp_avg_sq", self.exp_avg_sqs)):
            for name, t in zip(names, tensors, strict=True):
                out[f"{kind}/{name}"] = t.detach().cpu().numpy().copy()
        return out

    @torch.no_grad()
    def load_state_arrays(self, names: list[str], arrays: Mapping[str, np.ndarray]) -> None:
        """Restore :meth:`state_arrays` output (keys and shapes are checked by the caller)."""
        for kind, tensors in (("step", self.steps), ("exp_avg", self.exp_avgs), ("exp_avg_sq", self.exp_avg_sqs)):
            for name, t in zip(names, tensors, strict=True):
                t.copy_(torch.as_tensor(np.asarray(arrays[f"{kind}/{name}"], dtype=np.float32)))
