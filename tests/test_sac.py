"""SAC losses, networks, agent update, optimiser and checkpoints (real torch, small cases by hand)."""

from __future__ import annotations

import math
import shutil
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from common.config import ConfigError, parse
from common.sac import agent as agent_module
from common.sac import losses, native, scripted
from common.sac.agent import METRIC_NAMES, SACAgent
from common.sac.config import SACConfig, derive_seed
from common.sac.networks import Actor, TwinQ, value_net_from_arrays
from common.sac.optim import HAS_FUSED_KERNEL, Adam
from common.sac.replay import Batch, ReplayBuffer

OBS, ACT = 3, 2


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():  # type: ignore[no-untyped-def]
    """Tiny ops: a second OpenMP thread only adds contention on a shared machine (docs/benchmarks.md)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def t(values: list[float] | list[list[float]]) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32)


def random_batch(n: int = 32, seed: int = 0, obs_dim: int = OBS, act_dim: int = ACT) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(n, obs_dim, generator=g),
        actions=torch.rand(n, act_dim, generator=g) * 2 - 1,
        rewards=torch.randn(n, generator=g),
        next_obs=torch.randn(n, obs_dim, generator=g),
        terminated=(torch.rand(n, generator=g) < 0.2).float(),
        truncated=(torch.rand(n, generator=g) < 0.2).float(),
    )


# ------------------------------------------------------------------------------------------------ losses
def test_soft_q_target_by_hand() -> None:
    # r + gamma * (1 - terminated) * (next_q - alpha * next_log_prob)
    y = losses.soft_q_target(
        rewards=t([1.0, -1.0]),
        terminated=t([0.0, 0.0]),
        next_q=t([2.0, 4.0]),
        next_log_prob=t([0.5, -1.0]),
        alpha=0.2,
        gamma=0.9,
    )
    assert torch.allclose(y, t([1.0 + 0.9 * (2.0 - 0.1), -1.0 + 0.9 * (4.0 + 0.2)]))


def test_soft_q_target_clamps_to_bounds_by_hand() -> None:
    # clamp(r + gamma * (1 - terminated) * (next_q - alpha * next_log_prob), lo, hi): rows above, inside, below
    args = dict(rewards=t([1.0, 0.0, -1.0]), terminated=t([0.0, 0.0, 1.0]), next_q=t([5.0, 0.5, 9.0]),
                next_log_prob=t([0.0, 0.0, 0.0]), alpha=0.2, gamma=0.9)  # fmt: skip
    assert losses.soft_q_target(**args).tolist() == pytest.approx([5.5, 0.45, -1.0])  # type: ignore[arg-type]
    assert losses.soft_q_target(**args, bounds=(-0.5, 2.0)).tolist() == pytest.approx([2.0, 0.45, -0.5])  # type: ignore[arg-type]


def test_soft_q_target_cuts_bootstrap_only_at_termination() -> None:
    # Three copies of one transition: plain, terminated, truncated. Truncation is not an argument at all.
    y = losses.soft_q_target(
        rewards=t([0.5, 0.5, 0.5]),
        terminated=t([0.0, 1.0, 0.0]),
        next_q=t([3.0, 3.0, 3.0]),
        next_log_prob=t([0.0, 0.0, 0.0]),
        alpha=torch.tensor(1.0),
        gamma=0.5,
    )
    assert y.tolist() == [2.0, 0.5, 2.0]


def test_agent_targets_at_terminated_vs_truncated_steps() -> None:
    agent = SACAgent(OBS, ACT, SACConfig(gamma=0.9), seed=0)
    row = random_batch(1, seed=3)
    flags = [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)]  # (terminated, truncated)
    batch = Batch(
        obs=row.obs.repeat(4, 1),
        actions=row.actions.repeat(4, 1),
        rewards=row.rewards.repeat(4),
        next_obs=row.next_obs.repeat(4, 1),
        terminated=t([f[0] for f in flags]),
        truncated=t([f[1] for f in flags]),
    )
    noise = torch.randn(1, ACT).repeat(4, 1)
    y = agent.td_target(batch, noise)
    reward = row.rewards.item()
    assert y[1].item() == pytest.approx(reward) and y[3].item() == pytest.approx(reward)  # no bootstrap
    assert y[2].item() == y[0].item()  # truncated: bootstraps exactly like a non-terminal step
    assert y[0].item() != pytest.approx(reward)


def test_update_path_targets_at_terminated_vs_truncated_steps() -> None:
    # The fast path (SACAgent.gradients, used by update) computes its own targets: check them too.
    agent = SACAgent(OBS, ACT, SACConfig(gamma=0.9), seed=0)
    base = random_batch(16, seed=4)
    noise = torch.randn(32, ACT)
    zeros, ones = torch.zeros(16), torch.ones(16)
    critic_loss = {}
    for name, term, trunc in [("plain", zeros, zeros), ("terminated", ones, zeros), ("truncated", zeros, ones)]:
        _, metrics = agent.gradients(base._replace(terminated=term, truncated=trunc), noise)
        critic_loss[name] = metrics[0].item()
    with torch.no_grad():
        qf = agent.qf(base.obs, base.actions)
    assert critic_loss["terminated"] == pytest.approx(((qf - base.rewards) ** 2).mean().item(), rel=1e-6)
    assert critic_loss["truncated"] == critic_loss["plain"] != pytest.approx(critic_loss["terminated"])


def test_critic_loss_by_hand() -> None:
    qf = t([[1.0, 2.0], [3.0, 4.0]])  # (n_critics=2, n=2)
    target = t([1.0, 1.0])
    # squared errors 0, 1 (qf1) and 4, 9 (qf2): mean over critics of each MSE = (0.5 + 6.5) / 2
    assert losses.critic_loss(qf, target).item() == pytest.approx(3.5)
    # equals SB3's 0.5 * (mse(qf1) + mse(qf2))
    assert losses.critic_loss(qf, target).item() == pytest.approx(0.5 * (0.5 + 6.5))


def test_actor_loss_by_hand() -> None:
    log_prob = t([-1.0, 0.5])
    min_qf_pi = t([2.0, 1.0])
    # mean(alpha * log_prob - q) = ((0.5 * -1 - 2) + (0.5 * 0.5 - 1)) / 2
    assert losses.actor_loss(log_prob, min_qf_pi, 0.5).item() == pytest.approx(-1.625)


def test_temperature_loss_by_hand_and_direction() -> None:
    log_alpha = torch.tensor(math.log(0.5), requires_grad=True)
    log_prob = t([-0.1, -0.3])  # entropy estimate 0.2, above the target -1: alpha should shrink
    loss = losses.temperature_loss(log_alpha, log_prob, target_entropy=-1.0)
    assert loss.item() == pytest.approx(-math.log(0.5) * (-0.2 - 1.0))
    loss.backward()
    assert log_alpha.grad is not None
    assert log_alpha.grad.item() == pytest.approx(1.2)  # positive gradient: gradient descent lowers alpha
    # below the target entropy the gradient flips sign: alpha grows
    log_alpha.grad = None
    losses.temperature_loss(log_alpha, t([2.0, 3.0]), target_entropy=-1.0).backward()
    assert log_alpha.grad.item() == pytest.approx(-1.5)


def test_temperature_loss_does_not_reach_the_policy() -> None:
    log_prob = t([-0.1, -0.3]).requires_grad_()
    log_alpha = torch.tensor(0.0, requires_grad=True)
    losses.temperature_loss(log_alpha, log_prob, -1.0).backward()
    assert log_prob.grad is None


def test_value_target_and_loss_by_hand() -> None:
    target = losses.soft_value_target(t([2.0, 1.0]), t([-1.0, 0.5]), alpha=0.5)
    assert target.tolist() == [2.5, 0.75]
    assert not target.requires_grad
    assert losses.value_loss(t([1.0, 2.0]), t([0.0, 4.0])).item() == pytest.approx(2.5)


def test_polyak_update_by_hand() -> None:
    params = [torch.ones(2, 3), torch.full((4,), 2.0)]
    targets = [torch.zeros(2, 3), torch.zeros(4)]
    losses.polyak_update(params, targets, tau=0.1)
    assert torch.allclose(targets[0], torch.full((2, 3), 0.1))
    assert torch.allclose(targets[1], torch.full((4,), 0.2))
    losses.polyak_update(params, targets, tau=0.1)
    assert torch.allclose(targets[0], torch.full((2, 3), 0.19))
    with pytest.raises(ValueError):
        losses.polyak_update(params, targets[:1], tau=0.1)


# ------------------------------------------------------------------------------------------------ networks
def test_twin_q_matches_two_separate_mlps_with_set_weights() -> None:
    # obs_dim 1, act_dim 1, one hidden unit: qf_k(s, a) = w2_k * relu(w0_k . [s, a] + b0_k) + b2_k
    qf = TwinQ(1, 1, [1], torch.Generator().manual_seed(0))
    with torch.no_grad():
        qf.weights[0].copy_(t([[[1.0], [1.0]], [[2.0], [-1.0]]]))
        qf.biases[0].copy_(t([[[0.0]], [[0.5]]]))
        qf.weights[1].copy_(t([[[2.0]], [[-3.0]]]))
        qf.biases[1].copy_(t([[[1.0]], [[0.0]]]))
    obs, act = t([[1.0], [-2.0]]), t([[0.5], [1.0]])
    q = qf(obs, act)
    # qf1: 2 * relu(s + a) + 1 -> [4, 1];  qf2: -3 * relu(2 s - a + 0.5) -> [-6, 0]
    assert q.tolist() == [[4.0, 1.0], [-6.0, 0.0]]


def test_twin_q_detached_params_send_gradients_only_to_actions() -> None:
    qf = TwinQ(OBS, ACT, [8], torch.Generator().manual_seed(0))
    actions = torch.rand(5, ACT, requires_grad=True)
    qf(torch.randn(5, OBS), actions, detach_params=True).sum().backward()
    assert actions.grad is not None and actions.grad.abs().sum() > 0
    assert all(p.grad is None for p in qf.parameters())


def test_actor_log_prob_matches_torch_distributions() -> None:
    actor = Actor(OBS, ACT, [16, 16], torch.Generator().manual_seed(1))
    obs = torch.randn(64, OBS)
    noise = torch.randn(64, ACT)
    action, log_prob = actor.sample(obs, noise)
    mean, log_std = actor.distribution(obs)
    u = mean + log_std.exp() * noise
    normal = torch.distributions.Normal(mean.double(), log_std.exp().double())
    expected = (normal.log_prob(u.double()) - torch.log1p(-(torch.tanh(u.double()) ** 2))).sum(-1)
    assert torch.allclose(log_prob.double(), expected, atol=1e-4)
    assert torch.allclose(action, torch.tanh(u))
    assert action.abs().max() < 1


def test_actor_log_prob_is_finite_for_saturated_actions() -> None:
    actor = Actor(1, 1, [4], torch.Generator().manual_seed(0))
    with torch.no_grad():
        actor.biases[-1].copy_(t([30.0, -5.0]))  # mean 30 (tanh saturates), small std
        actor.weights[-1].zero_()
    action, log_prob = actor.sample(torch.zeros(3, 1), torch.zeros(3, 1))
    assert torch.isfinite(log_prob).all()
    assert action.tolist() == [[1.0], [1.0], [1.0]]


# ------------------------------------------------------------------------------------------------ agent
def test_each_loss_reaches_only_its_own_parameters() -> None:
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[16, 16]), seed=0)
    batch = random_batch()
    noise = torch.randn(2 * 32, ACT)
    critic_loss, actor_loss, alpha_loss, value_loss = agent.losses(batch, noise)[:4]
    groups = {
        "qf": list(agent.qf.parameters()),
        "actor": list(agent.actor.parameters()),
        "log_alpha": [agent.log_alpha],
        "vf": list(agent.vf.parameters()),
    }
    owner = {"critic": "qf", "actor": "actor", "alpha": "log_alpha", "value": "vf"}
    for name, loss in zip(owner, (critic_loss, actor_loss, alpha_loss, value_loss), strict=True):
        for group, params in groups.items():
            grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
            nonzero = any(g is not None and g.abs().sum() > 0 for g in grads)
            assert nonzero == (group == owner[name]), f"{name} loss and {group} parameters"
    assert all(not p.requires_grad for p in agent.qf_target.parameters())


def test_update_step_equals_separate_gradients_of_each_loss() -> None:
    cfg = SACConfig(hidden=[16, 16])
    agent = SACAgent(OBS, ACT, cfg, seed=0)
    batch = random_batch()
    noise = torch.randn(2 * 32, ACT)
    params = [p for p in agent.optimizer.params]
    terms = agent.losses(batch, noise)[:4]
    expected = [torch.zeros_like(p) for p in params]
    for loss in terms:
        for e, g in zip(expected, torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True), strict=True):
            if g is not None:
                e += g
    agent.optimizer.zero_grad()
    torch.autograd.backward(list(agent.losses(batch, noise)[:4]))
    for p, e in zip(params, expected, strict=True):
        assert p.grad is not None
        assert torch.allclose(p.grad, e, atol=1e-6)


@pytest.mark.parametrize(
    ("obs_dim", "act_dim", "hidden", "autotune"),
    [(3, 2, [16, 16], True), (5, 1, [8], True), (2, 4, [16, 8, 4], False)],
)
def test_hand_written_gradients_equal_autograd(obs_dim: int, act_dim: int, hidden: list[int], autotune: bool) -> None:
    """update() uses SACAgent.gradients; it must agree with autograd on the reference SACAgent.losses."""
    agent = SACAgent(obs_dim, act_dim, SACConfig(hidden=hidden, autotune_alpha=autotune), seed=0)
    batch = random_batch(48, seed=2, obs_dim=obs_dim, act_dim=act_dim)
    with torch.no_grad():  # a log-std bias that puts some samples on each clip of [LOG_STD_MIN, LOG_STD_MAX]
        agent.actor.biases[-1][act_dim:] = torch.linspace(-25.0, 5.0, act_dim) if act_dim > 1 else 3.0
    for step in range(3):
        noise = torch.randn(2 * 48, act_dim, generator=torch.Generator().manual_seed(step))
        params = agent.optimizer.params
        reference = agent.losses(batch, noise)
        expected = torch.autograd.grad(sum(t for t in reference[:4] if t.requires_grad), params, allow_unused=True)
        grads, metrics = agent.gradients(batch, noise)
        assert len(grads) == len(params)
        for name, p, g, e in zip(agent._optim_names, params, grads, expected, strict=True):
            e = torch.zeros_like(p) if e is None else e
            assert g.shape == p.shape, name
            assert torch.allclose(g, e, rtol=1e-4, atol=1e-6), f"{name}: max diff {(g - e).abs().max():.3g}"
        for name, ours, ref in zip(METRIC_NAMES, metrics, reference, strict=True):
            assert ours.item() == pytest.approx(ref.item(), rel=1e-5, abs=1e-6), name
        agent.optimizer.step(grads)  # move on, so later steps test other weights and Adam state


def _state(agent: SACAgent) -> dict[str, torch.Tensor]:
    """Every tensor an update changes: parameters, target critics, Adam's moments and step counts."""
    out = {name: p.detach().clone() for name, p in agent._named.items()}
    out |= {f"qf_target/{k}": v.clone() for k, v in agent.qf_target.state_dict().items()}
    out |= {f"optim/{k}": torch.from_numpy(v) for k, v in agent.optimizer.state_arrays(agent._optim_names).items()}
    return out


