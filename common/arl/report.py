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
import yaml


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
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())["arl"]
    per_iteration = int(cfg["adversary_episodes"]) + int(cfg["protagonist_episodes"])
    ax.plot([_episode_of(e, per_iteration) for e in evaluations], [e["success_rate"] for e in evaluations],
            marker=".")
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


def set_curves(set_dir: str | Path, out: str | Path | None = None,
               per_iteration: dict[str, int] | None = None,
               ylabel: str = "success rate, uniform starts") -> str | None:
    """``curves.png`` of a set: success over episodes, mean ± s.e. over seeds, per method
    (``per_iteration``: episodes per iteration of each method, for evaluations that carry no episode count;
    its order is the curves' order, and so their colours, as in the set's other figures)."""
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
    order = [m for m in per_iteration or {} if m in by_method] + sorted(set(by_method) - set(per_iteration or {}))
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for method in order:
        runs = by_method[method]
        n = min(len(r) for r in runs)
        episodes = np.array([_episode_of(e, (per_iteration or {}).get(method, 0)) for e in runs[0][:n]])
        success = np.array([[e["success_rate"] for e in r[:n]] for r in runs])
        mean = success.mean(0)
        se = success.std(0, ddof=1) / np.sqrt(len(runs)) if len(runs) > 1 else np.zeros_like(mean)
        ax.plot(episodes, mean, label=f"{method} ({len(runs)} seeds)")
        ax.fill_between(episodes, mean - se, mean + se, alpha=0.25)
    ax.set_xlabel("episodes")
    ax.set_ylabel(ylabel)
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


# --- a set of ``arl reproduce`` (OUT/reproduce.json): report.md and its figures ------------------------------


def _episode_of(evaluation: dict[str, Any], per_iteration: int) -> int:
    """An evaluation's episode count (an ``arl run`` evaluation before schema 4 carried only its iteration)."""
    if "episode" in evaluation:
        return int(evaluation["episode"])
    return int(evaluation["iteration"]) * per_iteration


def _checkpoints(episodes: int) -> list[int]:
    """The columns of the paper's Fig. 5 (1,000 / 2,000 / 3,000 / 4,000 of 4,000): each quarter of the budget."""
    return sorted({max(1, round(episodes * q / 4)) for q in (1, 2, 3, 4)})


def _at(evaluations: list[dict[str, Any]], episode: int, per_iteration: int) -> dict[str, Any] | None:
    """The last evaluation at or before ``episode``."""
    before = [e for e in evaluations if _episode_of(e, per_iteration) <= episode]
    return before[-1] if before else None


def _returns(maze: Any, evaluation: dict[str, Any]) -> np.ndarray:
    return _grid(maze, {tuple(maze.cell_of(p["start"])): p["return"] for p in evaluation["per_start"]})


