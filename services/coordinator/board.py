"""The run's TensorBoard event files, written by the coordinator under ``RUN_DIR/tensorboard/``.

The coordinator writes them for every role, from the learners' own status messages (their losses,
mean Q, alpha, entropy, updates per second, replay size, staleness): in compose, learners may run on
other hosts and the coordinator's run directory is the one place where a run's files are gathered
(results volume), so one writer there sees every learner without any learner needing the run
directory. Tags:

- ``<role>/<metric>`` for ``role`` in protagonist / adversary: ``critic_loss``, ``actor_loss``,
  ``alpha_loss``, ``value_loss``, ``alpha``, ``qf_mean``, ``entropy`` (the learner's last update),
  ``updates_per_s``, ``replay_size``, ``staleness_mean``, ``staleness_max``;
- ``phase/<phase>/adversary_return`` and ``phase/<phase>/protagonist_success``: means over the counted
  episodes of each phase that ended (the protagonist's success from where the adversary left it);
- ``eval/<field>`` (``success_rate``, ``mean_return``, ...) and ``progress/<field>``.

The x axis is the number of training episodes counted so far. Nothing is written when ``tensorboard``
is not installed (it is in the learner extra, with torch).
"""

from __future__ import annotations

import importlib.util
from typing import Any

import numpy as np

from common.messages import Status

LEARNER_COUNTERS = {"updates_per_s": "updates_per_s", "buffer": "replay_size", "staleness_mean": "staleness_mean",
                    "staleness_max": "staleness_max"}
"""A learner's status counter -> its TensorBoard name."""


class Board:
    def __init__(self, log_dir: Any) -> None:
        self.writer: Any = None
        if importlib.util.find_spec("tensorboard") is not None:
            from torch.utils.tensorboard import SummaryWriter  # only then: torch-free otherwise

            self.writer = SummaryWriter(str(log_dir))
        self.adversary_returns: list[float] = []  # of the counted episodes of the phase under way
        self.successes: list[bool] = []

    def metric(self, kind: str, fields: dict[str, Any], step: int, statuses: dict[str, Status]) -> None:
        """One ``metrics.jsonl`` line of the coordinator, as it is written: what of it goes on the board."""
        if kind in ("eval", "progress"):
            self.scalars(kind, fields, step)
        if kind == "progress":
            self.learners(statuses, step)
        elif kind == "episode" and fields.get("counted"):
            if fields.get("adversary_steps"):
                self.adversary_returns.append(float(fields["adversary_return"]))
            self.successes.append(bool(fields["success"]))
        elif kind == "phase" and fields.get("ended"):
            self.phase(str(fields["ended"]).split("/")[-1], self.adversary_returns, self.successes, step)
            self.adversary_returns, self.successes = [], []

    def scalars(self, prefix: str, fields: dict[str, Any], step: int) -> None:
        if self.writer is None:
            return
        for name, value in fields.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value):
                self.writer.add_scalar(f"{prefix}/{name}", value, step)

    def learners(self, statuses: dict[str, Status], step: int) -> None:
        """Each learner's last status: its losses (``info["losses"]``) and counters."""
        for service, st in statuses.items():
            role = service.removeprefix("learner_")
            losses = st.info.get("losses", {}) if isinstance(st.info.get("losses"), dict) else {}
            fields = dict(losses)  # whatever its SAC update reports (common.sac.agent.METRIC_NAMES)
            fields.update({name: st.counters[key] for key, name in LEARNER_COUNTERS.items() if key in st.counters})
            self.scalars(role, fields, step)

    def phase(self, phase: str, adversary_returns: list[float], successes: list[bool], step: int) -> None:
        """A phase that ended: its adversary's mean return and the protagonist's success rate."""
        fields: dict[str, Any] = {}
        if adversary_returns:
            fields["adversary_return"] = float(np.mean(adversary_returns))
        if successes:
            fields["protagonist_success"] = float(np.mean(successes))
        self.scalars(f"phase/{phase}", fields, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
