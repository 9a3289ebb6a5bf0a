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

:meth:`SACAgent.losses` writes the four losses with autograd: it is the readable reference. ``update``
computes the same gradients with the hand-written backward passes of :mod:`common.sac.networks` (about a
third faster at the default sizes, see ``docs/benchmarks.md``); ``tests/test_sac.py`` checks that the two
agree for every parameter.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from common.sac import losses
from common.sac.arrays import load_npz, save_npz
from common.sac.config import SACConfig, derive_seed
from common.sac.networks import Actor, TwinQ, ValueNet, load_module_arrays, module_arrays
from common.sac.optim import Adam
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
        self.optimizer = Adam([p for p in self._named.values() if p.requires_grad], lr=cfg.lr)
        self._optim_names = [k for k, p in self._named.items() if p.requires_grad]
        self._polyak_src = list(self.qf.parameters())
        self._polyak_dst = list(self.qf_target.parameters())
        self.generator = torch.Generator(device=self.device).manual_seed(derive_seed(seed, "noise"))
        self.num_updates = 0

    # ----------------------------------------------------------------------------------------- learning
    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step on ``batch`` (whose rewards the caller may have replaced); returns metrics.

        Metrics (:data:`METRIC_NAMES`): the four losses, ``alpha``, the mean of both critics on the batch
        and ``entropy`` = ``-mean(log pi(a|s))``, all from before the step.
        """
        if batch.obs.device != self.device:
            batch = Batch(*(t.to(self.device, non_blocking=True) for t in batch))
        noise = torch.randn(2 * batch.obs.shape[0], self.act_dim, generator=self.generator, device=self.device)
        grads, metrics = self.gradients(batch, noise)
        self.optimizer.step(grads)
        losses.polyak_update(self._polyak_src, self._polyak_dst, self.cfg.tau)
        self.num_updates += 1
        return dict(zip(METRIC_NAMES, torch.stack(metrics).tolist(), strict=True))

    @torch.no_grad()
    def gradients(self, batch: Batch, noise: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The gradients of :meth:`losses` for the optimiser's parameters (in order), and the metrics.

        Same inputs and same values as :meth:`losses`, computed by hand-written backward passes: forward
        passes that keep their activations, then the vector-Jacobian product of each loss. ``n`` is the
        batch size; ``noise`` rows ``[:n]`` sample ``a ~ pi(.|s)``, rows ``[n:]`` ``a' ~ pi(.|s')``.
        """
        obs, actions, rewards, next_obs, terminated = batch[:5]
        n = obs.shape[0]
        alpha_t = self.log_alpha.exp()
        alpha = float(alpha_t)

        # Forward. One policy pass over s and s' (rows [:n] and [n:]); only rows [:n] get gradients.
        pi_both, log_prob_both, pi_saved = self.actor.sample_saving(torch.cat([obs, next_obs]), noise)
        pi, log_prob = pi_both[:n], log_prob_both[:n]
        next_q = self.qf_target(next_obs, pi_both[n:]).amin(0)
        # Bootstrap unless terminated; truncation still bootstraps (see losses.soft_q_target).
        target = losses.soft_q_target(rewards, terminated, next_q, log_prob_both[n:], alpha, self.cfg.gamma)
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
        grad_q = torch.zeros_like(q_both)
        torch.mul(td_error, 2.0 / td_error.numel(), out=grad_q[:, :n])
        grad_q[:, n:].scatter_(0, argmin.unsqueeze(0), -1.0 / n)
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
            alpha_t,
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
            return losses.soft_q_target(batch.rewards, batch.terminated, next_q, next_log_prob, alpha, self.cfg.gamma)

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