def _maze_panels(rows: list[tuple[str, list[tuple[str, np.ndarray | None]]]], maze: Any, out: Path, label: str,
                 cmap: str = "viridis") -> str:
    """A grid of maze heatmaps (rows of titled panels; None: no data there) on one shared colour scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = [g for _, panels in rows for _, g in panels if g is not None and np.isfinite(g).any()]
    lo = float(min(np.nanmin(g) for g in values)) if values else 0.0
    hi = float(max(np.nanmax(g) for g in values)) if values else 1.0
    hi = hi if hi > lo else lo + 1e-6
    ncols = max(len(panels) for _, panels in rows)
    fig, axes = plt.subplots(len(rows), ncols, figsize=(2.3 * ncols + 1.0, 2.3 * len(rows) + 0.3), squeeze=False)
    im = None
    for r, (name, panels) in enumerate(rows):
        for c in range(ncols):
            ax = axes[r, c]
            title, g = panels[c] if c < len(panels) else ("", None)
            if c == 0 and name:  # the row's name, also beside a panel without data
                ax.text(-0.08, 0.5, name, rotation=90, ha="right", va="center", fontsize=9, transform=ax.transAxes)
            if g is None:
                ax.axis("off")
                ax.text(0.5, 0.5, f"{title}\nno data", ha="center", va="center", fontsize=8, transform=ax.transAxes)
                continue
            im = _draw_maze(ax, maze, g, lo, hi, cmap=cmap)
            ax.set_title(title, fontsize=8)
    if im is not None:
        fig.colorbar(im, ax=list(axes.ravel()), fraction=0.025, pad=0.02, label=label)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return out.name


def _bars(groups: list[str], series: dict[str, tuple[list[float], list[float]]], out: Path, ylabel: str) -> str:
    """Grouped bars (one group per start, one bar per method) with standard-error whiskers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.1 * len(groups) + 2.5, 3.4))
    width = 0.8 / max(1, len(series))
    x = np.arange(len(groups))
    for i, (name, (mean, se)) in enumerate(series.items()):
        ax.bar(x + (i - (len(series) - 1) / 2) * width, mean, width, yerr=np.nan_to_num(se), capsize=2, label=name)
    ax.set_xticks(x, groups, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out.name


def _fmt(mean: float, se: float) -> str:
    if not np.isfinite(mean):
        return "—"
    return f"{mean:.3f} ± {se:.3f}" if np.isfinite(se) else f"{mean:.3f}"


def _training_success(run_dir: Path, last: int = 100) -> float:
    """Success over the last ``last`` counted protagonist-phase training episodes (``metrics.jsonl``)."""
    rows = []
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row.get("kind") == "episode" and row.get("phase") == "protagonist" and row.get("counted", True):
            rows.append(bool(row["success"]))
    return float(np.mean(rows[-last:])) if rows else float("nan")


def set_report(out: str | Path) -> str:
    """``OUT/report.md`` and its figures for the ``arl reproduce`` set in ``out`` (from saved files alone)."""
    from common.arl.reproduce import finished, load_set, mean_se

    out = Path(out)
    spec, runs = load_set(out)
    lines = [f"# arl reproduce {spec.table}", "",
             f"Command: `arl reproduce {spec.table} --out {out} --seeds {' '.join(map(str, spec.seeds))} "
             f"--episodes {spec.episodes}{' --train' if spec.train else ''}"
             f"{''.join(' --layout ' + x for x in spec.layouts if x)}`"
             f"{' (extra overrides: ' + ', '.join(spec.extra) + ')' if spec.extra else ''}. Each run: "
             f"`{'arl train' if spec.train else 'arl run'}` of one method's config and one seed; "
             "mean ± standard error over the seeds that finished.", ""]
    done = [r for r in runs if finished(r)]
    if len(done) < len(runs):
        lines += [f"**{len(runs) - len(done)} of {len(runs)} runs not finished**: rows below are over the "
                  "finished seeds only; run the same command again to complete the set.", ""]
    if spec.table == "maze":
        lines += _maze_report(out, spec, done, mean_se)
    else:
        lines += _disentangle_report(out, spec, done, mean_se)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _wall(run: Any) -> float:
    meta = run.directory / "reproduce.json"
    return float(json.loads(meta.read_text())["wall_time_s"]) if meta.is_file() else float("nan")


def _summary(run: Any) -> dict[str, Any]:
    return dict(json.loads(run.summary_file.read_text()))


def _maze_report(out: Path, spec: Any, done: list[Any], mean_se: Any) -> list[str]:
    lines = ["Success rate and mean return: the final deterministic evaluation of the protagonist from the centre "
             "of every free non-goal cell (uniform starts). *paper*: Table III of the paper (its own maze, "
             "10,000 episodes), where it quotes the method. `-paper`: the paper's adversary (every extension "
             "off, docs/algorithm.md); ASAC without it: the project's default adversary (holds each action for "
             "10 steps).", ""]
    for layout in spec.layouts:
        runs = [r for r in done if r.layout == layout]
        lines += [f"## Layout `{layout}`", "",
                  "| method | adversary | K_A = K_P | N | episodes | success rate | mean return | per seed (success) "
                  "| paper | wall time per run (s) |", "|---|---|---:|---:|---:|---|---|---|---:|---|"]
        by_method = {m: [r for r in runs if r.method.name == m] for m in spec.methods}
        for name, mine in by_method.items():
            if not mine:
                lines.append(f"| {name} | | | | | not run yet | | | | |")
                continue
            m, shape = mine[0].method, mine[0].shape
            summaries = [_summary(r) for r in mine]
            success = [s["final_success_rate"] for s in summaries]
            walls = [_wall(r) for r in mine]
            lines.append(
                f"| {name} | {m.note} | {shape['K_A'] or '—'} | {shape['N']} | {shape['episodes']} "
                f"| {_fmt(*mean_se(success))} | {_fmt(*mean_se([s['final_mean_return'] for s in summaries]))} "
                f"| {', '.join(f'{v:.3f}' for v in success)} | {m.paper if m.paper is not None else '—'} "
                f"| {min(walls):.0f}–{max(walls):.0f} |")
        lines.append("")
        if runs:
            lines += _maze_figures(out, spec, layout, runs)
    return lines


def _maze_figures(out: Path, spec: Any, layout: str, runs: list[Any]) -> list[str]:
    """Returns, progression (Fig. 5), hand-overs per checkpoint, learning curves of one layout."""
    maze = _maze(runs[0].directory)
    if maze is None:
        return []
    seed = min(r.seed for r in runs)
    first = {r.method.name: r for r in runs if r.seed == seed}
    methods = [m for m in spec.methods if m in first]
    ckpts = _checkpoints(spec.episodes)
    lines = []
    finals = [(m, [(m, _returns(maze, _evaluations(first[m].directory)[-1]))]) for m in methods]
    name = _maze_panels([("", [p for _, panels in finals for p in panels])], maze, out / f"{layout}-returns.png",
                        "return from the start")
    lines += [f"![final returns]({name})", "",
              f"*Return from every start cell at the end (seed {seed}; one colour scale; walls grey, the goal "
              "green, the reset cell framed magenta).*", ""]
    rows = []
    for m in methods:
        per_it = first[m].shape["K_A"] + first[m].shape["K_P"]
        evals = _evaluations(first[m].directory)
        panels = []
        for c in ckpts:
            e = _at(evals, c, per_it)
            title = f"ep {_episode_of(e, per_it)}" if e else f"ep {c}"
            panels.append((title, _returns(maze, e) if e else None))
        rows.append((m, panels))
    name = _maze_panels(rows, maze, out / f"{layout}-progression.png", "return from the start")
    lines += [f"![progression]({name})", "",
              f"*The paper's Fig. 5: return from every start after each quarter of the budget (columns: the "
              f"last evaluation at or before episodes {', '.join(map(str, ckpts))}), one row per method, seed "
              f"{seed}, one colour scale.*", ""]
    rows = []
    for m in methods:
        if first[m].method.adversary_episodes == 0:
            continue
        per_it = first[m].shape["K_A"] + first[m].shape["K_P"]
        evals = _evaluations(first[m].directory)
        panels, previous = [], 0
        for c in ckpts:
            counts: dict[tuple[int, int], float] = {}
            for e in evals:
                if previous < _episode_of(e, per_it) <= c:
                    for k, v in e.get("instruments", {}).get("handover_counts", {}).items():
                        counts[_cell(k)] = counts.get(_cell(k), 0.0) + float(v)
            total = sum(counts.values())
            panels.append((f"ep {previous}–{c}",
                           _grid(maze, {k: v / total for k, v in counts.items()}) if total else None))
            previous = c
        rows.append((m, panels))
    if rows:
        name = _maze_panels(rows, maze, out / f"{layout}-handovers.png", "share of hand-overs", cmap="magma")
        lines += [f"![hand-overs]({name})", "",
                  f"*Where the adversary handed the protagonist over (its end states), share of the episodes "
                  f"per cell between checkpoints, seed {seed}, one colour scale.*", ""]
    curves = set_curves(out / layout, out / f"{layout}-curves.png", per_iteration={
        r.method.name: r.shape["K_A"] + r.shape["K_P"] for r in runs})
    if curves:
        lines += [f"![learning curves]({Path(curves).name})", "",
                  "*Evaluation success over episodes, mean ± s.e. over seeds.*", ""]
    maze.close()
    return lines


def _disentangle_report(out: Path, spec: Any, done: list[Any], mean_se: Any) -> list[str]:
    from common.arl.reproduce import DISENTANGLE_BUDGET, PAPER_DISENTANGLE, TRIALS

    lines = [f"Budget per run: {spec.episodes} episodes, {DISENTANGLE_BUDGET['updates_per_step']} SAC updates per "
             f"env step of the learning role, episodes of at most {int(DISENTANGLE_BUDGET['horizon'])} steps "
             "(the paper: 10,000 episodes x 5 updates per step, days on this "
             f"CPU), {DISENTANGLE_BUDGET['demonstrations']:.0%} of every protagonist minibatch from the planner's "
             "escapes of the 4 training starts (an extension: protagonist.demonstrations). "
             "*Train*: success over the last 100 training episodes of the protagonist's phases (starts "
             f"drawn from the 4 training starts, moved by the adversary's H_A steps). *Test*: {TRIALS} trials "
             "of the trained protagonist's stochastic policy from each of the 4 test starts (a deterministic "
             "policy from a fixed start would repeat one episode); *cleared the O*: the share of those trials "
             "whose S got farther from the O than the two can touch (disentangled, whether or not it reached "
             "0.5 m within the horizon). *Paper*: its simulated table, training "
             "/ test success (10,000 episodes, 10 runs).", "",
             "| method | H_A | K_A = K_P | episodes | train success (last 100) | test success (4 x 25) "
             "| per seed (test) | test: cleared the O | wall time per run (s) | paper (train / test) |",
             "|---|---:|---:|---:|---|---|---|---|---|---|"]
    series: dict[str, tuple[list[float], list[float]]] = {}
    groups = [f"train {k}" for k in range(4)] + [f"test {k}" for k in range(4)]
    for name in spec.methods:
        mine = [r for r in done if r.method.name == name]
        if not mine:
            lines.append(f"| {name} | | | | not run yet | | | | | |")
            continue
        cfg = yaml.safe_load((mine[0].directory / "config.yaml").read_text())
        trials = [json.loads((r.directory / "trials.json").read_text()) for r in mine]
        test = [float(np.mean([t["success_rate"] for t in tr["test"]])) for tr in trials]
        cleared = [float(np.mean([t["cleared_rate"] for t in tr["test"]])) if "cleared_rate" in tr["test"][0]
                   else float("nan") for tr in trials]  # trials.json from before the instrument: none
        walls = [_wall(r) for r in mine]
        paper = " / ".join(f"{v:.3f}" for v in PAPER_DISENTANGLE[name]) if name in PAPER_DISENTANGLE else "–"
        lines.append(f"| {name} | {cfg['arl']['adversary_horizon']} | {mine[0].shape['K_A'] or '—'} "
                     f"| {mine[0].shape['episodes']} "
                     f"| {_fmt(*mean_se([_training_success(r.directory) for r in mine]))} "
                     f"| {_fmt(*mean_se(test))} | {', '.join(f'{v:.2f}' for v in test)} "
                     f"| {_fmt(*mean_se(cleared)) if all(c == c for c in cleared) else '–'} "
                     f"| {min(walls):.0f}–{max(walls):.0f} | {paper} |")
        per_start = np.array([[t["success_rate"] for t in tr["train"]] + [t["success_rate"] for t in tr["test"]]
                              for tr in trials])
        se = (per_start.std(0, ddof=1) / np.sqrt(len(trials))) if len(trials) > 1 else np.full(len(groups), np.nan)
        series[name] = (list(per_start.mean(0)), list(se))
    lines.append("")
    if series:
        name = _bars(groups, series, out / "disentangle-success.png", f"success ({TRIALS} trials per start)")
        lines += [f"![success per start]({name})", "",
                  f"*Success of the trained protagonist from each training and test start ({TRIALS} trials of "
                  "its stochastic policy each), mean ± s.e. over seeds.*", ""]
        curves = set_curves(out, out / "disentangle-curves.png",
                            per_iteration={r.method.name: r.shape["K_A"] + r.shape["K_P"] for r in done},
                            ylabel="success rate, the 4 test starts")
        if curves:
            lines += ["![learning curves](disentangle-curves.png)", "",
                      "*Evaluation success (deterministic, the 4 test starts) over episodes, mean ± s.e.*", ""]
    return lines
