"""The two Point Maze backends: Gymnasium-Robotics' ``PointMaze_*`` and OGBench's ``pointmaze-*``.

:func:`resolve_env_id` tells which backend an id belongs to (importing its package only then)
and :func:`gym_make` builds its env; the constants are the envs' own numbers that they keep in
no attribute.

Examples:
    >>> resolve_env_id("PointMaze_UMaze-v3")
    ('gymnasium', 'PointMaze_UMaze-v3')
    >>> resolve_env_id("pointmaze-medium-navigate-v0")
    ('ogbench', 'pointmaze-medium-v0')
"""

from __future__ import annotations

import importlib
from pathlib import Path

import gymnasium as gym

__all__ = [
    "GYMNASIUM_SUCCESS_RADIUS",
    "GYMNASIUM_VELOCITY_LIMIT",
    "OGBENCH_ACTION_SCALE",
    "OGBENCH_DATASET_TYPES",
    "gym_make",
    "resolve_env_id",
]

# Constants of the envs' own code, which they keep in no attribute: Gymnasium-Robotics'
# PointMaze rewards ``distance <= 0.45`` and clips the ball's velocity to [-5, 5] before each
# step; OGBench's point agent moves its position by 0.2 * action and zeroes its velocity.
# tests/lab/test_maze.py checks each one against the env it comes from.
GYMNASIUM_SUCCESS_RADIUS = 0.45
GYMNASIUM_VELOCITY_LIMIT = 5.0
OGBENCH_ACTION_SCALE = 0.2
OGBENCH_DATASET_TYPES = ("navigate", "stitch", "explore")


def _import(module: str, package: str, env_id: str):
    # Imported here, not at the top: only the mazes need them, each only its own.
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ImportError(
            f"{env_id!r} needs {package}, which is not installed: "
            f'pip install "torchrl_edas[examples]" (or pip install {package})'
        ) from error


def gym_make(make_id: str, **kwargs) -> gym.Env:
    """``gym.make``, without the maze file gymnasium-robotics leaves in the temp folder.

    Its ``Maze.make_maze`` writes the maze's MJCF to a fresh ``ant_maze<time>.xml`` next to
    ``tempfile``'s files for every env and never removes it; the model is loaded by then.
    """
    env = gym.make(make_id, **kwargs)
    leftover = getattr(env.unwrapped, "tmp_xml_file_path", None)
    if leftover is not None:
        Path(leftover).unlink(missing_ok=True)
    return env


def resolve_env_id(env_id: str) -> tuple[str, str]:
    """``(backend, id to gym.make)`` of a Point Maze env id, or a ValueError naming it."""
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a string, got {type(env_id).__name__}")
    if env_id.startswith("PointMaze_"):
        gym.register_envs(_import("gymnasium_robotics", "gymnasium-robotics", env_id))
        make_id = env_id
        backend = "gymnasium"
    elif env_id.startswith("pointmaze-"):
        _import("ogbench", "ogbench", env_id)  # which registers the pointmaze-* envs
        parts = env_id.split("-")
        # OGBench names a dataset "<env>-<dataset type>-v0" and its env "<env>-v0".
        if len(parts) == 4 and parts[2] in OGBENCH_DATASET_TYPES:
            parts = [*parts[:2], parts[3]]
        if len(parts) != 3:
            raise ValueError(
                f"{env_id!r}: expected an OGBench 'pointmaze-<maze>-v0' env or a "
                f"'pointmaze-<maze>-<{'|'.join(OGBENCH_DATASET_TYPES)}>-v0' dataset id"
            )
        if parts[1] == "teleport":
            raise ValueError(
                f"{env_id!r}: the teleport maze is not supported (its teleporters are no "
                "walls: a cell planner cannot route through them and they break translations)"
            )
        make_id = "-".join(parts)
        backend = "ogbench"
    else:
        raise ValueError(
            f"{env_id!r} is no Point Maze env: expected a Gymnasium-Robotics id "
            "'PointMaze_<maze>-v3' (e.g. 'PointMaze_UMaze-v3') or an OGBench id "
            "'pointmaze-<maze>[-navigate]-v0' (e.g. 'pointmaze-medium-navigate-v0')"
        )
    if make_id not in gym.registry:
        raise ValueError(f"{env_id!r}: no env {make_id!r} is registered with gymnasium")
    return backend, make_id
