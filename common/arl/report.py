"""Figures of a run and of a set of runs, from their saved files alone (``arl report``).

A run directory (``arl train`` or ``arl run``) holds ``config.yaml``, ``metrics.jsonl`` and
``evaluations.json``; with the instruments of :mod:`common.arl.instruments` in each evaluation this draws:

- ``instruments.png`` (maze-like tasks): per evaluation checkpoint, where the adversary handed the
  protagonist over since the previous one (counts per cell); and, at the final evaluation, the
  protagonist's true return from each start next to its own estimate ``V_P`` (one shared colour scale)
  and the adversary's ``V_A``;
- ``curve.png``: evaluation success over episodes.

A set directory (one sub-directory per ``METHOD-seedN`` run) gets ``curves.png``: success over episodes,
mean ± standard error over seeds, one line per method.

matplotlib is a dependency of the learner side only (actors never import this module).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np


def _evaluations(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "evaluations.json"
    if path.exists():
        return list(json.loads(path.read_text()))
    rows = []
    metrics = run_dir / "metrics.jsonl"
    if metrics.exists():
        for line in metrics.read_text().splitlines():
            row = json.loads(line)
            if row.get("kind") == "eval":
                rows.append(row)
    return rows


def _maze(run_dir: Path) -> Any:
    """The run's env if it is a maze (it can draw cells), else None."""
    from common.envs.factory import make_env
    from common.service_config import load_service_config

    env = make_env(load_service_config(run_dir / "config.yaml", []).env)
    try:
        env.get_wrapper_attr("layout")
    except AttributeError:
        env.close()
        return None
    return env.unwrapped


def _grid(maze: Any, values: dict[tuple[int, int], float]) -> np.ndarray:
    layout = maze.layout
    grid = np.full((layout.n_rows, layout.n_cols), np.nan)
    for (r, c), v in values.items():
        grid[r, c] = v
    return grid


def _draw_maze(ax: Any, maze: Any, grid: np.ndarray, vmin: float, vmax: float, cmap: str = "viridis") -> Any:
    layout = maze.layout
    walls = np.array(layout.wall, dtype=float)
    ax.imshow(np.where(walls > 0, 1.0, np.nan), cmap="Greys", vmin=0, vmax=1.3)
    im = ax.imshow(grid, cmap=cmap, vmin=vmin, vmax=vmax)
    gr, gc = layout.goal
    rr, rc = layout.reset
    ax.add_patch(_rect(gc, gr, "limegreen", fill=True))
    ax.add_patch(_rect(rc, rr, "magenta", fill=False))
    ax.set_xticks([])
    ax.set_yticks([])
    return im


def _cell(key: str) -> tuple[int, int]:
    row, col = key.split(",")
    return int(row), int(col)


def _rect(col: int, row: int, colour: str, fill: bool) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((col - 0.5, row - 0.5), 1, 1, fill=fill, facecolor=colour, edgecolor=colour, linewidth=2)


