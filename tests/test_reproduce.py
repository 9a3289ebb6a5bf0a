"""``arl reproduce``: a set of runs of one of the paper's tables, resumed, reported (common/arl/reproduce.py).

The fast test runs a tiny maze set with ``arl train`` (no gradient steps: it checks the set, not learning);
the slow ones run both tables end to end through ``arl run`` at a tiny budget."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from common.arl.reproduce import MAZE_METHODS, PAPER_DISENTANGLE, PAPER_MAZE, TRIALS

ROOT = Path(__file__).resolve().parents[1]
NO_UPDATES = ["protagonist.learning_starts=1000000", "adversary.learning_starts=1000000"]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)}


def reproduce(*args: str, timeout: float = 900) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([sys.executable, "-m", "common.cli", "reproduce", *args], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def _row(report: str, method: str) -> list[str]:
    """The cells of ``method``'s row in the first table of ``report`` that has one."""
    for line in report.splitlines():
        if line.startswith(f"| {method} |"):
            return [c.strip() for c in line.strip("|").split("|")]
    raise AssertionError(f"no row for {method}")


def _mean_se(values: list[float]) -> str:
    import numpy as np

    a = np.array(values)
    return f"{a.mean():.3f} ± {a.std(ddof=1) / np.sqrt(len(a)):.3f}"


