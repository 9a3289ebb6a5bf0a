"""The adversary's reward ``r_A = -V_P(s')``, recomputed whenever a batch is sampled.

See ``docs/algorithm.md``: ``V_P`` keeps changing while adversary data sits in the replay buffer, so a
reward fixed at collection time would describe an old protagonist. Terminal transitions (the adversary's
step ended the task) keep the fixed reward they were stored with
(:func:`common.arl.episode.adversary_terminal_reward`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from common.sac.replay import Batch


def relabel_adversary(batch: Batch, value_net: Callable[[torch.Tensor], torch.Tensor]) -> Batch:
    """``batch`` with the reward of every non-terminal transition replaced by ``-value_net(next_obs)``.

    ``V_P`` is evaluated on the device of ``value_net``'s parameters (a replay buffer samples on the CPU,
    the net may be on a GPU); the batch comes back on its own device. A ``value_net`` without parameters
    (a plain function) gets ``next_obs`` where it is.
    """
    params = value_net.parameters() if isinstance(value_net, nn.Module) else iter(())
    first = next(params, None)
    device = first.device if first is not None else batch.next_obs.device
    with torch.no_grad():
        values = value_net(batch.next_obs.to(device)).reshape(-1).to(batch.rewards.device)
    return batch._replace(rewards=torch.where(batch.terminated > 0.5, batch.rewards, -values))