HAS_CXX = native.compiler() is not None
_NEEDS_CXX = pytest.mark.skipif(not HAS_CXX, reason="no C++ compiler")
IMPLS = ["script", "eager", pytest.param("cpp", marks=_NEEDS_CXX), pytest.param("cpp-generic", marks=_NEEDS_CXX)]
"""The fast path's implementations; ``cpp-generic`` is the C++ op's ATen-only path (what runs off the CPU)."""


def fast_agent(obs_dim: int, act_dim: int, cfg: SACConfig, seed: int) -> SACAgent:
    """An agent whose fast path is ready: built (``fast_impl: cpp`` must then run the C++ op, not fall back)."""
    generic = cfg.fast_impl == "cpp-generic"  # type: ignore[comparison-overlap]
    if generic:
        cfg = replace(cfg, fast_impl="cpp")
    agent = SACAgent(obs_dim, act_dim, cfg, seed)
    agent._native_generic = generic
    if cfg.fast and cfg.fast_impl == "cpp":
        agent._script_args = agent._build_script_args()
        assert agent.native, "fast_impl: cpp fell back to script although a C++ compiler is here"
    return agent


BINDING_BOUNDS = (-0.4, 0.6)
"""``target_bounds`` that clamp a good share of ``random_batch``'s targets at both ends (rewards ~ N(0, 1)),
but not all of them (``test_target_bounds_bind_in_every_update_path`` checks it)."""


