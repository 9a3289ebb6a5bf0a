"""SAC hyperparameters: one documented dataclass, parsed with :func:`common.config.parse`.

No torch here: actors and the coordinator read this config too.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from typing import Literal

import numpy as np


def derive_seed(seed: int, stream: str) -> int:
    """An independent seed for one random stream of ``seed`` (``"init"``, ``"noise"``, ``"replay"``, ...).

    The agent and the replay buffer of a role are usually given the same seed; deriving one seed per
    stream keeps their generators from replaying the same raw sequence.
    """
    state = np.random.SeedSequence([seed & 0xFFFFFFFF, seed >> 32 & 0xFFFFFFFF, zlib.crc32(stream.encode())])
    return int(state.generate_state(1, np.uint64)[0] >> 1)


DEMONSTRATION_SOURCES = ("escapes",)
"""Where demonstrations come from: ``escapes`` are the planner's escapes of ``arl/Disentangle-v0``'s
training starts (never its test starts), replayed through the env (:mod:`common.arl.demonstrations`)."""


@dataclass
class DemonstrationsConfig:
    """Demonstrations kept in a replay of their own for the whole run and sampled at a fixed share of every
    minibatch (as DDPGfD and SACfD do); see ``docs/algorithm.md``. Off unless set (``demonstrations: null``)."""

    source: Literal["escapes"] = "escapes"
    """:data:`DEMONSTRATION_SOURCES`."""
    fraction: float = 0.1
    """The share of each minibatch drawn from the demonstrations: ``round(fraction * batch_size)`` rows of
    every gradient step, the rest from the replay buffer."""

    def validate(self) -> list[str]:
        if not (0.0 < self.fraction < 1.0):
            return [f"fraction: must be in (0, 1), got {self.fraction}"]
        return []

    def rows(self, batch_size: int) -> int:
        """Rows of a minibatch of ``batch_size`` drawn from the demonstrations (at least 1, at most all but 1)."""
        return min(batch_size - 1, max(1, round(self.fraction * batch_size)))


@dataclass
class SACConfig:
    """Hyperparameters of one SAC agent (protagonist or adversary).

    Seeds are not part of this config: :class:`~common.sac.agent.SACAgent` and
    :class:`~common.sac.replay.ReplayBuffer` take an explicit ``seed`` so the runner can derive one
    per role (and per process) from the run's seed; each derives its streams with :func:`derive_seed`.
    """

    hidden: list[int] = field(default_factory=lambda: [64, 64])
    """Hidden layer widths, shared by the actor, both Q critics and the value net ``V_P`` (ReLU)."""

    lr: float = 3e-4
    """Adam learning rate for actor, critics, value net and temperature (as in SB3 and CleanRL)."""

    batch_size: int = 256
    """Transitions per gradient step (minibatch sampled uniformly with replacement)."""

    gamma: float = 0.99
    """Discount factor of the soft Bellman target."""

    tau: float = 0.005
    """Polyak coefficient: ``target <- (1 - tau) * target + tau * online`` after every update."""

    init_alpha: float = 1.0
    """Initial entropy temperature alpha. 1.0 is the default of stable-baselines (the paper's
    implementation), SB3 and CleanRL; with ``autotune_alpha`` it is only a starting point."""

    autotune_alpha: bool = True
    """Learn alpha towards ``target_entropy`` (SAC-v2). False keeps alpha fixed at ``init_alpha``."""

    target_entropy: float | None = None
    """Entropy target of the temperature loss; None means ``-act_dim`` (the SAC paper's heuristic)."""

    buffer_size: int = 1_000_000
    """Replay capacity in transitions; the oldest are overwritten once it is full."""

    learning_starts: int = 1000
    """Transitions in the replay buffer before the first update (the runner checks this)."""

    updates_per_step: float = 1.0
    """Gradient steps per collected transition (update-to-data ratio). The paper used 5 for
    disentangling and 1 for the maze. Fractions are allowed (0.25 = one update per 4 transitions)."""

    fast: bool = True
    """The update path: True runs the fused one (hand-written gradients, one flat Adam step, one polyak
    step), False the autograd reference (``backward`` through the losses, Adam and polyak per parameter).
    Both compute the same update (``tests/test_sac.py``); the fused one was ~1.7x faster here (docs/benchmarks.md)."""

    fast_impl: Literal["cpp", "script", "eager"] = "cpp"
    """How the fast path runs (with ``fast``). ``"cpp"``: each ``update`` call -- all its gradient steps,
    each with its Adam and polyak step -- is one C++ op (:mod:`common.sac.native`; on the CPU with fused
    loops for the element-wise work), built with the machine's C++ compiler at the first update of the
    first process (tens of seconds, then cached in ``~/.cache/arl/native`` or ``$ARL_NATIVE_CACHE``;
    ``python -m common.sac.native`` builds it ahead); where it cannot be built -- no compiler, as in the
    Docker learner image -- it says so in a warning and runs ``"script"``. ``"script"``: the same
    computation as one TorchScript function (:mod:`common.sac.scripted`; no compiler needed, scripted in
    about a second). ``"eager"``: the same hand-written gradients, flat Adam and polyak steps as eager
    torch ops from Python (the previous default). All compute the same updates to float rounding
    (``tests/test_sac.py``); speed in docs/benchmarks.md."""

    compile: bool = False
    """With ``fast`` and ``fast_impl: eager``: compile the gradient computation with ``torch.compile`` (needs
    a C++ compiler on the learner's machine; the first update of a process then takes tens of seconds to
    compile)."""

    device: str = "cpu"
    """Torch device of the learner ("cpu", "cuda", "cuda:1"). Replay storage stays in host memory."""

    target_bounds: tuple[float, float] | None = None
    """*Extension* (the paper: none; off by default). ``[lo, hi]`` clamps the critics' soft Bellman target
    ``y = r + gamma (1 - terminated) (min_k Q'_k(s', a') - alpha log pi(a'|s'))`` to ``[lo, hi]`` before the
    TD error, in every update path (the autograd reference and ``fast_impl`` eager, script and cpp). ``y``
    is a constant for the gradient, so only the target changes. Meant for tasks whose returns are known to
    lie in a range (``arl/Disentangle-v0``: ``[-64, 1]``), where bootstrapping from actions outside the
    data (demonstrations with a high update-to-data ratio) can drive Q far outside it; see
    ``docs/algorithm.md``. ``lo < hi``, both finite; null: no clamp."""

    demonstrations: DemonstrationsConfig | None = None
    """*Extension* (the paper: none). Demonstrations in every minibatch (:class:`DemonstrationsConfig`);
    the protagonist's only (the run config refuses them for the adversary)."""

    def resolved_target_bounds(self) -> tuple[float, float]:
        """``target_bounds`` as two floats; ``(-inf, inf)`` (no clamp) where it is null."""
        if self.target_bounds is None:
            return -math.inf, math.inf
        return float(self.target_bounds[0]), float(self.target_bounds[1])

    def resolved_target_entropy(self, act_dim: int) -> float:
        """``target_entropy`` with None replaced by ``-act_dim``."""
        return -float(act_dim) if self.target_entropy is None else float(self.target_entropy)

    def validate(self) -> list[str]:
        """Every out-of-range value, one line per problem (called by :func:`common.config.parse`)."""
        errors: list[str] = []
        if not self.hidden:
            errors.append("hidden: needs at least one layer")
        for i, width in enumerate(self.hidden):
            if width < 1:
                errors.append(f"hidden[{i}]: must be >= 1, got {width}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            errors.append(f"lr: must be a positive finite number, got {self.lr}")
        if self.batch_size < 1:
            errors.append(f"batch_size: must be >= 1, got {self.batch_size}")
        if not 0.0 <= self.gamma <= 1.0:
            errors.append(f"gamma: must be in [0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            errors.append(f"tau: must be in (0, 1], got {self.tau}")
        if not (self.init_alpha > 0 and math.isfinite(self.init_alpha)):
            errors.append(f"init_alpha: must be a positive finite number, got {self.init_alpha}")
        if self.target_entropy is not None and not math.isfinite(self.target_entropy):
            errors.append(f"target_entropy: must be finite or null, got {self.target_entropy}")
        if self.buffer_size < 1:
            errors.append(f"buffer_size: must be >= 1, got {self.buffer_size}")
        if self.learning_starts < 0:
            errors.append(f"learning_starts: must be >= 0, got {self.learning_starts}")
        if not (self.updates_per_step > 0 and math.isfinite(self.updates_per_step)):
            errors.append(f"updates_per_step: must be a positive finite number, got {self.updates_per_step}")
        if self.fast_impl not in ("cpp", "script", "eager"):
            errors.append(f"fast_impl: must be 'cpp', 'script' or 'eager', got {self.fast_impl!r}")
        if self.compile and self.fast_impl != "eager":
            errors.append("compile: true compiles the eager fast path: it needs fast_impl: eager")
        if self.target_bounds is not None:
            bounds = tuple(self.target_bounds)
            if len(bounds) != 2 or not all(
                isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b) for b in bounds
            ):
                errors.append(f"target_bounds: must be [lo, hi] of two finite numbers or null, got {bounds!r}")
            elif not bounds[0] < bounds[1]:
                errors.append(f"target_bounds: needs lo < hi, got [{bounds[0]}, {bounds[1]}]")
        if self.demonstrations is not None and self.batch_size < 2:
            errors.append("demonstrations: need batch_size >= 2 (a minibatch shares demonstrations and replay)")
        if not (self.device == "cpu" or self.device == "cuda" or self.device.startswith("cuda:")):
            errors.append(f"device: must be 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")
        return errors
