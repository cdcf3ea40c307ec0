"""dm_control Planar Reacher (hard) as a goal-reaching task in joint-angle space."""

from __future__ import annotations

import math

import torch

from torchrl_edas.experiments.tasks.base import GoalTask

__all__ = ["ReacherTask"]

_WRIST_LIMIT = math.radians(160)


class ReacherTask(GoalTask):
    """Goal-reaching on dm_control ``reacher/hard``, goals given as target joint angles.

    The state is ``position = (shoulder, wrist)`` angles and their velocities. A goal is a
    pair of target angles, so adding an offset to the shoulder angle rotates arm and goal
    together (the arm has no gravity): the symmetry EDAS should find. The shoulder is an
    unlimited hinge, so its distance wraps at 2 pi; the wrist is limited to +-160 deg.

    Success radius ``0.1`` rad (joint-space Euclidean distance): with links of 0.12 m the
    fingertip is then within about 0.025 m of the target, dm_control's hard tolerance
    (target 0.015 m + finger 0.01 m).

    Train and test goals split the shoulder circle: train goals have the shoulder in
    ``train_shoulder`` (default the half circle ``[-pi/2, pi/2)``), test goals in the other
    half; both draw the wrist uniformly in ``[-goal_wrist, goal_wrist]``.

    Keyword Args:
        train_shoulder: ``(low, high)`` shoulder range of train goals, ``high - low < 2 pi``.
        goal_wrist: wrist range of goals.
        start_wrist: starts draw the shoulder in ``[-pi, pi)``, the wrist in
            ``[-start_wrist, start_wrist]``, at rest.
        kp, kd: per-joint gains of the scripted PD controller.

    Examples:
        >>> import math, torch
        >>> task = ReacherTask()
        >>> g = torch.Generator().manual_seed(0)
        >>> test = task.sample_goals(100, split="test", generator=g)
        >>> bool((test[:, 0].cos() < 0).all())  # shoulder in the far half circle
        True
        >>> # 2 pi apart on the shoulder is the same arm pose
        >>> task.distance(torch.tensor([[math.pi - 0.01, 0.0]]), torch.tensor([[-math.pi, 0.0]]))
        tensor([0.0100])
    """

    domain = "reacher"
    task = "hard"
    position_dim = 2
    action_dim = 2
    success_radius = 0.1
    periodic = (True, False)

    def __init__(
        self,
        *,
        train_shoulder: tuple[float, float] = (-math.pi / 2, math.pi / 2),
        goal_wrist: float = 2.0,
        start_wrist: float = 2.5,
        kp: tuple[float, float] = (2.0, 1.0),
        kd: tuple[float, float] = (0.3, 0.1),
    ) -> None:
        low, high = train_shoulder
        if not 0 < high - low < 2 * math.pi:
            raise ValueError(f"train_shoulder must satisfy 0 < high - low < 2 pi, got {low, high}")
        for name, value in {"goal_wrist": goal_wrist, "start_wrist": start_wrist}.items():
            if not 0 < value < _WRIST_LIMIT:
                raise ValueError(f"{name} must be in (0, {_WRIST_LIMIT:.3f}) rad, got {value}")
        if len(kp) != 2 or len(kd) != 2 or min(kp) <= 0 or min(kd) < 0:
            raise ValueError(f"kp, kd need 2 gains each, kp > 0, kd >= 0; got {kp}, {kd}")
        self.train_shoulder = (float(low), float(high))
        self.goal_wrist, self.start_wrist = goal_wrist, start_wrist
        self.kp, self.kd = tuple(kp), tuple(kd)

    def sample_starts(self, n, *, generator=None):
        w = self.start_wrist
        position = self._uniform([-math.pi, -w], [math.pi, w], n, generator)
        return position, torch.zeros_like(position)

    def sample_goals(self, n, *, split="train", generator=None):
        """Train goals: shoulder in ``train_shoulder``; test goals: shoulder outside it."""
        self._check_split(split)
        low, high = self.train_shoulder
        if split == "test":
            low, high = high, low + 2 * math.pi
        goals = self._uniform([low, -self.goal_wrist], [high, self.goal_wrist], n, generator)
        # Goals are reported in [-pi, pi): the shoulder's angle, not its winding number.
        goals[:, 0] = torch.remainder(goals[:, 0] + math.pi, 2 * math.pi) - math.pi
        return goals

    def scripted_action(self, position, velocity, goal):
        kp = torch.tensor(self.kp, dtype=position.dtype)
        kd = torch.tensor(self.kd, dtype=position.dtype)
        return (kp * self.difference(goal, position) - kd * velocity).clamp(-1.0, 1.0)
