"""A batched goal-conditioned TorchRL environment over dm_control physics."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_edas.experiments.tasks.base import GoalTask
from torchrl_edas.experiments.tasks.physics import BatchedPhysics
from torchrl_edas.utils import make_generator

__all__ = ["GoalEnv"]

Sampler = Callable[..., torch.Tensor]


class GoalEnv(EnvBase):
    """A goal-reaching version of a dm_control task, ``batch_size`` copies stepped at once.

    Observations: the joint positions (``position_key``), velocities (``velocity_key``),
    the goal (``goal_key``, in joint-position coordinates) and a ``success_key`` flag
    (within ``task.success_radius`` of the goal). Reward ``task.reward(next position,
    goal)``. Episodes never terminate (reach *and stay*) and are truncated after
    ``max_steps``, so no dm_control time limit (1000 steps) ever resets one behind the
    user's back. The physics is the suite's own compiled model (:class:`BatchedPhysics`),
    compiled once for all ``batch_size`` copies instead of once per ``DMControlEnv``
    (docs/design-notes-lab.md, "Building and stepping many MuJoCo states").

    ``reset()`` draws starts from ``start_sampler`` and goals from ``goal_sampler``;
    ``reset(td, set_state=True)`` takes whichever of the position, velocity and goal
    entries ``td`` holds instead (the others are still drawn).

    Args:
        task: the :class:`GoalTask` (e.g. ``PointMassTask()``).

    Keyword Args:
        batch_size: ``()`` or ``(B,)``.
        max_steps: episode length before truncation.
        goal_sampler: ``f(n, generator=g) -> goals [n, d]``; default the task's train goals.
        start_sampler: ``f(n, generator=g) -> (position, velocity)``; default the task's.
        dtype: dtype of observations, actions and rewards (dm_control's float64 by default).
        position_key, velocity_key, goal_key, success_key: where the entries live.
        seed: seeds the samplers' generator (``set_seed`` does too).

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_edas.experiments.tasks import GoalEnv, PointMassTask
        >>> env = GoalEnv(PointMassTask(), batch_size=(3,), max_steps=5, seed=0)
        >>> check_env_specs(env)
        >>> td = env.rollout(10)
        >>> td.batch_size, bool(td["next", "truncated"][:, -1].all())
        (torch.Size([3, 5]), True)
    """

    _supports_set_state = True

    def __init__(
        self,
        task: GoalTask,
        *,
        batch_size: tuple[int, ...] | torch.Size = (),
        max_steps: int = 300,
        goal_sampler: Sampler | None = None,
        start_sampler: Sampler | None = None,
        dtype: torch.dtype = torch.float64,
        position_key: NestedKey = "position",
        velocity_key: NestedKey = "velocity",
        goal_key: NestedKey = "goal",
        success_key: NestedKey = "success",
        seed: int | None = None,
    ) -> None:
        batch_size = torch.Size(batch_size)
        if len(batch_size) > 1:
            raise ValueError(f"batch_size must be () or (B,), got {tuple(batch_size)}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype, got {dtype}")
        super().__init__(batch_size=batch_size)
        self.task, self.max_steps, self._dtype = task, max_steps, dtype
        self.goal_sampler = goal_sampler or task.sample_goals
        self.start_sampler = start_sampler or task.sample_starts
        self.position_key, self.velocity_key = position_key, velocity_key
        self.goal_key, self.success_key = goal_key, success_key
        self.physics = BatchedPhysics(task.domain, task.task, batch=max(batch_size.numel(), 1))
        self._goal = torch.zeros(self.physics.batch, task.position_dim, dtype=torch.float64)
        self._steps = torch.zeros(self.physics.batch, dtype=torch.int64)
        self._make_specs()
        self._set_seed(seed)

    def _make_specs(self) -> None:
        b, d, nv = self.batch_size, self.task.position_dim, self.physics.nv
        self.observation_spec = Composite(
            {
                self.position_key: Unbounded((*b, d), dtype=self._dtype),
                self.velocity_key: Unbounded((*b, nv), dtype=self._dtype),
                self.goal_key: Unbounded((*b, d), dtype=self._dtype),
                self.success_key: Binary(n=1, shape=(*b, 1), dtype=torch.bool),
            },
            shape=b,
        )
        self.action_spec = Bounded(-1.0, 1.0, (*b, self.physics.nu), dtype=self._dtype)
        self.reward_spec = Unbounded((*b, 1), dtype=self._dtype)
        flag = Categorical(2, (*b, 1), dtype=torch.bool)
        self.full_done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=b
        )

    def _set_seed(self, seed: int | None) -> None:
        self.rng = make_generator(seed=seed)

    def _flat(self, td: TensorDictBase, key: NestedKey, width: int) -> torch.Tensor:
        value = td.get(key).to(torch.float64).reshape(self.physics.batch, -1)
        if value.shape[-1] != width:
            raise ValueError(f"{key!r} must have {width} features, got {tuple(value.shape)}")
        return value

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        given = tensordict if tensordict is not None and kwargs.get("set_state") else None
        mask = torch.ones(self.physics.batch, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict:
            mask = tensordict.get("_reset").reshape(-1)
        index = mask.nonzero().squeeze(-1)
        n = len(index)
        position, velocity = self.start_sampler(n, generator=self.rng)
        goal = self.goal_sampler(n, generator=self.rng)
        if given is not None:
            if self.position_key in given.keys(True):
                position = self._flat(given, self.position_key, self.task.position_dim)[index]
            if self.velocity_key in given.keys(True):
                velocity = self._flat(given, self.velocity_key, self.physics.nv)[index]
            if self.goal_key in given.keys(True):
                goal = self._flat(given, self.goal_key, self.task.position_dim)[index]
        if goal.shape != (n, self.task.position_dim):
            raise ValueError(
                f"goals must be [{n}, {self.task.position_dim}], got {tuple(goal.shape)} "
                "(from goal_sampler or the reset tensordict)"
            )
        self.physics.set_state(position.numpy(), velocity.numpy(), index=index.tolist())
        self._goal[index] = goal.to(torch.float64)
        self._steps[index] = 0
        out = self._observe()
        for key in self.done_keys:
            out.set(key, torch.zeros((*self.batch_size, 1), dtype=torch.bool))
        return out

    def _observe(self) -> TensorDictBase:
        qpos, qvel = self.physics.state()
        position = torch.from_numpy(qpos)
        success = self.task.distance(position, self._goal) < self.task.success_radius

        def shaped(x: torch.Tensor) -> torch.Tensor:
            return x.reshape(*self.batch_size, x.shape[-1])

        return TensorDict(
            {
                self.position_key: shaped(position.to(self._dtype)),
                self.velocity_key: shaped(torch.from_numpy(qvel).to(self._dtype)),
                self.goal_key: shaped(self._goal.to(self._dtype)),
                self.success_key: shaped(success.unsqueeze(-1)),
            },
            batch_size=self.batch_size,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        if action.shape != self.action_spec.shape:
            raise ValueError(
                f"{self.action_key!r} must have shape {tuple(self.action_spec.shape)}, "
                f"got {tuple(action.shape)}"
            )
        self.physics.step(action.detach().to(torch.float64).reshape(self.physics.batch, -1))
        self._steps += 1
        out = self._observe()
        position = out.get(self.position_key)
        out.set(self.reward_key, self.task.reward(position, out.get(self.goal_key)))
        truncated = (self._steps >= self.max_steps).reshape(*self.batch_size, 1)
        out.set("truncated", truncated)
        out.set("terminated", torch.zeros_like(truncated))
        out.set("done", truncated.clone())
        return out
