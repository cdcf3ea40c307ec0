"""One :class:`TaskRecipe` per task: what the examples, the sweep and the benchmarks all read.

A recipe holds what belongs to the task, not to a run: its keys, its data and held-out
data, the bound objective that suits it, what certifying needs (angle periods, ensemble
size, the support of a maze's check), the known symmetry (the oracle), the evaluation
(splits, test starts, distance bins). Budgets (steps, network sizes) belong to a run's
config: the sweep trains every task with one budget on purpose, the examples with their own.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from tensordict import TensorDictBase

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.dynamics import DynamicsModel
from torchrl_edas.experiments.evaluation import split_evaluators
from torchrl_edas.experiments.pipeline import calibrated_check
from torchrl_edas.experiments.seeds import Seeds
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
from torchrl_edas.validity import ValidityCheck

__all__ = ["RECIPES", "TaskRecipe", "maze_recipe"]

# A maze's observation is [x, y, vx, vy]; both its goals are positions and move with them.
_MAZE_GOALS = {"desired_goal": ("observation", [0, 1]), "achieved_goal": ("observation", [0, 1])}


@dataclasses.dataclass(frozen=True)
class TaskRecipe:
    """How one task's data, bounds and evaluation are built, in one place.

    Examples:
        >>> recipe = RECIPES["reacher"]
        >>> [round(w, 4) for w in recipe.oracle.width["position"].tolist()], recipe.ensemble
        ([6.2832, 0.0], 4)
        >>> held = RECIPES["point_mass"].held_out(2, Seeds(0), steps=20)
        >>> held.batch_size
        torch.Size([40])
    """

    task: Callable[[], GoalTask]
    """The goal task (reward, goals, evaluation episodes)."""
    dataset: Callable[..., TensorDictBase]
    """``dataset(num_trajectories, seed=..., **kwargs)``: the offline data."""
    eval_steps: int | None
    """Steps per evaluation episode (None: the env's episode length)."""
    state_keys: tuple[str, ...] = ("position", "velocity")
    """The translated state entries (the bounds' keys)."""
    obs_keys: tuple[str, ...] = ("position", "velocity", "goal")
    """What the networks read: the state and the goal, never ``goal - position`` (which would
    make the task translation-invariant by construction and hide what EDAS does)."""
    goal_keys: Mapping[str, Any] = dataclasses.field(default_factory=lambda: {"goal": "position"})
    """``{goal_key: state_key}`` (or ``(state_key, dims)``): goals translated with their state."""
    achieved_key: str = "position"
    """The entry hindsight relabelling reads the reached goal from."""
    goal_key: str = "goal"
    """The goal entry relabelling rewrites."""
    objective: str = "equivariance"
    """The bound objective (BoundLearner's: Eq. 2, or ``relative``: Eq. 4 for noisy data)."""
    scale_key: str | None = None
    """Fit a model of the noise too (the relative objective's model)."""
    tolerance: str = "shared"
    """BoundLearner's tolerance."""
    certify: bool = True
    """Translate by the certified bounds; False: the learned ones (noisy Point Mass)."""
    ensemble: int = 4
    """Dynamics models that certify the bounds (step 1's and this many minus one more)."""
    periods: dict | None = None
    """Periods of wrapping state dimensions (angles), for the certification."""
    oracle: TranslationBounds | None = None
    """The known symmetry, where there is one (variant ``oracle``)."""
    test_starts: str = "uniform"
    """split_evaluators' test starts (dm_control tasks)."""
    distance_bins: tuple[float, ...] = ()
    """evaluate_splits' distance bins."""
    support_dims: tuple[int, ...] | None = None
    """Flat state features whose visited region the validity check holds translations in
    (a maze's positions); tasks with them also run the variant ``edas_valid``."""
    support_width: float = 0.15
    """The check's support grid, in standard deviations."""
    redraws: int = 6
    """Fresh offsets for a translation the check rejects."""
    split_evaluators: Callable[..., dict] | None = None
    """``split_evaluators(task, episodes=, steps=, seed=)`` of the task (a maze's); None:
    :func:`~torchrl_edas.experiments.evaluation.split_evaluators` with ``test_starts``."""

    def held_out(self, num_trajectories: int, seeds: Seeds, **kwargs) -> TensorDictBase:
        """Held-out trajectories (seed ``seeds.child("held_out")``), which the models never
        saw: they calibrate the validity check and certify the bounds."""
        return self.dataset(num_trajectories, seed=seeds.child("held_out"), **kwargs)

    def validity_check(
        self,
        models: Sequence[DynamicsModel],
        held_out: TensorDictBase,
        data: TensorDictBase,
        **changes: Any,
    ) -> ValidityCheck:
        """The task's :class:`~torchrl_edas.ValidityCheck` around ``models``, calibrated on
        ``held_out``, with its support the states of ``data``: the recipe's periods, support
        dimensions and width, each replaced by ``changes`` where given (``support_width=``,
        ``support_goals=``: :func:`~torchrl_edas.experiments.pipeline.calibrated_check`).

        Examples:
            >>> from torchrl_edas import DynamicsModel
            >>> recipe = RECIPES["point_mass"]
            >>> data, held = recipe.dataset(2, steps=30), recipe.held_out(1, Seeds(0), steps=30)
            >>> model = DynamicsModel(state_keys=list(recipe.state_keys), num_cells=(8,))
            >>> _ = model.fit(data, steps=3, progress=False)
            >>> recipe.validity_check([model], held, data).support_dims is None
            True
        """
        settings = {
            "periods": self.periods,
            "support_dims": self.support_dims,
            "support_width": self.support_width,
            **changes,
        }
        return calibrated_check(
            models, held_out, data, state_keys=list(self.state_keys), **settings
        )

    def evaluators(
        self,
        task: GoalTask,
        *,
        episodes: int,
        seed: int,
        steps: int | None = None,
        test_starts: str | None = None,
    ) -> dict:
        """``{split: evaluator}``: train and test goals (and the task's extra splits), with
        ``steps`` (None: :attr:`eval_steps`) and ``test_starts`` (None: :attr:`test_starts`)
        per episode."""
        steps = self.eval_steps if steps is None else steps
        if self.split_evaluators is not None:
            return self.split_evaluators(task, episodes=episodes, steps=steps, seed=seed)
        starts = self.test_starts if test_starts is None else test_starts
        return split_evaluators(task, episodes=episodes, steps=steps, seed=seed, test_starts=starts)


def _box(position: list[tuple[float, float]]) -> TranslationBounds:
    """Offsets of the positions within ``position`` (per dimension), none of the velocities."""
    low, high = zip(*position)
    zero = [0.0] * len(position)
    return TranslationBounds({"position": (list(low), list(high)), "velocity": (zero, zero)})


def maze_recipe(env_id: str) -> TaskRecipe:
    """A Point Maze (any Gymnasium-Robotics ``PointMaze_*`` or OGBench ``pointmaze-*`` id;
    needs gymnasium-robotics or ogbench)."""
    return TaskRecipe(
        task=functools.partial(MazeTask, env_id),
        dataset=functools.partial(maze_dataset, env_id),
        eval_steps=None,
        state_keys=("observation",),
        obs_keys=("observation", "desired_goal"),
        goal_keys=_MAZE_GOALS,
        achieved_key="achieved_goal",
        goal_key="desired_goal",
        ensemble=3,
        support_dims=(0, 1),
        split_evaluators=maze_split_evaluators,
    )


RECIPES: dict[str, TaskRecipe] = {
    "point_mass": TaskRecipe(
        task=PointMassTask,
        dataset=point_mass_dataset,
        eval_steps=300,
        # The oracle knows the arena: positions shift anywhere within it, velocities never.
        oracle=_box([(-PointMassTask.arena, PointMassTask.arena)] * 2),
        test_starts="matched",
        distance_bins=(0.2, 0.35),
    ),
    "noisy_point_mass": TaskRecipe(
        task=PointMassTask,
        dataset=functools.partial(noisy_point_mass_dataset, settle_steps=30),
        eval_steps=300,
        objective="relative",
        scale_key="next_scale",
        tolerance="per_dim",
        certify=False,
        test_starts="matched",
        distance_bins=(0.2, 0.35),
    ),
    "reacher": TaskRecipe(
        task=ReacherTask,
        dataset=reacher_dataset,
        eval_steps=100,
        # The shoulder is an angle: a turn past pi is the same state.
        periods={"position": [2 * math.pi, None]},
        # The known symmetry: any shoulder rotation, nothing else.
        oracle=_box([(-math.pi, math.pi), (0.0, 0.0)]),
        distance_bins=(1.5, 3.0),
    ),
    "maze_open": maze_recipe("PointMaze_Open-v3"),
    "maze_umaze": maze_recipe("PointMaze_UMaze-v3"),
    "maze_medium": maze_recipe("PointMaze_Medium-v3"),
}
"""The tasks of the examples (``crr_point_mass.py``, ``noisy_point_mass.py``,
``crr_reacher.py``, ``point_maze.py``) and of the sweep."""
