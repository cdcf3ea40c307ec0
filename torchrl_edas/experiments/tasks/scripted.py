"""The scripted PD controller that collects the datasets and sets the reference return."""

from __future__ import annotations

import torch
from tensordict import NestedKey
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_edas.experiments.tasks.base import GoalTask

__all__ = ["ScriptedController", "scripted_policy"]


class ScriptedController(nn.Module):
    """``task.scripted_action(position, velocity, goal)`` plus optional Gaussian action noise.

    The noise standard deviation is ``noise_std * min(1, distance / noise_fade)``: it fades
    out near the goal so that noisy trajectories still end *at rest* on it, like the paper's
    datasets whose only terminal states are their goals. Noisy actions are clamped to the
    actuators' ``[-1, 1]`` (MuJoCo would clamp them anyway; clamping here keeps the
    recorded action equal to the applied one).

    Args:
        task: the :class:`GoalTask` whose controller this is.

    Keyword Args:
        noise_std: standard deviation of the action noise far from the goal (0: none).
        noise_fade: distance to the goal below which the noise fades linearly to zero.
        generator: seeds the noise.

    Examples:
        >>> import torch
        >>> from torchrl_edas.experiments.tasks import PointMassTask
        >>> controller = ScriptedController(PointMassTask())
        >>> controller(torch.tensor([[0.1, 0.0]]), torch.zeros(1, 2), torch.zeros(1, 2)).tolist()
        [[-1.0, 0.0]]
    """

    def __init__(
        self,
        task: GoalTask,
        *,
        noise_std: float = 0.0,
        noise_fade: float = 0.1,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if noise_std < 0 or noise_fade <= 0:
            raise ValueError(f"need noise_std >= 0, noise_fade > 0; got {noise_std}, {noise_fade}")
        self.task, self.noise_std, self.noise_fade = task, noise_std, noise_fade
        self.generator = generator

    def forward(
        self, position: torch.Tensor, velocity: torch.Tensor, goal: torch.Tensor
    ) -> torch.Tensor:
        action = self.task.scripted_action(position, velocity, goal)
        if self.noise_std == 0:
            return action
        scale = (self.task.distance(position, goal) / self.noise_fade).clamp(max=1.0)
        noise = torch.randn(action.shape, generator=self.generator, dtype=action.dtype)
        return (action + self.noise_std * scale.unsqueeze(-1) * noise).clamp(-1.0, 1.0)


def scripted_policy(
    task: GoalTask,
    *,
    noise_std: float = 0.0,
    noise_fade: float = 0.1,
    generator: torch.Generator | None = None,
    position_key: NestedKey = "position",
    velocity_key: NestedKey = "velocity",
    goal_key: NestedKey = "goal",
    action_key: NestedKey = "action",
) -> TensorDictModule:
    """The :class:`ScriptedController` as a TensorDictModule reading and writing env keys.

    Examples:
        >>> from torchrl_edas.experiments.tasks import GoalEnv, PointMassTask
        >>> task = PointMassTask()
        >>> env = GoalEnv(task, batch_size=(2,), seed=0)
        >>> env.rollout(3, scripted_policy(task))["action"].shape
        torch.Size([2, 3, 2])
    """
    controller = ScriptedController(
        task, noise_std=noise_std, noise_fade=noise_fade, generator=generator
    )
    return TensorDictModule(
        controller, in_keys=[position_key, velocity_key, goal_key], out_keys=[action_key]
    )