@pytest.mark.parametrize("bounds", [None, BINDING_BOUNDS])
@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize(
    ("obs_dim", "act_dim", "hidden", "autotune", "n_updates"),
    [(3, 1, [64, 64], True, 1), (3, 2, [16, 16], True, 3), (2, 4, [16, 8, 4], False, 2), (5, 1, [8], True, 5)],
)
def test_fast_update_equals_the_autograd_reference_update(
    obs_dim: int, act_dim: int, hidden: list[int], autotune: bool, n_updates: int, impl: str,
    bounds: tuple[float, float] | None,
) -> None:  # fmt: skip
    """sac.fast (hand-written gradients, flat Adam, one polyak op; each fast_impl: the TorchScript call,
    the C++ op, the eager ops) against sac.fast: false (autograd, Adam and polyak per parameter), update
    by update: every parameter, the temperature, the target critics and Adam's state agree, as do the
    metrics; both draw the same noise. With and without ``target_bounds``."""
    n = 48
    cfg = SACConfig(hidden=hidden, autotune_alpha=autotune, fast_impl=impl, lr=1e-3, target_bounds=bounds)  # type: ignore[arg-type]
    agents = {fast: fast_agent(obs_dim, act_dim, replace(cfg, fast=fast), seed=4) for fast in (True, False)}
    for agent in agents.values():  # some log-std samples on each clip of [LOG_STD_MIN, LOG_STD_MAX]
        with torch.no_grad():
            agent.actor.biases[-1][act_dim:] = torch.linspace(-25.0, 5.0, act_dim) if act_dim > 1 else 3.0
    for call in range(4):
        batch = random_batch(n * n_updates, seed=10 + call, obs_dim=obs_dim, act_dim=act_dim)
        metrics = {fast: agent.update(batch, n_updates=n_updates) for fast, agent in agents.items()}
        for key in METRIC_NAMES:
            assert metrics[True][key] == pytest.approx(metrics[False][key], rel=1e-5, abs=1e-6), key
        fast, plain = _state(agents[True]), _state(agents[False])
        assert fast.keys() == plain.keys()
        for key in fast:
            assert torch.allclose(fast[key], plain[key], rtol=1e-5, atol=1e-6), (
                f"update {call}, {key}: max diff {(fast[key] - plain[key]).abs().max():.3g}")
    assert agents[True].num_updates == agents[False].num_updates == 4 * n_updates
    moved = SACAgent(obs_dim, act_dim, SACConfig(hidden=hidden, autotune_alpha=autotune), seed=4)
    assert (agents[True].log_alpha != moved.log_alpha).item() == autotune  # the temperature was learnt