def test_a_set_is_run_reported_and_resumed(tmp_path: Path) -> None:
    out = tmp_path / "set"
    sets = [a for item in NO_UPDATES for a in ("--set", item)]
    args = ["maze", "--train", "--episodes", "20", "--seeds", "0", "1", "--layout", "corridor", "--layout", "rooms",
            "--methods", "SAC", "ASAC10", "--out", str(out), *sets]
    first = reproduce(*args)
    assert re.search(r"8/8 runs finished \(0 before\)", first.stdout), first.stdout
    assert len(re.findall(r"^\[\d/8\] ", first.stdout, re.M)) == 8  # one plain line per run (not a terminal)
    dirs = {(layout, m, s): out / layout / f"{m}-seed{s}" for layout in ("corridor", "rooms")
            for m in ("SAC", "ASAC10") for s in (0, 1)}
    for d in dirs.values():
        for name in ("results.json", "config.yaml", "metrics.jsonl", "evaluations.json", "reproduce.json"):
            assert (d / name).is_file(), d / name
    # the report: one table per layout, mean ± s.e. over the seeds, the paper's number beside
    report = (out / "report.md").read_text()
    corridor = report.split("## Layout `rooms`")[0]
    for method in ("SAC", "ASAC10"):
        success = [json.loads((dirs["corridor", method, s] / "results.json").read_text())["final_success_rate"]
                   for s in (0, 1)]
        row = _row(corridor, method)
        assert row[5] == _mean_se(success)
        assert row[7] == ", ".join(f"{v:.3f}" for v in success)
        assert row[8] == str(PAPER_MAZE[method])
        assert row[4] == "20"  # the same episodes for every method
    for layout in ("corridor", "rooms"):
        for fig in ("returns", "progression", "handovers", "curves"):
            assert (out / f"{layout}-{fig}.png").stat().st_size > 5000, fig
            assert f"({layout}-{fig}.png)" in report
    # each run got its layout and K_A = K_P = 10
    cfg = yaml.safe_load((dirs["rooms", "ASAC10", 1] / "config.yaml").read_text())
    assert cfg["env"]["kwargs"]["layout"] == "rooms" and cfg["seed"] == 1
    arl = cfg["arl"]
    assert (arl["adversary_episodes"], arl["protagonist_episodes"], arl["iterations"]) == (10, 10, 1)

    stamps = {k: (d / "results.json").stat().st_mtime_ns for k, d in dirs.items()}
    again = reproduce(*args)
    assert "8/8 runs finished (8 before)" in again.stdout
    assert {k: (d / "results.json").stat().st_mtime_ns for k, d in dirs.items()} == stamps  # nothing ran again

    # an interrupted run (no summary) and a run of another config are run again, and only they
    (dirs["corridor", "SAC", 1] / "results.json").unlink()
    saved = dirs["rooms", "ASAC10", 0] / "config.yaml"
    changed = yaml.safe_load(saved.read_text())
    changed["protagonist"]["lr"] = 0.1
    saved.write_text(yaml.safe_dump(changed))
    # a run saved before a setting existed (the key absent, the default now) is finished; one whose saved
    # config today's schema refuses (a key it does not know) is run again
    older = dirs["rooms", "SAC", 1] / "config.yaml"
    old_cfg = yaml.safe_load(older.read_text())
    del old_cfg["protagonist"]["target_bounds"], old_cfg["protagonist"]["fast_impl"]
    older.write_text(yaml.safe_dump(old_cfg))
    unknown = dirs["corridor", "ASAC10", 0] / "config.yaml"
    unknown_cfg = yaml.safe_load(unknown.read_text())
    unknown_cfg["protagonist"]["no_such_setting"] = 1
    unknown.write_text(yaml.safe_dump(unknown_cfg))
    third = reproduce(*args)
    assert "8/8 runs finished (5 before)" in third.stdout
    rerun = {("corridor", "SAC", 1), ("rooms", "ASAC10", 0), ("corridor", "ASAC10", 0)}
    for k, d in dirs.items():
        assert ((d / "results.json").stat().st_mtime_ns != stamps[k]) == (k in rerun), k
    assert yaml.safe_load(saved.read_text())["protagonist"]["lr"] == 3.0e-4

    # arl report rebuilds the report and figures from the saved files alone
    report = (out / "report.md").read_text()
    (out / "report.md").unlink()
    (out / "corridor-progression.png").unlink()
    proc = subprocess.run([sys.executable, "-m", "common.cli", "report", str(out)], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (out / "report.md").read_text() == report
    assert (out / "corridor-progression.png").is_file()


def test_bad_arguments_are_one_line_errors(tmp_path: Path) -> None:
    for args, needle in ((["maze", "--layout", "nowhere"], "--layout"), (["maze", "--methods", "PPO"], "--methods"),
                         (["disentangle", "--layout", "rooms"], "--layout")):
        proc = subprocess.run([sys.executable, "-m", "common.cli", "reproduce", *args, "--out", str(tmp_path / "x")],
                              cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and needle in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_the_maze_table_has_the_papers_methods_with_equal_budgets() -> None:
    by_name = {m.name: m for m in MAZE_METHODS}
    assert {"SAC", "RA", "RA-hold", "ASAC10", "ASAC100", "ASAC1000", "ASAC10-paper", "ASAC100-paper",
            "ASAC1000-paper"} == set(by_name)
    for name in by_name:
        _, shape = by_name[name].plan(4000, 20)
        assert shape["episodes"] == 4000, name
    _, shape = by_name["ASAC1000"].plan(4000, 20)
    assert (shape["K_A"], shape["K_P"], shape["N"]) == (1000, 1000, 2)
    sets, _ = by_name["ASAC100-paper"].plan(4000, 20)
    assert "arl.adversary_action_repeat=1" in sets and "arl.adversary_episodes=100" in sets


def test_the_disentangling_runs_have_the_budget_and_the_training_escapes(tmp_path: Path) -> None:
    """Every run of the disentangling table resolves to DISENTANGLE_BUDGET: its episodes, updates per step
    for both roles, its episodes' horizon, and the protagonist's demonstrations (the training starts'
    escapes, an extension)."""
    from common.arl.reproduce import DISENTANGLE_BUDGET, DISENTANGLE_METHODS, SetSpec, wanted_config

    spec = SetSpec(table="disentangle", seeds=[0], episodes=int(DISENTANGLE_BUDGET["episodes"]),
                   methods=[m.name for m in DISENTANGLE_METHODS], layouts=[None], train=True)
    runs = spec.runs(tmp_path)
    assert len(runs) == 4
    for run in runs:
        cfg = wanted_config(run)
        arl = cfg["arl"]
        episodes = arl["iterations"] * (arl["adversary_episodes"] + arl["protagonist_episodes"])
        assert episodes == DISENTANGLE_BUDGET["episodes"]
        assert cfg["protagonist"]["updates_per_step"] == DISENTANGLE_BUDGET["updates_per_step"]
        assert cfg["adversary"]["updates_per_step"] == DISENTANGLE_BUDGET["updates_per_step"]
        assert cfg["protagonist"]["demonstrations"] == {"source": "escapes",
                                                         "fraction": DISENTANGLE_BUDGET["demonstrations"]}
        assert cfg["adversary"]["demonstrations"] is None
        assert cfg["env"]["kwargs"]["horizon"] == DISENTANGLE_BUDGET["horizon"]


@pytest.mark.slow
def test_the_maze_table_end_to_end_through_arl_run(tmp_path: Path) -> None:
    """Every method of Table III (one layout, 2 seeds, 40 episodes) through the distributed service."""
    out = tmp_path / "maze"
    reproduce("maze", "--episodes", "40", "--seeds", "0", "1", "--layout", "corridor", "--out", str(out),
              timeout=1800)
    report = (out / "report.md").read_text()
    for m in MAZE_METHODS:
        success = [json.loads((out / "corridor" / f"{m.name}-seed{s}" / "summary.json").read_text())
                   ["final_success_rate"] for s in (0, 1)]
        assert _row(report, m.name)[5] == _mean_se(success), m.name
    assert "not finished" not in report
    for fig in ("returns", "progression", "handovers", "curves"):
        assert (out / f"corridor-{fig}.png").is_file()


@pytest.mark.slow
def test_the_disentangling_table_end_to_end_through_arl_run(tmp_path: Path) -> None:
    """SAC and ASAC10 with H_A = 1, 5, 10 (2 seeds, 40 episodes): training success, 25 trials per start."""
    out = tmp_path / "dis"
    reproduce("disentangle", "--episodes", "40", "--seeds", "0", "1", "--out", str(out), timeout=1800)
    report = (out / "report.md").read_text()
    for name, horizon in (("SAC", 0), ("ASAC10-H1", 1), ("ASAC10-H5", 5), ("ASAC10-H10", 10)):
        run = out / f"{name}-seed0"
        trials = json.loads((run / "trials.json").read_text())
        assert len(trials["test"]) == 4 and len(trials["train"]) == 4 and trials["trials"] == TRIALS
        assert yaml.safe_load((run / "config.yaml").read_text())["arl"]["adversary_horizon"] == horizon
        row = _row(report, name)
        assert row[1] == str(horizon) and row[3] == "40"
        paper = PAPER_DISENTANGLE.get(name)
        assert row[9] == (" / ".join(f"{v:.3f}" for v in paper) if paper else "–")
        for kind in ("test", "train"):  # a trial that succeeded has cleared the O on its way
            assert all(t["successes"] <= t["cleared"] <= TRIALS for t in trials[kind])
        assert trials["clear_distance"] == pytest.approx(0.2024, abs=1e-4)
    assert (out / "disentangle-success.png").is_file()
    assert "10,000 episodes x 5 updates" in report
