"""Evaluation of goal-conditioned policies: the protocol, the evaluators, the splits, their metrics.

:class:`GoalEvaluator` is what every task's evaluator is: :class:`GoalEnvEvaluator` for the
dm_control tasks (here) and :class:`~torchrl_edas.experiments.tasks.MazeEvaluator` for the
Point Mazes (``tasks.maze``). :func:`split_evaluators` builds the train and test splits the
dm_control examples report; :func:`evaluate_splits` runs a policy on each split of any
evaluators and gathers success and normalized return, optionally by start-goal distance.

The protocol is not called ``Evaluator``: that is TorchRL's own ``torchrl.collectors.Evaluator``
(evaluation during training), which a user may import beside this one.

This module imports the tasks, never the other way: the tasks' evaluators satisfy the
protocol by their shape, and share :func:`summarize_episodes` from ``tasks.episodes``.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.experiments.tasks.base import GoalTask
from torchrl_edas.experiments.tasks.env import GoalEnv
from torchrl_edas.experiments.tasks.episodes import SUCCESS_DEFINITIONS, summarize_episodes
from torchrl_edas.experiments.tasks.scripted import scripted_policy
from torchrl_edas.utils import make_generator

__all__ = [
    "SUCCESS_DEFINITIONS",
    "GoalEnvEvaluator",
    "GoalEvaluator",
    "evaluate",
    "evaluate_splits",
    "split_evaluators",
    "summarize_episodes",
]

Policy = Callable[[TensorDictBase], TensorDictBase]


@runtime_checkable
class GoalEvaluator(Protocol):
    """What every task's evaluator is: fixed episodes (a start and a goal each), a policy in.

    Satisfied by :class:`GoalEnvEvaluator` (dm_control tasks) and
    :class:`~torchrl_edas.experiments.tasks.MazeEvaluator` (Point Mazes); ``isinstance(e,
    GoalEvaluator)`` checks the members below. Calling one runs a policy (a TensorDictModule,
    or any ``td -> td`` writing the action) on its ``B`` episodes, deterministically and
    without gradients, and returns :func:`summarize_episodes`' dict: ``success_rate``,
    ``success_final_rate``, ``success_any_rate``, ``normalized_return`` and the per-episode
    ``episodes`` TensorDict ``[B]``.

    Success, two definitions with two names (per episode, then averaged):

    - ``success_final``: the last state is within the task's success radius of the goal;
    - ``success_any``: some state of the episode is.

    ``success`` (and ``success_rate``) is the evaluator's headline, one of the two, named
    by its ``success_definition``: ``"final"`` for :class:`GoalEnvEvaluator` (reach the goal
    and stay there), ``"any"`` for ``MazeEvaluator`` (as Gymnasium-Robotics' and OGBench's
    mazes count it). The normalized return is ``min(1, R / R_ref)``, ``R_ref`` the return
    of the task's reference controller on the same episode.

    Attributes:
        initial: TensorDict ``[B]``, each episode's start state and goal, in the keys the
            policy reads.
        reference_return: ``[B]``, the reference controller's returns.
        start_distance: float64 ``[B]``, each episode's distance from start to goal, in the
            task's distance units.
        success_definition: ``"final"`` or ``"any"`` (a key of :data:`SUCCESS_DEFINITIONS`).

    Examples:
        >>> from torchrl_edas.experiments.tasks import PointMassTask
        >>> task = PointMassTask()
        >>> evaluator = GoalEnvEvaluator(task, task.sample_goals(2), steps=200)
        >>> isinstance(evaluator, GoalEvaluator), evaluator.success_definition
        (True, 'final')
    """

    initial: TensorDictBase
    reference_return: torch.Tensor
    success_definition: str

    @property
    def start_distance(self) -> torch.Tensor: ...

    def __call__(self, policy: Policy) -> dict: ...

    def close(self) -> None: ...


class GoalEnvEvaluator:
    """Runs policies on fixed (start, goal) pairs of a dm_control task in one batched env.

    A :class:`GoalEvaluator` (the protocol).

    One episode per goal, all in parallel in a :class:`GoalEnv` of ``batch_size =
    len(goals)``, each reset to its start and goal before it runs (so no dm_control time
    limit interferes), ``steps`` steps long, with deterministic actions
    (``ExplorationType.DETERMINISTIC``) and no gradients.

    Metrics, per episode then averaged:

    - success (``success_definition = "final"``): ``success_final``, the last state is
      within ``task.success_radius`` of the goal (reach the goal and stay there);
      ``success_any``, some state is, is reported too;
    - normalized return: ``min(1, R / R_ref)``, where ``R`` is the episode's return (sum of
      the task's 0/1 rewards) and ``R_ref`` the return of the noise-free scripted PD
      controller (``task.scripted_action``) from the same start to the same goal over the
      same ``steps``. So 1 means "as good as the scripted controller" and 0 "never at the
      goal"; the ``min`` caps a policy that beats the controller at 1, and the raw ``R``
      and ``R_ref`` are returned too. ``R_ref`` is computed once, at construction; a goal
      the controller cannot reach (``R_ref = 0``) is an error.

    Args:
        task: the :class:`GoalTask`.
        goals: ``[B, d]`` goals, e.g. ``task.sample_goals(B, split="test")``.

    Keyword Args:
        starts: ``(position [B, d], velocity [B, nv])``; default ``task.sample_starts``.
        steps: episode length.
        seed: seeds the default starts.
        dtype: observation and action dtype the policy sees (float32 for most networks).
        keys: passed to :class:`GoalEnv` (``position_key``, ``goal_key``, ...).

    Examples:
        >>> import torch
        >>> from torchrl_edas.experiments.tasks import PointMassTask, scripted_policy
        >>> task = PointMassTask()
        >>> goals = task.sample_goals(4, split="test", generator=torch.Generator().manual_seed(0))
        >>> evaluator = GoalEnvEvaluator(task, goals, steps=200)
        >>> result = evaluator(scripted_policy(task))
        >>> result["success_rate"], result["normalized_return"]
        (1.0, 1.0)
    """

    def __init__(
        self,
        task: GoalTask,
        goals: torch.Tensor,
        *,
        starts: tuple[torch.Tensor, torch.Tensor] | None = None,
        steps: int = 300,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        **keys,
    ) -> None:
        if goals.ndim != 2 or goals.shape[-1] != task.position_dim or len(goals) == 0:
            raise ValueError(f"goals must be [B>0, {task.position_dim}], got {tuple(goals.shape)}")
        n = len(goals)
        if starts is None:
            starts = task.sample_starts(n, generator=make_generator(seed=seed))
        position, velocity = starts
        if position.shape != goals.shape or velocity.shape[0] != n:
            raise ValueError(
                f"starts must be ([{n}, {task.position_dim}], [{n}, nv]) like goals, got "
                f"{tuple(position.shape)} and {tuple(velocity.shape)}"
            )
        self.task, self.steps = task, steps
        self.env = GoalEnv(task, batch_size=(n,), max_steps=steps, dtype=dtype, seed=seed, **keys)
        self.initial = TensorDict(
            {self.env.position_key: position, self.env.velocity_key: velocity},
            batch_size=[n],
        ).set(self.env.goal_key, goals)
        self.initial = self.initial.to(dtype)
        self.reference_return = self._run(scripted_policy(task, **self._policy_keys()))["return"]
        unreachable = (self.reference_return <= 0).nonzero().squeeze(-1)
        if len(unreachable):
            raise ValueError(
                f"the scripted controller never reaches goals {unreachable.tolist()} "
                f"(e.g. {goals[unreachable[0]].tolist()}) within {steps} steps"
            )

    success_definition = "final"
    """The headline success: at the goal at the last step."""

    @property
    def start_distance(self) -> torch.Tensor:
        """float64 ``[B]``: each episode's distance from its start position to its goal."""
        start = self.initial.to(torch.float64)
        return self.task.distance(start[self.env.position_key], start[self.env.goal_key])

    def _policy_keys(self) -> dict:
        env = self.env
        return {
            "position_key": env.position_key,
            "velocity_key": env.velocity_key,
            "goal_key": env.goal_key,
            "action_key": env.action_key,
        }

    def _run(self, policy: Policy) -> dict[str, torch.Tensor]:
        reset = self.env.reset(self.initial.clone(), set_state=True)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = self.env.rollout(
                self.steps,
                policy,
                tensordict=reset,
                auto_reset=False,
                break_when_any_done=False,
            )
        last = rollout[:, -1]["next"]
        return {
            "return": rollout["next", self.env.reward_key].sum(dim=(1, 2)).to(torch.float64),
            "success_final": last[self.env.success_key].squeeze(-1),
            "success_any": rollout["next", self.env.success_key].any(dim=1).squeeze(-1),
            "final_distance": self.task.distance(
                last[self.env.position_key].to(torch.float64),
                last[self.env.goal_key].to(torch.float64),
            ),
        }

    def __call__(self, policy: Policy) -> dict:
        """Runs ``policy`` (a TensorDictModule, or any ``td -> td`` writing the action).

        Returns:
            :func:`summarize_episodes`' result: ``success_rate`` (here
            ``success_final_rate``), ``success_final_rate``, ``success_any_rate``,
            ``normalized_return`` and ``episodes`` (batch ``[B]``: ``success``,
            ``success_final``, ``success_any``, ``return``, ``reference_return``,
            ``normalized_return``, ``final_distance``).
        """
        run = self._run(policy)
        return summarize_episodes(run, self.reference_return, success=self.success_definition)

    def close(self) -> None:
        """Closes the env."""
        self.env.close()


