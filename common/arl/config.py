"""The ARL hyperparameters: who acts, for how long, and the alternating phase schedule."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from common.arl.schedule import PROTAGONIST


@dataclass
class ARLConfig:
    """Algorithm 1 of the paper.

    adversary:
        ``"sac"`` a learning adversary (ASAC); ``"random"`` a uniformly random adversary (the RA
        baseline); ``"none"`` no adversary at all (plain SAC; same as ``adversary_horizon: 0``).
    adversary_horizon:
        ``H_A``, the adversary's steps from a reset state before the protagonist takes over.
        It may not exceed the env's horizon (the env's clock runs during the adversary's steps too).
    adversary_episodes:
        ``K_A``, episodes per iteration in which only the adversary learns (the protagonist collects).
        A non-learning adversary has nothing to learn: use 0 with ``random`` and ``none``.
    protagonist_episodes:
        ``K_P``, episodes per iteration in which only the protagonist learns (the adversary collects).
    iterations:
        ``N``, the number of (adversary phase, protagonist phase) iterations.
    adversary_action_repeat:
        *Extension* (the paper: 1). The adversary holds each action for this many env steps, so
        ``H_A`` steps are ``ceil(H_A / repeat)`` decisions; each decision is one transition of its
        learner, from the state it decided in to the state after the held steps. Applies to the random
        adversary too (``RA`` with the same repeat is the control). See ``docs/algorithm.md``.
    adversary_epsilon:
        *Extension* (the paper: 0). The probability that a decision of the learning adversary is
        uniformly random instead of its policy's, in every phase: exploration that does not decay with
        the adversary's entropy. See ``docs/algorithm.md``.
    adversary_horizon_min:
        *Extension* (the paper: null, every episode's adversary acts ``adversary_horizon`` steps). When
        set, each episode's adversary horizon is drawn uniformly from ``[adversary_horizon_min,
        adversary_horizon]``: the protagonist takes over anywhere along the adversary's way, not only at
        its end. See ``docs/algorithm.md``.
    adversary_random_share:
        *Extension* (the paper: 0). The probability that a protagonist-phase episode's adversary is the
        random one (uniform decisions, held like the learning adversary's) instead of the learning
        adversary: the protagonist's starts are then a mixture of where the adversary aims and where a
        random walk goes. The adversary learns from those transitions too (off-policy). Adversary-phase
        episodes always use the learning adversary. See ``docs/algorithm.md``.
    """

    adversary: Literal["sac", "random", "none"] = "sac"
    adversary_horizon: int = 100
    adversary_episodes: int = 10
    protagonist_episodes: int = 10
    iterations: int = 50
    adversary_action_repeat: int = 1
    adversary_epsilon: float = 0.0
    adversary_horizon_min: int | None = None
    adversary_random_share: float = 0.0

    def validate(self) -> list[str]:
        errors = []
        if self.adversary_horizon < 0:
            errors.append(f"adversary_horizon: must be 0 or more, got {self.adversary_horizon}")
        if self.adversary == "none" and self.adversary_horizon != 0:
            errors.append("adversary_horizon: must be 0 when adversary is 'none'")
        if self.adversary != "none" and self.adversary_horizon == 0:
            errors.append(f"adversary_horizon: a '{self.adversary}' adversary needs at least 1 step "
                          "(use adversary: none for plain SAC)")
        if self.adversary_episodes < 0:
            errors.append(f"adversary_episodes: must be 0 or more, got {self.adversary_episodes}")
        if self.adversary == "sac" and self.adversary_episodes == 0:
            errors.append("adversary_episodes: a learning adversary needs at least 1 episode per iteration")
        if self.adversary != "sac" and self.adversary_episodes != 0:
            errors.append(f"adversary_episodes: a '{self.adversary}' adversary does not learn; set 0 "
                          "(its episodes would only delay the protagonist)")
        if self.protagonist_episodes < 1:
            errors.append(f"protagonist_episodes: must be at least 1, got {self.protagonist_episodes}")
        if self.adversary_action_repeat < 1:
            errors.append(f"adversary_action_repeat: must be at least 1, got {self.adversary_action_repeat}")
        if not 0.0 <= self.adversary_epsilon <= 1.0:
            errors.append(f"adversary_epsilon: must be in [0, 1], got {self.adversary_epsilon}")
        if self.adversary_epsilon > 0 and self.adversary != "sac":
            errors.append(f"adversary_epsilon: only a learning adversary ('sac') has a policy to explore "
                          f"around, got adversary '{self.adversary}'")
        if self.adversary_horizon_min is not None and not 1 <= self.adversary_horizon_min <= self.adversary_horizon:
            errors.append(f"adversary_horizon_min: must be between 1 and adversary_horizon "
                          f"({self.adversary_horizon}), got {self.adversary_horizon_min}")
        if not 0.0 <= self.adversary_random_share <= 1.0:
            errors.append(f"adversary_random_share: must be in [0, 1], got {self.adversary_random_share}")
        if self.adversary_random_share > 0 and self.adversary != "sac":
            errors.append(f"adversary_random_share: only a learning adversary ('sac') is mixed with a random "
                          f"one, got adversary '{self.adversary}'")
        if self.iterations < 1:
            errors.append(f"iterations: must be at least 1, got {self.iterations}")
        return errors

    def draw_adversary_horizon(self, rng: np.random.Generator) -> int:
        """The adversary's horizon for one episode: ``adversary_horizon``, or a uniform draw from
        ``[adversary_horizon_min, adversary_horizon]`` when that is set."""
        if self.adversary_horizon_min is None:
            return self.adversary_horizon
        return int(rng.integers(self.adversary_horizon_min, self.adversary_horizon + 1))

    def random_adversary_episode(self, phase: str, rng: np.random.Generator) -> bool:
        """Whether this episode's adversary is the random one (``adversary_random_share``); no draw when
        the share is 0, so runs without it keep their random streams."""
        if self.adversary_random_share <= 0.0 or phase != PROTAGONIST:
            return False
        return bool(rng.random() < self.adversary_random_share)

    @property
    def total_episodes(self) -> int:
        return self.iterations * (self.adversary_episodes + self.protagonist_episodes)
