"""Goal-conditioned dm_control tasks, Point Mazes (the ``.maze`` package) and their datasets.

Evaluation: ``..evaluation`` (the ``GoalEvaluator`` protocol, the dm_control tasks' evaluator),
and for the mazes ``.maze.evaluation`` (:class:`MazeEvaluator`, re-exported here).
"""

import os
import sys

# dm_control chooses a rendering backend when it is imported; nothing here renders, and on a
# headless Linux machine its default (GLFW) warns that there is no display. A user's own
# MUJOCO_GL always wins.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

from torchrl_edas.experiments.tasks.base import GoalTask
from torchrl_edas.experiments.tasks.conditioning import GoalConditioning
from torchrl_edas.experiments.tasks.datasets import (
    collect,
    noisy_point_mass_dataset,
    point_mass_dataset,
    reacher_dataset,
)
from torchrl_edas.experiments.tasks.env import GoalEnv
from torchrl_edas.experiments.tasks.maze import (
    MazeEvaluator,
    MazeTask,
    TranslationReplay,
    maze_dataset,
    maze_expert_policy,
    maze_split_evaluators,
    ogbench_task_evaluator,
    replay_translations,
    translation_admissible,
    translation_error,
    translation_validity,
)
from torchrl_edas.experiments.tasks.physics import BatchedPhysics
from torchrl_edas.experiments.tasks.point_mass import PointMassTask
from torchrl_edas.experiments.tasks.reacher import ReacherTask
from torchrl_edas.experiments.tasks.scripted import ScriptedController, scripted_policy

__all__ = [
    "BatchedPhysics",
    "GoalConditioning",
    "GoalEnv",
    "GoalTask",
    "MazeEvaluator",
    "MazeTask",
    "PointMassTask",
    "ReacherTask",
    "ScriptedController",
    "TranslationReplay",
    "collect",
    "maze_dataset",
    "maze_expert_policy",
    "maze_split_evaluators",
    "noisy_point_mass_dataset",
    "ogbench_task_evaluator",
    "point_mass_dataset",
    "reacher_dataset",
    "replay_translations",
    "scripted_policy",
    "translation_admissible",
    "translation_error",
    "translation_validity",
]
