"""The simulator's ground truth on translated transitions: is each one the env can make?

:func:`translation_error` replays translated transitions in the simulator,
:func:`translation_validity` adds that the ball must be in a free cell, and
:func:`replay_translations` measures an augmentation (a replay buffer's batches, translated)
with both: the check that every maze experiment and benchmark runs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_edas.experiments.tasks.maze.envs import GYMNASIUM_VELOCITY_LIMIT
from torchrl_edas.experiments.tasks.maze.physics import cold_step
from torchrl_edas.experiments.tasks.maze.task import MazeTask, check_last_dim

__all__ = [
    "TranslationReplay",
    "clip_erased",
    "replay_translations",
    "translation_admissible",
    "translation_error",
    "translation_validity",
]


def _offsets(task: MazeTask, data: TensorDictBase, offsets: torch.Tensor) -> torch.Tensor:
    """``offsets`` checked against ``data`` and widened to ``[N, obs_dim]`` float64."""
    if data.batch_dims != 1:
        raise ValueError(
            f"data must have one batch dimension, got batch_size {tuple(data.batch_size)}"
        )
    check_last_dim(data.get("observation"), task.observation_dim, "data['observation']")
    n = data.batch_size[0]
    offsets = torch.as_tensor(offsets, dtype=torch.float64)
    if offsets.shape == (n, 2) and task.observation_dim == 4:
        offsets = torch.cat([offsets, offsets.new_zeros(n, 2)], -1)
    if offsets.shape != (n, task.observation_dim):
        raise ValueError(
            f"offsets must be [{n}, {task.observation_dim}] (or [{n}, 2], positions only) "
            f"for {n} transitions, got {tuple(offsets.shape)}"
        )
    return offsets


def translation_error(
    task: MazeTask, data: TensorDictBase, offsets: torch.Tensor, *, chunk: int = 65536
) -> torch.Tensor:
    """How far the translated transitions are from the simulator's: float64 ``[N]``.

    For each transition ``(s, a, s')`` of ``data`` (keys ``"observation"``, ``"action"``,
    ``("next", "observation")``) and offset ``u`` (``[N, obs_dim]``, or ``[N, 2]`` for
    positions only), the simulator is set to ``s + u`` (``qpos = x, y + u[:2]``, ``qvel =
    vx, vy + u[2:]``), steps once under ``a`` as the env steps (same clipping, same frame
    skip; from a cold solver start), and the result is compared with ``s' + u``: the
    largest absolute difference over the state's coordinates. ``chunk`` transitions go to
    ``mujoco.rollout`` at a time.

    Examples:
        >>> task = MazeTask("PointMaze_Open-v3")
        >>> from torchrl_edas.experiments.tasks import maze_dataset
        >>> data = maze_dataset("PointMaze_Open-v3", 1, steps=20)
        >>> error = translation_error(task, data, torch.zeros(20, 4, dtype=torch.float64))
        >>> float(error.max()) < 1e-12
        True
    """
    offsets = _offsets(task, data, offsets)
    start = (data.get("observation").to(torch.float64) + offsets).numpy()
    action = data.get("action").to(torch.float64).numpy()
    target = (data.get(("next", "observation")).to(torch.float64) + offsets).numpy()
    errors = [np.zeros(0)]
    for i in range(0, len(start), chunk):
        step = cold_step(task, start[i : i + chunk], action[i : i + chunk])
        errors.append(np.abs(step - target[i : i + chunk]).max(-1))
    return torch.from_numpy(np.concatenate(errors))


def translation_admissible(
    task: MazeTask, data: TensorDictBase, offsets: torch.Tensor
) -> torch.Tensor:
    """Whether both translated states of each transition have the ball's centre in a free
    cell: bool ``[N]``, the second condition of :func:`translation_validity`.

    Examples:
        >>> task = MazeTask("PointMaze_Open-v3")
        >>> from torchrl_edas.experiments.tasks import maze_dataset
        >>> data = maze_dataset("PointMaze_Open-v3", 1, steps=20)
        >>> far = torch.tensor([100.0, 0.0]).expand(20, 2)  # outside the maze
        >>> translation_admissible(task, data, far).any().item()
        False
    """
    offsets = _offsets(task, data, offsets)
    free = [
        task.in_free_cell(data.get(key).to(torch.float64)[:, :2] + offsets[:, :2])
        for key in ("observation", ("next", "observation"))
    ]
    return free[0] & free[1]


def clip_erased(task: MazeTask, data: TensorDictBase, offsets: torch.Tensor) -> torch.Tensor:
    """The part of each velocity offset the env's speed clip erases: float64 ``[N]``, the
    largest over the velocity's coordinates of ``|clip(v + du) - clip(v) - du|`` (zero for
    OGBench's point, which has no velocity, and wherever the clip does not bind).

    Gymnasium's PointMaze clips the velocity to [-5, 5] before each step, and a step can
    end faster than that: from such a state the env steps from the clipped velocity, so an
    offset of it changes nothing and ``s' + u`` differs from the env's next state by the
    offset itself, which no wall did.

    Examples:
        >>> task = MazeTask("PointMaze_Open-v3")
        >>> from tensordict import TensorDict
        >>> data = TensorDict({"observation": torch.tensor([[0.0, 0.0, 5.5, 1.0]])}, [1])
        >>> clip_erased(task, data, torch.tensor([[0.0, 0.0, 0.125, 0.125]])).tolist()
        [0.125]
    """
    offsets = _offsets(task, data, offsets)
    if task.backend != "gymnasium":
        return offsets.new_zeros(len(offsets))
    v = data.get("observation").to(torch.float64)[:, 2:4]
    du, limit = offsets[:, 2:4], GYMNASIUM_VELOCITY_LIMIT
    kept = (v + du).clamp(-limit, limit) - v.clamp(-limit, limit)
    return (kept - du).abs().amax(-1)


def translation_validity(
    task: MazeTask, data: TensorDictBase, offsets: torch.Tensor, *, atol: float = 1e-5
) -> torch.Tensor:
    """Whether each translated transition is one the env can make: bool ``[N]``.

    Valid when the simulator reproduces it, ``translation_error(task, data, offsets) <=
    atol`` (see :func:`translation_error`), and both translated states are ones the ball
    can be in: its centre in a free cell of the maze. The second condition is needed: the
    simulator alone lets a ball whose centre sits deep inside a wall block move freely (the
    nearest face of the block is then its bottom, at the height of the ball's centre, and
    the contact pushes along z only), and a ball outside the maze is in free space.

    Why ``atol = 1e-5``: the errors fall in two groups, far apart. Translations that keep
    the ball in free space reproduce the data to rounding; so do untranslated transitions,
    up to the small difference wall contacts make between the env's solver (which starts
    from the previous step's accelerations) and the check's (which starts from zero). A
    translation that changes a contact (a ball pushed into a wall, or one pulled off it)
    changes the step by orders of magnitude more, and a velocity offset ``du`` by about
    ``dt * du``: damping and the position update both see it. ``1e-5`` sits in the gap
    (tests/lab/test_maze.py checks both sides of it).

    Where the env's speed clip binds (Gymnasium's ball ends some steps faster than 5, 5-6% of
    a large maze's data), the clip erases a velocity offset (:func:`clip_erased`, ``e``): the
    next velocity then misses ``s' + u`` by about ``e`` where a free step misses it by ``dt *
    e``. The tolerance grows by ``(1 - dt) * e`` there (``dt`` the env's step time), so
    both are judged alike: the certified box's ~1e-4 velocity offsets pass where the clip
    binds as where it does not, and a velocity offset of 0.1 fails on both.

    Examples:
        >>> task = MazeTask("PointMaze_Open-v3")
        >>> from torchrl_edas.experiments.tasks import maze_dataset
        >>> data = maze_dataset("PointMaze_Open-v3", 1, steps=20)
        >>> velocity = torch.tensor([0.0, 0.0, 0.1, 0.0], dtype=torch.float64).expand(20, 4)
        >>> bool(translation_validity(task, data, torch.zeros(20, 4)).all())
        True
        >>> bool(translation_validity(task, data, velocity).any())
        False
    """
    if atol <= 0:
        raise ValueError(f"atol must be > 0, got {atol}")
    offsets = _offsets(task, data, offsets)
    admissible = translation_admissible(task, data, offsets)
    dt = task._model.opt.timestep * task._frame_skip
    tolerance = atol + (1 - dt) * clip_erased(task, data, offsets)
    return (translation_error(task, data, offsets) <= tolerance) & admissible


@dataclasses.dataclass
class TranslationReplay:
    """What :func:`replay_translations` found, per drawn transition and per translated one.

    Attributes:
        translated: bool ``[N]``, whether each drawn transition was translated (a non-zero
            offset), over all batches in the order drawn.
        valid: bool ``[M]``, whether each translated transition is physically valid
            (:func:`translation_validity`), ``M = translated.sum()``.
        augmented: the ``M`` translated transitions as the augmentation wrote them.
    """

    translated: torch.Tensor
    valid: torch.Tensor
    augmented: TensorDictBase

    def rates(self) -> dict[str, float | int]:
        """``{"valid", "translated", "checked"}``: the share of the translated transitions
        that are valid, the share of the drawn ones that were translated, and ``M``."""
        return {
            "valid": self.valid.double().mean().item(),
            "translated": self.translated.double().mean().item(),
            "checked": len(self.valid),
        }


def replay_translations(
    task: MazeTask,
    sample: Callable[[], TensorDictBase],
    augment: Callable[[TensorDictBase], TensorDictBase],
    batches: int,
    *,
    offset_key: NestedKey = ("edas", "offset", "observation"),
) -> TranslationReplay:
    """The simulator's ground truth on an augmentation: ``batches`` batches drawn by
    ``sample()``, each translated by ``augment`` (on a copy), and every translated
    transition replayed in the simulator (:func:`translation_validity`).

    A transition counts as translated when its recorded offset (``offset_key``, where
    :class:`~torchrl_edas.EquivariantAugment` records the observation's) is non-zero; one an
    augmentation's validity check rejected and left untranslated is not replayed. The
    draws happen in this order, batch after batch: ``sample()``, then ``augment``, so the
    same seeded buffer and augmentation give the same result.

    Args:
        task: the :class:`MazeTask` the data come from.
        sample: draws one batch of transitions ``[B]`` (e.g. a replay buffer's ``sample``).
        augment: translates a batch and records its offsets (e.g. an ``EquivariantAugment``).
        batches: how many batches.

    Examples:
        >>> from torchrl_edas import EquivariantAugment, TranslationBounds
        >>> task = MazeTask("PointMaze_Open-v3")
        >>> from torchrl_edas.experiments.tasks import maze_dataset
        >>> data = maze_dataset("PointMaze_Open-v3", 2, steps=10)
        >>> batch = data[torch.tensor([0, 10, 1, 11, 2, 12, 3, 13])]  # both trajectories
        >>> bounds = TranslationBounds({"observation": ([0.0] * 4, [0.0] * 4)})
        >>> replay = replay_translations(task, lambda: batch, EquivariantAugment(
        ...     bounds, goal_keys={"desired_goal": ("observation", [0, 1])}), batches=2)
        >>> replay.rates()  # zero offsets: nothing is translated, nothing replayed
        {'valid': nan, 'translated': 0.0, 'checked': 0}
    """
    if not (isinstance(batches, int) and batches > 0):
        raise ValueError(f"batches must be a positive integer, got {batches!r}")
    translated, valid, augmented = [], [], []
    for _ in range(batches):
        raw = sample()
        batch = augment(raw.clone())
        offset = batch.get(offset_key)
        moved = (offset != 0).any(-1)
        valid.append(translation_validity(task, raw[moved], offset[moved]))
        translated.append(moved)
        augmented.append(batch[moved])
    return TranslationReplay(torch.cat(translated), torch.cat(valid), torch.cat(augmented))
