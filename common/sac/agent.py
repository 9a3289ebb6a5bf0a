"""The SAC agent: networks, optimiser, one fused gradient step, acting, export and checkpoints.

:meth:`SACAgent.update` does one gradient step of critics, actor, temperature and value net, then the
polyak update of the target critics. All four losses are computed from the same parameters and their
gradients go into **one** Adam step (Acme's SAC likewise computes every gradient before applying any).
That is exact, not an approximation, because each loss only reaches its own parameters:

- the critic target is built without gradient from the target critics, with ``alpha`` a constant;
- the actor loss differentiates the critics with respect to the action only, never their parameters;
- the temperature loss and the value target treat ``log_prob`` / ``q`` as constants.

The one difference from SB3 / CleanRL, which step the critics before computing the actor loss, is that
the actor sees the critics of the start of the step rather than of its middle. Adam keeps separate
moments per parameter, so one optimiser over all parameters equals one optimiser per network.

Two paths compute an update, picked by ``SACConfig.fast``:

- the **fast** path (default): hand-written backward passes (those of :mod:`common.sac.networks`), one
  Adam step over all parameters at once (they, Adam's moments and step counts are views of flat buffers)
  and the polyak update as one ``lerp_`` of the flat target buffer. ``SACConfig.fast_impl`` says how it
  runs: ``"cpp"`` (default) runs a whole ``update`` call -- its ``K`` steps, each with Adam and polyak --
  as one C++ op built with the system's compiler (:mod:`common.sac.native`), falling back to ``"script"``
  where none can be built: the same computation as one TorchScript function (:mod:`common.sac.scripted`);
  ``"eager"`` runs :meth:`SACAgent.gradients` and :meth:`~common.sac.optim.Adam.step_flat` as
  eager ops from Python (the previous default), optionally compiled (``SACConfig.compile``);
- the **reference** path: :meth:`SACAgent.losses` writes the four losses with autograd (the readable
  version), ``backward`` fills ``.grad``, Adam and polyak run per parameter.

``tests/test_sac.py`` checks the hand-written gradients against autograd for every parameter, and the two
paths against each other update by update. ``update(batch, n_updates=k)`` takes ``k`` steps in one call
(the caller samples all their batches at once). Speed: ``docs/benchmarks.md``.
"""

from __future__ import annotations

import shutil
import threading
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.sac import losses, native
from common.sac.arrays import load_npz, save_npz
from common.sac.config import SACConfig, derive_seed
from common.sac.networks import Actor, TwinQ, ValueNet, load_module_arrays, module_arrays
from common.sac.numpy_policy import LOG_STD_MAX, LOG_STD_MIN
from common.sac.optim import Adam, flat_views
from common.sac.replay import Batch

METRIC_NAMES = ("critic_loss", "actor_loss", "alpha_loss", "value_loss", "alpha", "qf_mean", "entropy")
"""Keys of the dict returned by :meth:`SACAgent.update`, in order."""


def set_torch_threads(n: int) -> None:
    """Set torch's intra-op threads for this process (process-wide; call once at learner start).

    Use 1: at the default sizes (``[64, 64]``, batch 256) a second thread does not speed an update up, and
    on a busy machine its spin-waiting makes updates several times slower (``docs/benchmarks.md``).
    """
    torch.set_num_threads(n)


