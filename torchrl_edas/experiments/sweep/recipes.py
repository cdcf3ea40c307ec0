"""How a sweep builds each task: :class:`SweepTask`, the examples' recipes
(:data:`SWEEP_TASKS`), and the keys and variants every cell shares."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

from tensordict import TensorDictBase

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.experiments.tasks import (
    GoalTask,
    MazeTask,
    PointMassTask,
    ReacherTask,
    maze_dataset,
    maze_split_evaluators,
    noisy_point_mass_dataset,
    point_mass_dataset,
    reacher_dataset,
)

__all__ = ["STATE_KEYS", "SWEEP_TASKS", "VARIANTS", "SweepTask"]

STATE_KEYS = ["position", "velocity"]
GOAL_KEYS = {"goal": "position"}
OBS_KEYS = ["position", "velocity", "goal"]  # state and goal, as the examples' networks read
VARIANTS = ("none", "edas", "edas_learned", "edas_valid", "oracle")
# A maze's observation is [x, y, vx, vy]; its goals are positions.
_MAZE_GOALS = {"desired_goal": ("observation", [0, 1]), "achieved_goal": ("observation", [0, 1])}
# Learners whose policy imitates the data's actions toward the data's goals: relabelled goals
# would ask them to imitate moving at the goal itself (the examples' bc_relabel_ratio).
_IMITATION = ("bc", "bc_mse")
RESULT = "result.json"


@dataclasses.dataclass(frozen=True)
class SweepTask:
    """How a sweep builds one task's data, bounds and evaluation: the examples' recipe.

    Examples:
        >>> task = SWEEP_TASKS["reacher"]
        >>> [round(w, 4) for w in task.oracle.width["position"].tolist()], task.certify
        ([6.2832, 0.0], True)
    """

    task: Callable[[], GoalTask]
    """The goal task (reward, goals, evaluation episodes)."""
    dataset: Callable[..., TensorDictBase]
    """``dataset(num_trajectories, seed=...)``: the offline data (and the held-out data that
    certifies the bounds, seed ``1000 + seed``)."""
    eval_steps: int | None
    """Steps per evaluation episode (the example's; None: the env's episode length)."""
    objective: str = "equivariance"
    """The bound objective (BoundLearner's)."""
    scale_key: str | None = None
    """Fit a model of the noise too (noisy data: the relative objective's model)."""
    tolerance: str = "shared"
    """BoundLearner's tolerance."""
    certify: bool = True
    """Translate by the certified bounds (``certify_bounds`` on held-out data); False: the
    learned ones (noisy Point Mass, whose example does not certify)."""
    periods: dict | None = None
    """Periods of wrapping state dimensions (angles), for the certification."""
    oracle: TranslationBounds | None = None
    """The known symmetry, where there is one (variant ``oracle``)."""
    test_starts: str = "uniform"
    """split_evaluators' test starts."""
    distance_bins: tuple[float, ...] = ()
    """evaluate_splits' distance bins."""
    state_keys: tuple[str, ...] = tuple(STATE_KEYS)
    """The translated state entries (the bounds' keys)."""
    obs_keys: tuple[str, ...] = tuple(OBS_KEYS)
    """What the networks read: the state and the goal."""
    goal_keys: Mapping[str, Any] = dataclasses.field(default_factory=lambda: dict(GOAL_KEYS))
    """``{goal_key: state_key}`` (or ``(state_key, dims)``): goals translated with their state."""
    achieved_key: str = "position"
    """The entry hindsight relabelling reads the reached goal from."""
    goal_key: str = "goal"
    """The goal entry relabelling rewrites."""
    evaluators: Callable[..., dict] | None = None
    """``evaluators(task, episodes=, steps=, seed=)``: ``{split: evaluator}`` of the task
    (a maze's :func:`maze_split_evaluators`); None: ``split_evaluators`` with
    ``test_starts``."""
    support_dims: tuple[int, ...] | None = None
    """Flat state features whose visited region the validity check holds translations in
    (a maze's positions); tasks with them also run the variant ``edas_valid``: the box of
    Eq. 2's bounds on these dimensions and the certified ones elsewhere, each translation
    judged by the check (the maze example's)."""
    support_width: float = 0.15
    """The check's support grid, in standard deviations (the maze example's)."""
    redraws: int = 6
    """Fresh offsets for a translation the check rejects (the maze example's)."""


def _box(position: list[tuple[float, float]]) -> TranslationBounds:
    """Offsets of the positions within ``position`` (per dimension), none of the velocities."""
    low, high = zip(*position)
    zero = [0.0] * len(position)
    return TranslationBounds({"position": (list(low), list(high)), "velocity": (zero, zero)})


def _maze(env_id: str) -> SweepTask:
    """A Point Maze as ``examples/point_maze.py`` builds it (needs gymnasium-robotics)."""
    return SweepTask(
        task=lambda: MazeTask(env_id),
        dataset=lambda n, seed: maze_dataset(env_id, n, seed=seed),
        eval_steps=None,
        state_keys=("observation",),
        obs_keys=("observation", "desired_goal"),
        goal_keys=_MAZE_GOALS,
        achieved_key="achieved_goal",
        goal_key="desired_goal",
        evaluators=maze_split_evaluators,
        support_dims=(0, 1),
    )


SWEEP_TASKS: dict[str, SweepTask] = {
    "point_mass": SweepTask(
        task=PointMassTask,
        dataset=point_mass_dataset,
        eval_steps=300,
        oracle=_box([(-PointMassTask.arena, PointMassTask.arena)] * 2),
        test_starts="matched",
        distance_bins=(0.2, 0.35),
    ),
    "noisy_point_mass": SweepTask(
        task=PointMassTask,
        dataset=lambda n, seed: noisy_point_mass_dataset(n, seed=seed, settle_steps=30),
        eval_steps=300,
        objective="relative",
        scale_key="next_scale",
        tolerance="per_dim",
        certify=False,
        test_starts="matched",
        distance_bins=(0.2, 0.35),
    ),
    "reacher": SweepTask(
        task=ReacherTask,
        dataset=reacher_dataset,
        eval_steps=100,
        periods={"position": [2 * math.pi, None]},
        oracle=_box([(-math.pi, math.pi), (0.0, 0.0)]),
        distance_bins=(1.5, 3.0),
    ),
    "maze_open": _maze("PointMaze_Open-v3"),
    "maze_umaze": _maze("PointMaze_UMaze-v3"),
    "maze_medium": _maze("PointMaze_Medium-v3"),
}
"""The examples' tasks as the sweep builds them (``crr_point_mass.py``,
``noisy_point_mass.py``, ``crr_reacher.py``, ``point_maze.py`` on three Gymnasium-Robotics
mazes)."""
