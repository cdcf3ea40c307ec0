"""What a goal-reaching task is: physics, goal distance, reward, goals, scripted controller."""

from __future__ import annotations

import math

import torch

__all__ = ["GoalTask"]


class GoalTask:
    """A dm_control system turned into a goal-reaching task: reach the goal and stay there.

    The goal lives in the coordinates of one state key (``achieved_key``, the joint
    positions), so a translation of that key acts on state and goal alike and leaves their
    difference, hence the reward, unchanged: what EDAS needs. The reward of a transition is
    ``1[distance(next achieved state, goal) < success_radius]``; an episode is a success
    when the last state is within ``success_radius`` of the goal.

    Subclasses set the class attributes and implement ``sample_starts``, ``sample_goals``
    and ``scripted_action``.

    Attributes:
        domain, task: the dm_control suite task whose physics is simulated.
        position_dim, action_dim: joint and actuator counts.
        success_radius: the goal tolerance, in the units of the joint positions.
        periodic: per joint, whether the coordinate is an angle whose distance wraps at 2 pi.
    """

    domain: str
    task: str
    position_dim: int
    action_dim: int
    success_radius: float
    periodic: tuple[bool, ...]

    def difference(self, goal: torch.Tensor, achieved: torch.Tensor) -> torch.Tensor:
        """``goal - achieved`` per joint, angles wrapped into ``[-pi, pi)``."""
        if goal.shape[-1:] != (self.position_dim,) or achieved.shape[-1:] != (self.position_dim,):
            raise ValueError(
                f"{type(self).__name__}: goal and achieved states need {self.position_dim} "
                f"coordinates, got shapes {tuple(goal.shape)} and {tuple(achieved.shape)}"
            )
        diff = goal - achieved
        periodic = torch.tensor(self.periodic, device=diff.device)
        wrapped = torch.remainder(diff + math.pi, 2 * math.pi) - math.pi
        return torch.where(periodic, wrapped, diff)

    def distance(self, achieved: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Euclidean (angle-wrapped) distance ``[...]`` between achieved states and goals."""
        return self.difference(goal, achieved).norm(dim=-1)

    def reward(self, achieved: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The sparse goal reward ``[..., 1]``: 1 within ``success_radius`` of the goal, else 0."""
        near = self.distance(achieved, goal) < self.success_radius
        return near.unsqueeze(-1).to(torch.promote_types(achieved.dtype, torch.float32))

    def sample_starts(
        self, n: int, *, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` start positions and velocities, float64 ``[n, position_dim]`` each."""
        raise NotImplementedError

    def sample_goals(
        self, n: int, *, split: str = "train", generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """``n`` goals float64 ``[n, position_dim]`` from the ``"train"`` or ``"test"`` region."""
        raise NotImplementedError

    def scripted_action(
        self, position: torch.Tensor, velocity: torch.Tensor, goal: torch.Tensor
    ) -> torch.Tensor:
        """The noise-free PD controller's action in ``[-1, 1]``, batched over leading dims."""
        raise NotImplementedError

    def _check_split(self, split: str) -> None:
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")

    @staticmethod
    def _uniform(low, high, n: int, generator: torch.Generator | None) -> torch.Tensor:
        low = torch.as_tensor(low, dtype=torch.float64)
        high = torch.as_tensor(high, dtype=torch.float64)
        u = torch.rand((n, *low.shape), generator=generator, dtype=torch.float64)
        return low + (high - low) * u
