"""Goal-conditioned Point Maze: Gymnasium-Robotics' ``PointMaze_*`` and OGBench's ``pointmaze-*``.

:class:`MazeTask` reads the maze from the env and sets up a coverage split in the spirit of the
EDAS paper: the data's trajectories all end in the *train goal cells* (the cells nearest one
corner, by maze distance), test goals lie in the *test goal cells* (the farthest ones), where
no trajectory ends, while the data's states still cover the whole maze. :func:`maze_dataset`
collects that data with a noisy BFS-waypoint expert (:func:`maze_expert_policy`),
:func:`translation_error` / :func:`translation_validity` say with the simulator itself whether
a translated transition is physically possible, and :class:`MazeEvaluator` runs TorchRL
policies through TorchRL's ``GymWrapper`` of the env.
"""

from __future__ import annotations

import collections
import hashlib
import importlib
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import DoubleToFloat, GymWrapper, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from torchrl_edas.experiments.tasks.datasets import STEP_KEY, TRAJ_KEY, _cached
from torchrl_edas.experiments.tasks.scripted import ScriptedController
from torchrl_edas.utils import make_generator

__all__ = [
    "MazeEvaluator",
    "MazeTask",
    "maze_dataset",
    "maze_expert_policy",
    "maze_split_evaluators",
    "ogbench_task_evaluator",
    "translation_error",
    "translation_validity",
]

# Constants of the envs' own code, which they keep in no attribute: Gymnasium-Robotics'
# PointMaze rewards ``distance <= 0.45`` and clips the ball's velocity to [-5, 5] before each
# step; OGBench's point agent moves its position by 0.2 * action and zeroes its velocity.
# tests/test_maze.py checks each one against the env it comes from.
GYMNASIUM_SUCCESS_RADIUS = 0.45
GYMNASIUM_VELOCITY_LIMIT = 5.0
OGBENCH_ACTION_SCALE = 0.2
OGBENCH_DATASET_TYPES = ("navigate", "stitch", "explore")

# The order of the four moves breaks ties between equally short paths, the same way everywhere.
_MOVES = ((-1, 0), (0, -1), (1, 0), (0, 1))


def _import(module: str, package: str, env_id: str):
    # Imported here, not at the top: only the mazes need them, each only its own.
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ImportError(
            f"{env_id!r} needs {package}, which is not installed: "
            f'pip install "torchrl_edas[examples]" (or pip install {package})'
        ) from error


def _make(make_id: str, **kwargs) -> gym.Env:
    """``gym.make``, without the maze file gymnasium-robotics leaves in the temp folder.

    Its ``Maze.make_maze`` writes the maze's MJCF to a fresh ``ant_maze<time>.xml`` next to
    ``tempfile``'s files for every env and never removes it; the model is loaded by then.
    """
    env = gym.make(make_id, **kwargs)
    leftover = getattr(env.unwrapped, "tmp_xml_file_path", None)
    if leftover is not None:
        Path(leftover).unlink(missing_ok=True)
    return env


def _resolve(env_id: str) -> tuple[str, str]:
    """``(backend, id to gym.make)`` of a Point Maze env id, or a ValueError naming it."""
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a string, got {type(env_id).__name__}")
    if env_id.startswith("PointMaze_"):
        gym.register_envs(_import("gymnasium_robotics", "gymnasium-robotics", env_id))
        make_id = env_id
        backend = "gymnasium"
    elif env_id.startswith("pointmaze-"):
        _import("ogbench", "ogbench", env_id)  # which registers the pointmaze-* envs
        parts = env_id.split("-")
        # OGBench names a dataset "<env>-<dataset type>-v0" and its env "<env>-v0".
        if len(parts) == 4 and parts[2] in OGBENCH_DATASET_TYPES:
            parts = [*parts[:2], parts[3]]
        if len(parts) != 3:
            raise ValueError(
                f"{env_id!r}: expected an OGBench 'pointmaze-<maze>-v0' env or a "
                f"'pointmaze-<maze>-<{'|'.join(OGBENCH_DATASET_TYPES)}>-v0' dataset id"
            )
        if parts[1] == "teleport":
            raise ValueError(
                f"{env_id!r}: the teleport maze is not supported (its teleporters are no "
                "walls: a cell planner cannot route through them and they break translations)"
            )
        make_id = "-".join(parts)
        backend = "ogbench"
    else:
        raise ValueError(
            f"{env_id!r} is no Point Maze env: expected a Gymnasium-Robotics id "
            "'PointMaze_<maze>-v3' (e.g. 'PointMaze_UMaze-v3') or an OGBench id "
            "'pointmaze-<maze>[-navigate]-v0' (e.g. 'pointmaze-medium-navigate-v0')"
        )
    if make_id not in gym.registry:
        raise ValueError(f"{env_id!r}: no env {make_id!r} is registered with gymnasium")
    return backend, make_id


