"""Goal-conditioned dm_control tasks, the paper's datasets, and evaluation."""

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
