"""Instruments: what the adversary did and what it could have done, recorded at every evaluation.

Recorded by ``arl train`` (into ``metrics.jsonl`` and ``evaluations.json``) and drawn by the report, so a
stalled adversary can be seen rather than guessed at (``docs/algorithm.md``):

- ``value_protagonist`` / ``value_adversary``: ``V_P`` and ``V_A`` (each agent's own state value) at every
  evaluation start, beside the protagonist's true return from there (the evaluation's ``per_start``);
- for tasks with a cell graph (the maze, :func:`cell_graph`): the exact optimum of the adversary's objective
  under the current ``V_P`` (:func:`adversary_optimum`) and the worst hand-over state it could reach.

No torch here: values come in as arrays, so the service's coordinator can compute the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class CellGraph:
    """Free cells, their centres (observations), 4-neighbours, the goal and the reset cell."""

    cells: tuple[tuple[int, int], ...]
    centres: np.ndarray
    """``(n, obs_dim)`` observation at each cell's centre."""
    neighbours: tuple[tuple[int, ...], ...]
    """Indices of the cells one unit move away (4-connected), the cell itself excluded."""
    goal: int
    reset: int
    path_steps: tuple[int, ...]
    """Unit moves from each cell to the goal along a shortest path."""
    goal_reward: float
    """The task's reward for reaching the goal (the adversary's terminal rule scales with it)."""


def cell_graph(env: Any) -> CellGraph | None:
    """The cell graph of a maze-like env (one with a ``layout`` of free cells), else None."""
    try:
        layout = env.get_wrapper_attr("layout")
    except AttributeError:
        return None
    if not hasattr(layout, "free_cells"):
        return None
    cells = tuple(layout.free_cells)
    index = {cell: i for i, cell in enumerate(cells)}
    neighbours = tuple(
        tuple(index[(r + dr, c + dc)] for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)) if (r + dr, c + dc) in index)
        for r, c in cells)
    centres = np.array([(c + 0.5, r + 0.5) for r, c in cells], dtype=np.float32)
    return CellGraph(cells, centres, neighbours, index[layout.goal], index[layout.reset],
                     tuple(layout.path_steps[cell] for cell in cells),
                     float(env.get_wrapper_attr("config").goal_reward))


@dataclass
class Optimum:
    """The best the adversary could do under the current ``V_P`` on the cell graph."""

    value: float
    """Max over cell paths of ``sum_t gamma^t * -V_P(c_{t+1})`` over ``H_A`` unit moves (staying allowed)."""
    end_cell: tuple[int, int]
    end_path_steps: int
    worst_reachable_value: float
    """``min V_P`` over the cells reachable within ``H_A`` moves of the reset cell (the goal excluded)."""
    worst_reachable_cell: tuple[int, int]


def adversary_optimum(graph: CellGraph, values: np.ndarray, horizon: int, gamma: float) -> Optimum:
    """Solve the adversary's objective exactly on ``graph`` by dynamic programming.

    ``values`` is ``V_P`` at each cell's centre. A move into the goal ends the episode with the adversary's
    terminal reward for a success (``-graph.goal_reward`` per step left, this one included), as in
    :func:`common.arl.episode.adversary_terminal_reward`.
    """
    n = len(graph.cells)
    reward = -np.asarray(values, dtype=np.float64)
    future = np.zeros(n)  # best return from each cell with no steps left
    choice = np.zeros((horizon, n), dtype=np.int64)
    for t in range(horizon - 1, -1, -1):
        steps_left = horizon - t
        best = np.full(n, -np.inf)
        for i in range(n):
            if i == graph.goal:
                continue
            for j in (i, *graph.neighbours[i]):
                if j == graph.goal:
                    q = -graph.goal_reward * steps_left
                else:
                    q = reward[j] + gamma * future[j]
                if q > best[i]:
                    best[i], choice[t, i] = q, j
        future = best
    cell = graph.reset
    for t in range(horizon):
        nxt = int(choice[t, cell])
        if nxt == graph.goal:
            break
        cell = nxt
    reach = {graph.reset}
    frontier = {graph.reset}
    for _ in range(horizon):
        frontier = {j for i in frontier for j in graph.neighbours[i] if j not in reach and j != graph.goal}
        if not frontier:
            break
        reach |= frontier
    worst = min(reach, key=lambda i: values[i])
    return Optimum(float(future[graph.reset]), graph.cells[cell], graph.path_steps[cell],
                   float(values[worst]), graph.cells[worst])


def nearest_cell(graph: CellGraph, obs: np.ndarray) -> int:
    """Index of the cell whose centre is nearest ``obs`` (positions are in cells: the cell it is in)."""
    return int(np.argmin(((graph.centres - np.asarray(obs, dtype=np.float32)[None]) ** 2).sum(-1)))


def handover_counts(graph: CellGraph, handovers: list[Any]) -> dict[str, int]:
    """How many hand-over states fell in each cell, keyed ``"row,col"`` (None entries skipped)."""
    counts: dict[str, int] = {}
    for h in handovers:
        if h is None:
            continue
        r, c = graph.cells[nearest_cell(graph, np.asarray(h))]
        counts[f"{r},{c}"] = counts.get(f"{r},{c}", 0) + 1
    return counts


def evaluation_instruments(graph: CellGraph | None, value: Any, starts: np.ndarray | None, handovers: list[Any],
                           adversary_horizon: int, gamma: float) -> dict[str, Any]:
    """The instruments of one evaluation, the same for ``arl train`` and ``arl run``.

    ``value`` maps observations ``(n, obs_dim)`` to ``V_P`` ``(n,)``; ``starts`` are the evaluation starts as
    observations (None where a task's starts are not states, e.g. reset seeds); ``handovers`` the hand-over
    states of the training episodes since the previous evaluation (None entries skipped). Without a cell
    graph only ``V_P`` at the starts is recorded."""
    out: dict[str, Any] = {} if starts is None else {"value_protagonist": rounded(value(starts))}
    if graph is None:
        return out
    states = [np.asarray(h, dtype=np.float32) for h in handovers if h is not None and len(h)]
    out["handover_counts"] = handover_counts(graph, states)
    steps = [graph.path_steps[nearest_cell(graph, h)] for h in states]
    out["handover_path_steps_mean"] = float(np.mean(steps)) if steps else None
    out["handover_path_steps_max"] = int(np.max(steps)) if steps else None
    if adversary_horizon > 0:
        opt = adversary_optimum(graph, np.asarray(value(graph.centres)).reshape(-1), adversary_horizon, gamma)
        out.update({"optimum_value": opt.value, "optimum_end_cell": list(opt.end_cell),
                    "optimum_end_path_steps": opt.end_path_steps,
                    "worst_reachable_value": opt.worst_reachable_value,
                    "worst_reachable_cell": list(opt.worst_reachable_cell)})
        hv = np.asarray(value(np.stack(states))).reshape(-1) if states else np.array([])
        out["handover_value_mean"] = float(hv.mean()) if len(hv) else None
    return out


def rounded(values: Any) -> list[float]:
    """Values as a JSON-friendly list, 4 decimals."""
    return [round(float(v), 4) for v in np.asarray(values).ravel()]


def starts_as_states(starts: list[Any], obs_dim: int) -> np.ndarray | None:
    """The evaluation starts as an ``(n, obs_dim)`` array of observations, or None where they are not."""
    try:
        arr = np.array([np.asarray(s, dtype=np.float32).ravel() for s in starts], dtype=np.float32)
    except (TypeError, ValueError):
        return None
    return arr if arr.ndim == 2 and arr.shape[1] == obs_dim else None
