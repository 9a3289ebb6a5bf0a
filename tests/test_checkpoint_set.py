"""Checkpoint sets: written as a unit, switched atomically, verified on load; SIGKILL never leaves a torn set."""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.checkpoint_set import CURRENT, KEEP, CheckpointError, latest_set, write_set
from common.sac.arrays import load_npz, save_npz


def write_numbered(root: Path, n: int) -> None:
    write_set(root, {"data.npz": lambda p: save_npz(p, {"x": np.full(1000, n)}),
                     "counters.json": lambda p: p.write_text(json.dumps({"n": n}))}, meta={"n": n})


def test_roundtrip_keeps_the_newest_sets_only(tmp_path: Path) -> None:
    assert latest_set(tmp_path / "none") is None
    for n in range(1, 5):
        write_numbered(tmp_path, n)
    found = latest_set(tmp_path)
    assert found is not None and found.meta == {"n": 4}
    assert json.loads(found.file("counters.json").read_text()) == {"n": 4}
    assert int(load_npz(found.file("data.npz"))["x"][0]) == 4
    assert sorted(p.name for p in (tmp_path / "sets").iterdir()) == ["00000003", "00000004"][-KEEP:]
    assert (tmp_path / CURRENT).read_text().strip() == "00000004"


def test_a_damaged_newest_set_falls_back_to_the_one_before(tmp_path: Path) -> None:
    write_numbered(tmp_path, 1)
    write_numbered(tmp_path, 2)
    newest = tmp_path / "sets" / "00000002" / "data.npz"
    newest.write_bytes(newest.read_bytes()[:-10])  # truncated, as a disk that lost the tail would leave it
    found = latest_set(tmp_path)
    assert found is not None and found.meta == {"n": 1}
    (tmp_path / "sets" / "00000001" / "counters.json").unlink()
    with pytest.raises(CheckpointError, match=r"00000002: data.npz differs.*00000001: counters.json missing"):
        latest_set(tmp_path)


def test_a_crashed_write_is_never_current_and_is_cleaned_up(tmp_path: Path) -> None:
    write_numbered(tmp_path, 1)

    def crash(_: Path) -> None:
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError):
        write_set(tmp_path, {"data.npz": lambda p: save_npz(p, {"x": np.zeros(3)}), "boom.json": crash})
    assert [p.name for p in (tmp_path / "sets").glob(".*.partial")]  # the half-written set is there ...
    found = latest_set(tmp_path)
    assert found is not None and found.meta == {"n": 1}  # ... and never read
    write_numbered(tmp_path, 2)
    assert not list((tmp_path / "sets").glob(".*.partial"))  # the next write removes it
    with pytest.raises(ValueError, match="plain name"):
        write_set(tmp_path, {"../escape": lambda p: None})


WRITER = r"""
import json, sys
import numpy as np
from common.checkpoint_set import latest_set, write_set
from common.sac.agent import SACAgent, set_torch_threads
from common.sac.config import SACConfig
from common.sac.replay import ReplayBuffer

set_torch_threads(1)
root = sys.argv[1]
cfg = SACConfig(batch_size=32, hidden=[32, 32])
agent, buffer = SACAgent(3, 1, cfg, seed=0), ReplayBuffer(3, 1, 50_000, seed=0)
found = latest_set(root)
if found is not None:
    agent.load_checkpoint(found.file("agent.npz"))
    buffer = ReplayBuffer.load(found.file("replay.npz"))
rng = np.random.default_rng(len(buffer))
print("ready", flush=True)
while True:
    n = 2000
    buffer.add_batch(rng.normal(size=(n, 3)), rng.uniform(-1, 1, (n, 1)), rng.normal(size=n),
                     rng.normal(size=(n, 3)), np.zeros(n, bool), np.zeros(n, bool))
    agent.update(buffer.sample(cfg.batch_size))
    counters = {"updates": agent.num_updates, "transitions": len(buffer)}
    write_set(root, {"agent.npz": agent.save_checkpoint, "replay.npz": buffer.save,
                     "learner.json": lambda p: p.write_text(json.dumps(counters))}, meta=counters)
"""


def test_sigkill_at_random_moments_of_checkpoint_writes_never_tears_a_set(tmp_path: Path) -> None:
    """A real agent and replay checkpointed in a loop, killed 8 times at random: every resume is consistent."""
    rng = random.Random(7)
    root = tmp_path / "ckpt"
    resumed_at = []
    for _ in range(8):
        writer = subprocess.Popen([sys.executable, "-c", WRITER, str(root)], stdout=subprocess.PIPE, text=True)
        try:
            assert writer.stdout is not None and writer.stdout.readline().strip() == "ready"
            time.sleep(rng.uniform(0.2, 1.5))
        finally:
            writer.kill()
            writer.wait(timeout=30)
        found = latest_set(root)
        if found is None:
            continue  # killed before its first set was complete
        counters = json.loads(found.file("learner.json").read_text())
        assert found.meta == counters
        assert int(load_npz(found.file("agent.npz"))["num_updates"]) == counters["updates"]
        assert len(load_npz(found.file("replay.npz"))["rewards"]) == counters["transitions"]
        resumed_at.append(counters["updates"])
    assert len(resumed_at) >= 4, resumed_at
    assert resumed_at == sorted(resumed_at) and resumed_at[-1] > resumed_at[0]  # progress survived each kill
