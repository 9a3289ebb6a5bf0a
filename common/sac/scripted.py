"""The fast path's whole update call -- ``K`` gradient steps, each with Adam and polyak -- as one TorchScript function.

:func:`sac_steps` is :meth:`SACAgent.gradients <common.sac.agent.SACAgent.gradients>` (the hand-written
backward passes of :mod:`common.sac.networks`), :meth:`Adam.step_flat <common.sac.optim.Adam.step_flat>`
and the polyak ``lerp_`` of ``SACAgent._fast_step``, written once more over plain tensors and scripted
with ``torch.jit.script``, with the loop over the ``K`` steps of one ``update(batch, n_updates=K)`` call
inside it. TorchScript needs no C++ compiler and scripts this in about a second, at the first update of a
process. What it saves: eager torch pays the Python interpreter and the Python-to-C++ binding for every
op (~200 an update, a few microseconds each); the TorchScript interpreter calls the same ATen ops
directly, so no Python runs between the kernels of a call. Further op savings over the eager fast path
(same arithmetic):

- gradients are written straight into views of one preallocated flat gradient buffer (``out=``), so no
  ``reshape`` + ``cat`` to flatten them;
- everything that does not depend on the parameters is done once per call for all ``K`` steps: the
  ``[s; s']`` actor input, the critic inputs ``[s, a]`` / ``[s, .]`` / ``[s', .]`` (each step then copies
  its sampled actions in), ``gamma * (1 - terminated)`` and the noise-only terms of ``log pi``;
- Adam is ``torch._fused_adam_`` on the single flat buffer (one kernel; its bias corrections come from
  the step count on the device) where the build has it, else the formulas of ``step_flat``;
- the metrics are computed at the last step only.

The values agree with the eager fast path and the autograd reference to float rounding
(``tests/test_sac.py``). Nothing here reads a value back to the host, and every tensor made here is made
on the device of the inputs (``tests/test_sac.py`` runs it with ``meta`` as the default device).
"""

from __future__ import annotations

import threading
import warnings
from typing import Any

import torch
from torch import Tensor


def _forward(x: Tensor, ws: list[Tensor], bs: list[Tensor], stacked: bool) -> list[Tensor]:
    """The MLP on ``x``; returns every layer's input (``x``, the post-ReLU activations) and the output last."""
    acts = [x]
    last = len(ws) - 1
    for j in range(len(ws)):
        if stacked:
            y = torch.baddbmm(bs[j], x, ws[j])
        else:
            y = torch.addmm(bs[j], x, ws[j])
        if j < last:
            y = torch.relu_(y)
        acts.append(y)
        x = y
    return acts


def _backward(
    acts: list[Tensor], g: Tensor, wts: list[Tensor], gws: list[Tensor], gbs: list[Tensor], rows: int, stacked: bool
) -> Tensor:
    """Vector-Jacobian product of :func:`_forward` for ``dL/d out = g`` (covering the first ``g.size(-2)`` rows).

    Parameter gradients come from the first ``rows`` rows and are written into ``gws`` / ``gbs``; returns
    ``dL/dz0``, the gradient at the first layer's output before its ReLU. ``wts`` are the transposed weights.
    """
    m = g.size(-2)
    for j in range(len(wts) - 1, -1, -1):
        x = acts[j]
        if x.size(-2) != m:
            x = x.narrow(-2, 0, m)
        gk = g
        xk = x
        if rows != m:
            gk = g.narrow(-2, 0, rows)
            xk = x.narrow(-2, 0, rows)
        if stacked:
            torch.bmm(xk.transpose(1, 2), gk, out=gws[j])  # dL/dW = x^T g
            torch.sum(gk, dim=[1], keepdim=True, out=gbs[j])
        else:
            torch.mm(xk.t(), gk, out=gws[j])
            torch.sum(gk, dim=[0], keepdim=False, out=gbs[j])
        if j > 0:  # through the layer (g W^T), then through the ReLU that produced x
            if g.size(-1) == 1:  # an outer product: a broadcast multiply is many times faster than (b)mm
                through = g * wts[j]
            elif stacked:
                through = torch.bmm(g, wts[j])
            else:
                through = torch.mm(g, wts[j])
            g = torch.ops.aten.threshold_backward(through, x, 0.0)
    return g


