"""Every shipped config is valid, and the disentangling configs really train (a few episodes)."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.arl.runner import train_from_file
from common.service_config import load_service_config

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))


def test_the_configs_we_ship_are_the_ones_the_docs_name():
    assert {p.name for p in CONFIGS} >= {"maze.yaml", "maze-sac.yaml", "maze-ra.yaml", "disentangle.yaml",
                                         "disentangle-sac.yaml", "smoke.yaml"}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_config_parses(path: Path):
    cfg = load_service_config(path)
    assert cfg.arl.total_episodes > 0


@pytest.mark.parametrize("name", ["disentangle.yaml", "disentangle-sac.yaml"])
def test_the_disentangling_configs_train_end_to_end(name: str, tmp_path: Path):
    path = next(p for p in CONFIGS if p.name == name)
    overrides = ["arl.iterations=1", "protagonist.learning_starts=2", "protagonist.batch_size=2",
                 "arl.protagonist_episodes=2"]
    if name == "disentangle.yaml":
        overrides += ["arl.adversary_episodes=2", "adversary.learning_starts=1", "adversary.batch_size=1"]
    summary = train_from_file(path, out=tmp_path, overrides=overrides, quiet=True)
    assert summary["episodes"] == (4 if name == "disentangle.yaml" else 2)
    assert summary["updates_protagonist"] > 0
    assert (tmp_path / "evaluation.md").read_text().count("\n") == 2 + 4  # header + the 4 test starts
