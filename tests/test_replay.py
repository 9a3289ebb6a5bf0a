"""Replay buffer: storage, wrap-around, sampling, and pickle-free save / restore."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from common.sac.replay import Batch, ReplayBuffer

OBS, ACT = 3, 2


def transitions(n: int, start: int = 0) -> dict[str, np.ndarray]:
    """``n`` transitions whose values encode their index ``i`` (obs = i, next_obs = i + 0.5, ...)."""
    i = np.arange(start, start + n, dtype=np.float64)
    return {
        "obs": np.repeat(i[:, None], OBS, axis=1),
        "actions": np.repeat((i / 1000.0)[:, None], ACT, axis=1),
        "rewards": -i,
        "next_obs": np.repeat(i[:, None] + 0.5, OBS, axis=1),
        "terminated": i % 3 == 0,
        "truncated": i % 5 == 0,
    }


def add(buf: ReplayBuffer, data: dict[str, np.ndarray]) -> None:
    buf.add_batch(
        data["obs"], data["actions"], data["rewards"], data["next_obs"], data["terminated"], data["truncated"]
    )


def test_add_and_sample_shapes_dtypes_and_consistency() -> None:
    buf = ReplayBuffer(OBS, ACT, capacity=100, seed=0)
    add(buf, transitions(40))
    assert len(buf) == 40 and buf.pos == 40
    batch = buf.sample(64)
    assert isinstance(batch, Batch)
    shapes = [(64, OBS), (64, ACT), (64,), (64, OBS), (64,), (64,)]
    for tensor, shape in zip(batch, shapes, strict=True):
        assert isinstance(tensor, torch.Tensor) and tensor.dtype == torch.float32 and tensor.shape == shape
    i = batch.obs[:, 0]
    assert torch.all((i >= 0) & (i < 40))
    # every field of a sampled row belongs to the same transition
    assert torch.equal(batch.next_obs[:, 0], i + 0.5)
    assert torch.equal(batch.rewards, -i)
    assert torch.allclose(batch.actions[:, 0], i / 1000.0)
    assert torch.equal(batch.terminated, (i % 3 == 0).float())
    assert torch.equal(batch.truncated, (i % 5 == 0).float())


def test_terminated_and_truncated_are_stored_apart() -> None:
    buf = ReplayBuffer(1, 1, capacity=4, seed=0)
    flags = [(False, False), (True, False), (False, True), (True, True)]
    for k, (term, trunc) in enumerate(flags):
        buf.add(np.array([k]), np.array([0.0]), 0.0, np.array([k]), term, trunc)
    arrays = buf.arrays()
    assert arrays["terminated"].tolist() == [False, True, False, True]
    assert arrays["truncated"].tolist() == [False, False, True, True]
    assert arrays["terminated"].dtype == bool


def test_single_add_equals_batch_add() -> None:
    a = ReplayBuffer(OBS, ACT, capacity=10, seed=0)
    b = ReplayBuffer(OBS, ACT, capacity=10, seed=0)
    data = transitions(4)
    add(a, data)
    for k in range(4):
        b.add(*(data[f][k] for f in ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")))
    for key, value in a.arrays().items():
        np.testing.assert_array_equal(value, b.arrays()[key], err_msg=key)


def test_wrap_around_at_capacity_overwrites_the_oldest() -> None:
    buf = ReplayBuffer(OBS, ACT, capacity=5, seed=0)
    add(buf, transitions(3))
    add(buf, transitions(4, start=3))  # 7 in all: rows 0, 1 now hold transitions 5, 6
    assert len(buf) == 5 and buf.pos == 2
    assert buf.arrays()["rewards"].tolist() == [-5.0, -6.0, -2.0, -3.0, -4.0]
    seen = {int(v) for v in buf.sample(500).obs[:, 0].tolist()}
    assert seen == {2, 3, 4, 5, 6}


def test_batch_larger_than_capacity_keeps_the_last() -> None:
    buf = ReplayBuffer(OBS, ACT, capacity=4, seed=0)
    add(buf, transitions(2))
    add(buf, transitions(10, start=2))
    assert len(buf) == 4
    assert sorted(buf.arrays()["rewards"].tolist()) == [-11.0, -10.0, -9.0, -8.0]
    add(buf, transitions(1, start=12))  # and writing continues after the newest
    assert sorted(buf.arrays()["rewards"].tolist()) == [-12.0, -11.0, -10.0, -9.0]


def test_memory_is_preallocated_and_bounded() -> None:
    buf = ReplayBuffer(OBS, ACT, capacity=1000, seed=0)
    nbytes = buf._data.nbytes
    assert nbytes == 1000 * (2 * OBS + ACT + 3) * 4
    for k in range(5):
        add(buf, transitions(700, start=700 * k))
    assert buf._data.nbytes == nbytes and len(buf) == 1000


def test_bad_shapes_are_rejected() -> None:
    buf = ReplayBuffer(OBS, ACT, capacity=10, seed=0)
    data = transitions(3)
    with pytest.raises(ValueError, match="obs"):
        buf.add_batch(data["obs"][:, :2], data["actions"], data["rewards"], data["next_obs"],
                      data["terminated"], data["truncated"])  # fmt: skip
    with pytest.raises(ValueError, match="truncated"):
        buf.add_batch(data["obs"], data["actions"], data["rewards"], data["next_obs"],
                      data["terminated"], data["truncated"][:2])  # fmt: skip
    assert len(buf) == 0
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1)


def test_sampling_is_seeded() -> None:
    a, b = ReplayBuffer(OBS, ACT, 50, seed=7), ReplayBuffer(OBS, ACT, 50, seed=7)
    add(a, transitions(50))
    add(b, transitions(50))
    assert torch.equal(a.sample(32).obs, b.sample(32).obs)
    c = ReplayBuffer(OBS, ACT, 50, seed=8)
    add(c, transitions(50))
    assert not torch.equal(a.sample(32).obs, c.sample(32).obs)


@pytest.mark.parametrize("n", [0, 3, 7, 12])  # empty, partly filled, full, full after wrapping
def test_save_and_restore_round_trip(tmp_path: Path, n: int) -> None:
    buf = ReplayBuffer(OBS, ACT, capacity=7, seed=3)
    if n:
        add(buf, transitions(n))
        buf.sample(5)  # advance the sampling RNG: the restored buffer must continue from here
    path = tmp_path / "replay.npz"
    buf.save(path)
    restored = ReplayBuffer.load(path)
    assert (restored.obs_dim, restored.act_dim, restored.capacity) == (OBS, ACT, 7)
    assert len(restored) == len(buf) and restored.pos == buf.pos
    for key, value in buf.arrays().items():
        np.testing.assert_array_equal(restored.arrays()[key], value, err_msg=key)
        assert restored.arrays()[key].dtype == value.dtype
    np.testing.assert_array_equal(restored._data, buf._data)
    if n:
        for x, y in zip(buf.sample(16), restored.sample(16), strict=True):  # same draws after restore
            assert torch.equal(x, y)
    # and both keep writing to the same place
    add(buf, transitions(2, start=100))
    add(restored, transitions(2, start=100))
    np.testing.assert_array_equal(restored._data, buf._data)


def test_save_is_atomic_and_pickle_free(tmp_path: Path) -> None:
    buf = ReplayBuffer(OBS, ACT, capacity=10, seed=0)
    add(buf, transitions(4))
    path = tmp_path / "sub" / "replay.npz"
    buf.save(path)
    add(buf, transitions(2, start=4))
    buf.save(path)  # replaces the old file
    assert sorted(p.name for p in path.parent.iterdir()) == ["replay.npz"]  # no temporary left behind
    with np.load(path, allow_pickle=False) as f:
        assert len(f["rewards"]) == 6
        assert all(f[k].dtype != object for k in f.files)


def test_load_rejects_files_that_are_not_replay_buffers(tmp_path: Path) -> None:
    path = tmp_path / "other.npz"
    np.savez(path, x=np.zeros(3))
    with pytest.raises(ValueError, match="missing"):
        ReplayBuffer.load(path)
    buf = ReplayBuffer(OBS, ACT, capacity=10, seed=0)
    add(buf, transitions(4))
    arrays = buf.arrays()
    arrays["pos"] = np.array(9)  # inconsistent with 4 stored transitions
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="inconsistent"):
        ReplayBuffer.load(path)
