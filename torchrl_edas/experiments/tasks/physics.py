"""Many copies of one dm_control model, stepped together: cheap to build, cheap to step."""

from __future__ import annotations

import mujoco
import numpy as np
from dm_control import suite

__all__ = ["BatchedPhysics"]


class BatchedPhysics:
    """``batch`` MuJoCo states sharing the compiled model of one dm_control suite task.

    The suite's XML is parsed and compiled once; each of the ``batch`` copies is one
    ``MjData`` of that model (what each costs: docs/design-notes-lab.md, "Building and stepping
    many MuJoCo states").
    Stepping calls ``mujoco.mj_step`` directly, which is what dm_control's
    ``Physics.step`` does for these tasks (one physics step per control step: the suite's
    point mass and reacher have ``timestep = control_timestep = 0.02`` s).

    Args:
        domain: dm_control suite domain, e.g. ``"point_mass"``.
        task: dm_control suite task, e.g. ``"easy"``.
        batch: how many independent states to hold.

    Examples:
        >>> import numpy as np
        >>> physics = BatchedPhysics("point_mass", "easy", batch=3)
        >>> physics.set_state(np.zeros((3, 2)), np.zeros((3, 2)))
        >>> qpos, qvel = physics.step(np.ones((3, 2)))
        >>> qpos.shape, bool((qvel > 0).all())
        ((3, 2), True)
    """

    def __init__(self, domain: str, task: str, *, batch: int) -> None:
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        env = suite.load(domain, task)
        self.model: mujoco.MjModel = env.physics.model.ptr
        self.control_timestep = float(env.control_timestep())
        n_sub_steps = round(self.control_timestep / self.model.opt.timestep)
        if n_sub_steps != 1:
            raise ValueError(f"{domain}/{task}: {n_sub_steps} physics steps per control step")
        self.batch = batch
        self.nq, self.nv, self.nu = self.model.nq, self.model.nv, self.model.nu
        self.data = [mujoco.MjData(self.model) for _ in range(batch)]

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray, index=None) -> None:
        """Sets joint positions ``[k, nq]`` and velocities ``[k, nv]`` of copies ``index``."""
        index = range(self.batch) if index is None else [int(i) for i in index]
        qpos, qvel = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
        if qpos.shape != (len(index), self.nq) or qvel.shape != (len(index), self.nv):
            raise ValueError(
                f"expected qpos [{len(index)}, {self.nq}] and qvel [{len(index)}, {self.nv}], "
                f"got {tuple(qpos.shape)} and {tuple(qvel.shape)}"
            )
        for row, i in enumerate(index):
            data = self.data[i]
            mujoco.mj_resetData(self.model, data)
            data.qpos[:] = qpos[row]
            data.qvel[:] = qvel[row]
            mujoco.mj_forward(self.model, data)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions ``[batch, nq]`` and velocities ``[batch, nv]`` (float64 copies)."""
        return (
            np.stack([d.qpos.copy() for d in self.data]),
            np.stack([d.qvel.copy() for d in self.data]),
        )

    def step(self, ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Applies ``ctrl [batch, nu]`` for one control step; returns the new state.

        Controls outside the actuators' ``ctrlrange`` are clamped by MuJoCo, as in dm_control.
        """
        ctrl = np.asarray(ctrl, np.float64)
        if ctrl.shape != (self.batch, self.nu):
            raise ValueError(f"expected ctrl [{self.batch}, {self.nu}], got {tuple(ctrl.shape)}")
        for data, u in zip(self.data, ctrl, strict=True):
            data.ctrl[:] = u
            mujoco.mj_step(self.model, data)
        return self.state()
