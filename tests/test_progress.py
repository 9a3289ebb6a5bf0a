"""What ``arl run`` shows (services/progress.py): a live bar with ETA on a terminal, plain lines otherwise,
and a summary table at the end whose numbers are the run's."""

from __future__ import annotations

import json
import os
import pty
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.messages import Status
from services.progress import RunProgress, summary_table

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)}


def _status(counted: int, notice: str | None = None) -> Status:
    info = {"phase": "protagonist", "iterations": 2, "last_eval": {"success_rate": 0.5, "iteration": 1}}
    if notice:
        info["notice"] = notice
    return Status(run_id="r", service="coordinator", process_id="coordinator", time=time.time(),
                  counters={"iteration": 1, "episodes_in_phase": 2, "quota": 4, "episodes_counted": counted,
                            "actors": 2, "transitions_per_s": 10.0, "updates_per_s": 5.0, "staleness_mean": 0.0},
                  dropped={}, info=info)


def test_the_summary_table_carries_the_runs_numbers(tmp_path: Path) -> None:
    summary = {"final_success_rate": 0.4375, "final_mean_return": -1.25, "episodes": {"counted": 16},
               "iterations": 2, "figures": ["evaluation.md", "heatmap.png"]}
    text = summary_table(summary, tmp_path, 12.3, {"coordinator": 0, "actor-0": 0})
    assert re.search(r"final success rate\s*│\s*0\.438", text) and re.search(r"final mean return\s*│\s*-1\.250", text)
    assert "16 in 2 iterations" in text and "12 s" in text and str(tmp_path) in text and "all exited 0" in text
    failed = summary_table(summary, tmp_path, 1.0, {"coordinator": 0, "actor-0": -9})
    assert "{'actor-0': -9}" in failed


def test_plain_lines_are_periodic_and_show_a_notice(capsys: pytest.CaptureFixture[str]) -> None:
    progress = RunProgress(16, terminal=False)
    progress.update(_status(4), "line one", None)
    progress.update(_status(5), "line two", None)  # within PLAIN_EVERY_S: not printed
    out = capsys.readouterr().out
    assert "4/16 episodes (25 %)  line one" in out and "line two" not in out
    progress.close()


def test_the_terminal_line_shows_a_bar_eta_and_the_notice() -> None:
    """rich draws into a pseudo-terminal: the bar, the ETA and the extra notice string."""
    code = ("import time\n"
            "from tests.test_progress import _status\n"
            "from services.progress import RunProgress\n"
            "p = RunProgress(16)\n"
            "assert p.bar is not None\n"
            "for n in (4, 8):\n"
            "    p.update(_status(n, 'waiting for learner_adversary: no update for 12 s'), 'plain')\n"
            "    time.sleep(0.3)\n"
            "p.close()\n")
    text = _in_pty([sys.executable, "-c", code], timeout=60)
    assert "ETA" in text and "8/16 episodes" in text and "━" in text, text
    assert "waiting for learner_adversary: no update for 12 s" in text


def _in_pty(cmd: list[str], timeout: float) -> str:
    main, child = pty.openpty()
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**_env(), "COLUMNS": "200", "TERM": "xterm"}, stdout=child,
                            stderr=child, stdin=subprocess.DEVNULL)
    os.close(child)
    chunks = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([main], [], [], 0.2)
        if ready:
            try:
                data = os.read(main, 65536)
            except OSError:
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    proc.wait(timeout=10)
    os.close(main)
    text = b"".join(chunks).decode(errors="replace")
    assert proc.returncode == 0, text[-3000:]
    return re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text)


@pytest.mark.slow
def test_arl_run_ends_with_the_table_and_prints_plain_progress_when_not_a_terminal(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(tmp_path),
                           "--set", "service.run_id=progress-plain"], cwd=ROOT, env=_env(), capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert re.search(r"^  \d+/16 episodes \(\d+ %\)  iteration ", proc.stdout, re.M)  # plain, periodic
    assert "\r" not in proc.stdout and "━" not in proc.stdout  # no bar drawn into a pipe
    assert re.search(rf"final success rate\s*│\s*{summary['final_success_rate']:.3f}", proc.stdout)
    assert "16 in 2 iterations" in proc.stdout and "{'" not in proc.stdout.split("arl run: done.")[1]


@pytest.mark.slow
def test_arl_reproduce_draws_a_bar_over_the_set_on_a_terminal(tmp_path: Path) -> None:
    text = _in_pty([sys.executable, "-m", "common.cli", "reproduce", "maze", "--train", "--episodes", "20",
                    "--seeds", "0", "1", "--layout", "corridor", "--methods", "SAC", "--out", str(tmp_path),
                    "--set", "protagonist.learning_starts=1000000"], timeout=600)
    assert "reproduce" in text and "ETA" in text and "2/2" in text, text
    assert "corridor SAC seed 0: success" in text and "corridor SAC seed 1: success" in text
