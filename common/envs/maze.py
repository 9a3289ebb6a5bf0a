"""``arl/ContinuousMaze-v0``: a point mass in a grid maze (the paper's section IV-A).

Frame
    Positions are in cells. ``x`` runs along the columns (to the right), ``y`` along the rows (down, in
    the order the layout's rows are written). Cell ``(row, col)`` is the unit square
    ``[col, col + 1) x [row, row + 1)``; its centre is ``(col + 0.5, row + 0.5)``. The observation is
    ``(x, y)`` as float32; the observation space is the box ``[0, n_cols] x [0, n_rows]``. Rendered
    images use the same orientation as the layout text (image row ``i`` is ``y = i / px``).

Dynamics
    The action is a velocity in cells per step. It is clipped to ``[-1, 1]`` per component (the action
    box) and then its *norm* is capped at 1: the agent moves at most one cell per step in any
    direction. The agent is a point that keeps a ``clearance`` (default 0.1 cell) from every wall --
    equivalently, an axis-aligned square of half-width ``clearance`` -- so every wall cell acts as the
    box ``[col - clearance, col + 1 + clearance] x [row - clearance, row + 1 + clearance]``.

    A move is the straight segment from the position to position + action. Collision is exact (a
    segment-box test against every wall cell the segment's bounding box touches, never sampling): if
    the segment enters a wall, the component of the action that causes the collision is dropped (the
    paper's rule), i.e. the agent does not move along that axis at all this step:

    * if the move along x alone would collide and the move along y alone would not, only y is kept
      (the agent slides along the wall); likewise the other way round;
    * if both single-axis moves collide, the agent stays where it is;
    * if neither alone collides but the diagonal does (heading straight at a wall's corner), the
      smaller component is dropped (x is kept on a tie).

    Every move the agent makes is therefore a straight segment checked to be free: no move, at any
    speed or direction, passes through a wall or a wall's corner. Touching a wall's clearance box is
    allowed; entering it is not (the boxes are tested 1e-9 cell smaller than the clearance, so that
    rounding in a position meant to sit exactly at the clearance never blocks a move).

Reward and episode
    Ending a step in the goal cell gives ``goal_reward`` (default +1) and terminates the episode with
    ``info["success"] = True``. Any other step costs ``step_penalty + move_penalty * |a|`` (defaults
    0.04 and 0.01, ``|a|`` the norm of the capped action, so between -0.04 and -0.05 a step: the scale
    of the paper's maze, whose SAC baseline's mean return of -3.47 at 27 % success means about -0.05 a
    failed step; smaller penalties leave SAC's entropy bonus to dominate the reward). After
    ``horizon`` steps (default 100) the episode is truncated (``truncated`` is False on a step that
    terminates). Stepping on after the end keeps working (the env keeps its own clock and reports
    truncation again), which the ARL hand-over never needs but does not break.

Starts (see :mod:`common.envs.starts`)
    ``"train"``: uniform in the reset cell; ``"eval"``: a free non-goal cell chosen uniformly, then a
    uniform position in it; ``"current"``: keep the position, restart the clock; an explicit start is a
    position ``(x, y)``, inside a free non-goal cell and not within ``clearance`` of a wall.
    "Uniform in a cell" means uniform on the cell shrunk by ``clearance`` on every side, the part of a
    cell that is free whatever its neighbours. ``eval_starts()`` is the centre of every free non-goal
    cell, row by row.

Layout
    ASCII rows: ``#`` wall, ``.`` free, ``G`` the goal (exactly one), ``S`` the reset cell (exactly one,
    unless ``reset_cell`` names it instead; then an ``S`` counts as free). The border must be wall and
    every free cell must reach the goal. At construction the env computes, per free cell, the number of
    unit axis moves along a shortest 4-connected path (``layout.path_steps``; from anywhere in the
    cell's shrunk square these moves reach the goal in exactly that many steps, and from anywhere else
    in the cell one step to its centre comes first) and a lower bound on the steps any policy needs
    (``layout.min_steps``: king moves, since a step changes the row and the column by at most one
    each). The horizon must cover ``max(path_steps) + 1``, so the goal is reachable from every state.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from common.config import ConfigError, parse
from common.envs.render import colormap
from common.envs.starts import CURRENT, EVAL, NAMED_STARTS, TRAIN, start_from_options

Cell = tuple[int, int]
"""A cell as ``(row, col)``: ``layout[row][col]``."""

WALL: Final = "#"
FREE: Final = "."
GOAL: Final = "G"
RESET: Final = "S"
_KNOWN = WALL + FREE + GOAL + RESET

# The default maze (15 x 15 cells, 97 free). The goal is in the top-left corner and the reset cell
# ``S`` four cells below it, so plain training from ``S`` only sees the left column; the top row right
# of the goal is behind the wall next to it and is the farthest part of the maze: 68 unit moves along
# the only path, and no policy needs fewer than 54 steps from there (``min_steps``). Nine dead ends.
DEFAULT_LAYOUT: Final[tuple[str, ...]] = (
    "###############",
    "#G..#.........#",
    "###.#######.#.#",
    "#.#S#.....#.#.#",
    "#.#.#.###.###.#",
    "#.#.#.#.#.#...#",
    "#.#.#.#.#.#.#.#",
    "#...#.#.#.#.#.#",
    "#.###.#.#.#.###",
    "#.#...#.#.#...#",
    "#.###.#.#.#.#.#",
    "#.....#.#.#.#.#",
    "#######.#.###.#",
    "#.............#",
    "###############",
)

# A maze of another character: four open 6 x 6 rooms joined in a chain by one-cell doors (top left ->
# top right -> bottom right -> bottom left), goal and reset cell in the top-left room. 147 free cells;
# the bottom-left room is 32 unit moves from the goal, all through the other three rooms.
ROOMS_LAYOUT: Final[tuple[str, ...]] = (
    "###############",
    "#G.....#......#",
    "#......#......#",
    "#......#......#",
    "#...S.........#",
    "#......#......#",
    "#......#......#",
    "###########.###",
    "#......#......#",
    "#......#......#",
    "#.............#",
    "#......#......#",
    "#......#......#",
    "#......#......#",
    "###############",
)

# Kept aside: never used to choose a method or a setting, only to report on (docs/results.md). A
# serpentine of two-cell-wide corridors, 133 free cells, the far end 48 unit moves from the goal.
SERPENTINE_LAYOUT: Final[tuple[str, ...]] = (
    "###############",
    "#G.S..........#",
    "#.............#",
    "##########....#",
    "#.............#",
    "#.............#",
    "#....##########",
    "#.............#",
    "#.............#",
    "##########....#",
    "#.............#",
    "#.............#",
    "#....##########",
    "#.............#",
    "###############",
)

LAYOUTS: Final[dict[str, tuple[str, ...]]] = {
    "corridor": DEFAULT_LAYOUT, "rooms": ROOMS_LAYOUT, "serpentine": SERPENTINE_LAYOUT}
"""Named layouts: ``layout: rooms`` in a config picks one (``corridor`` is the default)."""

_ROUNDING: Final = 1e-9  # cells: how much of the clearance rounding may eat (see ContinuousMaze)
_STEPS4: Final = ((0, 1), (1, 0), (0, -1), (-1, 0))
_STEPS8: Final = tuple((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc)

# Colours (RGB) of rendered cells, after the paper's Fig. 4: free cells light yellow, the reset cell
# purple, the goal green.
_WALL_RGB: Final = (40, 40, 48)
_FREE_RGB: Final = (255, 246, 200)
_RESET_RGB: Final = (150, 90, 200)
_GOAL_RGB: Final = (50, 170, 70)
_AGENT_RGB: Final = (215, 35, 35)
_NO_VALUE_RGB: Final = (200, 200, 200)


@dataclass
class MazeConfig:
    """Keyword arguments of :class:`ContinuousMaze` (see the module docstring for their meaning).

    ``layout``: rows of the maze, as a list of strings or one multi-line string (lines are stripped), or
    the name of one of :data:`LAYOUTS` (``corridor``, the default; ``rooms``; ``serpentine``).
    ``reset_cell``: ``[row, col]`` of the reset cell, instead of (or overriding) the ``S`` in the layout.
    ``goal_reward``: reward of the step that reaches the goal.
    ``step_penalty``, ``move_penalty``: a non-goal step gives ``-(step_penalty + move_penalty * |a|)``.
    ``horizon``: steps of an episode (``H_P``) before truncation.
    ``clearance``: distance the agent keeps from walls, in cells, in (0, 0.5).
    ``render_cell_px``: pixels per cell in rendered images.
    """

    layout: list[str] | str = field(default_factory=lambda: list(DEFAULT_LAYOUT))
    reset_cell: tuple[int, int] | None = None
    goal_reward: float = 1.0
    step_penalty: float = 0.04
    move_penalty: float = 0.01
    horizon: int = 100
    clearance: float = 0.1
    render_cell_px: int = 16

    def validate(self) -> list[str]:
        errors = []
        for name in ("goal_reward", "step_penalty", "move_penalty"):
            value = getattr(self, name)
            if not math.isfinite(value):
                errors.append(f"{name}: must be a finite number, got {value!r}")
            elif name != "goal_reward" and value < 0:
                errors.append(f"{name}: is the size of a penalty and must be >= 0, got {value!r}")
        if not 0.0 < self.clearance < 0.5:
            errors.append(f"clearance: must be in (0, 0.5) cell, got {self.clearance!r}")
        if not 1 <= self.render_cell_px <= 256:
            errors.append(f"render_cell_px: must be in [1, 256], got {self.render_cell_px!r}")
        if self.horizon < 1:
            errors.append(f"horizon: must be at least 1, got {self.horizon!r}")
        layout, layout_errors = _analyse(self.layout, self.reset_cell)
        errors.extend(layout_errors)
        if layout is not None and self.horizon >= 1:
            far = layout.farthest_cell
            need = layout.path_steps[far] + 1
            if need > self.horizon:
                errors.append(
                    f"horizon: {self.horizon} steps do not reach the goal from every state of this layout: "
                    f"cell {far} is {layout.path_steps[far]} cell moves from it, plus one step to the "
                    f"cell's centre, so the horizon must be at least {need}"
                )
        return errors


@dataclass(frozen=True)
class MazeLayout:
    """A checked maze layout and the step distances of its cells to the goal."""

    rows: tuple[str, ...]
    wall: tuple[tuple[bool, ...], ...]
    goal: Cell
    reset: Cell
    free_cells: tuple[Cell, ...]
    """Every free cell (the goal and the reset cell included), row by row."""
    path_steps: dict[Cell, int]
    """Unit axis moves along a shortest 4-connected path from the cell to the goal."""
    min_steps: dict[Cell, int]
    """A lower bound on the steps any policy needs from the cell: king moves to the goal."""

    @property
    def n_rows(self) -> int:
        return len(self.rows)

    @property
    def n_cols(self) -> int:
        return len(self.rows[0])

    @property
    def start_cells(self) -> tuple[Cell, ...]:
        """The free cells an episode may start in (all but the goal), row by row."""
        return tuple(cell for cell in self.free_cells if cell != self.goal)

    @property
    def farthest_cell(self) -> Cell:
        """The first (row-major) of the cells with the most ``path_steps``."""
        return max(self.free_cells, key=lambda cell: self.path_steps[cell])

    @classmethod
    def build(cls, layout: Sequence[str] | str, reset_cell: Cell | None = None) -> MazeLayout:
        """Check ``layout`` (and ``reset_cell``) or raise :class:`ConfigError` listing every problem."""
        out, errors = _analyse(layout, reset_cell)
        if errors or out is None:
            raise ConfigError(errors or ["layout: invalid"], "maze layout")
        return out


def _analyse(layout: Sequence[str] | str, reset_cell: Sequence[int] | None) -> tuple[MazeLayout | None, list[str]]:
    """The layout and no errors, or None and every problem found (each line naming its key)."""
    if isinstance(layout, str) and layout.strip() in LAYOUTS:
        rows = list(LAYOUTS[layout.strip()])
    elif isinstance(layout, str):
        rows = [line.strip() for line in layout.strip().splitlines()]
    else:
        rows = list(layout)
    if not rows or not all(isinstance(row, str) for row in rows):
        return None, ["layout: expected a non-empty list of strings (rows of the maze)"]
    if len(rows) < 3 or len(rows[0]) < 3:
        return None, [f"layout: a maze needs at least 3 x 3 cells (a wall border around it), got "
                      f"{len(rows)} rows of {len(rows[0])}"]
    errors: list[str] = []
    width = len(rows[0])
    for r, row in enumerate(rows):
        if len(row) != width:
            errors.append(f"layout: row {r} has {len(row)} cells, row 0 has {width}: rows must be equally long")
    if errors:
        return None, errors
    for r, row in enumerate(rows):
        for c, ch in enumerate(row):
            if ch not in _KNOWN:
                errors.append(f"layout: row {r}, column {c}: unknown character {ch!r} "
                              f"(use '#' wall, '.' free, 'G' goal, 'S' reset cell)")
    if errors:
        return None, errors
    height = len(rows)
    border = [(r, c) for r in range(height) for c in range(width)
              if (r in (0, height - 1) or c in (0, width - 1)) and rows[r][c] != WALL]
    if border:
        shown = ", ".join(str(cell) for cell in border[:5]) + (" ..." if len(border) > 5 else "")
        errors.append(f"layout: the border must be wall '#', but {len(border)} border cells are not: {shown}")
    goals = [(r, c) for r in range(height) for c in range(width) if rows[r][c] == GOAL]
    if len(goals) != 1:
        errors.append(f"layout: needs exactly one goal cell 'G', found {len(goals)}"
                      + (f" at {', '.join(map(str, goals))}" if goals else ""))
    marked = [(r, c) for r in range(height) for c in range(width) if rows[r][c] == RESET]
    reset: Cell | None = None
    if reset_cell is not None:
        rr, rc = int(reset_cell[0]), int(reset_cell[1])
        if not (0 <= rr < height and 0 <= rc < width):
            errors.append(f"reset_cell: {(rr, rc)} is outside the {height} x {width} layout")
        elif rows[rr][rc] == WALL:
            errors.append(f"reset_cell: {(rr, rc)} is a wall")
        elif rows[rr][rc] == GOAL:
            errors.append(f"reset_cell: {(rr, rc)} is the goal cell")
        else:
            reset = (rr, rc)
    elif len(marked) != 1:
        errors.append(f"layout: needs exactly one reset cell 'S' (or the reset_cell key), found {len(marked)}"
                      + (f" at {', '.join(map(str, marked))}" if marked else ""))
    else:
        reset = marked[0]
    if errors or reset is None:
        return None, errors
    wall = tuple(tuple(ch == WALL for ch in row) for row in rows)
    goal = goals[0]
    free = tuple((r, c) for r in range(height) for c in range(width) if not wall[r][c])
    path_steps = _bfs(wall, goal, _STEPS4)
    unreached = [cell for cell in free if cell not in path_steps]
    if unreached:
        shown = ", ".join(str(cell) for cell in unreached[:8]) + (" ..." if len(unreached) > 8 else "")
        return None, [f"layout: {len(unreached)} free cells have no path to the goal {goal}: {shown}"]
    return MazeLayout(
        rows=tuple(rows), wall=wall, goal=goal, reset=reset, free_cells=free,
        path_steps=path_steps, min_steps=_bfs(wall, goal, _STEPS8),
    ), []


def _bfs(wall: tuple[tuple[bool, ...], ...], goal: Cell, moves: Iterable[Cell]) -> dict[Cell, int]:
    """Steps from every free cell reachable from ``goal`` by ``moves`` (the border is wall)."""
    moves = tuple(moves)
    dist = {goal: 0}
    queue = deque([goal])
    while queue:
        r, c = queue.popleft()
        for dr, dc in moves:
            nxt = (r + dr, c + dc)
            if not wall[nxt[0]][nxt[1]] and nxt not in dist:
                dist[nxt] = dist[(r, c)] + 1
                queue.append(nxt)
    return dist


class ContinuousMaze(gym.Env[np.ndarray, np.ndarray]):
    """A point mass in a grid maze; see the module docstring for the frame, dynamics and reward.

    ``ContinuousMaze(render_mode=None, **kwargs)``: the kwargs are the keys of :class:`MazeConfig`;
    an unknown key or a bad value raises :class:`common.config.ConfigError` naming it.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012
    observation_space: spaces.Box
    action_space: spaces.Box

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        self.config = parse(MazeConfig, kwargs, source="ContinuousMaze kwargs")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError([f"render_mode: must be one of {self.metadata['render_modes']} or None, "
                               f"got {render_mode!r}"], "ContinuousMaze kwargs")
        self.render_mode = render_mode
        self.layout = MazeLayout.build(self.config.layout, self.config.reset_cell)
        self.horizon = int(self.config.horizon)
        n_rows, n_cols = self.layout.n_rows, self.layout.n_cols
        self.observation_space = spaces.Box(
            low=np.zeros(2, dtype=np.float32),
            high=np.array([n_cols, n_rows], dtype=np.float32),
            dtype=np.float32,
        )
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(2,), dtype=np.float32)
        # Hot-path constants as plain Python values (scalar float math is faster than numpy here).
        # Collisions use the clearance less a hair, so that a position meant to sit exactly at the
        # clearance (e.g. a start at a cell's shrunk square, then unit moves) is never blocked by the
        # rounding of its coordinates.
        self._m = float(self.config.clearance) - _ROUNDING
        self._wall = self.layout.wall
        self._last_row = n_rows - 1
        self._last_col = n_cols - 1
        self._goal_row, self._goal_col = self.layout.goal
        self._goal_reward = float(self.config.goal_reward)
        self._step_penalty = float(self.config.step_penalty)
        self._move_penalty = float(self.config.move_penalty)
        self._start_cells = self.layout.start_cells
        self._x = 0.0
        self._y = 0.0
        self._t = 0
        self._placed = False
        self._background: np.ndarray | None = None

    # ---- the start API (common/envs/starts.py) ------------------------------------------------------

    def eval_starts(self) -> list[tuple[float, float]]:
        """The centre ``(x, y)`` of every free non-goal cell, row by row."""
        return [self.cell_centre(cell) for cell in self._start_cells]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        start = start_from_options(options)
        if isinstance(start, str):
            if start == TRAIN:
                self._x, self._y = self._sample_in(self.layout.reset)
            elif start == EVAL:
                cell = self._start_cells[int(self.np_random.integers(len(self._start_cells)))]
                self._x, self._y = self._sample_in(cell)
            elif start == CURRENT:
                if not self._placed:
                    raise RuntimeError("reset(options={'start': 'current'}) before any other reset")
            else:
                raise ValueError(f"unknown start {start!r}: expected one of {NAMED_STARTS} or a position (x, y)")
        else:
            self._x, self._y = self.check_start(start)
        self._placed = True
        self._t = 0
        return np.array((self._x, self._y), dtype=np.float32), {}

    def check_start(self, start: Any) -> tuple[float, float]:
        """``start`` as a position ``(x, y)`` the agent may start at, or ValueError saying why not."""
        try:
            arr = np.asarray(start, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"unknown start {start!r}: expected one of {NAMED_STARTS} or a position (x, y)") from exc
        if arr.shape != (2,):
            raise ValueError(f"unknown start {start!r}: expected one of {NAMED_STARTS} or a position (x, y)")
        x, y = float(arr[0]), float(arr[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"start position {(x, y)} is not finite")
        row, col = math.floor(y), math.floor(x)
        if not (0 <= row <= self._last_row and 0 <= col <= self._last_col):
            raise ValueError(f"start position {(x, y)} is outside the maze")
        if self._wall[row][col]:
            raise ValueError(f"start position {(x, y)} is inside the wall cell {(row, col)}")
        if (row, col) == self.layout.goal:
            raise ValueError(f"start position {(x, y)} is inside the goal cell {(row, col)}")
        if self._in_clearance(x, y):
            raise ValueError(f"start position {(x, y)} is within the clearance ({self.config.clearance}) of a wall")
        return x, y

    # ---- dynamics -------------------------------------------------------------------------------------

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        values = action.tolist() if type(action) is np.ndarray else action
        try:
            ax, ay = values
            ax = float(ax)
            ay = float(ay)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be 2 numbers (vx, vy), got {action!r}") from exc
        # Clip to the action box, then cap the norm: at most one cell per step in any direction.
        ax = -1.0 if ax < -1.0 else (1.0 if ax > 1.0 else ax)
        ay = -1.0 if ay < -1.0 else (1.0 if ay > 1.0 else ay)
        norm2 = ax * ax + ay * ay
        if not norm2 <= 2.0:  # only NaN gets here: the clips pass it through
            raise ValueError(f"action must be finite, got {action!r}")
        if norm2 > 1.0:
            scale = 1.0 / math.sqrt(norm2)
            ax *= scale
            ay *= scale
            norm = 1.0
        else:
            norm = math.sqrt(norm2)
        if not self._placed:
            raise RuntimeError("step() before reset()")
        x, y = self._x, self._y
        nx, ny = x + ax, y + ay
        if ay == 0.0:
            if ax != 0.0 and self._blocked_x(x, y, nx):
                nx = x
        elif ax == 0.0:
            if self._blocked_y(x, y, ny):
                ny = y
        elif self._blocked(x, y, nx, ny):
            # Drop the component that causes the collision (each remaining move is itself checked).
            block_x = self._blocked_x(x, y, nx)
            block_y = self._blocked_y(x, y, ny)
            if block_x and block_y:
                nx, ny = x, y
            elif block_x:
                nx = x
            elif block_y or abs(ax) >= abs(ay):  # (or heading at a corner: keep the larger component)
                ny = y
            else:
                nx = x
        self._x, self._y = nx, ny
        self._t += 1
        # Positions are positive, so int() is floor().
        success = int(ny) == self._goal_row and int(nx) == self._goal_col
        if success:
            reward = self._goal_reward
            truncated = False
        else:
            reward = -(self._step_penalty + self._move_penalty * norm)
            truncated = self._t >= self.horizon
        return np.array((nx, ny), dtype=np.float32), reward, success, truncated, {"success": success}

    def _blocked(self, x: float, y: float, nx: float, ny: float) -> bool:
        """Whether the segment (x, y) -> (nx, ny) enters the clearance box of a wall cell.

        Liang-Barsky clipping of the segment against each wall box near it (open boxes: touching is
        free), plus a direct test of the end point so that rounding can never leave the agent inside.
        """
        m = self._m
        dx = nx - x
        dy = ny - y
        if dx >= 0.0:
            c0, c1 = int(x - m), int(nx + m)
        else:
            c0, c1 = int(nx - m), int(x + m)
        if dy >= 0.0:
            r0, r1 = int(y - m), int(ny + m)
        else:
            r0, r1 = int(ny - m), int(y + m)
        if c1 > self._last_col:
            c1 = self._last_col
        if r1 > self._last_row:
            r1 = self._last_row
        wall = self._wall
        for r in range(r0, r1 + 1):
            row = wall[r]
            y0 = r - m
            y1 = r + 1.0 + m
            for c in range(c0, c1 + 1):
                if not row[c]:
                    continue
                x0 = c - m
                x1 = c + 1.0 + m
                if x0 < nx < x1 and y0 < ny < y1:
                    return True
                if dx > 0.0:
                    lo, hi = (x0 - x) / dx, (x1 - x) / dx
                elif dx < 0.0:
                    lo, hi = (x1 - x) / dx, (x0 - x) / dx
                elif x0 < x < x1:
                    lo, hi = 0.0, 1.0
                else:
                    continue
                if dy > 0.0:
                    ty0, ty1 = (y0 - y) / dy, (y1 - y) / dy
                elif dy < 0.0:
                    ty0, ty1 = (y1 - y) / dy, (y0 - y) / dy
                elif y0 < y < y1:
                    ty0, ty1 = 0.0, 1.0
                else:
                    continue
                if ty0 > lo:
                    lo = ty0
                if ty1 < hi:
                    hi = ty1
                if lo < 0.0:
                    lo = 0.0
                if hi > 1.0:
                    hi = 1.0
                if lo < hi:
                    return True
        return False

    def _blocked_x(self, x: float, y: float, nx: float) -> bool:
        """Whether the move along x alone, (x, y) -> (nx, y), enters a wall's clearance box."""
        m = self._m
        lo, hi = (x, nx) if nx >= x else (nx, x)
        c0, c1 = int(lo - m), min(int(hi + m), self._last_col)
        wall = self._wall
        for r in range(int(y - m), min(int(y + m), self._last_row) + 1):
            if not r - m < y < r + 1.0 + m:
                continue
            row = wall[r]
            for c in range(c0, c1 + 1):
                if row[c] and lo < c + 1.0 + m and hi > c - m:
                    return True
        return False

    def _blocked_y(self, x: float, y: float, ny: float) -> bool:
        """Whether the move along y alone, (x, y) -> (x, ny), enters a wall's clearance box."""
        m = self._m
        lo, hi = (y, ny) if ny >= y else (ny, y)
        c0, c1 = int(x - m), min(int(x + m), self._last_col)
        wall = self._wall
        for r in range(int(lo - m), min(int(hi + m), self._last_row) + 1):
            if not (lo < r + 1.0 + m and hi > r - m):
                continue
            row = wall[r]
            for c in range(c0, c1 + 1):
                if row[c] and c - m < x < c + 1.0 + m:
                    return True
        return False

    def _in_clearance(self, x: float, y: float) -> bool:
        """Whether (x, y) is strictly inside the clearance box of a wall cell."""
        m = self._m
        col, row = int(x), int(y)
        for r in range(max(row - 1, 0), min(row + 1, self._last_row) + 1):
            for c in range(max(col - 1, 0), min(col + 1, self._last_col) + 1):
                if self._wall[r][c] and c - m < x < c + 1 + m and r - m < y < r + 1 + m:
                    return True
        return False

    def _sample_in(self, cell: Cell) -> tuple[float, float]:
        """A uniform position in ``cell`` shrunk by the clearance on every side."""
        m = self.config.clearance
        u, v = self.np_random.uniform(m, 1.0 - m, size=2)
        return cell[1] + float(u), cell[0] + float(v)

    # ---- geometry helpers ----------------------------------------------------------------------------

    @property
    def position(self) -> tuple[float, float]:
        """The agent's position ``(x, y)`` in full precision (the observation is its float32 copy)."""
        return self._x, self._y

    @staticmethod
    def cell_of(position: Sequence[SupportsFloat] | np.ndarray) -> Cell:
        """The cell ``(row, col)`` holding ``position = (x, y)``."""
        return math.floor(float(position[1])), math.floor(float(position[0]))

    @staticmethod
    def cell_centre(cell: Cell) -> tuple[float, float]:
        """The centre ``(x, y)`` of ``cell = (row, col)``."""
        return cell[1] + 0.5, cell[0] + 0.5

    # ---- rendering -----------------------------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        """The maze, the reset cell, the goal and the agent as an RGB uint8 image (``rgb_array``)."""
        if self.render_mode is None:
            gym.logger.warn("ContinuousMaze.render() without a render_mode: make it with render_mode='rgb_array'")
            return None
        if self._background is None:
            self._background = self._upscale(self._cell_colours())
        image = self._background.copy()
        if self._placed:
            px = self.config.render_cell_px
            radius = max(1.5, 0.2 * px)
            cx, cy = self._x * px, self._y * px
            r0, r1 = max(int(cy - radius), 0), min(int(cy + radius) + 1, image.shape[0])
            c0, c1 = max(int(cx - radius), 0), min(int(cx + radius) + 1, image.shape[1])
            rows = np.arange(r0, r1)[:, None] + 0.5
            cols = np.arange(c0, c1)[None, :] + 0.5
            disc = (rows - cy) ** 2 + (cols - cx) ** 2 <= radius * radius
            image[r0:r1, c0:c1][disc] = _AGENT_RGB
        return image

    def render_values(
        self,
        values: Mapping[Cell, float] | Sequence[float] | np.ndarray,
        vmin: float | None = None,
        vmax: float | None = None,
    ) -> np.ndarray:
        """An RGB uint8 image shading each free cell by a value (e.g. the return from that start).

        ``values`` is one of: a mapping ``(row, col) -> value``; a sequence aligned with
        :meth:`eval_starts` (one value per start cell); an ``(n_rows, n_cols)`` array (wall entries are
        ignored). Cells without a (finite) value are grey, walls dark, the goal green, the reset cell
        framed in purple. ``vmin``/``vmax`` default to the smallest/largest value given.
        """
        layout = self.layout
        grid = np.full((layout.n_rows, layout.n_cols), np.nan)
        if isinstance(values, Mapping):
            for cell, value in values.items():
                r, c = int(cell[0]), int(cell[1])
                if not (0 <= r < layout.n_rows and 0 <= c < layout.n_cols) or layout.wall[r][c]:
                    raise ValueError(f"render_values: {cell} is not a free cell of the maze")
                grid[r, c] = float(value)
        else:
            arr = np.asarray(values, dtype=np.float64)
            if arr.shape == grid.shape:
                grid[:] = arr
            elif arr.shape == (len(self._start_cells),):
                for (r, c), value in zip(self._start_cells, arr, strict=True):
                    grid[r, c] = value
            else:
                raise ValueError(
                    f"render_values: expected a mapping cell -> value, {len(self._start_cells)} values (one per "
                    f"eval start) or a {grid.shape} array, got shape {arr.shape}"
                )
        free = ~np.array(layout.wall)
        known = free & np.isfinite(grid)
        if vmin is None:
            vmin = float(grid[known].min()) if known.any() else 0.0
        if vmax is None:
            vmax = float(grid[known].max()) if known.any() else 1.0
        cells = np.empty((layout.n_rows, layout.n_cols, 3), dtype=np.uint8)
        cells[:] = _NO_VALUE_RGB
        cells[known] = colormap(grid[known], vmin, vmax)
        cells[~free] = _WALL_RGB
        cells[layout.goal] = _GOAL_RGB
        image = self._upscale(cells)
        px = self.config.render_cell_px
        width = max(1, px // 8)
        r, c = layout.reset
        frame = image[r * px:(r + 1) * px, c * px:(c + 1) * px]
        frame[:width] = frame[-width:] = _RESET_RGB
        frame[:, :width] = frame[:, -width:] = _RESET_RGB
        return image

    def _cell_colours(self) -> np.ndarray:
        layout = self.layout
        cells = np.empty((layout.n_rows, layout.n_cols, 3), dtype=np.uint8)
        cells[:] = _FREE_RGB
        cells[np.array(layout.wall)] = _WALL_RGB
        cells[layout.reset] = _RESET_RGB
        cells[layout.goal] = _GOAL_RGB
        return cells

    def _upscale(self, cells: np.ndarray) -> np.ndarray:
        px = self.config.render_cell_px
        return np.ascontiguousarray(cells.repeat(px, axis=0).repeat(px, axis=1))
