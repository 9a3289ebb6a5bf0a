"""Torch-free inference: NumpyPolicy / NumpyValue agree with the torch agent, and need no torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.sac.agent import SACAgent
from common.sac.config import SACConfig
from common.sac.numpy_policy import LOG_STD_MAX, LOG_STD_MIN, NumpyPolicy, NumpyValue

REPO = Path(__file__).resolve().parents[1]
OBS, ACT = 7, 7  # the disentangling task's sizes


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():  # type: ignore[no-untyped-def]
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def random_agent(seed: int, hidden: list[int] | None = None, scale: float = 1.0) -> SACAgent:
    """An agent whose actor and value weights are all random normal (not just the init's small range)."""
    agent = SACAgent(OBS, ACT, SACConfig(hidden=hidden or [64, 64]), seed=seed)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in [*agent.actor.parameters(), *agent.vf.parameters()]:
            p.copy_(torch.randn(p.shape, generator=g) * scale / np.sqrt(max(p.shape[0], 1)))
    return agent


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_deterministic_actions_match_torch(seed: int) -> None:
    agent = random_agent(seed)
    policy = NumpyPolicy(agent.export_policy())
    obs = np.random.default_rng(seed).standard_normal((256, OBS)).astype(np.float32) * 3
    ours, theirs = policy.act(obs, deterministic=True), agent.act(obs, deterministic=True)
    assert ours.dtype == np.float32 and ours.shape == (256, ACT)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-5)
    np.testing.assert_allclose(policy.act(obs[0], deterministic=True), theirs[0], rtol=0, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stochastic_actions_match_torch_with_the_same_noise(seed: int) -> None:
    agent = random_agent(seed)
    policy = NumpyPolicy(agent.export_policy())
    rng = np.random.default_rng(100 + seed)
    obs = rng.standard_normal((256, OBS)).astype(np.float32) * 3
    noise = rng.standard_normal((256, ACT)).astype(np.float32)
    ours = policy.act(obs, deterministic=False, noise=noise)
    np.testing.assert_allclose(ours, agent.act(obs, deterministic=False, noise=noise), rtol=0, atol=1e-5)
    assert not np.allclose(ours, policy.act(obs, deterministic=True))


def test_distribution_matches_torch_including_the_log_std_clip() -> None:
    agent = random_agent(3, scale=60.0)  # large weights: log_std hits both clips
    policy = NumpyPolicy(agent.export_policy())
    obs = np.random.default_rng(0).standard_normal((128, OBS)).astype(np.float32)
    mean, log_std = policy.distribution(obs)
    with torch.no_grad():
        t_mean, t_log_std = agent.actor.distribution(torch.from_numpy(obs))
    assert log_std.min() == LOG_STD_MIN and log_std.max() == LOG_STD_MAX
    # The means reach 5.6e5 here (weights x 60), and some are small differences of such terms: a float32
    # result is exact to ~1e-7 of the terms' scale, not of its own value, so the tolerance follows the
    # largest mean (numpy 2.4 / torch 2.16 differ by up to 0.06, and by 0.02 on a mean of 484, where atol
    # was 1e-3).
    scale = float(np.abs(t_mean.numpy()).max())
    np.testing.assert_allclose(mean, t_mean.numpy(), rtol=1e-5, atol=1e-6 * scale)
    np.testing.assert_allclose(log_std, t_log_std.numpy(), rtol=1e-5, atol=1e-3)


def test_value_matches_torch() -> None:
    agent = random_agent(4, hidden=[32, 16])
    value = NumpyValue(agent.export_value())
    obs = np.random.default_rng(1).standard_normal((300, OBS)).astype(np.float32)
    np.testing.assert_allclose(value(obs), agent.value(obs), rtol=0, atol=1e-5)
    assert value(obs[0]).shape == ()


def test_own_generator_is_seeded_and_rng_can_be_passed() -> None:
    arrays = random_agent(5).export_policy()
    obs = np.zeros((4, OBS), np.float32)
    a, b = NumpyPolicy(arrays, seed=9), NumpyPolicy(arrays, seed=9)
    np.testing.assert_array_equal(a.act(obs), b.act(obs))
    x = a.act(obs, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(x, b.act(obs, rng=np.random.default_rng(1)))
    assert np.all(np.abs(x) <= 1)


def test_malformed_arrays_are_rejected() -> None:
    arrays = random_agent(6).export_policy()
    with pytest.raises(ValueError, match="missing"):
        NumpyPolicy({k: v for k, v in arrays.items() if k != "biases.1"})
    with pytest.raises(ValueError, match="unexpected"):
        NumpyPolicy({**arrays, "extra": np.zeros(1)})
    with pytest.raises(ValueError, match="finite"):
        NumpyPolicy({**arrays, "weights.0": np.full_like(arrays["weights.0"], np.inf)})
    with pytest.raises(ValueError, match="inconsistent"):
        NumpyPolicy({**arrays, "weights.1": arrays["weights.1"][:5]})
    with pytest.raises(ValueError, match="1 output"):
        NumpyValue(arrays)
    with pytest.raises(ValueError, match="obs"):
        NumpyPolicy(arrays).act(np.zeros((2, OBS + 1)))


def test_numpy_policy_imports_without_torch() -> None:
    code = (
        "import sys, numpy as np\n"
        "sys.modules['torch'] = None  # any import of torch now fails\n"
        "from common.sac.numpy_policy import NumpyPolicy, NumpyValue\n"
        "from common.sac.config import SACConfig\n"
        "from common.sac.arrays import load_npz, save_npz\n"
        "layers = {'weights.0': np.ones((2, 4), np.float32), 'biases.0': np.zeros(4, np.float32)}\n"
        "print(NumpyPolicy(layers).act(np.ones(2), deterministic=True))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