def sac_steps(
    actor_w: list[Tensor],
    actor_b: list[Tensor],
    actor_wt: list[Tensor],
    qf_w: list[Tensor],
    qf_b: list[Tensor],
    qf_wt: list[Tensor],
    target_w: list[Tensor],
    target_b: list[Tensor],
    vf_w: list[Tensor],
    vf_b: list[Tensor],
    vf_wt: list[Tensor],
    actor_gw: list[Tensor],
    actor_gb: list[Tensor],
    qf_gw: list[Tensor],
    qf_gb: list[Tensor],
    vf_gw: list[Tensor],
    vf_gb: list[Tensor],
    log_alpha: Tensor,
    alpha_grad: Tensor,
    flat_param: Tensor,
    flat_grad: Tensor,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    steps: Tensor,
    adam_lists: list[list[Tensor]],
    flat_qf: Tensor,
    flat_target: Tensor,
    obs: Tensor,
    actions: Tensor,
    rewards: Tensor,
    next_obs: Tensor,
    terminated: Tensor,
    noise: Tensor,
    n_updates: int,
    gamma: float,
    bound_target: bool,
    target_lo: float,
    target_hi: float,
    tau: float,
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
    target_entropy: float,
    log_std_min: float,
    log_std_max: float,
    autotune: bool,
    fused_adam: bool,
) -> Tensor:
    """``n_updates`` SAC gradient steps (critics, actor, temperature, value net; Adam; polyak), in place.

    The parameters (``*_w``, ``*_b``: detached views of ``flat_param``; ``*_wt`` their transposes),
    gradients (``*_gw``, ``*_gb``, ``alpha_grad``: views of ``flat_grad`` in the same layout), Adam's
    state (``exp_avg``, ``exp_avg_sq``, the per-parameter step counts ``steps``; ``adam_lists`` is
    ``[[flat_param], [flat_grad], [exp_avg], [exp_avg_sq], [steps[0]]]``), the target critics
    (``target_*``: views of ``flat_target``) and ``flat_qf`` (the critics' slice of ``flat_param``) are
    :class:`~common.sac.agent.SACAgent`'s own buffers. Step ``i`` uses batch rows ``[i n, (i + 1) n)`` and
    ``noise[i]`` (``(2n, act_dim)``: rows ``[:n]`` sample ``a ~ pi(.|s)``, rows ``[n:]`` ``a' ~ pi(.|s')``).
    ``log_std_min``, ``log_std_max``: the actor's log-std clip. With ``bound_target`` the target is
    clamped to ``[target_lo, target_hi]`` (``SACConfig.target_bounds``). Returns the metrics of the last step
    (``METRIC_NAMES`` order), from before that step.
    """
    rows = obs.size(0)
    n = rows // n_updates
    obs_dim = obs.size(1)
    act_dim = actions.size(1)
    dim = obs_dim + act_dim
    device = obs.device
    n_critics = qf_w[0].size(0)
    obs_k = obs.reshape(n_updates, n, obs_dim)
    next_k = next_obs.reshape(n_updates, n, obs_dim)
    # Work that does not depend on the parameters, once for all steps.
    actor_in = torch.cat([obs_k, next_k], dim=1)  # (K, 2n, obs): one policy pass over s and s'
    critic_in = torch.empty(n_updates, 2 * n, dim, device=device)  # rows [:n] (s, a), [n:] (s, pi(s))
    critic_in.view(n_updates, 2, n, dim)[:, :, :, :obs_dim].copy_(obs_k.unsqueeze(1))
    critic_in[:, :n, obs_dim:].copy_(actions.reshape(n_updates, n, act_dim))
    target_in = torch.empty(n_updates, n, dim, device=device)  # (s', a')
    target_in[:, :, :obs_dim].copy_(next_k)
    discount = torch.rsub(terminated, 1.0).mul_(gamma).reshape(n_updates, n)  # gamma (1 - terminated)
    rewards_k = rewards.reshape(n_updates, n)
    # log pi = const + 2 sum(u + softplus(-2u) - log_std / 2): the noise-only terms (see Actor.sample)
    half_log_2pi = 0.9189385332046727
    log2 = 0.6931471805599453
    lp_const = noise.square().sum(-1).mul_(-0.5).sub_(act_dim * (half_log_2pi + 2.0 * log2))
    grad_q = torch.empty(n_critics, 2 * n, 1, device=device)  # dL/dq for the stacked critic outputs
    grad_td = grad_q[:, :n, 0]
    grad_min = grad_q[:, n:, 0]
    grad_actor_out = torch.empty(n, 2 * act_dim, device=device)
    grad_u = grad_actor_out[:, :act_dim]
    grad_log_std = grad_actor_out[:, act_dim:]
    w0_action_t = qf_wt[0][:, :, obs_dim:]  # (n_critics, h, act): dz0 -> d action
    td_scale = 2.0 / (n_critics * n)
    metrics = torch.empty(0, device=device)
    for i in range(n_updates):
        alpha = log_alpha.exp()  # a tensor: nothing is read back to the host
        # Forward. Actor on s and s' (rows [:n] and [n:]); only rows [:n] get gradients.
        a_acts = _forward(actor_in[i], actor_w, actor_b, False)
        out = a_acts[-1]
        mean = out[:, :act_dim]
        raw_log_std = out[:, act_dim:]
        log_std = raw_log_std.clamp(log_std_min, log_std_max)
        scaled_noise = log_std.exp().mul_(noise[i])  # std * noise = u - mean
        u = mean + scaled_noise
        action = torch.tanh(u)
        half = torch.sub(u + torch.nn.functional.softplus(u * -2.0), log_std, alpha=0.5).sum(-1)
        log_prob_both = torch.add(lp_const[i], half, alpha=2.0)
        log_prob = log_prob_both[:n]
        # Target: r + gamma (1 - terminated) (min_k Q'_k(s', a') - alpha log pi(a'|s')); truncation bootstraps.
        target_in[i, :, obs_dim:].copy_(action[n:])
        t_out = _forward(target_in[i].expand(n_critics, n, dim), target_w, target_b, True)[-1]
        next_v = torch.addcmul(t_out.amin(0).squeeze(-1), alpha, log_prob_both[n:], value=-1.0)
        target = torch.addcmul(rewards_k[i], discount[i], next_v)
        if bound_target:  # SACConfig.target_bounds: clamp(y, lo, hi)
            target = target.clamp_(target_lo, target_hi)
        # Both critic passes at once: rows [:n] at (s, a), rows [n:] at (s, pi(s)).
        critic_in[i, n:, obs_dim:].copy_(action[:n])
        x_q = critic_in[i].expand(n_critics, 2 * n, dim)
        q_acts = _forward(x_q, qf_w, qf_b, True)
        q_both = q_acts[-1].squeeze(-1)
        qf = q_both[:, :n]
        min_qf_pi, argmin = q_both[:, n:].min(0)
        v_acts = _forward(a_acts[0][:n], vf_w, vf_b, False)
        value_target = torch.addcmul(min_qf_pi, alpha, log_prob, value=-1.0)
        log_prob_mean = log_prob.mean()

        # Backward (as SACAgent.gradients). Critic loss mean((qf - y)^2) on rows [:n]; actor loss
        # mean(alpha log_prob - min(qf_pi)) on rows [n:]: -1/n on the critic that attains the minimum.
        td_error = qf - target
        torch.mul(td_error, td_scale, out=grad_td)
        grad_min.zero_().scatter_(0, argmin.unsqueeze(0), -1.0 / n)
        grad_z0 = _backward(q_acts, grad_q, qf_wt, qf_gw, qf_gb, n, True)
        grad_pi = torch.bmm(grad_z0[:, n:], w0_action_t).sum(0)  # d actor_loss / d pi
        # Actor: with a = tanh(u), g_u = g_a (1 - a^2) + 2 a g_lp, g_log_std = g_u std noise - g_lp
        # (zero where the clip is active), g_lp = alpha / n (see Actor.sample_backward).
        g_lp = alpha / n
        a_pi = action[:n]
        torch.sub(grad_pi, a_pi * torch.sub(a_pi * grad_pi, g_lp, alpha=2.0), out=grad_u)
        torch.mul(grad_u, scaled_noise[:n], out=grad_log_std)
        grad_log_std.sub_(g_lp).mul_(raw_log_std[:n] == log_std[:n])
        _backward(a_acts, grad_actor_out, actor_wt, actor_gw, actor_gb, n, False)
        value_error = v_acts[-1].squeeze(-1) - value_target
        _backward(v_acts, value_error.mul(2.0 / n).unsqueeze(-1), vf_wt, vf_gw, vf_gb, n, False)
        alpha_coef = torch.add(log_prob_mean, target_entropy).neg_()
        if autotune:  # temperature loss -log_alpha (mean(log_prob) + target_entropy)
            alpha_grad.copy_(alpha_coef)

        if i == n_updates - 1:  # before the step: alpha_loss reads log_alpha
            if autotune:
                alpha_loss = log_alpha * alpha_coef
            else:
                alpha_loss = torch.zeros((), device=device)
            metrics = torch.stack(
                [
                    td_error.square().mean(),  # critic loss
                    alpha * log_prob_mean - min_qf_pi.mean(),  # actor loss
                    alpha_loss,
                    value_error.square().mean(),  # value loss
                    alpha,
                    qf.mean(),
                    log_prob_mean.neg(),  # entropy
                ]
            )

        # Adam, one step of every parameter (torch.optim.Adam's formulas), then polyak.
        steps.add_(1.0)
        if fused_adam:
            # The lists come from the caller: TorchScript drops this call (it returns nothing) when its
            # argument lists are built here, in the function.
            torch._fused_adam_(
                adam_lists[0], adam_lists[1], adam_lists[2], adam_lists[3], [], adam_lists[4],
                lr=lr, beta1=beta1, beta2=beta2, weight_decay=0.0, eps=eps, amsgrad=False, maximize=False,
            )  # fmt: skip
        else:
            step = steps[0]
            step_size = torch.pow(beta1, step).sub_(1.0).reciprocal_().mul_(lr)  # -lr / (1 - b1^t)
            bias2_sqrt = torch.pow(beta2, step).neg_().add_(1.0).sqrt_()
            exp_avg.lerp_(flat_grad, 1.0 - beta1)
            exp_avg_sq.mul_(beta2).addcmul_(flat_grad, flat_grad, value=1.0 - beta2)
            denom = exp_avg_sq.sqrt().div_(bias2_sqrt).add_(eps).div_(step_size)
            flat_param.addcdiv_(exp_avg, denom)
        flat_target.lerp_(flat_qf, tau)
    return metrics


_LOCK = threading.Lock()
_SCRIPTED: list[Any] = []


def scripted_sac_steps() -> Any:
    """:func:`sac_steps` scripted (once per process, about a second; thread-safe).

    Where this torch cannot script it (TorchScript is deprecated and may go), says so in a warning and
    returns :func:`sac_steps` itself: the same computation run by Python, op by op.
    """
    with _LOCK:
        if not _SCRIPTED:
            try:
                script = getattr(torch.jit, "script", None)  # deprecated for torch.compile; gone in torch 2.16
                if script is None:
                    raise RuntimeError(f"torch {torch.__version__} has no torch.jit.script")
                with warnings.catch_warnings():  # torch.compile needs a C++ compiler: see above
                    warnings.simplefilter("ignore", FutureWarning)
                    _SCRIPTED.append(script(sac_steps))
            except Exception as exc:  # any failure to script means: run it unscripted
                warnings.warn(
                    f"sac fast_impl: script: torch.jit.script failed, running the update unscripted: {exc}",
                    RuntimeWarning,
                    stacklevel=2,
                )
                _SCRIPTED.append(sac_steps)
        return _SCRIPTED[0]