@pytest.mark.parametrize("impl", IMPLS)
def test_fast_update_stays_with_the_reference_over_many_updates(impl: str) -> None:
    """300 updates (60 calls of 5, batch 256, the disentangling task's shapes and a sparse reward): the
    fast path's value net and temperature stay within 1e-3 of the autograd reference's, so an error that
    accumulates (Adam's state, the polyak step, the temperature) shows up here even where one update
    agrees (a long run that diverged was checked this way). Single parameters are not compared: Adam's
    ``m / sqrt(v)`` turns the rounding of a near-zero gradient into a full ``lr`` step either way, and a
    few actor weights drift apart by up to ~0.02 in both directions without changing what the nets compute."""
    obs_dim = act_dim = 7
    agents = {fast: fast_agent(obs_dim, act_dim, SACConfig(fast=fast, fast_impl=impl), seed=0)  # type: ignore[arg-type]
              for fast in (True, False)}
    g = torch.Generator().manual_seed(1)
    probe = (torch.rand(64, obs_dim, generator=torch.Generator().manual_seed(9)) * 2 - 1).numpy()
    for _ in range(60):
        n = 5 * 256
        obs, act = torch.rand(n, obs_dim, generator=g) * 2 - 1, torch.rand(n, act_dim, generator=g) * 2 - 1
        rew = -0.002 * act.norm(dim=1) + (torch.rand(n, generator=g) < 0.01).float()
        batch = Batch(obs, act, rew, obs + 0.02 * act, (torch.rand(n, generator=g) < 0.02).float(), torch.zeros(n))
        for agent in agents.values():
            agent.update(batch, n_updates=5)
    fast, plain = agents[True], agents[False]
    np.testing.assert_allclose(fast.value(probe), plain.value(probe), rtol=1e-3, atol=1e-3)
    assert abs(float(fast.log_alpha) - float(plain.log_alpha)) < 1e-4
    assert float(np.abs(fast.value(probe)).mean()) > 1.0  # the values did move far from their start


