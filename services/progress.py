"""What ``arl run`` shows a person: one live status line with a bar and ETA on a terminal, plain lines
every :data:`PLAIN_EVERY_S` otherwise (CI, logs), and at the end a short summary table.

The line is drawn from the coordinator's status (``arl status`` shows the same data); an extra notice
string (``info["notice"]`` of that status, or one passed in) is shown at its end on a terminal; the plain
lines are the launcher's ``_progress_line``, which shows it too. rich draws the bar and
the table (the learner extra; the launcher runs where the learners' dependencies are).
"""

from __future__ import annotations

import io
import sys
import time
from pathlib import Path
from typing import Any

from common.messages import Status

PLAIN_EVERY_S = 10.0
"""How often a plain (not a terminal) progress line is printed."""


class RunProgress:
    """The live line of one run: ``update`` with each coordinator status; ``note`` for one-off lines."""

    def __init__(self, total_episodes: int, quiet: bool = False, terminal: bool | None = None) -> None:
        self.total = max(1, total_episodes)
        self.quiet = quiet
        self.terminal = sys.stdout.isatty() if terminal is None else terminal
        self.last_plain = 0.0
        self.started = time.monotonic()
        self.bar: Any = None
        if not quiet and self.terminal:
            from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn("[bold]arl run"), BarColumn(bar_width=24), TaskProgressColumn(),
                                TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.description}"),
                                transient=False)
            self.task = self.bar.add_task("starting", total=self.total)
            self.bar.start()

    def update(self, st: Status, line: str, notice: str | None = None) -> None:
        """Show the coordinator's status ``st``; ``line``: its plain-text form (the non-terminal output)."""
        if self.quiet:
            return
        done = int(st.counters.get("episodes_counted", 0))
        c, i = st.counters, st.info
        if self.bar is not None:
            ev = i.get("last_eval") or {}
            notice = notice or i.get("notice")
            text = (f"{done}/{self.total} episodes  it {int(c['iteration'])}/{i['iterations']} {i['phase']}  "
                    f"{c['updates_per_s']:.0f} upd/s  eval {ev.get('success_rate', float('nan')):.2f}"
                    + (f"  [yellow]{notice}" if notice else ""))
            self.bar.update(self.task, completed=done, description=text)
        elif time.monotonic() - self.last_plain >= PLAIN_EVERY_S:
            self.last_plain = time.monotonic()
            print(f"  {done}/{self.total} episodes ({100 * done / self.total:.0f} %)  {line}", flush=True)

    def note(self, text: str) -> None:
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.console.print(text)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


def summary_table(summary: dict[str, Any], run_dir: Path, wall_s: float, codes: dict[str, int | None]) -> str:
    """The end of a run in a few rows: success, return, episodes, wall time, where the files are."""
    from rich.console import Console
    from rich.table import Table

    episodes = summary.get("episodes", {})
    counted = episodes.get("counted") if isinstance(episodes, dict) else episodes
    failed = {name: code for name, code in codes.items() if code not in (0, None)}
    table = Table(title="arl run: done.", show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    rows = [("final success rate", _num(summary.get("final_success_rate"))),
            ("final mean return", _num(summary.get("final_mean_return"), "+.3f")),
            ("episodes counted", f"{counted} in {summary.get('iterations')} iterations"),
            ("wall time", f"{wall_s:.0f} s"),
            ("files", f"{run_dir}/ (config.yaml, metrics.jsonl, evaluations.json, "
                      f"{', '.join(summary.get('figures', []))}, tensorboard/, checkpoints/, logs/)"),
            ("processes", "all exited 0" if not failed else f"exit codes {failed}")]
    for key, value in rows:
        table.add_row(key, value)
    console = Console(width=120, force_terminal=False, no_color=True, record=True, file=io.StringIO())
    console.print(table)
    return "\n".join(line.rstrip() for line in console.export_text().rstrip().splitlines())


def _num(value: Any, fmt: str = ".3f") -> str:
    return format(value, fmt) if isinstance(value, (int, float)) else "-"
