"""dm_control Point Mass as a goal-reaching task: move the mass to a goal position and stop."""

from __future__ import annotations

import torch

from torchrl_edas.experiments.tasks.base import GoalTask

__all__ = ["PointMassTask"]


class PointMassTask(GoalTask):
    """Goal-reaching on dm_control ``point_mass/easy``: a 0.3 kg mass on a 0.6 m square.

    Physics (from the suite's XML): slide joints limited to ``[-0.29, 0.29]`` m, joint
    damping 1, motors with gear 0.1 and controls in ``[-1, 1]``, 0.02 s per control step,
    so the top speed is about 0.1 m/s. The goal is an ``(x, y)`` position; success within
    ``success_radius = 0.03`` m (three times the mass's radius).

    Keyword Args:
        start_range: starts are uniform in ``[-start_range, start_range]^2``, at rest.
        goal_range: test goals are uniform in ``[-goal_range, goal_range]^2`` ...
        min_test_goal_norm: ... at least this far from the centre, the dataset's only goal.
        kp, kd: gains of the scripted PD controller.

    Examples:
        >>> import torch
        >>> task = PointMassTask()
        >>> goals = task.sample_goals(4, split="test", generator=torch.Generator().manual_seed(0))
        >>> bool((goals.norm(dim=-1) >= 0.1).all()), task.sample_goals(2).tolist()
        (True, [[0.0, 0.0], [0.0, 0.0]])
        >>> task.reward(torch.tensor([[0.01, 0.0], [0.2, 0.0]]), torch.zeros(2, 2)).squeeze(-1)
        tensor([1., 0.])
    """

    domain = "point_mass"
    task = "easy"
    position_dim = 2
    action_dim = 2
    success_radius = 0.03
    periodic = (False, False)
    arena = 0.29

    def __init__(
        self,
        *,
        start_range: float = 0.27,
        goal_range: float = 0.25,
        min_test_goal_norm: float = 0.1,
        kp: float = 50.0,
        kd: float = 12.0,
    ) -> None:
        for name, value in {"start_range": start_range, "goal_range": goal_range}.items():
            if not 0 < value <= self.arena:
                raise ValueError(f"{name} must be in (0, {self.arena}], got {value}")
        if not 0 <= min_test_goal_norm < goal_range:
            raise ValueError(
                f"min_test_goal_norm must be in [0, goal_range={goal_range}), "
                f"got {min_test_goal_norm}"
            )
        if kp <= 0 or kd < 0:
            raise ValueError(f"need kp > 0 and kd >= 0, got kp={kp}, kd={kd}")
        self.start_range, self.goal_range = start_range, goal_range
        self.min_test_goal_norm = min_test_goal_norm
        self.kp, self.kd = kp, kd

    def sample_starts(self, n, *, generator=None):
        r = self.start_range
        position = self._uniform([-r, -r], [r, r], n, generator)
        return position, torch.zeros_like(position)

    def sample_goals(self, n, *, split="train", generator=None):
        """Train goals: the centre, the dataset's only terminal state. Test goals: elsewhere."""
        self._check_split(split)
        if split == "train":
            return torch.zeros(n, 2, dtype=torch.float64)
        goals = torch.empty(0, 2, dtype=torch.float64)
        g = self.goal_range
        while len(goals) < n:
            draw = self._uniform([-g, -g], [g, g], 2 * n, generator)
            goals = torch.cat([goals, draw[draw.norm(dim=-1) >= self.min_test_goal_norm]])
        return goals[:n]

    def scripted_action(self, position, velocity, goal):
        action = self.kp * self.difference(goal, position) - self.kd * velocity
        return action.clamp(-1.0, 1.0)
