"""The phase clock of Algorithm 1: ``K_A`` adversary episodes, then ``K_P`` protagonist episodes, ``N`` times.

An episode counts in the phase it started in, so an episode still running when the phase changes (in
the distributed service, on another actor) is neither lost nor counted twice. Phases with a quota of 0
are skipped. The clock is plain data: the coordinator persists it and restores it.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.roles import ADVERSARY, DONE, PROTAGONIST
from common.roles import ClockPhase as Phase


@dataclass
class PhaseClock:
    """Where the run stands: iteration, phase, and finished episodes counted in the current phase."""

    adversary_episodes: int
    protagonist_episodes: int
    iterations: int
    iteration: int = 0
    phase: Phase = ADVERSARY
    episodes_in_phase: int = 0

    def __post_init__(self) -> None:
        if self.adversary_episodes < 0 or self.protagonist_episodes < 1 or self.iterations < 1:
            raise ValueError("need adversary_episodes >= 0, protagonist_episodes >= 1, iterations >= 1")
        if self.phase == ADVERSARY and self.adversary_episodes == 0:
            self.phase = PROTAGONIST

    @property
    def done(self) -> bool:
        return self.phase == DONE

    @property
    def quota(self) -> int:
        """Episodes the current phase needs in all."""
        if self.phase == ADVERSARY:
            return self.adversary_episodes
        if self.phase == PROTAGONIST:
            return self.protagonist_episodes
        return 0

    def record(self, iteration: int, phase: str) -> bool:
        """Count one finished episode that started in ``(iteration, phase)``; True when the phase changed.

        Episodes that started in an earlier phase are not counted: the phase they belonged to is over
        and already had its quota.
        """
        if self.done or iteration != self.iteration or phase != self.phase:
            return False
        self.episodes_in_phase += 1
        if self.episodes_in_phase < self.quota:
            return False
        self.episodes_in_phase = 0
        if self.phase == ADVERSARY:
            self.phase = PROTAGONIST
        else:
            self.iteration += 1
            if self.iteration >= self.iterations:
                self.phase = DONE
            else:
                self.phase = ADVERSARY if self.adversary_episodes > 0 else PROTAGONIST
        return True
