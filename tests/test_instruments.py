"""The instruments of docs/algorithm.md on real mazes: the adversary's exact optimum and hand-over counts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.arl.instruments import adversary_optimum, cell_graph, handover_counts
from common.envs.factory import EnvConfig, make_env

# The goal at the left end, the reset cell next to it; the corridor goes on to the right.
CORRIDOR = ["#######",
            "#GS...#",
            "#######"]


def _graph(layout):
    env = make_env(EnvConfig(id="arl/ContinuousMaze-v0", kwargs={"layout": layout, "horizon": 10}))
    return cell_graph(env)


def test_the_cell_graph_of_a_maze_and_none_for_other_tasks():
    g = _graph(CORRIDOR)
    assert g.cells == ((1, 1), (1, 2), (1, 3), (1, 4), (1, 5))
    assert g.goal == 0 and g.reset == 1 and g.path_steps == (0, 1, 2, 3, 4) and g.goal_reward == 1.0
    assert g.neighbours[0] == (1,) and sorted(g.neighbours[2]) == [1, 3]
    np.testing.assert_allclose(g.centres[4], [5.5, 1.5])
    pendulum = make_env(EnvConfig(id="Pendulum-v1", horizon=200, train_seeds=[0], eval_seeds=[1]))
    assert cell_graph(pendulum) is None


def test_the_optimum_walks_to_the_worst_cell_and_stays_there():
    g = _graph(CORRIDOR)
    values = np.array([0.0, 0.5, -1.0, -3.0, -2.0])  # V_P: worst at (1,4), three moves out
    gamma = 0.9
    opt = adversary_optimum(g, values, horizon=4, gamma=gamma)
    # moves: (1,2) -> (1,3) -> (1,4) -> stay: rewards -V_P = 1, 3, 3 (the first move is out of the reset cell)
    assert opt.value == pytest.approx(1.0 + gamma * 3.0 + gamma**2 * 3.0 + gamma**3 * 3.0)
    assert opt.end_cell == (1, 4) and opt.end_path_steps == 3
    assert opt.worst_reachable_value == -3.0 and opt.worst_reachable_cell == (1, 4)
    short = adversary_optimum(g, values, horizon=1, gamma=gamma)
    assert short.end_cell == (1, 3) and short.worst_reachable_cell == (1, 3)  # only one move away


def test_the_goal_pays_minus_r_per_step_left_so_the_optimum_avoids_it_unless_staying_is_worse():
    g = _graph(CORRIDOR)
    # V_P far above the success reward next to the goal: entering it (-1 per step left) beats staying
    values = np.array([0.0, 5.0, 5.0, 5.0, 5.0])
    opt = adversary_optimum(g, values, horizon=3, gamma=1.0)
    assert opt.value == pytest.approx(-3.0) and opt.end_cell == (1, 2)  # the last cell before the goal


def test_handover_counts_key_cells_by_row_and_column():
    g = _graph(CORRIDOR)
    assert handover_counts(g, [[2.5, 1.5], [2.9, 1.2], [5.1, 1.8], None]) == {"1,2": 2, "1,5": 1}


def test_arl_train_records_hand_overs_and_instruments_and_arl_report_draws_them(tmp_path: Path):
    from common.arl.report import compare_returns, run_figures
    from common.arl.runner import train_from_file

    out = tmp_path / "run"
    train_from_file(Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml", out=out, quiet=True,
                    overrides=["arl.adversary_action_repeat=2", "arl.adversary_epsilon=0.5"])
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    episodes = [r for r in rows if r["kind"] == "episode"]
    assert all(len(r["handover"]) == 2 for r in episodes)
    evaluations = json.loads((out / "evaluations.json").read_text())
    inst = evaluations[-1]["instruments"]
    assert len(inst["value_protagonist"]) == len(inst["value_adversary"]) == evaluations[-1]["starts"]
    assert sum(inst["handover_counts"].values()) == 8  # the 8 episodes of the last iteration
    # the optimum recorded is the one solved from the V_P recorded beside it (V_P at every free cell but the goal)
    import yaml

    cfg = yaml.safe_load((out / "config.yaml").read_text())
    graph = cell_graph(make_env(EnvConfig(**cfg["env"])))
    starts = [tuple(int(x) for x in np.floor(p["start"][::-1])) for p in evaluations[-1]["per_start"]]
    by_cell = dict(zip(starts, inst["value_protagonist"], strict=True))
    values = np.array([by_cell.get(cell, 0.0) for cell in graph.cells])
    again = adversary_optimum(graph, values, cfg["arl"]["adversary_horizon"], cfg["adversary"]["gamma"])
    assert inst["optimum_value"] == pytest.approx(again.value, abs=1e-3)
    assert inst["worst_reachable_value"] == pytest.approx(min(inst["value_protagonist"]), abs=1e-3)
    assert inst["adversary/alpha"] > 0 and inst["protagonist/alpha"] > 0
    assert run_figures(out) == ["curve.png", "instruments.png"]
    assert (out / "instruments.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    side = compare_returns([out, out], ["a", "b"], tmp_path / "side.png")
    assert Path(side).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