def evaluate(policy: Policy, task: GoalTask, goals: torch.Tensor, **kwargs) -> dict:
    """One-off :class:`GoalEnvEvaluator` call; build one once to evaluate repeatedly.

    Examples:
        >>> import torch
        >>> from torchrl_edas.experiments.tasks import PointMassTask, scripted_policy
        >>> task = PointMassTask()
        >>> evaluate(scripted_policy(task), task, task.sample_goals(3), steps=200)["success_rate"]
        1.0
    """
    return GoalEnvEvaluator(task, goals, **kwargs)(policy)


def split_evaluators(
    task: GoalTask,
    *,
    episodes: int,
    steps: int,
    seed: int = 0,
    test_starts: str = "uniform",
) -> dict[str, GoalEnvEvaluator]:
    """``{"train": GoalEnvEvaluator, "test": GoalEnvEvaluator}``: ``episodes`` seeded goals
    of each split.

    Train episodes start from ``task.sample_starts``. With ``test_starts="uniform"`` so do
    the test episodes, wherever their goals are; on Point Mass that makes them longer (the
    train goal is the centre of the arena, test goals are off-centre, so uniform starts are
    farther from them) and test returns then mix generalization with difficulty. With
    ``"matched"`` test episode ``i`` starts at ``test_goal_i + (train_start_i -
    train_goal_i)``, the train episode's displacement translated to the new goal, so both
    splits ask for the same journeys. Where that start leaves ``[-task.start_range,
    task.start_range]`` along an axis, the displacement is reflected along that axis: the
    start moves to the other side of the goal, at the same distance (redrawing the
    displacement instead would keep only the short ones and make the test split easier:
    docs/design-notes-lab.md, "Matched test starts"). The
    uniform-start test episodes are then kept as a third split, ``"test_uniform"``, so
    those numbers are still reported.

    Keyword Args:
        episodes: episodes (goals) per split.
        steps: episode length.
        seed: seeds goals and starts.
        test_starts: ``"uniform"`` or ``"matched"`` (needs ``task.start_range``: positions
            that start uniformly in a box, like
            :class:`~torchrl_edas.experiments.tasks.PointMassTask`).

    Examples:
        >>> from torchrl_edas.experiments.tasks import PointMassTask
        >>> task = PointMassTask()
        >>> evaluators = split_evaluators(task, episodes=3, steps=200)
        >>> [len(e.reference_return) for e in evaluators.values()]
        [3, 3]
        >>> matched = split_evaluators(task, episodes=3, steps=200, test_starts="matched")
        >>> list(matched)
        ['train', 'test', 'test_uniform']
        >>> train, test = (matched[s].initial for s in ("train", "test"))
        >>> distance = [(e["position"] - e["goal"]).norm(dim=-1) for e in (train, test)]
        >>> torch.allclose(*distance)
        True
    """
    if test_starts not in ("uniform", "matched"):
        raise ValueError(f"test_starts must be 'uniform' or 'matched', got {test_starts!r}")
    if test_starts == "matched" and not hasattr(task, "start_range"):
        raise ValueError(f"test_starts='matched' needs task.start_range; {task} has none")
    seeds = Seeds(seed)
    goals = {
        split: task.sample_goals(
            episodes, split=split, generator=seeds.generator(f"eval/goals/{split}")
        )
        for split in ("train", "test")
    }
    train_seed, test_seed = seeds.child("eval/train"), seeds.child("eval/test")
    starts = task.sample_starts(episodes, generator=make_generator(seed=train_seed))
    train = GoalEnvEvaluator(task, goals["train"], starts=starts, steps=steps, seed=train_seed)
    out = {"train": train}
    uniform = GoalEnvEvaluator(task, goals["test"], steps=steps, seed=test_seed)
    if test_starts == "uniform":
        return {**out, "test": uniform}
    displacement = starts[0] - goals["train"]
    position = goals["test"] + displacement
    outside = position.abs() > task.start_range
    position = torch.where(outside, goals["test"] - displacement, position)
    if (still := (position.abs() > task.start_range).any(-1)).any():
        raise ValueError(
            f"{int(still.sum())} matched test starts leave [-{task.start_range}, "
            f"{task.start_range}] on both sides of their goal (e.g. goal "
            f"{goals['test'][still][0].tolist()}, train displacement "
            f"{displacement[still][0].tolist()})"
        )
    test = GoalEnvEvaluator(
        task, goals["test"], starts=(position, starts[1]), steps=steps, seed=test_seed
    )
    return {**out, "test": test, "test_uniform": uniform}


