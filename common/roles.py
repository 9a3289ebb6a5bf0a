"""The roles and phases of Algorithm 1, and which learners a run has: the one place each is written.

Torch-free and Zenoh-free (the actor imports it). Everything else imports these names:
:mod:`common.keys` (the roles in key expressions), :mod:`common.messages` (the values a message may
carry), :mod:`common.arl.schedule` (the phase clock), :mod:`common.arl.episode` (whose transition a
step is), the coordinator's evaluation rounds, the launcher, the coordinator and the actor (who runs).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Final, Literal, Protocol, TypeAlias

if TYPE_CHECKING:
    from common.arl.config import ARLConfig

ADVERSARY: Final = "adversary"
PROTAGONIST: Final = "protagonist"
EVALUATION: Final = "evaluation"
"""The phase announced while an evaluation round runs: nobody learns, the protagonist's version holds."""
DONE: Final = "done"
"""The phase once the last iteration has finished."""

ROLES: Final = (ADVERSARY, PROTAGONIST)
"""The two agents; each has its own transitions, weights and value keys, and its own learner."""
TRAINING_PHASES: Final = ROLES
"""The phases in which a role learns: a transition is tagged with one of them."""
PHASES: Final = (ADVERSARY, PROTAGONIST, EVALUATION, DONE)
"""Every phase the coordinator announces."""

Role: TypeAlias = Literal["adversary", "protagonist"]
Phase: TypeAlias = Literal["adversary", "protagonist", "evaluation", "done"]
"""A phase as announced (messages)."""
ClockPhase: TypeAlias = Literal["adversary", "protagonist", "done"]
"""A phase of the clock (:class:`common.arl.schedule.PhaseClock`): evaluation is the coordinator's, not the clock's."""


class _HasARL(Protocol):
    @property
    def arl(self) -> ARLConfig: ...


def learners_for(cfg: _HasARL) -> tuple[Role, ...]:
    """The roles that have a learner in this run: the protagonist always, the adversary only when it learns
    (``arl.adversary: sac``). A random adversary (``"random"``) acts but keeps no data; with ``"none"``
    (``adversary_horizon: 0``) there is no adversary step at all."""
    return (PROTAGONIST, ADVERSARY) if cfg.arl.adversary == "sac" else (PROTAGONIST,)


def adversary_acts(cfg: _HasARL) -> bool:
    """Whether episodes have adversary steps (``"sac"`` or ``"random"``; ``"none"`` is plain SAC)."""
    return cfg.arl.adversary != "none"


def learner_service(role: str) -> str:
    """The service name of a role's learner (``learner_protagonist``): its process, principal and status key."""
    return f"learner_{role}"


__all__ = ["ADVERSARY", "DONE", "EVALUATION", "PHASES", "PROTAGONIST", "ROLES", "TRAINING_PHASES", "ClockPhase",
           "Phase", "Role", "adversary_acts", "learner_service", "learners_for"]
