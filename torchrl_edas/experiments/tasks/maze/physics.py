"""The maze's simulator, stepped as the envs step, without their Python layers.

:class:`MazePhysics` steps ``batch`` MuJoCo states one env step at a time (what
:func:`~torchrl_edas.experiments.tasks.maze_dataset` collects with); :func:`cold_step` steps
many states once each, in C, from a cold solver start (what the ground truth replays).
"""

from __future__ import annotations

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from torchrl_edas.experiments.tasks.maze.envs import (
    GYMNASIUM_VELOCITY_LIMIT,
    OGBENCH_ACTION_SCALE,
)
from torchrl_edas.experiments.tasks.maze.task import MazeTask

__all__ = ["MazePhysics", "cold_step"]


class MazePhysics:
    """``batch`` MuJoCo states of the task's env model, stepped exactly as the env steps.

    Gymnasium's PointEnv: clip the action to [-1, 1] and the velocity to [-5, 5], set the
    controls, ``mj_step`` ``frame_skip`` times (its ``set_state`` before the step runs an
    ``mj_forward`` that changes no state, and its ``mj_rnePostConstraint`` after it only
    fills force quantities: both are left out). OGBench's PointEnv: move the position by
    ``0.2 * action`` (unclipped, as there), zero the velocity, ``mj_step`` ``frame_skip``
    times. tests/lab/test_maze.py checks the result bit for bit against the env's own step.
    """

    def __init__(self, task: MazeTask, batch: int) -> None:
        self.task, self.model = task, task._model
        self.data = [mujoco.MjData(self.model) for _ in range(batch)]

    def set_state(self, observation: np.ndarray) -> None:
        for data, obs in zip(self.data, observation, strict=True):
            mujoco.mj_resetData(self.model, data)
            data.qpos[:] = obs[:2]
            data.qvel[:] = obs[2:4] if len(obs) == 4 else 0.0
            mujoco.mj_forward(self.model, data)

    def step(self, action: np.ndarray) -> np.ndarray:
        """Applies ``action [batch, 2]``; returns the observations ``[batch, obs_dim]``."""
        gymnasium = self.task.backend == "gymnasium"
        out = np.empty((len(self.data), self.task.observation_dim))
        for i, (data, a) in enumerate(zip(self.data, action, strict=True)):
            if gymnasium:
                data.qvel[:] = np.clip(
                    data.qvel, -GYMNASIUM_VELOCITY_LIMIT, GYMNASIUM_VELOCITY_LIMIT
                )
                data.ctrl[:] = np.clip(a, -1.0, 1.0)
            else:
                data.qpos[:] = data.qpos + OGBENCH_ACTION_SCALE * a
                data.qvel[:] = 0.0
            mujoco.mj_step(self.model, data, nstep=self.task._frame_skip)
            out[i, :2] = data.qpos
            if gymnasium:
                out[i, 2:] = data.qvel
        return out


def cold_step(task: MazeTask, observation: np.ndarray, action: np.ndarray) -> np.ndarray:
    """One env step from each of ``observation [N, obs_dim]`` under ``action [N, 2]``, in
    C (``mujoco.rollout``), every step from a cold solver start (``qacc_warmstart = 0``):
    the result is a function of the state and the action alone."""
    model, n = task._model, len(observation)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = mujoco.MjData(model)
    template = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, template, spec)
    state = np.tile(template, (n, 1))
    # The full-physics state holds time, qpos, qvel, ... in the order of their mjtState bits.
    size = mujoco.mj_stateSize
    t, nq = size(model, mujoco.mjtState.mjSTATE_TIME), size(model, mujoco.mjtState.mjSTATE_QPOS)
    qpos, qvel = slice(t, t + nq), slice(t + nq, t + nq + model.nv)
    if task.backend == "gymnasium":
        state[:, qpos] = observation[:, :2]
        limit = GYMNASIUM_VELOCITY_LIMIT
        state[:, qvel] = np.clip(observation[:, 2:4], -limit, limit)
        control = np.clip(action, -1.0, 1.0)
    else:
        state[:, qpos] = observation[:, :2] + OGBENCH_ACTION_SCALE * action
        state[:, qvel] = 0.0
        control = np.zeros_like(action)  # OGBench never sets its motors' controls
    control = np.repeat(control[:, None], task._frame_skip, axis=1)
    states, _ = mj_rollout.rollout(
        model, data, state, control, initial_warmstart=np.zeros((n, model.nv))
    )
    last = states[:, -1]
    if task.backend == "gymnasium":
        return np.concatenate([last[:, qpos], last[:, qvel]], -1)
    return last[:, qpos].copy()