def evaluate_splits(
    policy, evaluators: Mapping[str, GoalEvaluator], *, distance_bins: Sequence[float] = ()
) -> dict[str, dict[str, Any]]:
    """``{split: {"success", "success_final", "success_any", "normalized_return"}}`` of
    ``policy`` under each evaluator.

    ``success`` is each evaluator's headline success, ``success_final`` and ``success_any``
    the two definitions by name (:class:`GoalEvaluator`). With ``distance_bins`` (edges, in the
    task's distance units) each split also gets ``"by_start_distance"``: the episodes
    grouped by the distance from their start to their goal (``evaluator.start_distance``),
    with each group's count, success and normalized return, so train and test goals can be
    compared at equal distances.

    Args:
        policy: a TensorDictModule writing the action.
        evaluators: ``{split: GoalEvaluator}``, any task's (see :class:`GoalEvaluator`).

    Keyword Args:
        distance_bins: inner bin edges, increasing.

    Examples:
        >>> import torch
        >>> from torchrl_edas.experiments.tasks import PointMassTask, scripted_policy
        >>> task = PointMassTask()
        >>> evaluators = {"train": GoalEnvEvaluator(task, task.sample_goals(2), steps=200)}
        >>> evaluate_splits(scripted_policy(task), evaluators)["train"]
        {'success': 1.0, 'success_final': 1.0, 'success_any': 1.0, 'normalized_return': 1.0}
        >>> out = evaluate_splits(scripted_policy(task), evaluators, distance_bins=[0.2])
        >>> out["train"]["by_start_distance"]["bins"]
        ['[0, 0.2)', '[0.2, inf)']
    """
    edges = [0.0, *map(float, distance_bins), float("inf")]
    if any(b <= a for a, b in itertools.pairwise(edges)):
        raise ValueError(f"distance_bins must be increasing and > 0, got {list(distance_bins)}")
    out = {}
    for split, evaluator in evaluators.items():
        result = evaluator(policy)
        out[split] = {
            "success": result["success_rate"],
            "success_final": result["success_final_rate"],
            "success_any": result["success_any_rate"],
            "normalized_return": result["normalized_return"],
        }
        if len(edges) > 2:
            episodes, distance = result["episodes"], evaluator.start_distance
            groups = [(distance >= lo) & (distance < hi) for lo, hi in itertools.pairwise(edges)]
            out[split]["by_start_distance"] = {
                "bins": [f"[{lo:g}, {hi:g})" for lo, hi in itertools.pairwise(edges)],
                "count": [int(m.sum()) for m in groups],
                "success": [_mean(episodes["success"], m) for m in groups],
                "normalized_return": [_mean(episodes["normalized_return"], m) for m in groups],
            }
    return out


def _mean(values: torch.Tensor, mask: torch.Tensor) -> float | None:
    return values[mask].double().mean().item() if mask.any() else None
