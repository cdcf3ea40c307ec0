"""A TorchRL transform that turns any env exposing joint positions into a goal-reaching one."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_edas.experiments.tasks.base import GoalTask
from torchrl_edas.utils import make_generator

__all__ = ["GoalConditioning"]


class GoalConditioning(Transform):
    """Adds a goal to the observation and replaces the reward with the task's goal reward.

    For TorchRL's own dm_control wrapper: ``TransformedEnv(DMControlEnv("point_mass",
    "easy"), GoalConditioning(PointMassTask()))``. At reset the goal is the one the reset
    tensordict carries under ``goal_key``, else a draw from ``goal_sampler``; it is carried
    through every step. The reward becomes ``task.reward(next position, goal)`` and a
    ``success_key`` flag is added. (:class:`GoalEnv` does the same in one batched env whose
    start states can be set; this transform keeps the wrapped env's own starts and time limit,
    1000 steps for the dm_control suite.)

    Args:
        task: the :class:`GoalTask`.

    Keyword Args:
        goal_sampler: ``f(n, generator=g) -> goals [n, d]``; default the task's train goals.
        position_key, goal_key, success_key, reward_key: where the entries live.
        seed: seeds the goal draws.

    Examples:
        >>> import torch
        >>> from torchrl.envs import DMControlEnv, TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_edas.experiments.tasks import PointMassTask
        >>> task = PointMassTask()
        >>> sampler = lambda n, generator: task.sample_goals(n, split="test", generator=generator)
        >>> env = TransformedEnv(
        ...     DMControlEnv("point_mass", "easy"), GoalConditioning(task, goal_sampler=sampler))
        >>> check_env_specs(env, seed=0)
        >>> td = env.rollout(5)
        >>> expected = task.reward(td["next", "position"], td["goal"])
        >>> torch.equal(td["next", "reward"], expected)
        True
    """

    def __init__(
        self,
        task: GoalTask,
        *,
        goal_sampler: Callable[..., torch.Tensor] | None = None,
        position_key: NestedKey = "position",
        goal_key: NestedKey = "goal",
        success_key: NestedKey = "success",
        reward_key: NestedKey = "reward",
        seed: int | None = None,
    ) -> None:
        super().__init__(in_keys=[position_key], out_keys=[goal_key, success_key, reward_key])
        self.task = task
        self.goal_sampler = goal_sampler or task.sample_goals
        self.position_key, self.goal_key = position_key, goal_key
        self.success_key, self.reward_key = success_key, reward_key
        self.rng = make_generator(seed=seed)

    def _score(self, td: TensorDictBase, goal: torch.Tensor) -> torch.Tensor:
        position = td.get(self.position_key)
        td.set(self.goal_key, goal)
        near = self.task.distance(position, goal) < self.task.success_radius
        td.set(self.success_key, near.unsqueeze(-1))
        return self.task.reward(position, goal)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        position = tensordict_reset.get(self.position_key)
        given = None if tensordict is None else tensordict.get(self.goal_key, None)
        if given is None:
            n = max(tensordict_reset.batch_size.numel(), 1)
            drawn = self.goal_sampler(n, generator=self.rng)
            given = drawn.reshape(position.shape)
        elif given.shape != position.shape:
            raise ValueError(
                f"the reset goal {self.goal_key!r} has shape {tuple(given.shape)}, expected "
                f"{tuple(position.shape)} like {self.position_key!r}"
            )
        self._score(tensordict_reset, given.to(position.dtype))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        reward = self._score(next_tensordict, tensordict.get(self.goal_key))
        next_tensordict.set(self.reward_key, reward.to(next_tensordict.get(self.reward_key)))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        position = observation_spec[self.position_key]
        observation_spec[self.goal_key] = Unbounded(position.shape, dtype=position.dtype)
        observation_spec[self.success_key] = Binary(
            n=1, shape=(*position.shape[:-1], 1), dtype=torch.bool
        )
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        # The goal is state as well as observation: TransformedEnv.reset only passes state
        # entries on, and a reset tensordict's goal must reach ``_reset``.
        position = self.parent.full_observation_spec[self.position_key]
        input_spec["full_state_spec"][self.goal_key] = Unbounded(
            position.shape, dtype=position.dtype
        )
        return input_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("GoalConditioning is an env transform; append it to a TransformedEnv")
