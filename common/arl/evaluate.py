"""Deterministic evaluation of the protagonist on the test distribution, and the figures of a run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from common.arl.episode import Policy, run_episode
from common.envs.starts import eval_starts


def _plain(start: Any) -> Any:
    """A JSON-friendly form of an explicit start."""
    if isinstance(start, np.ndarray):
        return [round(float(x), 6) for x in start.ravel()]
    if isinstance(start, (np.integer, np.floating)):
        return start.item()
    return start


def evaluate(env: gym.Env, policy: Policy) -> dict[str, Any]:
    """One episode of ``policy`` (no adversary) from each of the env's ``eval_starts()``."""
    per_start = []
    for start in eval_starts(env):
        result = run_episode(env, policy, start=start)
        per_start.append(start_result(start, result.protagonist_return, result.success, result.protagonist_steps))
    return summarize(per_start)


def start_result(start: Any, ret: float, success: bool, steps: int) -> dict[str, Any]:
    """One evaluation episode's entry in ``per_start``."""
    return {"start": _plain(start), "return": float(ret), "success": bool(success), "steps": int(steps)}


def summarize(per_start: list[dict[str, Any]]) -> dict[str, Any]:
    """An evaluation from its episodes, in ``eval_starts()`` order (see :func:`start_result`)."""
    returns = np.array([p["return"] for p in per_start], dtype=np.float64)
    successes = np.array([p["success"] for p in per_start], dtype=np.float64)
    return {"kind": "eval", "starts": len(per_start), "success_rate": float(successes.mean()),
            "mean_return": float(returns.mean()), "per_start": per_start}


def write_figures(env: gym.Env, evaluation: dict[str, Any], run_dir: Path) -> list[str]:
    """The run's figures: a heatmap of return per start where the env can draw one, and a table always."""
    written = []
    lines = ["| start | return | success | steps |", "|---|---:|:---:|---:|"]
    for p in evaluation["per_start"]:
        lines.append(f"| {p['start']} | {p['return']:+.3f} | {'yes' if p['success'] else 'no'} | {p['steps']} |")
    table = run_dir / "evaluation.md"
    table.write_text("\n".join(lines) + "\n")
    written.append(table.name)
    try:
        render_values = env.get_wrapper_attr("render_values")  # the maze: one cell per start
    except AttributeError:
        return written
    from common.envs.render import write_png

    png = run_dir / "heatmap.png"
    write_png(png, render_values([p["return"] for p in evaluation["per_start"]]))
    written.append(png.name)
    return written