@pytest.mark.parametrize("impl", IMPLS)
def test_n_updates_in_one_call_equal_the_same_updates_one_by_one(impl: str) -> None:
    """update(batch of k * n rows, n_updates=k) is k updates on consecutive row blocks, with the noise of
    one draw of k blocks: the same as k single updates fed those blocks and that noise."""
    cfg = SACConfig(hidden=[16, 16], fast_impl=impl)  # type: ignore[arg-type]
    together, one_by_one = fast_agent(OBS, ACT, cfg, seed=1), fast_agent(OBS, ACT, cfg, seed=1)
    batch = random_batch(3 * 32, seed=5)
    noise = torch.randn(3, 64, ACT, generator=torch.Generator().manual_seed(derive_seed(1, "noise")))
    metrics = together.update(batch, n_updates=3)
    for i in range(3):
        block = Batch(*(x[32 * i : 32 * (i + 1)] for x in batch))
        if impl == "eager":
            last = one_by_one._fast_step(block, noise[i])
        else:
            last = one_by_one._scripted_steps(block, noise[i : i + 1], 1)
    assert metrics == dict(zip(METRIC_NAMES, last.tolist(), strict=True))
    for key, value in _state(together).items():
        assert torch.equal(value, _state(one_by_one)[key]), key
    with pytest.raises(ValueError, match="does not split"):
        together.update(random_batch(50), n_updates=3)


@pytest.mark.parametrize("impl", ["reference", *IMPLS])
def test_target_bounds_bind_in_every_update_path(impl: str) -> None:
    """With ``target_bounds`` each path's critic loss is ``mean((Q(s, a) - clamp(y, lo, hi))^2)``, computed
    here by hand from the unbounded target of the same parameters and noise; and the bounds bind on some
    rows (at both ends) but not all, so the loss differs from the unbounded one: this fails if any path
    skips the clamp (or clamps where it should not)."""
    lo, hi = BINDING_BOUNDS
    n, seed = 64, 2
    batch = random_batch(n, seed=7)
    noise = torch.randn(1, 2 * n, ACT, generator=torch.Generator().manual_seed(derive_seed(seed, "noise")))
    fast = impl != "reference"

    def agent_for(bounds: tuple[float, float] | None) -> SACAgent:
        cfg = SACConfig(hidden=[16, 16], fast=fast, fast_impl=impl if fast else "cpp", target_bounds=bounds)  # type: ignore[arg-type]
        return fast_agent(OBS, ACT, cfg, seed=seed)

    free = agent_for(None)
    y = free.td_target(batch, noise[0, n:])  # the unbounded target, from the reference's code
    with torch.no_grad():
        qf = free.qf(batch.obs, batch.actions)
    above, below = int((y > hi).sum()), int((y < lo).sum())
    assert above > 0 and below > 0 and above + below < n, (above, below)
    clamped_loss = ((qf - y.clamp(lo, hi)) ** 2).mean().item()
    free_loss = ((qf - y) ** 2).mean().item()
    assert clamped_loss != pytest.approx(free_loss, rel=1e-3)
    bounded = agent_for(BINDING_BOUNDS)
    assert bounded.td_target(batch, noise[0, n:]).tolist() == pytest.approx(y.clamp(lo, hi).tolist(), abs=1e-6)
    assert bounded.update(batch)["critic_loss"] == pytest.approx(clamped_loss, rel=1e-5)  # metrics: before the step
    assert free.update(batch)["critic_loss"] == pytest.approx(free_loss, rel=1e-5)


@pytest.mark.parametrize(
    ("fast", "impl"),
    [(True, "script"), (True, "eager"), (False, "eager"), pytest.param(True, "cpp", marks=_NEEDS_CXX),
     pytest.param(True, "cpp-generic", marks=_NEEDS_CXX)],
)  # fmt: skip
def test_update_creates_no_tensor_on_the_default_device(fast: bool, impl: str) -> None:
    """Device-agnostic update code: every tensor it makes is on the agent's device (or follows its inputs).

    No GPU here, so the check runs the other way round: under ``torch.device("meta")`` as the default
    device, a tensor created without ``device=`` lands on ``meta`` and mixing it with the agent's CPU
    tensors raises. The update must run and give bit for bit what it gives without that default."""
    cfg = SACConfig(hidden=[16, 16], fast=fast, fast_impl=impl)  # type: ignore[arg-type]
    inside, outside = fast_agent(OBS, ACT, cfg, seed=2), fast_agent(OBS, ACT, cfg, seed=2)
    batch = random_batch(64)
    with torch.device("meta"):
        got = inside.update(batch, n_updates=2)
    assert got == outside.update(batch, n_updates=2)
    assert all(torch.equal(v, _state(outside)[k]) for k, v in _state(inside).items())


@pytest.mark.slow
@pytest.mark.skipif(not any(shutil.which(cc) for cc in ("c++", "g++", "clang++")), reason="no C++ compiler")
def test_compiled_fast_path_equals_the_eager_one() -> None:
    """sac.compile: true runs the same gradients through torch.compile (tens of seconds to compile)."""
    cfgs = [SACConfig(hidden=[16, 16], fast_impl="eager", compile=c) for c in (True, False)]
    agents = [SACAgent(OBS, ACT, cfg, seed=3) for cfg in cfgs]
    for call in range(3):
        batch = random_batch(64, seed=20 + call)
        compiled, eager = (agent.update(batch, n_updates=2) for agent in agents)
        for key in METRIC_NAMES:
            assert compiled[key] == pytest.approx(eager[key], rel=1e-5, abs=1e-6), key
    assert torch.allclose(agents[0].flat_params, agents[1].flat_params, rtol=1e-5, atol=1e-6)
    assert torch.allclose(agents[0].flat_target, agents[1].flat_target, rtol=1e-5, atol=1e-6)


