"""Soft Actor-Critic: config, networks, losses, replay buffer, agent, and torch-free policy inference.

One file per concept:

- :mod:`common.sac.config` -- :class:`SACConfig`, the documented hyperparameters (no torch).
- :mod:`common.sac.networks` -- tanh-Gaussian actor, twin Q critics (stacked), state-value net ``V_P``.
- :mod:`common.sac.losses` -- the SAC losses and the polyak update as small pure functions.
- :mod:`common.sac.replay` -- preallocated replay buffer, terminated and truncated kept apart.
- :mod:`common.sac.optim` -- Adam over a fixed parameter list, one fused kernel per step.
- :mod:`common.sac.agent` -- :class:`SACAgent`: one fused gradient step, acting, export, checkpoints.
- :mod:`common.sac.numpy_policy` -- :class:`NumpyPolicy` / :class:`NumpyValue` for actors without torch.
- :mod:`common.sac.arrays` -- atomic ``.npz`` save / pickle-free load of named arrays (no torch).

This package ``__init__`` imports nothing, so ``common.sac.numpy_policy`` loads without torch.
"""