def run_figures(run_dir: str | Path) -> list[str]:
    """Draw a run's figures into ``run_dir``; returns the file names written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    evaluations = _evaluations(run_dir)
    if not evaluations:
        return []
    written = []
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([e["episode"] for e in evaluations], [e["success_rate"] for e in evaluations], marker=".")
    ax.set_xlabel("episodes")
    ax.set_ylabel("success rate (evaluation starts)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(run_dir / "curve.png", dpi=110)
    plt.close(fig)
    written.append("curve.png")

    maze = _maze(run_dir)
    final = evaluations[-1]
    inst = final.get("instruments")
    if maze is None or inst is None:
        return written
    cells = [tuple(maze.cell_of(p["start"])) for p in final["per_start"]] if "per_start" in final else []
    checkpoints = [e for e in evaluations if e.get("instruments", {}).get("handover_counts")]
    if len(checkpoints) > 8:  # at most 8 panels, evenly spread, the last one included
        idx = np.unique(np.linspace(0, len(checkpoints) - 1, 8).round().astype(int))
        checkpoints = [checkpoints[i] for i in idx]
    if not checkpoints and not cells:
        return written
    # top row: where the adversary handed over, per checkpoint; bottom row: the final values
    ncols = max(len(checkpoints), 3)
    fig, grid = plt.subplots(2, ncols, figsize=(2.3 * ncols, 5.4), squeeze=False)
    for ax in grid.ravel():
        ax.axis("off")
    top_row, axes = grid[0], grid[1]
    im = None
    for ax, e in zip(top_row, checkpoints, strict=False):
        ax.axis("on")
        counts = {_cell(k): float(v) for k, v in e["instruments"]["handover_counts"].items()}
        share = {k: v / sum(counts.values()) for k, v in counts.items()}
        im = _draw_maze(ax, maze, _grid(maze, share), 0.0, max(share.values()) if share else 1.0, cmap="magma")
        ax.set_title(f"hand-overs to ep {e['episode']}", fontsize=8)
    if im is not None:
        fig.colorbar(im, ax=top_row[len(checkpoints) - 1], fraction=0.046, pad=0.02, label="share")
    if cells:
        returns = {c: p["return"] for c, p in zip(cells, final["per_start"], strict=True)}
        vp = dict(zip(cells, inst["value_protagonist"], strict=True))
        lo = min(min(returns.values()), min(vp.values()))
        hi = max(max(returns.values()), max(vp.values()))
        base = 0
        for ax in axes[:3]:
            ax.axis("on")
        _draw_maze(axes[base], maze, _grid(maze, returns), lo, hi)
        axes[base].set_title("true return", fontsize=8)
        im = _draw_maze(axes[base + 1], maze, _grid(maze, vp), lo, hi)
        axes[base + 1].set_title("V_P (same scale)", fontsize=8)
        fig.colorbar(im, ax=axes[base + 1], fraction=0.046, pad=0.02)
        if "value_adversary" in inst:
            va = dict(zip(cells, inst["value_adversary"], strict=True))
            im = _draw_maze(axes[base + 2], maze, _grid(maze, va), min(va.values()), max(va.values()), cmap="cividis")
            axes[base + 2].set_title("V_A", fontsize=8)
            fig.colorbar(im, ax=axes[base + 2], fraction=0.046, pad=0.02)
        else:
            axes[base + 2].axis("off")
        axes[0].set_title(f"true return, ep {final['episode']}", fontsize=8)
    fig.tight_layout()
    fig.savefig(run_dir / "instruments.png", dpi=110)
    plt.close(fig)
    written.append("instruments.png")
    return written


_RUN_NAME = re.compile(r"^(?P<method>.+)-seed(?P<seed>\d+)$")


def set_curves(set_dir: str | Path, out: str | Path | None = None) -> str | None:
    """``curves.png`` of a set: success over episodes, mean ± s.e. over seeds, per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    set_dir = Path(set_dir)
    by_method: dict[str, list[list[dict[str, Any]]]] = {}
    for sub in sorted(p for p in set_dir.iterdir() if p.is_dir()):
        m = _RUN_NAME.match(sub.name)
        evaluations = _evaluations(sub) if m else []
        if m and evaluations:
            by_method.setdefault(m["method"], []).append(evaluations)
    if not by_method:
        return None
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for method, runs in by_method.items():
        n = min(len(r) for r in runs)
        episodes = np.array([e["episode"] for e in runs[0][:n]])
        success = np.array([[e["success_rate"] for e in r[:n]] for r in runs])
        mean = success.mean(0)
        se = success.std(0, ddof=1) / np.sqrt(len(runs)) if len(runs) > 1 else np.zeros_like(mean)
        ax.plot(episodes, mean, label=f"{method} ({len(runs)} seeds)")
        ax.fill_between(episodes, mean - se, mean + se, alpha=0.25)
    ax.set_xlabel("episodes")
    ax.set_ylabel("success rate, uniform starts")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(out) if out else set_dir / "curves.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def compare_returns(run_dirs: list[str | Path], labels: list[str], out: str | Path) -> str:
    """One row of maze heatmaps, the final evaluation return from every start of each run, on one shared
    colour scale with a colour bar (goal filled green, reset cell framed magenta)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grids = []
    maze = None
    for run_dir in run_dirs:
        maze = _maze(Path(run_dir))
        if maze is None:
            raise ValueError(f"{run_dir}: not a maze run")
        final = _evaluations(Path(run_dir))[-1]
        grids.append(_grid(maze, {tuple(maze.cell_of(p["start"])): p["return"] for p in final["per_start"]}))
    lo = float(min(np.nanmin(g) for g in grids))
    hi = float(max(np.nanmax(g) for g in grids))
    fig, axes = plt.subplots(1, len(grids), figsize=(2.6 * len(grids) + 0.8, 3.0), squeeze=False)
    im = None
    for ax, grid, label in zip(axes[0], grids, labels, strict=True):
        im = _draw_maze(ax, maze, grid, lo, hi)
        ax.set_title(label, fontsize=9)
    assert im is not None  # at least one run
    fig.colorbar(im, ax=list(axes[0]), fraction=0.03, pad=0.02, label="return from the start")
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return str(out)