def test_cpp_without_a_compiler_falls_back_to_the_scripted_update(monkeypatch: pytest.MonkeyPatch) -> None:
    """No compiler (the Docker learner image): building says why, and fast_impl: cpp warns once and runs
    the TorchScript update, with its results."""
    monkeypatch.setattr(native, "compiler", lambda: None)
    with pytest.raises(native.NativeUnavailableError, match="no C\\+\\+ compiler"):
        native.build()
    monkeypatch.setattr(native, "load", lambda: native.build())  # skip the per-process cache of a loaded op
    monkeypatch.setattr(agent_module, "_WARNED", [])
    cfg = SACConfig(hidden=[16, 16], fast_impl="script")
    fallback, scripted = SACAgent(OBS, ACT, replace(cfg, fast_impl="cpp"), seed=3), SACAgent(OBS, ACT, cfg, seed=3)
    batch = random_batch(64, seed=1)
    with pytest.warns(RuntimeWarning, match="fast_impl: cpp is not available here.*no C\\+\\+ compiler"):
        got = fallback.update(batch, n_updates=2)
    assert not fallback.native
    assert got == scripted.update(batch, n_updates=2)
    assert torch.equal(fallback.flat_params, scripted.flat_params)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process
        SACAgent(OBS, ACT, replace(cfg, fast_impl="cpp"), seed=3).update(batch)


