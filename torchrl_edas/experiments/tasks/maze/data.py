"""Point Maze datasets in the coverage setting: the noisy expert, simulated as the env steps."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.experiments.tasks.datasets import STEP_KEY, TRAJ_KEY, _cached
from torchrl_edas.experiments.tasks.maze.physics import MazePhysics
from torchrl_edas.experiments.tasks.maze.task import MazeTask, maze_expert_policy

__all__ = ["maze_dataset"]


def _collect(
    task: MazeTask,
    goals: torch.Tensor,
    starts: torch.Tensor,
    *,
    steps: int,
    noise_std: float,
    generator: torch.Generator,
    progress: bool,
) -> TensorDict:
    n = len(goals)
    controller = maze_expert_policy(task, noise_std=noise_std, generator=generator).module
    physics = MazePhysics(task, n)
    observation = starts.numpy().copy()
    physics.set_state(observation)
    observations, actions = [observation], []
    for _ in tqdm(range(steps), desc=f"collect {task.env_id}", disable=not progress):
        action = controller(torch.from_numpy(observation), goals).numpy()
        observation = physics.step(action)
        actions.append(action)
        observations.append(observation)
    obs = torch.from_numpy(np.stack(observations, 1))  # [n, steps + 1, obs_dim]
    goal = goals[:, None].expand(n, steps, 2).clone()
    now, later = obs[:, :-1], obs[:, 1:]
    done = torch.zeros(n, steps, 1, dtype=torch.bool)
    done[:, -1] = True
    data = TensorDict(
        {
            "observation": now,
            "achieved_goal": now[..., :2].clone(),
            "desired_goal": goal,
            "action": torch.from_numpy(np.stack(actions, 1)),
            "next": {
                "observation": later,
                "achieved_goal": later[..., :2].clone(),
                "desired_goal": goal.clone(),
                "reward": task.reward(later[..., :2], goal),
                "done": done,
                "terminated": torch.zeros_like(done),
                "truncated": done.clone(),
            },
            TRAJ_KEY: torch.arange(n).unsqueeze(-1).expand(n, steps).clone(),
            STEP_KEY: torch.arange(steps).expand(n, steps).unsqueeze(-1).clone(),
        },
        batch_size=[n, steps],
    )
    return data.reshape(-1)


def maze_dataset(
    env_id: str,
    num_trajectories: int = 100,
    *,
    seed: int = 0,
    steps: int | None = None,
    noise_std: float = 0.5,
    cache_dir: str | Path | None = None,
    task: MazeTask | None = None,
    progress: bool = False,
) -> TensorDictBase:
    """A Point Maze dataset in the coverage setting: every trajectory ends at rest on a goal
    in a train goal cell, starting anywhere (``task.start_region``).

    Goals from ``task.sample_goals(split="train")``, starts from ``task.sample_starts``, at
    rest; the noisy expert (:func:`maze_expert_policy` with ``noise_std``) drives each
    trajectory for ``steps`` steps, simulated as the env steps (the env's MuJoCo model, one
    state per trajectory, the env's frame skip and clipping), without the env's Python
    layers. Rewards are the env's sparse reward (:meth:`MazeTask.reward`); nothing
    terminates (Gymnasium's PointMaze is a continuing task) and each trajectory is
    truncated at its last step. float64 throughout.

    Args:
        env_id: the env id (see :class:`MazeTask`).
        num_trajectories: how many trajectories.

    Keyword Args:
        seed: seeds goals, starts and noise; the same seed gives the same data.
        steps: transitions per trajectory (default: the env's episode length).
        noise_std: the expert's action noise far from the goal.
        cache_dir: if given, the data is saved there (memmap with a manifest) on the first
            call and loaded from there on the next ones.
        task: a configured :class:`MazeTask` of ``env_id`` (default ``MazeTask(env_id)``).
        progress: show a progress bar.

    Returns:
        A TensorDict of batch ``[num_trajectories * steps]`` with ``"observation"``
        ``[obs_dim]``, ``"achieved_goal"`` ``[2]``, ``"desired_goal"`` ``[2]``, ``"action"``
        ``[2]``, ``("next", ...)`` of the first three, ``("next", "reward")``,
        ``("next", "done"/"terminated"/"truncated")``, ``("collector", "traj_ids")`` and
        ``"step_count"``, trajectory after trajectory.

    Examples:
        >>> data = maze_dataset("PointMaze_UMaze-v3", 2, steps=200)
        >>> data.batch_size, data["observation"].shape, data["next", "reward"].dtype
        (torch.Size([400]), torch.Size([400, 4]), torch.float64)
        >>> task = MazeTask("PointMaze_UMaze-v3")
        >>> end = data["next", "achieved_goal"].reshape(2, 200, 2)[:, -1]
        >>> (task.xy_to_cell(end)[:, None] == task.train_cells).all(-1).any(-1).tolist()
        [True, True]
    """
    task = MazeTask(env_id) if task is None else task
    if task.env_id != env_id:
        raise ValueError(f"task is for {task.env_id!r}, not for env_id={env_id!r}")
    steps = task.max_episode_steps if steps is None else steps
    if not (isinstance(num_trajectories, int) and num_trajectories > 0):
        raise ValueError(f"num_trajectories must be a positive integer, got {num_trajectories!r}")
    if not (isinstance(steps, int) and steps > 0):
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if noise_std < 0:
        raise ValueError(f"noise_std must be >= 0, got {noise_std}")
    seeds = Seeds(seed)
    goals = task.sample_goals(
        num_trajectories, split="train", generator=seeds.generator("data/goals")
    )
    starts = task.sample_starts(num_trajectories, generator=seeds.generator("data/starts"))
    tag = hashlib.sha1(repr(task).encode()).hexdigest()[:10]
    name = f"maze-{env_id}-n{num_trajectories}-s{seed}-T{steps}-noise{noise_std}-{tag}"
    return _cached(
        name,
        cache_dir,
        lambda: _collect(
            task,
            goals,
            starts,
            steps=steps,
            noise_std=noise_std,
            generator=seeds.generator("data/actions"),
            progress=progress,
        ),
    )
