"""The safety layer between a policy and a robot driver: what may be commanded, whatever the policy says.

Independent of the policy and of the learner: it sees only the measured joint positions, the previous
target and the proposed target. :meth:`SafetyLayer.filter` returns the target to send, after, in order:

1. **non-finite** (NaN/inf anywhere): refused; the caller holds and ends the episode (``stop``);
2. **per-step**: each joint's move from the previous target clamped to ``max_step_rad``;
3. **velocity**: each joint's move from the *measured* position clamped to ``max_velocity * period``;
4. **joint limits**: clamped to the URDF's limits shrunk by ``joint_margin_rad``;
5. **workspace**: the flange and the S's centre (forward kinematics) must stay in the box
   ``workspace_low..workspace_high``; a target outside is refused, and the previous target (inside,
   by induction) is held instead.

Every clamp and refusal is counted under its name (:attr:`SafetyLayer.counts`) and logged (rate-limited).
:meth:`SafetyLayer.within` is the invariant every sent target satisfies (the property test checks it).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common.kinematics import ArmKinematics
from common.service_config import RobotConfig

EVENTS = ("non_finite", "step_clamped", "velocity_clamped", "joint_limit", "workspace")
"""What :attr:`SafetyLayer.counts` counts (each command counts at most once per event)."""

_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Filtered:
    """What :meth:`SafetyLayer.filter` decided for one proposed target."""

    target: np.ndarray
    """What to send (the previous target when refused)."""
    events: tuple[str, ...]
    """The clamps and refusals applied (names of :data:`EVENTS`)."""
    stop: bool
    """The proposal was refused in a way that ends the episode (non-finite)."""


class SafetyLayer:
    """Limits from a :class:`RobotConfig` and the arm's URDF; one per hardware actor."""

    def __init__(self, cfg: RobotConfig, kinematics: ArmKinematics, say: Callable[[str], None] | None = None) -> None:
        self.kin = kinematics
        self.lower = kinematics.lower + cfg.joint_margin_rad
        self.upper = kinematics.upper - cfg.joint_margin_rad
        self.max_step = float(cfg.max_step_rad)
        self.max_move = float(cfg.max_velocity) * cfg.period_s
        self.box_low = np.array(cfg.workspace_low, dtype=np.float64)
        self.box_high = np.array(cfg.workspace_high, dtype=np.float64)
        self.counts: Counter[str] = Counter()
        self.commands = 0
        self._say = say
        self._last_log = 0.0

    def in_workspace(self, q: np.ndarray) -> bool:
        flange, s_centre = self.kin.fk(q)
        pts = np.stack([flange, s_centre])
        return bool(np.all(pts >= self.box_low) and np.all(pts <= self.box_high))

    def within(self, target: np.ndarray, previous: np.ndarray, measured: np.ndarray) -> bool:
        """Whether ``target`` satisfies every limit (with ``previous`` sent before, ``measured`` now)."""
        t = np.asarray(target, dtype=np.float64)
        return bool(np.all(np.isfinite(t))
                    and np.all(t >= self.lower - _TOLERANCE) and np.all(t <= self.upper + _TOLERANCE)
                    and np.all(np.abs(t - previous) <= self.max_step + _TOLERANCE)
                    and np.all(np.abs(t - measured) <= self.max_move + _TOLERANCE)
                    and self.in_workspace(t))

    def start_target(self, measured: np.ndarray) -> np.ndarray:
        """The first ``previous`` target of an episode: the measured position, inside the joint limits
        (a start outside them is outside the task)."""
        return np.clip(np.asarray(measured, dtype=np.float64), self.lower, self.upper)

    def filter(self, proposed: np.ndarray, previous: np.ndarray, measured: np.ndarray) -> Filtered:
        """The target to send instead of ``proposed`` (see the module docstring)."""
        self.commands += 1
        prop = np.asarray(proposed, dtype=np.float64)
        prev = np.asarray(previous, dtype=np.float64)
        meas = np.asarray(measured, dtype=np.float64)
        if prop.shape != prev.shape or not np.all(np.isfinite(prop)):
            return self._done(prev, ("non_finite",), stop=True)
        events = []
        t = np.clip(prop, prev - self.max_step, prev + self.max_step)
        if np.any(t != prop):
            events.append("step_clamped")
        v = np.clip(t, meas - self.max_move, meas + self.max_move)
        if np.any(v != t):
            events.append("velocity_clamped")
        j = np.clip(v, self.lower, self.upper)
        if np.any(j != v):
            events.append("joint_limit")
        if not self.within(j, prev, meas):
            events.append("workspace")
            # hold the previous target where it is itself safe now; else the measured position, clamped
            hold = prev if self.within(prev, prev, meas) else np.clip(meas, self.lower, self.upper)
            return self._done(hold, tuple(events), stop=False)
        return self._done(j, tuple(events), stop=False)

    def _done(self, target: np.ndarray, events: tuple[str, ...], stop: bool) -> Filtered:
        for e in events:
            self.counts[e] += 1
        if events and self._say is not None and time.monotonic() - self._last_log > 1.0:
            self._last_log = time.monotonic()
            self._say(f"safety: {', '.join(events)} (command {self.commands}; totals {dict(self.counts)})")
        return Filtered(target, events, stop)