@pytest.mark.skipif(not HAS_CXX, reason="no C++ compiler")
def test_native_library_is_built_once_and_cached(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("ARL_NATIVE_CACHE", str(tmp_path))
    cxx = native.compiler()
    assert cxx is not None
    path = native.library_path(cxx)
    assert path.is_relative_to(tmp_path) and not path.exists()
    assert native.build() == path and path.is_file()
    mtime = path.stat().st_mtime_ns
    assert native.build() == path and path.stat().st_mtime_ns == mtime  # cached: not rebuilt


def test_unscriptable_update_runs_unscripted(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where torch.jit.script fails (TorchScript is deprecated), fast_impl: script runs the same function
    unscripted, with the same results, and says so."""

    def refuse(fn: object) -> None:
        raise RuntimeError("no TorchScript here")

    has_script = hasattr(torch.jit, "script")  # torch 2.16 has none: every fast_impl: script runs unscripted
    monkeypatch.setattr(scripted, "_SCRIPTED", [])
    monkeypatch.setattr(torch.jit, "script", refuse, raising=False)
    with pytest.warns(RuntimeWarning, match="no TorchScript here"):
        assert scripted.scripted_sac_steps() is scripted.sac_steps
    batch = random_batch(64, seed=2)
    unscripted = SACAgent(OBS, ACT, SACConfig(hidden=[16, 8], fast_impl="script"), seed=5)
    metrics = unscripted.update(batch, n_updates=2)
    monkeypatch.undo()
    reference = SACAgent(OBS, ACT, SACConfig(hidden=[16, 8], fast_impl="script"), seed=5)
    assert reference.update(batch, n_updates=2) == pytest.approx(metrics, rel=1e-6, abs=1e-7)
    assert unscripted._script_args is not None and unscripted._script_args[0] is scripted.sac_steps
    assert reference._script_args is not None
    assert (reference._script_args[0] is not scripted.sac_steps) == has_script
    assert torch.allclose(unscripted.flat_params, reference.flat_params, rtol=1e-6, atol=1e-7)


def test_agent_parameters_are_views_of_the_flat_buffers() -> None:
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[16]), seed=0)
    with torch.no_grad():
        agent.flat_params.zero_()
        agent.flat_target.fill_(2.0)
    assert all(torch.all(p == 0) for p in agent.optimizer.params) and agent.log_alpha.item() == 0.0
    assert all(torch.all(p == 2.0) for p in agent.qf_target.parameters())
    assert agent.optimizer.flat_param is agent.flat_params


def test_update_returns_metrics_and_moves_parameters() -> None:
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[16, 16]), seed=0)
    before = agent.export_policy()
    target_before = [p.clone() for p in agent.qf_target.parameters()]
    metrics = agent.update(random_batch())
    assert list(metrics) == list(METRIC_NAMES)
    assert all(isinstance(v, float) and math.isfinite(v) for v in metrics.values())
    assert metrics["alpha"] == pytest.approx(1.0)  # from before the step
    assert agent.num_updates == 1
    after = agent.export_policy()
    assert any(not np.array_equal(before[k], after[k]) for k in before)
    # target critics moved by tau towards the critics (polyak), not onto them
    for old, new, online in zip(target_before, agent.qf_target.parameters(), agent.qf.parameters(), strict=True):
        assert torch.allclose(new, old + 0.005 * (online - old), atol=1e-7)


def test_updates_reduce_critic_loss_on_a_fixed_batch() -> None:
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[32, 32], lr=1e-3), seed=0)
    batch = random_batch(64, seed=1)
    history = [agent.update(batch)["critic_loss"] for _ in range(150)]
    assert np.mean(history[-10:]) < 0.5 * np.mean(history[:10])


def test_update_accepts_relabelled_rewards() -> None:
    # The adversary learner replaces rewards by -V_P(next_obs) at sampling time.
    protagonist = SACAgent(OBS, ACT, SACConfig(hidden=[16, 16]), seed=1)
    v_p = value_net_from_arrays(protagonist.export_value())
    adversary = SACAgent(OBS, ACT, SACConfig(hidden=[16, 16]), seed=2)
    batch = random_batch()
    with torch.no_grad():
        relabelled = batch._replace(rewards=-v_p(batch.next_obs))
    assert torch.allclose(relabelled.rewards, -torch.from_numpy(protagonist.value(batch.next_obs.numpy())))
    metrics = adversary.update(relabelled)
    assert math.isfinite(metrics["critic_loss"])


def test_fixed_alpha_stays_fixed() -> None:
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[8], autotune_alpha=False, init_alpha=0.2), seed=0)
    for _ in range(3):
        metrics = agent.update(random_batch())
    assert metrics["alpha"] == pytest.approx(0.2)
    assert metrics["alpha_loss"] == 0.0


def test_alpha_moves_towards_target_entropy() -> None:
    # A target entropy far above what the policy has makes alpha grow.
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[8], target_entropy=50.0, lr=1e-2), seed=0)
    for _ in range(20):
        metrics = agent.update(random_batch())
    assert metrics["alpha"] > 1.0


def test_act_shapes_range_and_determinism() -> None:
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[16]), seed=0)
    obs = np.random.default_rng(0).standard_normal((5, OBS)).astype(np.float32)
    assert agent.act(obs, deterministic=True).shape == (5, ACT)
    single = agent.act(obs[0], deterministic=True)
    assert single.shape == (ACT,) and single.dtype == np.float32
    np.testing.assert_allclose(single, agent.act(obs, deterministic=True)[0], rtol=0, atol=1e-6)
    stochastic = agent.act(obs)
    assert np.all(np.abs(stochastic) <= 1) and not np.array_equal(stochastic, agent.act(obs))
    noise = np.ones((5, ACT), dtype=np.float32)
    np.testing.assert_array_equal(agent.act(obs, noise=noise), agent.act(obs, noise=noise))


def test_value_and_exported_value_net_agree() -> None:
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[16, 8]), seed=0)
    agent.update(random_batch())
    obs = np.random.default_rng(1).standard_normal((7, OBS)).astype(np.float32)
    v = agent.value(obs)
    assert v.shape == (7,) and agent.value(obs[0]).shape == ()
    net = value_net_from_arrays(agent.export_value())
    with torch.no_grad():
        np.testing.assert_allclose(net(torch.from_numpy(obs)).numpy(), v, rtol=0, atol=1e-6)
    other = SACAgent(OBS, ACT, SACConfig(hidden=[16, 8]), seed=5)
    other.load_value(agent.export_value())
    np.testing.assert_array_equal(other.value(obs), v)


def test_exported_arrays_are_checked_on_load() -> None:
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[16]), seed=0)
    arrays = agent.export_value()
    bad = dict(arrays, **{"weights.0": np.full_like(arrays["weights.0"], np.nan)})
    with pytest.raises(ValueError, match="finite"):
        agent.load_value(bad)
    with pytest.raises(ValueError, match="missing"):
        value_net_from_arrays({k: v for k, v in arrays.items() if k != "biases.1"})
    with pytest.raises(ValueError, match="shape"):
        agent.load_value(dict(arrays, **{"biases.0": np.zeros(3, np.float32)}))


# ------------------------------------------------------------------------------------------------ checkpoints
def test_checkpoint_round_trip_resumes_bit_exactly(tmp_path) -> None:  # type: ignore[no-untyped-def]
    cfg = SACConfig(hidden=[16, 16])
    batch = random_batch()
    a = SACAgent(OBS, ACT, cfg, seed=0)
    for _ in range(3):
        a.update(batch)
    path = tmp_path / "agent.npz"
    a.save_checkpoint(path)
    with np.load(path, allow_pickle=False) as f:  # plain arrays only
        assert "optim/exp_avg/actor/weights.0" in f.files
    b = SACAgent(OBS, ACT, cfg, seed=123)
    b.load_checkpoint(path)
    assert b.num_updates == 3
    for _ in range(2):
        assert a.update(batch) == b.update(batch)  # same noise draws, same optimiser state
    sa, sb = a.state_dict_arrays(), b.state_dict_arrays()
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


def test_checkpoint_load_reports_every_problem() -> None:
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[16]), seed=0)
    arrays = agent.state_dict_arrays()
    del arrays["log_alpha"]
    arrays["actor/weights.0"] = np.zeros((1, 1), np.float32)
    arrays["surprise"] = np.zeros(1)
    with pytest.raises(ValueError) as info:
        agent.load_state_arrays(arrays)
    message = str(info.value)
    assert "log_alpha" in message and "actor/weights.0" in message and "surprise" in message


# ------------------------------------------------------------------------------------------------ optimiser
@pytest.mark.parametrize("fused", [False, *([True] if HAS_FUSED_KERNEL else [])])
def test_adam_matches_torch_optim(fused: bool) -> None:
    g = torch.Generator().manual_seed(0)
    ours = [torch.randn(4, 3, generator=g).requires_grad_(), torch.randn(5, generator=g).requires_grad_()]
    ref = [p.detach().clone().requires_grad_() for p in ours]
    opt = Adam(ours, lr=1e-2, fused=fused)
    ref_opt = torch.optim.Adam(ref, lr=1e-2, fused=fused, foreach=False if not fused else None)
    for _ in range(5):
        grads = [torch.randn(p.shape, generator=g) for p in ours]
        for p, q, gr in zip(ours, ref, grads, strict=True):
            p.grad, q.grad = gr.clone(), gr.clone()
        opt.step()
        ref_opt.step()
    for p, q in zip(ours, ref, strict=True):
        assert torch.allclose(p, q, atol=1e-7, rtol=0)


def test_flat_adam_step_matches_torch_optim() -> None:
    """Adam.step_flat (the fast path's optimiser step, on one flat buffer) against torch.optim.Adam."""
    g = torch.Generator().manual_seed(0)
    flat = torch.randn(17, generator=g)
    ours = [flat[:12].view(4, 3), flat[12:].view(5)]
    ref = [p.detach().clone().requires_grad_() for p in ours]
    opt = Adam(ours, lr=1e-2, flat_param=flat)
    ref_opt = torch.optim.Adam(ref, lr=1e-2, foreach=False)
    for _ in range(6):
        grad = torch.randn(17, generator=g)
        ref[0].grad, ref[1].grad = grad[:12].view(4, 3).clone(), grad[12:].clone()
        opt.step_flat(grad)
        ref_opt.step()
    for p, q in zip(ours, ref, strict=True):
        assert torch.allclose(p, q, atol=1e-7, rtol=1e-6)
    assert opt.state_arrays(["a", "b"])["step/b"] == 6
    with pytest.raises(ValueError, match="consecutive"):
        Adam([flat[:5], flat[6:]], lr=1e-2, flat_param=flat)


def test_adam_skips_parameters_without_gradient() -> None:
    a, b = torch.ones(2, requires_grad=True), torch.ones(2, requires_grad=True)
    opt = Adam([a, b], lr=0.1)
    a.grad = torch.ones(2)
    opt.step()
    assert torch.all(a < 1) and torch.all(b == 1)
    assert opt.state_arrays(["a", "b"])["step/b"] == 0


# ------------------------------------------------------------------------------------------------ config
def test_config_defaults_and_parse_errors() -> None:
    cfg = parse(SACConfig, {})
    assert cfg.hidden == [64, 64] and cfg.batch_size == 256 and cfg.validate() == []
    assert cfg.resolved_target_entropy(7) == -7.0
    with pytest.raises(ConfigError) as info:
        parse(SACConfig, {"gamma": 1.5, "tau": 0.0, "hidden": [64, 0], "batch_size": 0, "lr": -1})
    text = "\n".join(info.value.errors)
    for key in ("gamma", "tau", "hidden[1]", "batch_size", "lr"):
        assert key in text
    with pytest.raises(ConfigError, match="nope: unknown key"):
        parse(SACConfig, {"nope": 1})
    assert parse(SACConfig, {}).fast_impl == "cpp"
    assert parse(SACConfig, {"fast_impl": "eager"}).fast_impl == "eager"
    with pytest.raises(ConfigError, match="fast_impl: must be one of"):
        parse(SACConfig, {"fast_impl": "numba"})
    with pytest.raises(ConfigError, match=r"compile: .*fast_impl: eager"):
        parse(SACConfig, {"compile": True})
    assert parse(SACConfig, {"compile": True, "fast_impl": "eager"}).compile


def test_config_target_bounds() -> None:
    assert parse(SACConfig, {}).target_bounds is None
    assert parse(SACConfig, {}).resolved_target_bounds() == (-math.inf, math.inf)
    cfg = parse(SACConfig, {"target_bounds": [-64, 1.0]})
    assert cfg.target_bounds == (-64.0, 1.0) and cfg.resolved_target_bounds() == (-64.0, 1.0)
    assert parse(SACConfig, {"target_bounds": None}).target_bounds is None
    for bad, match in [
        ([1.0, 1.0], r"target_bounds: needs lo < hi"),
        ([2.0, -1.0], r"target_bounds: needs lo < hi"),
        ([0.0, float("inf")], r"target_bounds\[1\]: expected a finite number"),
        ([float("nan"), 0.0], r"target_bounds\[0\]: expected a finite number"),
        ([0.0], r"target_bounds: expected 2 items"),
        ([0.0, 1.0, 2.0], r"target_bounds: expected 2 items"),
        ("0, 1", r"target_bounds: expected a list"),
        ([0.0, "1"], r"target_bounds\[1\]: expected a number"),
    ]:
        with pytest.raises(ConfigError, match=match):
            parse(SACConfig, {"target_bounds": bad})
    # built directly (not parsed): validate() still names the key
    assert any("target_bounds" in e for e in SACConfig(target_bounds=(0.0, math.nan)).validate())
    assert any("target_bounds" in e for e in SACConfig(target_bounds=(1.0, -1.0)).validate())
    with pytest.raises(ValueError, match="target_bounds"):
        SACAgent(OBS, ACT, SACConfig(target_bounds=(1.0, 1.0)), seed=0)


def test_agent_rejects_invalid_config() -> None:
    with pytest.raises(ValueError, match="updates_per_step"):
        SACAgent(OBS, ACT, SACConfig(updates_per_step=0), seed=0)


def test_replay_sample_feeds_update() -> None:
    buf = ReplayBuffer(OBS, ACT, capacity=100, seed=0)
    rng = np.random.default_rng(0)
    n = 50
    buf.add_batch(
        rng.standard_normal((n, OBS)),
        rng.uniform(-1, 1, (n, ACT)),
        rng.standard_normal(n),
        rng.standard_normal((n, OBS)),
        rng.random(n) < 0.1,
        rng.random(n) < 0.1,
    )
    agent = SACAgent(OBS, ACT, SACConfig(hidden=[16], batch_size=16), seed=0)
    metrics = agent.update(buf.sample(16))
    assert math.isfinite(metrics["critic_loss"])