class SACAgent:
    """One SAC learner: actor, twin critics ``qf`` (+ ``qf_target``), value net ``vf``, ``log_alpha``.

    ``seed`` fixes parameter initialisation and the noise of :meth:`update` and stochastic :meth:`act`.
    """

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig, seed: int) -> None:
        errors = cfg.validate()
        if errors:
            raise ValueError("invalid SACConfig: " + "; ".join(errors))
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        self.target_entropy = cfg.resolved_target_entropy(act_dim)
        init = torch.Generator().manual_seed(derive_seed(seed, "init"))
        self.actor = Actor(obs_dim, act_dim, cfg.hidden, init).to(self.device)
        self.qf = TwinQ(obs_dim, act_dim, cfg.hidden, init).to(self.device)
        self.qf_target = TwinQ(obs_dim, act_dim, cfg.hidden, init).to(self.device)
        self.qf_target.load_state_dict(self.qf.state_dict())
        self.qf_target.requires_grad_(False)
        self.vf = ValueNet(obs_dim, cfg.hidden, init).to(self.device)
        self.log_alpha = torch.tensor(
            float(np.log(cfg.init_alpha)), device=self.device, requires_grad=cfg.autotune_alpha
        )
        self._named = self._named_params()
        trainable = [p for p in self._named.values() if p.requires_grad]
        # One flat buffer for all trained parameters (each parameter a view of it), one for the target
        # critics: the fast path's Adam and polyak steps are then a few operations on whole buffers.
        self.flat_params = _flatten(trainable)
        self.flat_target = _flatten(list(self.qf_target.parameters()))
        for module in (self.actor, self.qf, self.qf_target, self.vf):
            module._cache_params()
        first_qf = next(i for i, p in enumerate(trainable) if p is next(iter(self.qf.parameters())))
        qf_offset = sum(p.numel() for p in trainable[:first_qf])
        self._flat_qf = self.flat_params.narrow(0, qf_offset, self.flat_target.numel())  # qf's parameters
        self.optimizer = Adam(trainable, lr=cfg.lr, flat_param=self.flat_params)
        self._optim_names = [k for k, p in self._named.items() if p.requires_grad]
        self._polyak_src = list(self.qf.parameters())
        self._polyak_dst = list(self.qf_target.parameters())
        self.generator = torch.Generator(device=self.device).manual_seed(derive_seed(seed, "noise"))
        self.num_updates = 0
        self._flat_gradients = self.flat_gradients
        if cfg.fast and cfg.compile:
            self._flat_gradients = compiled(self.flat_gradients)
        self._script_args: tuple[Any, ...] | None = None  # fast_impl script / cpp: built at the first update
        self._native_generic = False  # tests: the C++ op's ATen-only path (what runs off the CPU) on the CPU
        self.native = False
        """Whether updates run the C++ op (``fast_impl: cpp`` and it could be built); known after the first update."""

    # ----------------------------------------------------------------------------------------- learning
    def update(self, batch: Batch, n_updates: int = 1) -> dict[str, float]:
        """``n_updates`` gradient steps on ``batch`` (whose rewards the caller may have replaced); returns metrics.

        Step ``i`` uses rows ``[i * m, (i + 1) * m)`` of the batch, ``m = len(batch) / n_updates``: the
        caller samples the batches of all steps at once (``buffer.sample(n_updates * batch_size)``).
        ``cfg.fast`` picks the path: the fused one (hand-written gradients, flat Adam and polyak steps) or
        the autograd reference (:meth:`losses`, ``backward``, Adam and polyak per parameter); both give
        the same updates (``tests/test_sac.py``) and draw the same noise.

        Metrics (:data:`METRIC_NAMES`) are those of the last step: the four losses, ``alpha``, the mean of
        both critics on its batch and ``entropy`` = ``-mean(log pi(a|s))``, all from before that step.
        """
        rows = batch.obs.shape[0]
        if n_updates < 1 or rows % n_updates:
            raise ValueError(f"a batch of {rows} rows does not split into {n_updates} updates")
        if batch.obs.device != self.device:
            batch = Batch(*(t.to(self.device, non_blocking=True) for t in batch))
        m = rows // n_updates
        # all the steps' noise in one draw: rows [:m] of each sample a ~ pi(.|s), rows [m:] a' ~ pi(.|s')
        noise = torch.randn(n_updates, 2 * m, self.act_dim, generator=self.generator, device=self.device)
        if self.cfg.fast and self.cfg.fast_impl != "eager":
            metrics = self._scripted_steps(batch, noise, n_updates)
            self.num_updates += n_updates
            return dict(zip(METRIC_NAMES, metrics.tolist(), strict=True))
        step = self._fast_step if self.cfg.fast else self._plain_step
        metrics = torch.empty(0)
        for i in range(n_updates):
            part = batch if n_updates == 1 else Batch(*(t.narrow(0, i * m, m) for t in batch))
            metrics = step(part, noise[i])
        self.num_updates += n_updates
        return dict(zip(METRIC_NAMES, metrics.tolist(), strict=True))

    def _scripted_steps(self, batch: Batch, noise: torch.Tensor, n_updates: int) -> torch.Tensor:
        """``n_updates`` fast-path steps in one call of the C++ op or the TorchScript function; the last metrics."""
        if self._script_args is None:
            self._script_args = self._build_script_args()
        fn, params, hyper = self._script_args
        with torch.no_grad():
            if self.native:
                out: torch.Tensor = fn(
                    *params, [batch.obs, batch.actions, batch.rewards, batch.next_obs, batch.terminated, noise],
                    n_updates, *hyper,
                )  # fmt: skip
            else:
                # Without the profiling executor's optimisation passes (nothing here to fuse on a CPU): no
                # profiling runs at the first calls of each new K, and no slower steady state (measured).
                with torch.jit.optimized_execution(False):
                    out = fn(
                        *params, batch.obs, batch.actions, batch.rewards, batch.next_obs, batch.terminated, noise,
                        n_updates, *hyper,
                    )  # fmt: skip
        return out

    def _build_script_args(self) -> tuple[Any, tuple[Any, ...], tuple[Any, ...]]:
        """The scripted step function and its fixed arguments: views of this agent's flat buffers.

        Parameter views alias ``flat_params`` (updated in place, so they stay valid); the gradient views
        alias one flat gradient buffer in the same layout, which the function fills by ``out=`` writes.
        """
        from common.sac.scripted import scripted_sac_steps  # scripts on first use (about a second)

        trainable = self.optimizer.params
        flat_grad = torch.zeros_like(self.flat_params)
        grad_views = dict(zip(self._optim_names, flat_views(flat_grad, trainable), strict=True))
        alpha_grad = grad_views.get("log_alpha", torch.zeros((), device=self.device))

        def layers(module: Any) -> list[list[torch.Tensor]]:
            ws = [w.detach() for w in module.weights]
            return [ws, [b.detach() for b in module.biases], [w.mT for w in ws]]

        def grads(prefix: str, module: Any) -> list[list[torch.Tensor]]:
            n = len(module.weights)
            return [[grad_views[f"{prefix}/{kind}.{i}"] for i in range(n)] for kind in ("weights", "biases")]

        target = layers(self.qf_target)[:2]
        opt = self.optimizer
        hyper = (
            self.cfg.gamma, self.cfg.target_bounds is not None, *self.cfg.resolved_target_bounds(),
            self.cfg.tau, opt.lr, opt.beta1, opt.beta2, opt.eps, self.target_entropy,
            float(LOG_STD_MIN), float(LOG_STD_MAX), self.cfg.autotune_alpha, opt.fused,
        )  # fmt: skip
        if self.cfg.fast_impl == "cpp":
            try:
                op = native.load()
            except native.NativeUnavailableError as exc:
                warn_native_unavailable(str(exc))
            else:
                self.native = True
                nets = [t for m in (self.actor, self.qf) for ts in layers(m) for t in ts]
                nets += [t for ts in (*target, *layers(self.vf)) for t in ts]
                grad_list = [t for m, name in ((self.actor, "actor"), (self.qf, "qf"), (self.vf, "vf"))
                             for ts in grads(name, m) for t in ts]  # fmt: skip
                state = [
                    self.log_alpha.detach(), alpha_grad, self.flat_params, flat_grad, opt.exp_avg_flat,
                    opt.exp_avg_sq_flat, opt.steps_flat, self._flat_qf, self.flat_target,
                ]  # fmt: skip
                counts = tuple(len(m.weights) for m in (self.actor, self.qf, self.vf))
                return op, (nets, *counts, grad_list, state), (*hyper, self._native_generic)
        params = (
            *layers(self.actor), *layers(self.qf), *target, *layers(self.vf),
            *grads("actor", self.actor), *grads("qf", self.qf), *grads("vf", self.vf),
            self.log_alpha.detach(), alpha_grad, self.flat_params, flat_grad,
            opt.exp_avg_flat, opt.exp_avg_sq_flat, opt.steps_flat,
            [[self.flat_params], [flat_grad], [opt.exp_avg_flat], [opt.exp_avg_sq_flat], [opt.steps_flat[0]]],
            self._flat_qf, self.flat_target,
        )  # fmt: skip
        return scripted_sac_steps(), params, hyper

    def _fast_step(self, batch: Batch, noise: torch.Tensor) -> torch.Tensor:
        grad, metrics = self._flat_gradients(batch, noise)
        self.optimizer.step_flat(grad)
        with torch.no_grad():
            self.flat_target.lerp_(self._flat_qf, self.cfg.tau)  # polyak, all target critics in one op
        return metrics

    def _plain_step(self, batch: Batch, noise: torch.Tensor) -> torch.Tensor:
        self.optimizer.zero_grad()
        terms = self.losses(batch, noise)
        torch.autograd.backward([t for t in terms[:4] if t.requires_grad])
        self.optimizer.step()
        losses.polyak_update(self._polyak_src, self._polyak_dst, self.cfg.tau)
        return torch.stack([t.detach() for t in terms])

    @torch.no_grad()
    def flat_gradients(self, batch: Batch, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`gradients` as one flat gradient (``flat_params``' layout) and the metrics stacked."""
        grads, metrics = self.gradients(batch, noise)
        return torch.cat([g.reshape(-1) for g in grads]), torch.stack(metrics)

    @torch.no_grad()
    def gradients(self, batch: Batch, noise: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The gradients of :meth:`losses` for the optimiser's parameters (in order), and the metrics.

        Same inputs and same values as :meth:`losses`, computed by hand-written backward passes: forward
        passes that keep their activations, then the vector-Jacobian product of each loss. ``n`` is the
        batch size; ``noise`` rows ``[:n]`` sample ``a ~ pi(.|s)``, rows ``[n:]`` ``a' ~ pi(.|s')``.
        """
        obs, actions, rewards, next_obs, terminated = batch[:5]
        n = obs.shape[0]
        alpha = self.log_alpha.detach().exp()  # a tensor: nothing is read back to the host

        # Forward. One policy pass over s and s' (rows [:n] and [n:]); only rows [:n] get gradients.
        pi_both, log_prob_both, pi_saved = self.actor.sample_saving(torch.cat([obs, next_obs]), noise)
        pi, log_prob = pi_both[:n], log_prob_both[:n]
        next_q = self.qf_target(next_obs, pi_both[n:]).amin(0)
        # Bootstrap unless terminated; truncation still bootstraps (see losses.soft_q_target).
        target = losses.soft_q_target(
            rewards, terminated, next_q, log_prob_both[n:], alpha, self.cfg.gamma, self.cfg.target_bounds
        )
        # Both critic passes at once: rows [:n] at (s, a) for the critic loss, rows [n:] at (s, pi(s))
        # for the actor loss and the value target.
        q_both, q_saved = self.qf.q_saving(torch.cat([obs, obs]), torch.cat([actions, pi]))
        qf, qf_pi = q_both[:, :n], q_both[:, n:]
        min_qf_pi, argmin = qf_pi.min(0)
        v, v_saved = self.vf.forward_saving(obs)
        v = v.squeeze(-1)
        value_target = losses.soft_value_target(min_qf_pi, log_prob, alpha)
        log_prob_mean = log_prob.mean()

        # Backward. dL/dq for the stacked critic outputs: the critic loss mean((qf - y)^2) over the
        # (n_critics, n) entries on rows [:n]; the actor loss mean(alpha log_prob - min(qf_pi)) on rows
        # [n:], -1/n on the critic that attains the minimum.
        td_error = qf - target
        grad_min = torch.zeros_like(qf_pi).scatter_(0, argmin.unsqueeze(0), -1.0 / n)
        grad_q = torch.cat([td_error * (2.0 / td_error.numel()), grad_min], dim=1)
        qf_grads, grad_z0 = self.qf.backward(q_saved, grad_q.unsqueeze(-1), weight_rows=n)
        grad_pi = self.qf.action_grad(grad_z0[:, n:], self.obs_dim)  # d actor_loss / d pi
        # The actor loss also has alpha * mean(log_prob): d/d log_prob = alpha / n.
        actor_grads = self.actor.sample_backward(pi_saved, grad_pi, alpha / n)
        value_error = v - value_target
        vf_grads, _ = self.vf.backward(v_saved, value_error.mul(2.0 / n).unsqueeze(-1))
        grads = [*actor_grads, *qf_grads, *vf_grads]
        if self.cfg.autotune_alpha:
            # temperature loss -log_alpha * (mean(log_prob) + target_entropy)
            alpha_coef = (log_prob_mean + self.target_entropy).neg_()
            grads.insert(0, alpha_coef)
            alpha_loss = self.log_alpha * alpha_coef
        else:
            alpha_loss = torch.zeros((), device=self.device)

        metrics = [
            td_error.square().mean(),  # critic loss
            alpha * log_prob_mean - min_qf_pi.mean(),  # actor loss
            alpha_loss,
            value_error.square().mean(),  # value loss
            alpha,
            qf.mean(),
            log_prob_mean.neg(),  # entropy
        ]
        return grads, metrics

    def td_target(self, batch: Batch, noise: torch.Tensor) -> torch.Tensor:
        """Soft TD target ``y`` of shape ``(n,)`` for ``batch``, with ``a' = tanh(mean + std * noise)``.

        Bootstraps from ``s'`` unless ``terminated``; a truncated step bootstraps (``losses.soft_q_target``).
        """
        with torch.no_grad():
            alpha = self.log_alpha.exp()
            next_pi, next_log_prob = self.actor.sample(batch.next_obs, noise)
            next_q = self.qf_target(batch.next_obs, next_pi).amin(0)
            return losses.soft_q_target(
                batch.rewards, batch.terminated, next_q, next_log_prob, alpha, self.cfg.gamma, self.cfg.target_bounds
            )

    def losses(self, batch: Batch, noise: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The losses of one update and its metrics, as 0-d tensors in :data:`METRIC_NAMES` order.

        ``noise`` is standard normal ``(2n, act_dim)``: rows ``[:n]`` sample ``a ~ pi(.|s)``, rows ``[n:]``
        sample ``a' ~ pi(.|s')`` for the target. The first four are the critic, actor, temperature and value
        losses; each has a gradient only for its own parameters (``tests/test_sac.py`` checks that).
        """
        obs, actions = batch.obs, batch.actions
        n = obs.shape[0]
        target = self.td_target(batch, noise[n:])
        alpha = self.log_alpha.detach().exp()

        pi, log_prob = self.actor.sample(obs, noise[:n])
        log_prob_mean = log_prob.detach().mean()
        qf = self.qf(obs, actions)
        critic_loss = losses.critic_loss(qf, target)
        # min(0).values, not amin(0): its backward is one scatter, amin's is six ops (ties split evenly).
        min_qf_pi = self.qf(obs, pi, detach_params=True).min(0).values
        actor_loss = losses.actor_loss(log_prob, min_qf_pi, alpha)
        with torch.no_grad():
            value_target = losses.soft_value_target(min_qf_pi, log_prob, alpha)
        value_loss = losses.value_loss(self.vf(obs), value_target)
        if self.cfg.autotune_alpha:
            alpha_loss = losses.temperature_loss(self.log_alpha, log_prob_mean, self.target_entropy)
        else:
            alpha_loss = torch.zeros((), device=self.device)
        return critic_loss, actor_loss, alpha_loss, value_loss, alpha, qf.detach().mean(), -log_prob_mean

    # ----------------------------------------------------------------------------------------- acting
    @torch.inference_mode()
    def act(self, obs: np.ndarray, deterministic: bool = False, noise: np.ndarray | None = None) -> np.ndarray:
        """Actions in ``[-1, 1]`` (float32) for ``obs`` of shape ``(obs_dim,)`` or ``(n, obs_dim)``.

        Stochastic actions use ``noise`` (standard normal, shaped like the actions) if given, else a draw
        from the agent's generator; :class:`~common.sac.numpy_policy.NumpyPolicy` takes the same noise.
        """
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device).reshape(-1, self.obs_dim)
        mean, log_std = self.actor.distribution(x)
        if deterministic:
            action = torch.tanh(mean)
        else:
            if noise is None:
                eps = torch.randn(mean.shape, generator=self.generator, device=self.device)
            else:
                eps = torch.as_tensor(np.asarray(noise, dtype=np.float32), device=self.device).reshape(mean.shape)
            action = torch.tanh(mean + log_std.exp() * eps)
        out = action.cpu().numpy()
        return out[0] if np.ndim(obs) == 1 else out

    @torch.inference_mode()
    def value(self, obs: np.ndarray) -> np.ndarray:
        """``V_P(obs)``: shape ``(n,)`` for ``obs`` of shape ``(n, obs_dim)``, ``()`` for one observation."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device).reshape(-1, self.obs_dim)
        v = self.vf(x).cpu().numpy()
        return v.reshape(()) if np.ndim(obs) == 1 else v

    # ----------------------------------------------------------------------------------------- export
    def export_policy(self) -> dict[str, np.ndarray]:
        """Actor weights as float32 arrays by layer name (the layout of :mod:`common.sac.numpy_policy`)."""
        return module_arrays(self.actor)

    def export_value(self) -> dict[str, np.ndarray]:
        """``V_P`` weights as float32 arrays by layer name; see :func:`~common.sac.networks.value_net_from_arrays`."""
        return module_arrays(self.vf)

    def load_value(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Replace this agent's ``vf`` weights by exported ones (same shapes, finite) or raise ValueError."""
        load_module_arrays(self.vf, arrays)

    def load_policy(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Replace this agent's actor weights by exported ones (same shapes, finite) or raise ValueError."""
        load_module_arrays(self.actor, arrays)

    # ----------------------------------------------------------------------------------------- checkpoints
    def _named_params(self) -> dict[str, torch.Tensor]:
        named: dict[str, torch.Tensor] = {"log_alpha": self.log_alpha}
        for prefix, module in (("actor", self.actor), ("qf", self.qf), ("vf", self.vf)):
            for name, p in module.named_parameters():
                named[f"{prefix}/{name}"] = p
        return named

    def state_dict_arrays(self) -> dict[str, np.ndarray]:
        """Everything needed to resume training bit-exactly, as numpy arrays (no pickle).

        Keys: ``actor/*``, ``qf/*``, ``qf_target/*``, ``vf/*``, ``log_alpha``; the Adam state
        ``optim/step/<param>``, ``optim/exp_avg/<param>``, ``optim/exp_avg_sq/<param>``; the noise
        generator's state ``generator_state`` (uint8) and ``num_updates``.
        """
        out = {name: p.detach().cpu().numpy().copy() for name, p in self._named.items()}
        for name, t in self.qf_target.state_dict().items():
            out[f"qf_target/{name}"] = t.cpu().numpy().copy()
        for key, value in self.optimizer.state_arrays(self._optim_names).items():
            out[f"optim/{key}"] = value
        out["generator_state"] = self.generator.get_state().numpy().copy()
        out["num_updates"] = np.array(self.num_updates, dtype=np.int64)
        return out

    def load_state_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Restore :meth:`state_dict_arrays` output; raises ValueError listing every mismatch (and loads nothing)."""
        expected = self.state_dict_arrays()
        problems = [f"missing array {k!r}" for k in sorted(set(expected) - set(arrays))]
        problems += [f"unexpected array {k!r}" for k in sorted(set(arrays) - set(expected))]
        for k in sorted(set(expected) & set(arrays)):
            if k != "generator_state" and np.shape(arrays[k]) != np.shape(expected[k]):
                problems.append(f"{k}: shape {np.shape(arrays[k])}, expected {np.shape(expected[k])}")
        if problems:
            raise ValueError("invalid SAC checkpoint: " + "; ".join(problems))
        with torch.no_grad():
            for name, p in self._named.items():
                p.copy_(torch.as_tensor(np.asarray(arrays[name], dtype=np.float32)))
            for name, t in self.qf_target.state_dict().items():
                t.copy_(torch.as_tensor(np.asarray(arrays[f"qf_target/{name}"], dtype=np.float32)))
        optim = {k.removeprefix("optim/"): v for k, v in arrays.items() if k.startswith("optim/")}
        self.optimizer.load_state_arrays(self._optim_names, optim)
        self.generator.set_state(torch.from_numpy(np.array(arrays["generator_state"], dtype=np.uint8)))
        self.num_updates = int(arrays["num_updates"])

    def save_checkpoint(self, path: str | Path) -> None:
        """:meth:`state_dict_arrays` to an ``.npz`` file, written atomically (no pickle)."""
        save_npz(path, self.state_dict_arrays())

    def load_checkpoint(self, path: str | Path) -> None:
        """Restore a file written by :meth:`save_checkpoint` (read with ``allow_pickle=False``)."""
        self.load_state_arrays(load_npz(path))


def compiled(fn: Callable[[Batch, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]) -> Callable[..., Any]:
    """``fn`` compiled with ``torch.compile`` (one graph, static shapes); needs a C++ compiler for the CPU."""
    if not any(shutil.which(cc) for cc in ("c++", "g++", "clang++")):
        raise ValueError("sac compile: true needs a C++ compiler (c++, g++ or clang++) on this machine")
    return torch.compile(fn, fullgraph=True, dynamic=False)


def warn_native_unavailable(reason: str) -> None:
    """Say once per process that ``fast_impl: cpp`` runs the TorchScript update instead, and why."""
    with _WARNED_LOCK:
        if _WARNED:
            return
        _WARNED.append(reason)
    warnings.warn(
        f"sac fast_impl: cpp is not available here, using fast_impl: script (the same updates): {reason}",
        RuntimeWarning,
        stacklevel=3,
    )


_WARNED: list[str] = []
_WARNED_LOCK = threading.Lock()


def _flatten(params: list[torch.Tensor]) -> torch.Tensor:
    """A flat copy of ``params``, each parameter then made a view of its slice (values unchanged)."""
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    offset = 0
    for p in params:
        p.data = flat[offset : offset + p.numel()].view(p.shape)
        offset += p.numel()
    return flat
