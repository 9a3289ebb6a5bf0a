"""The adversary's reward ``r_A = -V_P(s')``, recomputed whenever a batch is sampled.

See ``docs/algorithm.md``: ``V_P`` keeps changing while adversary data sits in the replay buffer, so a
reward fixed at collection time would describe an old protagonist. Terminal transitions (the adversary's
step ended the task) keep the fixed reward they were stored with
(:func:`common.arl.episode.adversary_terminal_reward`).
"""

from __future__ import annotations

import torch
from torch import nn

from common.sac.replay import Batch


def relabel_adversary(batch: Batch, value_net: nn.Module) -> Batch:
    """``batch`` with the reward of every non-terminal transition replaced by ``-value_net(next_obs)``."""
    with torch.no_grad():
        values = value_net(batch.next_obs).reshape(-1)
    return batch._replace(rewards=torch.where(batch.terminated > 0.5, batch.rewards, -values))
