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
                     tuple(layout.path_steps[cell] for cell in cells))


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


def adversary_optimum(graph: CellGraph, values: np.ndarray, horizon: int, gamma: float,
                      goal_reward: float) -> Optimum:
    """Solve the adversary's objective exactly on ``graph`` by dynamic programming.

    ``values`` is ``V_P`` at each cell's centre. A move into the goal ends the episode with the adversary's
    terminal reward for a success (``-goal_reward`` per step left, this one included), as in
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
                    q = -goal_reward * steps_left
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
