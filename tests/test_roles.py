"""Roles, phases and who runs: written once (common/roles.py), and the launcher, coordinator and actor agree."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from common.roles import ADVERSARY, PROTAGONIST, adversary_acts, learner_service, learners_for
from common.service_config import ServiceRunConfig, load_service_config

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
DEFINED_ONCE = {"ROLES", "PHASES", "TRAINING_PHASES", "ADVERSARY", "PROTAGONIST", "EVALUATION", "DONE", "Phase", "Role"}


@pytest.mark.parametrize(("overrides", "learners", "acts"), [
    ([], (PROTAGONIST, ADVERSARY), True),
    (["arl.adversary=random", "arl.adversary_episodes=0"], (PROTAGONIST,), True),
    (["arl.adversary=none", "arl.adversary_horizon=0", "arl.adversary_episodes=0"], (PROTAGONIST,), False),
])
def test_who_runs_follows_the_adversary_setting(overrides: list[str], learners: tuple[str, ...], acts: bool) -> None:
    from common.messages import DropCounter
    from services.coordinator.state import CoordinatorState

    cfg: ServiceRunConfig = load_service_config(SMOKE, overrides)
    assert learners_for(cfg) == learners
    assert adversary_acts(cfg) is acts
    core = CoordinatorState(cfg, DropCounter(), lambda: [])
    assert core.learners == [learner_service(r) for r in learners]  # whose status the coordinator waits for


def test_the_launcher_starts_the_learners_of_learners_for() -> None:
    """launch.py names no role itself: the learners it starts are learners_for's (read from its source)."""
    source = (ROOT / "services" / "launch.py").read_text()
    assert "learners_for(cfg)" in source and "\"adversary\"" not in source and "arl.adversary ==" not in source


def test_roles_and_phases_are_assigned_in_common_roles_only() -> None:
    """No other module assigns the names common/roles.py defines (an import is not an assignment)."""
    found = []
    for path in sorted([*(ROOT / "common").rglob("*.py"), *(ROOT / "services").rglob("*.py")]):
        if path == ROOT / "common" / "roles.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            targets = (node.targets if isinstance(node, ast.Assign)
                       else [node.target] if isinstance(node, ast.AnnAssign) else [])
            for t in targets:
                if isinstance(t, ast.Name) and t.id in DEFINED_ONCE:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {t.id}")
    assert not found, found



@pytest.mark.slow
@pytest.mark.parametrize("overrides", [
    ("arl.adversary=random", "arl.adversary_episodes=0"),
    ("arl.adversary=none", "arl.adversary_horizon=0", "arl.adversary_episodes=0"),
], ids=["random", "none"])
def test_a_run_without_a_learning_adversary_has_no_adversary_learner_and_completes(tmp_path: Path,
                                                                                  overrides: tuple[str, ...]) -> None:
    """``arl run`` starts the learners of learners_for, the coordinator waits for those alone, and the actors
    send only the protagonist's transitions: the run completes with exact counts."""
    from tests.test_service import arl_run, check_complete_run, learner_counters, metrics, transitions_sent

    proc = arl_run(tmp_path, *overrides)
    check_complete_run(tmp_path, proc)
    assert sorted(p.stem for p in (tmp_path / "logs").glob("learner_*.log")) == ["learner_protagonist"]
    assert not (tmp_path / "checkpoints" / ADVERSARY).exists()
    assert learner_counters(tmp_path, PROTAGONIST)["ingested"] == transitions_sent(tmp_path)
    episodes = [m for m in metrics(tmp_path) if m["kind"] == "episode" and m["counted"]]
    adversary_steps = sum(m["adversary_steps"] for m in episodes)
    assert (adversary_steps > 0) == ("arl.adversary=random" in overrides), adversary_steps