class MazeTask:
    """A Point Maze env as a goal-reaching task with a train/test split of goal cells.

    Reads from the env (``env_id``, any ``PointMaze_*`` id of Gymnasium-Robotics or OGBench's
    ``pointmaze-<maze>-v0`` and its dataset ids such as ``pointmaze-medium-navigate-v0``) its
    maze map, its cell <-> xy conversion, its goal radius (Gymnasium: 0.45, OGBench: 1.0),
    the uniform noise it adds to cell centres (Gymnasium: +-0.25 cell, OGBench: +-1 of its
    4-unit cells) and its episode length. Cells are ``(row, col)`` of the map.

    The coverage split: free cells are ordered by BFS distance from ``corner`` (ties by row,
    then column); the ``train_fraction`` nearest are the *train goal cells*, where every
    dataset trajectory ends, and the ``test_fraction`` farthest the *test goal cells*
    (disjoint from the train ones). Starts are uniform over all free cells
    (``start_region="all"``), so the data still sees every wall, or over the train cells only
    (``"train"``).

    States are the env's observation: ``[x, y, vx, vy]`` for Gymnasium, ``[x, y]`` for
    OGBench (its point agent has no velocity: each step moves it by ``0.2 * action`` and
    zeroes its velocity). Goals are ``[x, y]``. The reward is the envs' sparse one, also
    for Gymnasium's ``Dense`` ids.

    Args:
        env_id: the env (or OGBench dataset) id.

    Keyword Args:
        train_fraction, test_fraction: shares of the free cells that are train and test goal
            cells (at least one cell each), ``train_fraction + test_fraction <= 1``.
        corner: the cell the split is measured from (default: the free cell with the least
            ``row + col``, the top-left of Gymnasium's mazes).
        start_region: ``"all"`` or ``"train"``, where dataset starts are drawn.
        kp, kd: gains of the expert's PD controller (defaults: tuned per backend so the
            noise-free expert reaches every goal from every start within the episode length;
            docstring of :meth:`scripted_action`).
        align: how far (in cells) the ball may be off the centre line of its next corridor
            before the expert lets it move along that corridor.

    Attributes:
        backend, make_id: ``"gymnasium"`` or ``"ogbench"``, and the id ``gym.make`` gets.
        walls: bool ``[rows, cols]``, the map (True: wall).
        free_cells, train_cells, test_cells: long ``[k, 2]`` cells (row, col); the split's
            cells in order of their distance from ``corner``.
        cell_distance: long ``[C, C]``, BFS distances between ``free_cells``.
        cell_size, success_radius, goal_noise, max_episode_steps: the env's.
        observation_dim: 4 (Gymnasium) or 2 (OGBench).
        tasks: OGBench's evaluation tasks, long ``[5, 2 (start, goal), 2]`` cells (Gymnasium:
            None).

    Examples:
        >>> task = MazeTask("PointMaze_UMaze-v3")
        >>> task.free_cells.tolist()
        [[1, 1], [1, 2], [1, 3], [2, 3], [3, 1], [3, 2], [3, 3]]
        >>> task.train_cells.tolist(), task.test_cells.tolist()
        ([[1, 1], [1, 2]], [[3, 2], [3, 1]])
        >>> task.shortest_path((1, 1), (3, 1)).tolist()
        [[1, 1], [1, 2], [1, 3], [2, 3], [3, 3], [3, 2], [3, 1]]
        >>> task.cell_to_xy(torch.tensor([1, 1])).tolist()
        [-1.0, 1.0]
        >>> task.xy_to_cell(torch.tensor([-1.2, 0.8]))
        tensor([1, 1])
        >>> goal = torch.tensor([[0.0, 0.0]], dtype=torch.float64)
        >>> task.reward(torch.tensor([[0.3, 0.3], [0.4, 0.0]], dtype=torch.float64), goal)
        tensor([[1.],
                [1.]], dtype=torch.float64)
    """

    position_dim = 2
    action_dim = 2

    def __init__(
        self,
        env_id: str,
        *,
        train_fraction: float = 1 / 3,
        test_fraction: float = 1 / 3,
        corner: tuple[int, int] | None = None,
        start_region: str = "all",
        kp: float | None = None,
        kd: float | None = None,
        align: float = 0.3,
    ) -> None:
        self.backend, self.make_id = _resolve(env_id)
        self.env_id = env_id
        for name, value in {
            "train_fraction": train_fraction,
            "test_fraction": test_fraction,
        }.items():
            if not 0 < value < 1:
                raise ValueError(f"{name} must be in (0, 1), got {value}")
        if train_fraction + test_fraction > 1:
            raise ValueError(
                f"train_fraction + test_fraction must be <= 1, got {train_fraction} + "
                f"{test_fraction}"
            )
        if start_region not in ("all", "train"):
            raise ValueError(f"start_region must be 'all' or 'train', got {start_region!r}")
        if not 0 < align < 0.5:
            raise ValueError(f"align must be in (0, 0.5) cells, got {align}")
        env = _make(self.make_id)
        unwrapped = env.unwrapped
        self.max_episode_steps = int(env.spec.max_episode_steps)
        if self.backend == "gymnasium":
            maze = unwrapped.maze
            walls = [[cell == 1 for cell in row] for row in maze.maze_map]
            origin = maze.cell_rowcol_to_xy(np.array([0, 0]))
            step = maze.cell_rowcol_to_xy(np.array([1, 1])) - origin
            self.success_radius = GYMNASIUM_SUCCESS_RADIUS
            self.goal_noise = float(unwrapped.position_noise_range * maze.maze_size_scaling)
            self.observation_dim = 4
            self._model = unwrapped.point_env.model
            self._frame_skip = int(unwrapped.point_env.frame_skip)
            self.tasks = None
            default_kp, default_kd = 10.0, 2.0
        else:
            walls = (np.asarray(unwrapped.maze_map) == 1).tolist()
            origin = np.asarray(unwrapped.ij_to_xy((0, 0)), dtype=np.float64)
            step = np.asarray(unwrapped.ij_to_xy((1, 1)), dtype=np.float64) - origin
            # OGBench keeps these in private attributes only (maze.py: _goal_tol, _noise).
            self.success_radius = float(unwrapped._goal_tol)
            self.goal_noise = float(unwrapped._noise * unwrapped._maze_unit / 4)
            self.observation_dim = 2
            self._model = unwrapped.model
            self._frame_skip = int(unwrapped.frame_skip)
            self.tasks = torch.tensor(
                [[info["init_ij"], info["goal_ij"]] for info in unwrapped.task_infos]
            )
            # a = 1 / OGBENCH_ACTION_SCALE moves the agent onto its target in one step.
            default_kp, default_kd = 1 / OGBENCH_ACTION_SCALE, 0.0
        env.close()
        self.walls = torch.tensor(walls, dtype=torch.bool)
        self._origin = torch.as_tensor(origin, dtype=torch.float64)
        self._step = torch.as_tensor(step, dtype=torch.float64)
        self.cell_size = float(abs(self._step[0]))
        self.kp = default_kp if kp is None else float(kp)
        self.kd = default_kd if kd is None else float(kd)
        if self.kp <= 0 or self.kd < 0:
            raise ValueError(f"need kp > 0 and kd >= 0, got kp={self.kp}, kd={self.kd}")
        self.align = float(align)
        self.train_fraction, self.test_fraction = float(train_fraction), float(test_fraction)
        self.start_region = start_region

        self.free_cells = (~self.walls).nonzero()
        self._index = torch.full(self.walls.shape, -1, dtype=torch.long)
        self._index[self.free_cells[:, 0], self.free_cells[:, 1]] = torch.arange(
            len(self.free_cells)
        )
        self._centres = self.cell_to_xy(self.free_cells)
        self._plan()
        if corner is None:
            corner = tuple(self.free_cells[self.free_cells.sum(-1).argmin()].tolist())
        self.corner = (int(corner[0]), int(corner[1]))
        start = self._cell_index(torch.tensor(self.corner))
        if start < 0:
            raise ValueError(f"corner {self.corner} is not a free cell of {env_id!r}")
        distance = self.cell_distance[start]
        if (distance < 0).any():
            raise ValueError(f"{env_id!r}: some free cells cannot be reached from {self.corner}")
        # Stable sort of row-major cells: ties keep row, then column order.
        order = torch.sort(distance, stable=True).indices
        n = len(order)
        n_train = max(1, round(train_fraction * n))
        n_test = max(1, round(test_fraction * n))
        if n_train + n_test > n:
            raise ValueError(f"{env_id!r} has {n} free cells: too few for both splits")
        self.train_cells = self.free_cells[order[:n_train]]
        self.test_cells = self.free_cells[order[n - n_test :]]

    def __repr__(self) -> str:
        settings = ", ".join(f"{k}={v!r}" for k, v in self.settings().items())
        return f"MazeTask({self.env_id!r}, {settings})"

    def settings(self) -> dict:
        """The constructor's keyword arguments, resolved: what tells two tasks apart."""
        return {
            "train_fraction": self.train_fraction,
            "test_fraction": self.test_fraction,
            "corner": self.corner,
            "start_region": self.start_region,
            "kp": self.kp,
            "kd": self.kd,
            "align": self.align,
        }

    # ----- cells --------------------------------------------------------------------------

    def cell_to_xy(self, cells: torch.Tensor) -> torch.Tensor:
        """The centres ``[..., 2]`` (float64 x, y) of cells ``[..., 2]`` (row, col)."""
        cells = torch.as_tensor(cells)
        _check_last(cells, 2, "cells")
        return self._origin + cells.flip(-1).to(torch.float64) * self._step

    def xy_to_cell(self, xy: torch.Tensor) -> torch.Tensor:
        """The cells ``[..., 2]`` (row, col, long) holding positions ``[..., 2]``.

        As the envs' own ``cell_xy_to_rowcol`` / ``xy_to_ij``; cells outside the map are
        returned as they are (rows or columns < 0 or past the map).
        """
        xy = torch.as_tensor(xy)
        _check_last(xy, 2, "xy")
        colrow = torch.floor((xy.to(torch.float64) - self._origin) / self._step + 0.5)
        return colrow.flip(-1).long()

    def _cell_index(self, cells: torch.Tensor) -> torch.Tensor:
        """Index into ``free_cells`` of each cell ``[..., 2]``; -1 for walls and outside."""
        rows, cols = cells[..., 0], cells[..., 1]
        inside = (rows >= 0) & (rows < self.walls.shape[0]) & (cols >= 0)
        inside &= cols < self.walls.shape[1]
        index = self._index[
            rows.clamp(0, self.walls.shape[0] - 1), cols.clamp(0, self.walls.shape[1] - 1)
        ]
        return torch.where(inside, index, -1)

    def _free_index(self, xy: torch.Tensor) -> torch.Tensor:
        """The free cell of each position ``[..., 2]``; where the position is in a wall or
        outside the maze, the free cell whose centre is nearest."""
        index = self._cell_index(self.xy_to_cell(xy))
        if (index < 0).any():
            nearest = (xy[..., None, :].double() - self._centres).norm(dim=-1).argmin(-1)
            index = torch.where(index < 0, nearest, index)
        return index

    def is_free(self, cells: torch.Tensor) -> torch.Tensor:
        """Whether each cell ``[..., 2]`` is a free cell of the maze."""
        cells = torch.as_tensor(cells)
        _check_last(cells, 2, "cells")
        return self._cell_index(cells.long()) >= 0

    def in_free_cell(self, xy: torch.Tensor) -> torch.Tensor:
        """Whether each position ``[..., 2]`` lies in a free cell: where the ball's centre can
        be (it never crosses into a wall cell: the deepest the data presses the ball into a
        wall is about half its radius)."""
        return self.is_free(self.xy_to_cell(xy))

    def _plan(self) -> None:
        """All-pairs BFS: ``cell_distance [C, C]`` (in cells, -1 if unreachable), the next
        cell toward each goal cell and the end of the straight run that starts there."""
        cells = [tuple(cell) for cell in self.free_cells.tolist()]
        index = {cell: i for i, cell in enumerate(cells)}
        neighbours = [
            [index[(r + dr, c + dc)] for dr, dc in _MOVES if (r + dr, c + dc) in index]
            for r, c in cells
        ]
        n = len(cells)
        distance = [[-1] * n for _ in range(n)]  # distance[goal][cell]
        for goal, row in enumerate(distance):
            row[goal] = 0
            queue = collections.deque([goal])
            while queue:
                cell = queue.popleft()
                for other in neighbours[cell]:
                    if row[other] < 0:
                        row[other] = row[cell] + 1
                        queue.append(other)
        # next_cell[goal][cell]: the first neighbour one step nearer the goal; the cell itself
        # at the goal and where the goal is unreachable.
        next_cell = [
            [
                next(i for i in neighbours[cell] if row[i] == row[cell] - 1) if row[cell] > 0
                else cell
                for cell in range(n)
            ]
            for row in distance
        ]  # fmt: skip

        def move(a: int, b: int) -> tuple[int, int]:
            return cells[b][0] - cells[a][0], cells[b][1] - cells[a][1]

        def run_end(goal: int, cell: int) -> int:
            end = next_cell[goal][cell]
            if end == cell:
                return cell
            step = move(cell, end)
            while end != goal and move(end, next_cell[goal][end]) == step:
                end = next_cell[goal][end]
            return end

        ends = [[run_end(goal, cell) for cell in range(n)] for goal in range(n)]
        # The graph is undirected: distances are symmetric; the tables index [cell, goal].
        self.cell_distance = torch.tensor(distance)
        self._next = torch.tensor(next_cell).T.contiguous()
        self._run_end = torch.tensor(ends).T.contiguous()

    def shortest_path(self, start: tuple[int, int], goal: tuple[int, int]) -> torch.Tensor:
        """The cells ``[L, 2]`` of a shortest 4-connected path, both ends included.

        Raises ValueError if either cell is a wall, outside the maze, or unreachable.
        """
        ends = []
        for name, cell in {"start": start, "goal": goal}.items():
            cell = torch.as_tensor(cell).long()
            if cell.shape != (2,) or self._cell_index(cell) < 0:
                raise ValueError(
                    f"{name} {cell.tolist()} is not a free cell (row, col) of {self.env_id!r}"
                )
            ends.append(self._cell_index(cell).item())
        cell, target = ends
        if self.cell_distance[cell, target] < 0:
            raise ValueError(f"{self.env_id!r}: no path from {start} to {goal}")
        path = [cell]
        while cell != target:
            cell = self._next[cell, target].item()
            path.append(cell)
        return self.free_cells[path]

    # ----- goals, rewards, starts ---------------------------------------------------------

    def distance(self, achieved: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Euclidean distance ``[...]`` between achieved positions and goals ``[..., 2]``."""
        _check_last(achieved, 2, "achieved")
        _check_last(goal, 2, "goal")
        return (goal - achieved).norm(dim=-1)

    def reward(self, achieved: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The env's sparse reward ``[..., 1]``: 1 within ``success_radius`` (inclusive, as
        the envs compare), else 0, in ``achieved``'s floating dtype."""
        near = self.distance(achieved, goal) <= self.success_radius
        return near.unsqueeze(-1).to(torch.promote_types(achieved.dtype, torch.float32))

    def _cells_of(self, split: str) -> torch.Tensor:
        cells = {"train": self.train_cells, "test": self.test_cells, "all": self.free_cells}
        if split not in cells:
            raise ValueError(f"split must be 'train', 'test' or 'all', got {split!r}")
        return cells[split]

    def sample_positions(
        self, n: int, *, split: str = "all", generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """``n`` positions float64 ``[n, 2]``: a uniform cell of ``split`` (``"train"``,
        ``"test"`` or ``"all"`` free cells), its centre plus the env's uniform noise."""
        cells = self._cells_of(split)
        pick = torch.randint(len(cells), (n,), generator=generator)
        noise = torch.rand(n, 2, generator=generator, dtype=torch.float64) * 2 - 1
        return self.cell_to_xy(cells[pick]) + self.goal_noise * noise

    def sample_goals(
        self, n: int, *, split: str = "train", generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """``n`` goals ``[n, 2]`` in the ``split`` goal cells (see :meth:`sample_positions`)."""
        return self.sample_positions(n, split=split, generator=generator)

    def sample_starts(
        self, n: int, *, region: str | None = None, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """``n`` start states ``[n, observation_dim]`` at rest, positions uniform over the
        free cells of ``region`` (``"all"`` or ``"train"``; default ``start_region``)."""
        region = self.start_region if region is None else region
        if region not in ("all", "train"):
            raise ValueError(f"region must be 'all' or 'train', got {region!r}")
        position = self.sample_positions(n, split=region, generator=generator)
        return torch.cat([position, position.new_zeros(n, self.observation_dim - 2)], -1)

    def split_observation(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(position [..., 2], velocity [..., 2])`` of observations; OGBench's have no
        velocity, which is then zero."""
        _check_last(observation, self.observation_dim, "observation")
        position = observation[..., :2]
        if self.observation_dim == 2:
            return position, torch.zeros_like(position)
        return position, observation[..., 2:4]

    # ----- the expert ---------------------------------------------------------------------

    def scripted_action(
        self, position: torch.Tensor, velocity: torch.Tensor, goal: torch.Tensor
    ) -> torch.Tensor:
        """The noise-free expert's action in ``[-1, 1]``, batched over leading dims.

        BFS waypoints the D4RL way, stateless: the target is the centre of the last cell of
        the straight run of the shortest path that starts at the ball's cell (so the ball
        runs down corridors and brakes before turns), the exact goal once in the goal's
        cell. Before it moves along a new corridor, the ball first centres itself across it
        (within ``align`` cells of the centre line, or it targets its own cell's centre),
        which keeps it off the corners. A PD law ``kp * (target - position) - kd *
        velocity`` follows the target. Gymnasium's ball (4.2 kg, 100 N per unit action,
        capped at 5 m/s) gets ``kp = 10, kd = 2``: the speed it settles at, ``(kp / kd)
        * distance``, is one it can brake from at full force (24 m/s^2); OGBench's point,
        which moves by ``0.2 * action``, gets ``kp = 5``: it steps onto targets closer than
        0.2.
        """
        index = self._free_index(position)
        goal_index = self._free_index(goal)
        centres = self._centres.to(position.dtype)
        here = centres[index]
        step = torch.sign(centres[self._next[index, goal_index]] - here)
        across = ((position - here) * (1 - step.abs())).abs().amax(-1)
        aligned = (across <= self.align * self.cell_size).unsqueeze(-1)
        target = torch.where(aligned, centres[self._run_end[index, goal_index]], here)
        target = torch.where((index == goal_index).unsqueeze(-1), goal, target)
        action = self.kp * (target - position) - self.kd * velocity
        return action.clamp(-1.0, 1.0)

    def expert_action(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """:meth:`scripted_action` from observations ``[..., observation_dim]``."""
        position, velocity = self.split_observation(observation)
        _check_last(goal, 2, "goal")
        return self.scripted_action(position, velocity, goal)

    def make_env(self, **kwargs) -> gym.Env:
        """``gym.make`` of the env (``kwargs`` go to it)."""
        return _make(self.make_id, **kwargs)


def _check_last(value: torch.Tensor, size: int, name: str) -> None:
    if value.ndim == 0 or value.shape[-1] != size:
        raise ValueError(f"{name} must be [..., {size}], got {tuple(value.shape)}")


class _ObservationController(nn.Module):
    """A :class:`ScriptedController` reading observations instead of positions/velocities."""

    def __init__(self, task: MazeTask, controller: ScriptedController) -> None:
        super().__init__()
        self.task, self.controller = task, controller

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        position, velocity = self.task.split_observation(observation)
        return self.controller(position, velocity, goal.to(position.dtype))


def maze_expert_policy(
    task: MazeTask,
    *,
    noise_std: float = 0.0,
    noise_fade: float | None = None,
    generator: torch.Generator | None = None,
) -> TensorDictModule:
    """The expert (:meth:`MazeTask.scripted_action`) as a policy on the env's keys.

    Reads ``"observation"`` and ``"desired_goal"``, writes ``"action"``. With
    ``noise_std > 0``, Gaussian action noise fades linearly within ``noise_fade`` (default:
    one cell) of the goal, so noisy trajectories still end at rest on it
    (:class:`~torchrl_edas.experiments.tasks.ScriptedController`).

    Examples:
        >>> from tensordict import TensorDict
        >>> task = MazeTask("PointMaze_UMaze-v3")
        >>> td = TensorDict({"observation": torch.tensor([[-1.0, 1.0, 0.0, 0.0]]),
        ...                  "desired_goal": torch.tensor([[1.0, 1.0]])}, batch_size=[1])
        >>> maze_expert_policy(task)(td)["action"]
        tensor([[1., 0.]])
    """
    controller = ScriptedController(
        task,
        noise_std=noise_std,
        noise_fade=task.cell_size if noise_fade is None else noise_fade,
        generator=generator,
    )
    return TensorDictModule(
        _ObservationController(task, controller),
        in_keys=["observation", "desired_goal"],
        out_keys=["action"],
    )


# ----- the simulator ---------------------------------------------------------------------


class _Physics:
    """``batch`` MuJoCo states of the task's env model, stepped exactly as the env steps.

    Gymnasium's PointEnv: clip the action to [-1, 1] and the velocity to [-5, 5], set the
    controls, ``mj_step`` ``frame_skip`` times (its ``set_state`` before the step runs an
    ``mj_forward`` that changes no state, and its ``mj_rnePostConstraint`` after it only
    fills force quantities: both are left out). OGBench's PointEnv: move the position by
    ``0.2 * action`` (unclipped, as there), zero the velocity, ``mj_step`` ``frame_skip``
    times. tests/test_maze.py checks the result bit for bit against the env's own step.
    """

    def __init__(self, task: MazeTask, batch: int) -> None:
        self.task, self.model = task, task._model
        self.data = [mujoco.MjData(self.model) for _ in range(batch)]

    def set_state(self, observation: np.ndarray) -> None:
        for data, obs in zip(self.data, observation, strict=True):
            mujoco.mj_resetData(self.model, data)
            data.qpos[:] = obs[:2]
            data.qvel[:] = obs[2:4] if len(obs) == 4 else 0.0
            mujoco.mj_forward(self.model, data)

    def step(self, action: np.ndarray) -> np.ndarray:
        """Applies ``action [batch, 2]``; returns the observations ``[batch, obs_dim]``."""
        gymnasium = self.task.backend == "gymnasium"
        out = np.empty((len(self.data), self.task.observation_dim))
        for i, (data, a) in enumerate(zip(self.data, action, strict=True)):
            if gymnasium:
                data.qvel[:] = np.clip(
                    data.qvel, -GYMNASIUM_VELOCITY_LIMIT, GYMNASIUM_VELOCITY_LIMIT
                )
                data.ctrl[:] = np.clip(a, -1.0, 1.0)
            else:
                data.qpos[:] = data.qpos + OGBENCH_ACTION_SCALE * a
                data.qvel[:] = 0.0
            mujoco.mj_step(self.model, data, nstep=self.task._frame_skip)
            out[i, :2] = data.qpos
            if gymnasium:
                out[i, 2:] = data.qvel
        return out


def _rollout_step(task: MazeTask, observation: np.ndarray, action: np.ndarray) -> np.ndarray:
    """One env step from each of ``observation [N, obs_dim]`` under ``action [N, 2]``, in
    C (``mujoco.rollout``), every step from a cold solver start (``qacc_warmstart = 0``):
    the result is a function of the state and the action alone."""
    model, n = task._model, len(observation)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = mujoco.MjData(model)
    template = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, template, spec)
    state = np.tile(template, (n, 1))
    # The full-physics state holds time, qpos, qvel, ... in the order of their mjtState bits.
    size = mujoco.mj_stateSize
    t, nq = size(model, mujoco.mjtState.mjSTATE_TIME), size(model, mujoco.mjtState.mjSTATE_QPOS)
    qpos, qvel = slice(t, t + nq), slice(t + nq, t + nq + model.nv)
    if task.backend == "gymnasium":
        state[:, qpos] = observation[:, :2]
        limit = GYMNASIUM_VELOCITY_LIMIT
        state[:, qvel] = np.clip(observation[:, 2:4], -limit, limit)
        control = np.clip(action, -1.0, 1.0)
    else:
        state[:, qpos] = observation[:, :2] + OGBENCH_ACTION_SCALE * action
        state[:, qvel] = 0.0
        control = np.zeros_like(action)  # OGBench never sets its motors' controls
    control = np.repeat(control[:, None], task._frame_skip, axis=1)
    states, _ = mj_rollout.rollout(
        model, data, state, control, initial_warmstart=np.zeros((n, model.nv))
    )
    last = states[:, -1]
    if task.backend == "gymnasium":
        return np.concatenate([last[:, qpos], last[:, qvel]], -1)
    return last[:, qpos].copy()


# ----- the dataset -----------------------------------------------------------------------


def _collect(
    task: MazeTask,
    goals: torch.Tensor,
    starts: torch.Tensor,
    *,
    steps: int,
    noise_std: float,
    generator: torch.Generator,
    progress: bool,
) -> TensorDict:
    n = len(goals)
    controller = maze_expert_policy(task, noise_std=noise_std, generator=generator).module
    physics = _Physics(task, n)
    observation = starts.numpy().copy()
    physics.set_state(observation)
    observations, actions = [observation], []
    for _ in tqdm(range(steps), desc=f"collect {task.env_id}", disable=not progress):
        action = controller(torch.from_numpy(observation), goals).numpy()
        observation = physics.step(action)
        actions.append(action)
        observations.append(observation)
    obs = torch.from_numpy(np.stack(observations, 1))  # [n, steps + 1, obs_dim]
    goal = goals[:, None].expand(n, steps, 2).clone()
    now, later = obs[:, :-1], obs[:, 1:]
    done = torch.zeros(n, steps, 1, dtype=torch.bool)
    done[:, -1] = True
    data = TensorDict(
        {
            "observation": now,
            "achieved_goal": now[..., :2].clone(),
            "desired_goal": goal,
            "action": torch.from_numpy(np.stack(actions, 1)),
            "next": {
                "observation": later,
                "achieved_goal": later[..., :2].clone(),
                "desired_goal": goal.clone(),
                "reward": task.reward(later[..., :2], goal),
                "done": done,
                "terminated": torch.zeros_like(done),
                "truncated": done.clone(),
            },
            TRAJ_KEY: torch.arange(n).unsqueeze(-1).expand(n, steps).clone(),
            STEP_KEY: torch.arange(steps).expand(n, steps).unsqueeze(-1).clone(),
        },
        batch_size=[n, steps],
    )
    return data.reshape(-1)


def maze_dataset(
    env_id: str,
    num_trajectories: int = 100,
    *,
    seed: int = 0,
    steps: int | None = None,
    noise_std: float = 0.5,
    cache_dir: str | Path | None = None,
    task: MazeTask | None = None,
    progress: bool = False,
) -> TensorDictBase:
    """A Point Maze dataset in the coverage setting: every trajectory ends at rest on a goal
    in a train goal cell, starting anywhere (``task.start_region``).

    Goals from ``task.sample_goals(split="train")``, starts from ``task.sample_starts``, at
    rest; the noisy expert (:func:`maze_expert_policy` with ``noise_std``) drives each
    trajectory for ``steps`` steps, simulated as the env steps (the env's MuJoCo model, one
    state per trajectory, the env's frame skip and clipping), without the env's Python
    layers. Rewards are the env's sparse reward (:meth:`MazeTask.reward`); nothing
    terminates (Gymnasium's PointMaze is a continuing task) and each trajectory is
    truncated at its last step. float64 throughout.

    Args:
        env_id: the env id (see :class:`MazeTask`).
        num_trajectories: how many trajectories.

    Keyword Args:
        seed: seeds goals, starts and noise; the same seed gives the same data.
        steps: transitions per trajectory (default: the env's episode length).
        noise_std: the expert's action noise far from the goal.
        cache_dir: if given, the data is saved there (memmap with a manifest) on the first
            call and loaded from there on the next ones.
        task: a configured :class:`MazeTask` of ``env_id`` (default ``MazeTask(env_id)``).
        progress: show a progress bar.

    Returns:
        A TensorDict of batch ``[num_trajectories * steps]`` with ``"observation"``
        ``[obs_dim]``, ``"achieved_goal"`` ``[2]``, ``"desired_goal"`` ``[2]``, ``"action"``
        ``[2]``, ``("next", ...)`` of the first three, ``("next", "reward")``,
        ``("next", "done"/"terminated"/"truncated")``, ``("collector", "traj_ids")`` and
        ``"step_count"``, trajectory after trajectory.

    Examples:
        >>> data = maze_dataset("PointMaze_UMaze-v3", 2, steps=200)
        >>> data.batch_size, data["observation"].shape, data["next", "reward"].dtype
        (torch.Size([400]), torch.Size([400, 4]), torch.float64)
        >>> task = MazeTask("PointMaze_UMaze-v3")
        >>> end = data["next", "achieved_goal"].reshape(2, 200, 2)[:, -1]
        >>> (task.xy_to_cell(end)[:, None] == task.train_cells).all(-1).any(-1).tolist()
        [True, True]
    """
    task = MazeTask(env_id) if task is None else task
    if task.env_id != env_id:
        raise ValueError(f"task is for {task.env_id!r}, not for env_id={env_id!r}")
    steps = task.max_episode_steps if steps is None else steps
    if not (isinstance(num_trajectories, int) and num_trajectories > 0):
        raise ValueError(f"num_trajectories must be a positive integer, got {num_trajectories!r}")
    if not (isinstance(steps, int) and steps > 0):
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if noise_std < 0:
        raise ValueError(f"noise_std must be >= 0, got {noise_std}")
    goals = task.sample_goals(num_trajectories, split="train", generator=make_generator(seed=seed))
    starts = task.sample_starts(num_trajectories, generator=make_generator(seed=seed + 1))
    tag = hashlib.sha1(repr(task).encode()).hexdigest()[:10]
    name = f"maze-{env_id}-n{num_trajectories}-s{seed}-T{steps}-noise{noise_std}-{tag}"
    return _cached(
        name,
        cache_dir,
        lambda: _collect(
            task,
            goals,
            starts,
            steps=steps,
            noise_std=noise_std,
            generator=make_generator(seed=seed + 2),
            progress=progress,
        ),
    )


# ----- ground truth ----------------------------------------------------------------------


def _offsets(task: MazeTask, data: TensorDictBase, offsets: torch.Tensor) -> torch.Tensor:
    """``offsets`` checked against ``data`` and widened to ``[N, obs_dim]`` float64."""
    if data.batch_dims != 1:
        raise ValueError(
            f"data must have one batch dimension, got batch_size {tuple(data.batch_size)}"
        )
    _check_last(data.get("observation"), task.observation_dim, "data['observation']")
    n = data.batch_size[0]
    offsets = torch.as_tensor(offsets, dtype=torch.float64)
    if offsets.shape == (n, 2) and task.observation_dim == 4:
        offsets = torch.cat([offsets, offsets.new_zeros(n, 2)], -1)
    if offsets.shape != (n, task.observation_dim):
        raise ValueError(
            f"offsets must be [{n}, {task.observation_dim}] (or [{n}, 2], positions only) "
            f"for {n} transitions, got {tuple(offsets.shape)}"
        )
    return offsets


def translation_error(
    task: MazeTask, data: TensorDictBase, offsets: torch.Tensor, *, chunk: int = 65536
) -> torch.Tensor:
    """How far the translated transitions are from the simulator's: float64 ``[N]``.

    For each transition ``(s, a, s')`` of ``data`` (keys ``"observation"``, ``"action"``,
    ``("next", "observation")``) and offset ``u`` (``[N, obs_dim]``, or ``[N, 2]`` for
    positions only), the simulator is set to ``s + u`` (``qpos = x, y + u[:2]``, ``qvel =
    vx, vy + u[2:]``), steps once under ``a`` as the env steps (same clipping, same frame
    skip; from a cold solver start), and the result is compared with ``s' + u``: the
    largest absolute difference over the state's coordinates. ``chunk`` transitions go to
    ``mujoco.rollout`` at a time.

    Examples:
        >>> task = MazeTask("PointMaze_Open-v3")
        >>> data = maze_dataset("PointMaze_Open-v3", 1, steps=20)
        >>> error = translation_error(task, data, torch.zeros(20, 4, dtype=torch.float64))
        >>> float(error.max()) < 1e-12
        True
    """
    offsets = _offsets(task, data, offsets)
    start = (data.get("observation").to(torch.float64) + offsets).numpy()
    action = data.get("action").to(torch.float64).numpy()
    target = (data.get(("next", "observation")).to(torch.float64) + offsets).numpy()
    errors = [np.zeros(0)]
    for i in range(0, len(start), chunk):
        step = _rollout_step(task, start[i : i + chunk], action[i : i + chunk])
        errors.append(np.abs(step - target[i : i + chunk]).max(-1))
    return torch.from_numpy(np.concatenate(errors))


def translation_validity(
    task: MazeTask, data: TensorDictBase, offsets: torch.Tensor, *, atol: float = 1e-5
) -> torch.Tensor:
    """Whether each translated transition is one the env can make: bool ``[N]``.

    Valid when the simulator reproduces it, ``translation_error(task, data, offsets) <=
    atol`` (see :func:`translation_error`), and both translated states are ones the ball
    can be in: its centre in a free cell of the maze. The second condition is needed: the
    simulator alone lets a ball whose centre sits deep inside a wall block move freely (the
    nearest face of the block is then its bottom, at the height of the ball's centre, and
    the contact pushes along z only), and a ball outside the maze is in free space.

    Why ``atol = 1e-5``: the errors fall in two groups, far apart. Translations that keep
    the ball in free space reproduce the data to rounding (~1e-15); so do untranslated
    transitions, but for those in wall contact, where the env's solver starts from the
    previous step's accelerations and the check from zero, which moves them by up to
    ~4e-6 (measured on Medium under random actions; the expert's data has no such
    transitions). A translation that changes a contact (a ball pushed into a wall, or one
    pulled off it) changes the step by 1e-4 to several units (most by > 1e-2), and a
    velocity offset ``du`` by about ``dt * du`` (1e-3 for 0.1 m/s on Gymnasium's 0.01 s
    step): damping and the position update both see it. ``1e-5`` sits in the gap.

    Examples:
        >>> task = MazeTask("PointMaze_Open-v3")
        >>> data = maze_dataset("PointMaze_Open-v3", 1, steps=20)
        >>> velocity = torch.tensor([0.0, 0.0, 0.1, 0.0], dtype=torch.float64).expand(20, 4)
        >>> bool(translation_validity(task, data, torch.zeros(20, 4)).all())
        True
        >>> bool(translation_validity(task, data, velocity).any())
        False
    """
    if atol <= 0:
        raise ValueError(f"atol must be > 0, got {atol}")
    offsets = _offsets(task, data, offsets)
    admissible = [
        task.in_free_cell(data.get(key).to(torch.float64)[:, :2] + offsets[:, :2])
        for key in ("observation", ("next", "observation"))
    ]
    return (translation_error(task, data, offsets) <= atol) & admissible[0] & admissible[1]


# ----- evaluation ------------------------------------------------------------------------


class _FixedReset(gym.Wrapper):
    """Resets its env to a set ``start`` state and ``goal``; OGBench's observation becomes
    Gymnasium's dict (``observation``, ``achieved_goal``, ``desired_goal``)."""

    def __init__(self, env: gym.Env, task: MazeTask) -> None:
        super().__init__(env)
        self.task = task
        self.start = np.zeros(task.observation_dim)
        self.goal = np.zeros(2)
        box = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.observation_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Box(
                    -np.inf, np.inf, shape=(task.observation_dim,), dtype=np.float64
                ),
                "achieved_goal": box,
                "desired_goal": box,
            }
        )

    def _dict(self, observation: np.ndarray) -> dict:
        observation = np.asarray(observation, dtype=np.float64)
        return {
            "observation": observation.copy(),
            "achieved_goal": observation[:2].copy(),
            "desired_goal": self.goal.copy(),
        }

    def reset(self, *, seed=None, options=None):
        unwrapped = self.env.unwrapped
        if self.task.backend == "gymnasium":
            _, info = self.env.reset(seed=seed)
            unwrapped.goal = self.goal.copy()
            unwrapped.update_target_site_pos()
            unwrapped.point_env.set_state(self.start[:2].copy(), self.start[2:].copy())
        else:
            # OGBench draws its reset noise from numpy's global generator: it is put back.
            state = np.random.get_state()  # noqa: NPY002
            try:
                _, info = self.env.reset(seed=seed)
            finally:
                np.random.set_state(state)  # noqa: NPY002
            unwrapped.set_goal(goal_xy=self.goal.copy())
            unwrapped.set_xy(self.start[:2].copy())
        return self._dict(self.start), info

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        if self.task.backend == "ogbench":
            observation = self._dict(observation)
        else:
            observation = self._dict(observation["observation"])
        return observation, reward, terminated, truncated, info


class MazeEvaluator:
    """Runs policies on fixed (start, goal) pairs through TorchRL's ``GymWrapper`` of the env.

    The episodes run ``num_envs`` at a time in a gymnasium ``SyncVectorEnv`` (autoreset
    off) wrapped by TorchRL's ``GymWrapper``, each sub-env reset to its episode's start and
    goal, ``steps`` steps long, with deterministic actions (``ExplorationType.DETERMINISTIC``)
    and no gradients. The policy reads ``"observation"`` and ``"desired_goal"`` (also
    ``"achieved_goal"``) and writes ``"action"``. Gymnasium's envs run as registered
    (continuing task: the goal stays put once reached); OGBench's with
    ``terminate_at_goal=False``, so every episode runs all its steps; the time limit is one
    past ``steps`` so that no sub-env is done, hence reset, inside a rollout.

    Metrics, per episode then averaged, as
    :class:`~torchrl_edas.experiments.evaluation.Evaluator` has them:

    - success: the goal was reached, within ``task.success_radius``, at some step
      (Gymnasium's ``info["success"]`` at any step; OGBench's success, which ends its
      episodes there);
    - normalized return: ``min(1, R / R_ref)``, ``R`` the sum of :meth:`MazeTask.reward`
      over the episode and ``R_ref`` that of the noise-free expert from the same start to
      the same goal (computed once, here; a goal the expert never reaches is an error).

    Args:
        task: the :class:`MazeTask`.
        goals: ``[B, 2]`` goals.
        starts: ``[B, obs_dim]`` start states (default: ``task.sample_starts(B,
            region="all")``, seeded by ``seed``).

    Keyword Args:
        steps: episode length (default: the env's).
        seed: seeds the default starts.
        num_envs: sub-envs run side by side (default ``min(B, 25)``); each costs a MuJoCo
            model compilation (~0.1 s) once.
        dtype: observation dtype the policy sees (float32 for most networks).

    Examples:
        >>> task = MazeTask("PointMaze_Open-v3")
        >>> goals = task.sample_goals(2, split="test", generator=torch.Generator().manual_seed(0))
        >>> evaluator = MazeEvaluator(task, goals, steps=100)
        >>> result = evaluator(maze_expert_policy(task))
        >>> result["success_rate"], result["normalized_return"]
        (1.0, 1.0)
    """

    def __init__(
        self,
        task: MazeTask,
        goals: torch.Tensor,
        starts: torch.Tensor | None = None,
        *,
        steps: int | None = None,
        seed: int = 0,
        num_envs: int | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        goals = torch.as_tensor(goals, dtype=torch.float64)
        if goals.ndim != 2 or goals.shape[-1] != 2 or len(goals) == 0:
            raise ValueError(f"goals must be [B>0, 2], got {tuple(goals.shape)}")
        n = len(goals)
        if starts is None:
            starts = task.sample_starts(n, region="all", generator=make_generator(seed=seed))
        starts = torch.as_tensor(starts, dtype=torch.float64)
        if starts.shape != (n, task.observation_dim):
            raise ValueError(
                f"starts must be [{n}, {task.observation_dim}] like goals ({n} of them) for "
                f"{task.env_id!r}, got {tuple(starts.shape)}"
            )
        steps = task.max_episode_steps if steps is None else steps
        if not (isinstance(steps, int) and steps > 0):
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
        num_envs = min(n, 25) if num_envs is None else num_envs
        if not (isinstance(num_envs, int) and num_envs > 0):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.task, self.goals, self.starts, self.steps = task, goals, starts, steps
        num_envs = min(num_envs, n)
        kwargs = {"max_episode_steps": steps + 1}
        if task.backend == "ogbench":
            kwargs["terminate_at_goal"] = False
        self._vector = gym.vector.SyncVectorEnv(
            [lambda: _FixedReset(task.make_env(**kwargs), task) for _ in range(num_envs)],
            autoreset_mode=gym.vector.AutoresetMode.DISABLED,
        )
        self.env = GymWrapper(self._vector)
        if dtype != torch.float64:
            self.env = TransformedEnv(self.env, DoubleToFloat())
        self.reference_return = self._run(maze_expert_policy(task))["return"]
        unreachable = (self.reference_return <= 0).nonzero().squeeze(-1)
        if len(unreachable):
            i = unreachable[0].item()
            raise ValueError(
                f"the expert never reaches the goal of episodes {unreachable.tolist()} (e.g. "
                f"episode {i}: start {starts[i].tolist()}, goal {goals[i].tolist()}) within "
                f"{steps} steps"
            )

    def _run(self, policy) -> dict[str, torch.Tensor]:
        n, width = len(self.goals), self._vector.num_envs
        returns, successes, distances = [], [], []
        for first in range(0, n, width):
            # A short last batch repeats its last episode in the spare sub-envs.
            episodes = [min(first + i, n - 1) for i in range(width)]
            for env, i in zip(self._vector.envs, episodes, strict=True):
                env.start, env.goal = self.starts[i].numpy(), self.goals[i].numpy()
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                rollout = self.env.rollout(
                    self.steps, policy, auto_reset=True, break_when_any_done=False
                )
            keep = min(width, n - first)
            reached = rollout["next", "achieved_goal"][:keep].to(torch.float64)
            goal = rollout["next", "desired_goal"][:keep].to(torch.float64)
            reward = self.task.reward(reached, goal).squeeze(-1)
            returns.append(reward.sum(-1))
            successes.append(reward.amax(-1) > 0)
            distances.append(self.task.distance(reached[:, -1], goal[:, -1]))
        return {
            "return": torch.cat(returns),
            "success": torch.cat(successes),
            "final_distance": torch.cat(distances),
        }

    def __call__(self, policy) -> dict:
        """Runs ``policy`` (a TensorDictModule, or any ``td -> td`` writing ``"action"``).

        Returns:
            ``{"success_rate": float, "normalized_return": float, "episodes": TensorDict}``,
            ``episodes`` holding per-episode ``success``, ``return``, ``reference_return``,
            ``normalized_return`` and ``final_distance`` (batch ``[B]``).
        """
        # Imported here: evaluation imports the tasks package, which imports this module.
        from torchrl_edas.experiments.evaluation import summarize_episodes

        return summarize_episodes(self._run(policy), self.reference_return)

    def close(self) -> None:
        """Closes the sub-envs."""
        self.env.close()


def _starts_away_from(
    task: MazeTask, goals: torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """Uniform starts over the free cells, redrawn where one falls in its goal's cell."""
    starts = task.sample_starts(len(goals), region="all", generator=generator)
    same = (task.xy_to_cell(starts[:, :2]) == task.xy_to_cell(goals)).all(-1)
    while same.any():
        starts[same] = task.sample_starts(int(same.sum()), region="all", generator=generator)
        same = (task.xy_to_cell(starts[:, :2]) == task.xy_to_cell(goals)).all(-1)
    return starts


def maze_split_evaluators(
    task: MazeTask,
    *,
    episodes: int,
    steps: int | None = None,
    seed: int = 0,
    num_envs: int | None = None,
) -> dict[str, MazeEvaluator]:
    """``{"train": MazeEvaluator, "test": MazeEvaluator}``: ``episodes`` seeded goals each.

    Train goals are drawn in the train goal cells, test goals in the test goal cells, both
    as the env draws them (a cell's centre plus its uniform noise); starts are uniform over
    all free cells, redrawn where one falls in its own goal's cell.

    Examples:
        >>> task = MazeTask("PointMaze_UMaze-v3")
        >>> evaluators = maze_split_evaluators(task, episodes=2, steps=150)
        >>> {split: e.reference_return.gt(0).all().item() for split, e in evaluators.items()}
        {'train': True, 'test': True}
    """
    out = {}
    for i, split in enumerate(("train", "test")):
        generator = make_generator(seed=seed + i)
        goals = task.sample_goals(episodes, split=split, generator=generator)
        starts = _starts_away_from(task, goals, generator)
        out[split] = MazeEvaluator(task, goals, starts, steps=steps, num_envs=num_envs)
    return out


def ogbench_task_evaluator(
    task: MazeTask,
    *,
    episodes_per_task: int = 1,
    steps: int | None = None,
    seed: int = 0,
    num_envs: int | None = None,
) -> MazeEvaluator:
    """A :class:`MazeEvaluator` of OGBench's evaluation tasks (5 per maze), in task order.

    Episode ``k * episodes_per_task + j`` is the ``j``-th of task ``k + 1``: OGBench's start
    and goal cells (``task.tasks``), each cell centre plus OGBench's uniform noise (+-1 in
    its 4-unit cells), seeded here instead of by numpy's global generator. Success as
    OGBench counts it: within its goal radius (1.0) at some step, in 1000 steps by default.

    Examples:
        >>> task = MazeTask("pointmaze-medium-navigate-v0")
        >>> evaluator = ogbench_task_evaluator(task, steps=400)
        >>> evaluator(maze_expert_policy(task))["success_rate"]
        1.0
    """
    if task.backend != "ogbench":
        raise ValueError(f"{task.env_id!r} is no OGBench env: it has no evaluation tasks")
    generator = make_generator(seed=seed)
    cells = task.tasks.repeat_interleave(episodes_per_task, dim=0)  # [B, 2 (start, goal), 2]

    def noisy(cell: torch.Tensor) -> torch.Tensor:
        noise = torch.rand(cell.shape, generator=generator, dtype=torch.float64) * 2 - 1
        return task.cell_to_xy(cell) + task.goal_noise * noise

    starts, goals = noisy(cells[:, 0]), noisy(cells[:, 1])
    return MazeEvaluator(task, goals, starts, steps=steps, num_envs=num_envs)
