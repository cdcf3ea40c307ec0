"""A Point Maze as a goal-reaching task (:class:`MazeTask`), and its expert as a policy.

:class:`MazeTask` reads the maze from the env and sets up a coverage split in the spirit of
the EDAS paper: the data's trajectories all end in the *train goal cells* (the cells nearest
one corner, by maze distance), test goals lie in the *test goal cells* (the farthest ones),
where no trajectory ends, while the data's states still cover the whole maze. Its expert
follows the planner's BFS waypoints (:mod:`.planner`); :func:`maze_expert_policy` wraps it as
a TorchRL policy on the env's keys.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_edas.experiments.tasks.maze.envs import (
    GYMNASIUM_SUCCESS_RADIUS,
    OGBENCH_ACTION_SCALE,
    gym_make,
    resolve_env_id,
)
from torchrl_edas.experiments.tasks.maze.planner import plan_paths
from torchrl_edas.experiments.tasks.scripted import ScriptedController

__all__ = ["MazeTask", "check_last_dim", "maze_expert_policy"]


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
        self.backend, self.make_id = resolve_env_id(env_id)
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
        env = gym_make(self.make_id)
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
        plan = plan_paths(self.free_cells)
        self.cell_distance, self._next, self._run_end = plan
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
        # A test goal next to a train goal cell is reached by the train trajectories' last
        # steps (the goals' noise alone nearly spans a cell): no coverage split is left.
        gap = self.cell_distance[order[:n_train]][:, order[n - n_test :]].min().item()
        if gap < 2:
            raise ValueError(
                f"{env_id!r}: its {n} free cells leave the train and test goal cells "
                f"neighbours ({n_train} train, {n_test} test, {gap} cell apart): too small "
                "for distinct train and test goals; a maze needs test goal cells at least 2 "
                "cells from the train ones"
            )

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
        check_last_dim(cells, 2, "cells")
        return self._origin + cells.flip(-1).to(torch.float64) * self._step

    def xy_to_cell(self, xy: torch.Tensor) -> torch.Tensor:
        """The cells ``[..., 2]`` (row, col, long) holding positions ``[..., 2]``.

        As the envs' own ``cell_xy_to_rowcol`` / ``xy_to_ij``; cells outside the map are
        returned as they are (rows or columns < 0 or past the map).
        """
        xy = torch.as_tensor(xy)
        check_last_dim(xy, 2, "xy")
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
        check_last_dim(cells, 2, "cells")
        return self._cell_index(cells.long()) >= 0

    def in_free_cell(self, xy: torch.Tensor) -> torch.Tensor:
        """Whether each position ``[..., 2]`` lies in a free cell: where the ball's centre can
        be (it never crosses into a wall cell: the deepest the data presses the ball into a
        wall is about half its radius)."""
        return self.is_free(self.xy_to_cell(xy))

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
        check_last_dim(achieved, 2, "achieved")
        check_last_dim(goal, 2, "goal")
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
        check_last_dim(observation, self.observation_dim, "observation")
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
        check_last_dim(goal, 2, "goal")
        return self.scripted_action(position, velocity, goal)

    def support_grid(self, cells: float) -> dict:
        """The :class:`~torchrl_edas.ValidityCheck` arguments of a support grid over the
        positions in the maze's own units: ``support_cell``, ``cells`` maze cells wide (the
        env's cell size, Gymnasium's ``maze_size_scaling`` or OGBench's ``maze_unit``), and
        ``support_anchor``, a corner of the maze's cells, so that with ``1 / cells`` a whole
        number every wall's face is a grid line and no grid cell holds both free space and
        wall.

        Examples:
            >>> MazeTask("PointMaze_UMaze-v3").support_grid(0.25)
            {'support_cell': 0.25, 'support_anchor': [-2.5, 2.5]}
        """
        if not (isinstance(cells, (int, float)) and 0 < cells <= 1):
            raise ValueError(f"support grid width must be in (0, 1] maze cells, got {cells!r}")
        corner = self._origin - self._step / 2
        return {"support_cell": float(cells) * self.cell_size, "support_anchor": corner.tolist()}

    def make_env(self, **kwargs) -> gym.Env:
        """``gym.make`` of the env (``kwargs`` go to it)."""
        return gym_make(self.make_id, **kwargs)


def check_last_dim(value: torch.Tensor, size: int, name: str) -> None:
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
