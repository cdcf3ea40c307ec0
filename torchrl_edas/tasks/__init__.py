"""Goal-conditioned dm_control tasks, the paper's datasets, and evaluation."""

import os
import sys

# dm_control chooses a rendering backend when it is imported; nothing here renders, and on a
# headless Linux machine its default (GLFW) warns that there is no display. A user's own
# MUJOCO_GL always wins.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

from torchrl_edas.tasks.base import GoalTask
from torchrl_edas.tasks.conditioning import GoalConditioning
from torchrl_edas.tasks.datasets import (
    collect,
    noisy_point_mass_dataset,
    point_mass_dataset,
    reacher_dataset,
)
from torchrl_edas.tasks.env import GoalEnv
from torchrl_edas.tasks.evaluation import Evaluator, evaluate
from torchrl_edas.tasks.physics import BatchedPhysics
from torchrl_edas.tasks.point_mass import PointMassTask
from torchrl_edas.tasks.reacher import ReacherTask
from torchrl_edas.tasks.scripted import ScriptedController, scripted_policy

__all__ = [
    "BatchedPhysics",
    "Evaluator",
    "GoalConditioning",
    "GoalEnv",
    "GoalTask",
    "PointMassTask",
    "ReacherTask",
    "ScriptedController",
    "collect",
    "evaluate",
    "noisy_point_mass_dataset",
    "point_mass_dataset",
    "reacher_dataset",
    "scripted_policy",
]
