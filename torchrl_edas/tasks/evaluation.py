"""Success rate and normalized return of a goal-conditioned policy on a set of goals."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_edas.tasks.base import GoalTask
from torchrl_edas.tasks.env import GoalEnv
from torchrl_edas.tasks.scripted import scripted_policy

__all__ = ["Evaluator", "evaluate"]

Policy = Callable[[TensorDictBase], TensorDictBase]


class Evaluator:
    """Runs policies on fixed (start, goal) pairs in one batched env built once.

    One episode per goal, all in parallel in a :class:`GoalEnv` of ``batch_size =
    len(goals)``, each reset to its start and goal before it runs (so no dm_control time
    limit interferes), ``steps`` steps long, with deterministic actions
    (``ExplorationType.DETERMINISTIC``) and no gradients.

    Metrics, per episode then averaged:

    - success: the last state is within ``task.success_radius`` of the goal;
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
        >>> from torchrl_edas.tasks import PointMassTask, scripted_policy
        >>> task = PointMassTask()
        >>> goals = task.sample_goals(4, split="test", generator=torch.Generator().manual_seed(0))
        >>> evaluator = Evaluator(task, goals, steps=200)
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
            starts = task.sample_starts(n, generator=torch.Generator().manual_seed(seed))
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
            "success": last[self.env.success_key].squeeze(-1),
            "final_distance": self.task.distance(
                last[self.env.position_key].to(torch.float64),
                last[self.env.goal_key].to(torch.float64),
            ),
        }

    def __call__(self, policy: Policy) -> dict:
        """Runs ``policy`` (a TensorDictModule, or any ``td -> td`` writing the action).

        Returns:
            ``{"success_rate": float, "normalized_return": float, "episodes": TensorDict}``,
            ``episodes`` holding per-episode ``success``, ``return``, ``reference_return``,
            ``normalized_return`` and ``final_distance`` (batch ``[B]``).
        """
        run = self._run(policy)
        normalized = (run["return"] / self.reference_return).clamp(max=1.0)
        episodes = TensorDict(
            {**run, "reference_return": self.reference_return, "normalized_return": normalized},
            batch_size=[len(normalized)],
        )
        return {
            "success_rate": run["success"].double().mean().item(),
            "normalized_return": normalized.mean().item(),
            "episodes": episodes,
        }


def evaluate(policy: Policy, task: GoalTask, goals: torch.Tensor, **kwargs) -> dict:
    """One-off :class:`Evaluator` call; build an ``Evaluator`` once to evaluate repeatedly.

    Examples:
        >>> import torch
        >>> from torchrl_edas.tasks import PointMassTask, scripted_policy
        >>> task = PointMassTask()
        >>> evaluate(scripted_policy(task), task, task.sample_goals(3), steps=200)["success_rate"]
        1.0
    """
    return Evaluator(task, goals, **kwargs)(policy)
