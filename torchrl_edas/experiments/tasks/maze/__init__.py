"""Goal-conditioned Point Maze: Gymnasium-Robotics' ``PointMaze_*`` and OGBench's ``pointmaze-*``.

One module per seam:

- :mod:`.envs`: the two backends (which package an id needs, ``gym.make``, the envs' constants);
- :mod:`.planner`: all-pairs shortest paths between free cells (BFS);
- :mod:`.task`: :class:`MazeTask` (the maze, its coverage split of goal cells, its expert) and
  :func:`maze_expert_policy`;
- :mod:`.physics`: the simulator, stepped as the envs step;
- :mod:`.data`: :func:`maze_dataset`, the noisy expert's data, every trajectory ending in a
  train goal cell;
- :mod:`.validity`: the simulator's ground truth on translated transitions
  (:func:`translation_error`, :func:`translation_validity`, :func:`replay_translations`);
- :mod:`.evaluation`: :class:`MazeEvaluator` and the splits (:func:`maze_split_evaluators`,
  :func:`ogbench_task_evaluator`).

Examples:
    >>> import torch
    >>> task = MazeTask("PointMaze_UMaze-v3")
    >>> data = maze_dataset("PointMaze_UMaze-v3", 1, steps=10, task=task)
    >>> bool(translation_validity(task, data, torch.zeros(10, 4)).all())
    True
"""

from torchrl_edas.experiments.tasks.maze.data import maze_dataset
from torchrl_edas.experiments.tasks.maze.envs import (
    GYMNASIUM_SUCCESS_RADIUS,
    GYMNASIUM_VELOCITY_LIMIT,
    OGBENCH_ACTION_SCALE,
    OGBENCH_DATASET_TYPES,
)
from torchrl_edas.experiments.tasks.maze.evaluation import (
    MazeEvaluator,
    maze_split_evaluators,
    ogbench_task_evaluator,
)
from torchrl_edas.experiments.tasks.maze.task import MazeTask, maze_expert_policy
from torchrl_edas.experiments.tasks.maze.validity import (
    TranslationReplay,
    clip_erased,
    replay_translations,
    translation_admissible,
    translation_error,
    translation_validity,
)

__all__ = [
    "GYMNASIUM_SUCCESS_RADIUS",
    "GYMNASIUM_VELOCITY_LIMIT",
    "OGBENCH_ACTION_SCALE",
    "OGBENCH_DATASET_TYPES",
    "MazeEvaluator",
    "MazeTask",
    "TranslationReplay",
    "clip_erased",
    "maze_dataset",
    "maze_expert_policy",
    "maze_split_evaluators",
    "ogbench_task_evaluator",
    "replay_translations",
    "translation_admissible",
    "translation_error",
    "translation_validity",
]
