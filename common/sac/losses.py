"""SAC losses and the polyak update as small pure functions on tensors.

Names follow the SAC papers and CleanRL: ``qf`` values of shape ``(n_critics, n)`` (row 0 is ``qf1``,
row 1 ``qf2``), ``log_alpha``, ``target_entropy``. Every function returns a scalar loss to *minimise*.
Which tensors are detached is part of each contract and documented there: the reference
``SACAgent.losses`` differentiates all losses in one backward pass, so a loss must only send gradients
into its own parameters. ``SACAgent.gradients`` (what ``update`` runs) uses ``soft_q_target``,
``soft_value_target`` and ``polyak_update`` as they are and differentiates the other losses by hand.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch.nn import functional as F


def soft_q_target(
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    next_q: torch.Tensor,
    next_log_prob: torch.Tensor,
    alpha: torch.Tensor | float,
    gamma: float,
    bounds: tuple[float, float] | None = None,
) -> torch.Tensor:
    """Soft Bellman target ``y = r + gamma * (1 - terminated) * (next_q - alpha * log pi(a'|s'))``.

    With ``bounds = (lo, hi)`` (``SACConfig.target_bounds``, an extension; None: none) the target is
    ``clamp(y, lo, hi)``.

    ``next_q`` is ``min(qf1_target, qf2_target)(s', a')`` with ``a' ~ pi(.|s')``. Call under
    ``torch.no_grad()``.

    Bootstrapping is cut only at a **termination** (a true terminal state of the MDP: its value is 0).
    A **truncation** -- a time limit, or the ARL hand-over from adversary to protagonist -- is not a
    property of the state, so the target still bootstraps from ``s'``; that is why ``truncated`` is not an
    argument here. (For this to be right, ``s'`` of a truncated step must be the real last observation,
    not the observation after an automatic reset.)
    """
    next_v = next_q - alpha * next_log_prob
    target = torch.addcmul(rewards, 1.0 - terminated, next_v, value=gamma)  # r + gamma * (1 - term) * next_v
    if bounds is not None:
        target = target.clamp_(bounds[0], bounds[1])
    return target


def critic_loss(qf: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``mean_i mean((qf_i(s, a) - y)^2)``: the critics' mean squared TD error. ``qf`` is ``(n_critics, n)``.

    For two critics this equals SB3's ``0.5 * (mse(qf1) + mse(qf2))`` (CleanRL sums them, twice this).
    """
    return F.mse_loss(qf, target.expand_as(qf))


def actor_loss(log_prob: torch.Tensor, min_qf_pi: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
    """``mean(alpha * log pi(a|s) - min(qf1, qf2)(s, a))`` with ``a ~ pi(.|s)`` reparameterised.

    ``alpha`` must be detached and ``min_qf_pi`` computed with detached critic parameters (gradients
    reach the actor through the action only).
    """
    return (alpha * log_prob - min_qf_pi).mean()


def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """``-log_alpha * mean(log pi(a|s) + target_entropy)``, with ``log_prob`` detached.

    Raises alpha when the policy's entropy ``-mean(log pi)`` falls below ``target_entropy``. Written on
    ``log_alpha`` (as softlearning and SB3 do) rather than on ``alpha``, so the step size does not scale
    with alpha. ``log_prob`` may be the batch or already its mean.
    """
    return log_alpha * (log_prob.detach().mean() + target_entropy).neg()


def soft_value_target(min_qf_pi: torch.Tensor, log_prob: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
    """One-sample estimate of the soft value ``E_{a~pi}[min(qf1, qf2)(s, a) - alpha log pi(a|s)]``, detached."""
    return (min_qf_pi - alpha * log_prob).detach()


def value_loss(v: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``mean((V(s) - target)^2)``; ``target`` from :func:`soft_value_target` (already detached)."""
    return F.mse_loss(v, target)


@torch.no_grad()
def polyak_update(params: Iterable[torch.Tensor], target_params: Iterable[torch.Tensor], tau: float) -> None:
    """``target <- (1 - tau) * target + tau * param`` for each pair, in place.

    ``torch._foreach_lerp_`` does all pairs in one call (``lerp(t, p, tau) = t + tau * (p - t)``); the
    same multi-tensor kernels back ``torch.optim``'s ``foreach`` implementations.
    """
    targets = list(target_params)
    sources = list(params)
    if len(targets) != len(sources):
        raise ValueError(f"{len(sources)} params but {len(targets)} target params")
    torch._foreach_lerp_(targets, sources, tau)
