"""Hindsight goal relabelling for offline data, as a transform that runs before augmentation."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from torchrl.data.replay_buffers.her import HindsightStrategy
from torchrl.envs.transforms import Transform

from torchrl_edas.data import chunks
from torchrl_edas.utils import key_str

__all__ = ["HindsightRelabel"]

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _next(key: NestedKey) -> NestedKey:
    return unravel_key(("next", key))


class HindsightRelabel(Transform):
    """Replaces the goal of sampled transitions with a state achieved later in the same trajectory.

    A replay-buffer transform for offline data. Append it *before*
    :class:`~torchrl_edas.EquivariantAugment`: it relabels the raw (untranslated) sample
    first, and the augmentation then translates state, next state and the new goal by one
    offset, so relabelled and translated samples stay consistent. (TorchRL's
    ``HERReplayBuffer`` relabels *after* the buffer's transforms, so a translated sample
    would get an untranslated goal back.)

    A replay buffer runs its transforms before it writes the sampled storage indices into
    the batch, so a sample is located in its trajectory by two entries that travel with the
    data: the trajectory id (``traj_key``) and the step within it (``step_key``, as TorchRL's
    ``StepCounter`` writes it). Later achieved states are read from ``source``, the dataset
    the buffer holds (trajectories in any order, each with steps ``0 .. L-1``).

    With probability ``ratio`` a sampled element gets the new goal
    ``source[("next", achieved_key)]`` at a step chosen by ``strategy`` (TorchRL's
    :class:`~torchrl.data.replay_buffers.her.HindsightStrategy`): ``"future"`` (uniform over
    this step and the later ones of the trajectory), ``"final"`` (its last step),
    ``"episode"`` (any of its steps) or ``"random"`` (any transition of ``source``). The
    goal is written to ``goal_key`` and, where the batch has it, ``("next", goal_key)``, and
    the reward of relabelled elements is recomputed as
    ``reward_fn(batch[("next", achieved_key)], new_goal)``. Others pass through unchanged.
    The mask of the last call is :attr:`last_relabelled`. Identity on ``extend``.

    Args:
        source: the offline dataset (a TensorDict with batch ``[N]``); only its
            ``("next", achieved_key)``, ``traj_key`` and ``step_key`` entries are kept. A
            source stored in order (each trajectory's steps ``0 .. L-1``, trajectories by
            increasing id) is read in place, its achieved states not copied: a memory-mapped
            one stays on disk, and later changes to it are seen.

    Keyword Args:
        reward_fn: ``reward_fn(achieved, goal) -> reward [..., 1]``, e.g. ``task.reward``.
        ratio: probability that a sampled element is relabelled.
        strategy: ``"future"``, ``"final"``, ``"episode"`` or ``"random"``.
        achieved_key: the state entry a goal is compared with (its ``("next", ...)`` value
            is the achieved state).
        goal_key, reward_key, traj_key, step_key: where those entries live.
        generator: a ``torch.Generator`` for reproducible relabelling.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_edas import HindsightRelabel
        >>> def reward(achieved, goal):  # 1 within 0.03 of the goal
        ...     return ((achieved - goal).norm(dim=-1, keepdim=True) < 0.03).float()
        >>> traj, step = torch.arange(4).repeat_interleave(25), torch.arange(25).repeat(4)
        >>> position = torch.stack([0.01 * step, 0.1 * traj], -1)  # x: time, y: trajectory
        >>> achieved, goal = position + torch.tensor([0.01, 0.0]), torch.zeros(100, 2)
        >>> data = TensorDict(
        ...     {"position": position, "goal": goal, "step_count": step.unsqueeze(-1),
        ...      "collector": {"traj_ids": traj},
        ...      "next": {"position": achieved, "goal": goal, "reward": reward(achieved, goal)}},
        ...     batch_size=[100],
        ... )
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=16)
        >>> _ = rb.extend(data)
        >>> relabel = HindsightRelabel(data, reward_fn=reward, ratio=1.0,
        ...                            generator=torch.Generator().manual_seed(0))
        >>> _ = rb.append_transform(relabel)
        >>> batch = rb.sample()
        >>> bool(relabel.last_relabelled.all()), bool((batch["goal"] != 0).any())
        (True, True)
        >>> # each new goal is a later achieved state of the sample's own trajectory
        >>> bool((batch["goal"][:, 0] > batch["position"][:, 0]).all())
        True
        >>> torch.equal(batch["goal"][:, 1], batch["position"][:, 1])
        True
        >>> torch.equal(batch["next", "reward"], reward(batch["next", "position"], batch["goal"]))
        True
    """

    def __init__(
        self,
        source: TensorDictBase,
        *,
        reward_fn: RewardFn,
        ratio: float = 0.5,
        strategy: str | HindsightStrategy = "future",
        achieved_key: NestedKey = "position",
        goal_key: NestedKey = "goal",
        reward_key: NestedKey = ("next", "reward"),
        traj_key: NestedKey = ("collector", "traj_ids"),
        step_key: NestedKey = "step_count",
        generator: torch.Generator | None = None,
    ) -> None:
        if not callable(reward_fn):
            raise TypeError(f"reward_fn must be callable, got {type(reward_fn)}")
        if not (isinstance(ratio, (int, float)) and 0.0 <= ratio <= 1.0):
            raise ValueError(f"ratio must be a probability in [0, 1], got {ratio!r}")
        try:
            strategy = HindsightStrategy(strategy)
        except ValueError:
            names = [s.value for s in HindsightStrategy]
            raise ValueError(f"strategy must be one of {names}, got {strategy!r}") from None
        self.goal_key, self.reward_key = unravel_key(goal_key), unravel_key(reward_key)
        self.achieved_key = unravel_key(achieved_key)
        self.traj_key, self.step_key = unravel_key(traj_key), unravel_key(step_key)
        keys = [self.goal_key, _next(self.goal_key), self.reward_key]
        super().__init__(in_keys=keys, out_keys=keys)
        self.reward_fn, self.ratio, self.strategy = reward_fn, float(ratio), strategy
        self.generator = generator
        self.last_relabelled: torch.Tensor | None = None
        self._index(source)

    def _source_entry(self, source: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = source.get(key, None)
        if value is None:
            raise KeyError(f"HindsightRelabel: source has no entry {key_str(key)!r}")
        if value.shape[:1] != source.batch_size[:1]:
            raise ValueError(f"{key_str(key)!r} must have a leading dimension {len(source)}")
        return value

    def _index(self, source: TensorDictBase) -> None:
        if not isinstance(source, TensorDictBase) or source.batch_dims != 1 or not len(source):
            raise ValueError("source must be a non-empty TensorDict with batch [N]")
        achieved = self._source_entry(source, _next(self.achieved_key))
        traj_entry = self._source_entry(source, self.traj_key)
        step_entry = self._source_entry(source, self.step_key)
        lengths = self._ordered_lengths(traj_entry, step_entry)
        if lengths is not None:
            # Stored in order (the way data is collected): the source itself is the index,
            # read where it lives (a memory-mapped dataset stays on disk), nothing copied.
            self._achieved, self._length = achieved, lengths
            self._start = torch.cumsum(lengths, 0) - lengths
            return
        traj = traj_entry.reshape(len(source)).long()
        step = step_entry.reshape(len(source)).long()
        if traj.min() < 0 or step.min() < 0:
            raise ValueError("trajectory ids and steps must be >= 0")
        # Sorting by (trajectory, step) lays each trajectory out as one block, so a future
        # state is a fixed offset away in the sorted rows.
        order = torch.argsort(traj * (int(step.max()) + 1) + step)
        traj, step = traj[order], step[order]
        length = torch.bincount(traj)
        start = torch.cumsum(length, 0) - length
        expected = torch.arange(len(traj)) - start[traj]
        bad = (step != expected).nonzero()
        if len(bad):
            i = int(bad[0])
            raise ValueError(
                f"trajectory {int(traj[i])} of source does not hold steps 0..L-1 exactly once "
                f"(found step {int(step[i])} where {int(expected[i])} was expected)"
            )
        self._achieved, self._start, self._length = achieved[order], start, length

    @staticmethod
    def _ordered_lengths(traj_entry: torch.Tensor, step_entry: torch.Tensor) -> torch.Tensor | None:
        """Trajectory lengths (by id) when the rows are trajectories in increasing id, each
        its steps ``0 .. L-1`` in order; ``None`` otherwise. Read in chunks."""
        lengths = torch.zeros(0, dtype=torch.long)
        last_traj = last_step = None
        for traj_part, step_part in zip(chunks(traj_entry), chunks(step_entry), strict=True):
            traj, step = traj_part.reshape(-1).long(), step_part.reshape(-1).long()
            if len(traj) != len(traj_part) or len(step) != len(traj_part):
                return None
            if last_traj is not None:
                traj, step = torch.cat([last_traj, traj]), torch.cat([last_step, step])
            elif traj[0] < 0 or step[0] != 0:
                return None
            same = traj[1:] == traj[:-1]
            following = torch.where(
                same, step[1:] == step[:-1] + 1, (traj[1:] > traj[:-1]) & (step[1:] == 0)
            )
            if not following.all():
                return None
            new = traj if last_traj is None else traj[1:]
            counts = torch.bincount(new)
            if len(counts) > len(lengths):
                lengths = torch.cat([lengths, lengths.new_zeros(len(counts) - len(lengths))])
            lengths[: len(counts)] += counts
            last_traj, last_step = traj[-1:], step[-1:]
        return lengths

    def _goal_rows(self, traj: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        n, gen = len(traj), self.generator
        if self.strategy is HindsightStrategy.RANDOM:
            return torch.randint(len(self._achieved), (n,), generator=gen)
        length = self._length[traj]
        first = step if self.strategy is HindsightStrategy.FUTURE else torch.zeros_like(step)
        if self.strategy is HindsightStrategy.FINAL:
            first = length - 1
        span = (length - first).double()
        offset = (torch.rand(n, generator=gen, dtype=torch.float64) * span).long()
        return self._start[traj] + first + offset.clamp(max=(span - 1).long())

    def _located(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"HindsightRelabel: {key_str(key)!r} not found in the sampled batch; it locates "
                "each sample in its trajectory"
            )
        value = value.reshape(-1).long()
        if value.numel() != tensordict.numel():
            raise ValueError(f"{key_str(key)!r} must hold one value per sampled element")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Relabels a fraction ``ratio`` of ``tensordict`` in place and returns it."""
        shape = tensordict.batch_size
        traj = self._located(tensordict, self.traj_key)
        step = self._located(tensordict, self.step_key)
        known = traj < len(self._length)
        unknown = ~known | (step >= self._length[torch.where(known, traj, 0)])
        if unknown.any():
            i = int(unknown.nonzero()[0])
            raise ValueError(
                f"sample (trajectory {int(traj[i])}, step {int(step[i])}) is not in source"
            )
        mask = torch.rand(len(traj), generator=self.generator) < self.ratio
        goal = tensordict.get(self.goal_key)
        new_goal = self._achieved[self._goal_rows(traj, step)].to(goal)
        mask_b = mask.view(*shape, *([1] * (goal.ndim - len(shape))))
        new_goal = torch.where(mask_b, new_goal.view(goal.shape), goal)
        tensordict.set(self.goal_key, new_goal)
        if _next(self.goal_key) in tensordict.keys(True):
            tensordict.set(_next(self.goal_key), new_goal.clone())
        reward = tensordict.get(self.reward_key)
        new_reward = self.reward_fn(tensordict.get(_next(self.achieved_key)), new_goal).to(reward)
        if new_reward.shape != reward.shape:
            raise ValueError(
                f"reward_fn returned shape {tuple(new_reward.shape)}, but "
                f"{key_str(self.reward_key)!r} has shape {tuple(reward.shape)}"
            )
        mask_r = mask.view(*shape, *([1] * (reward.ndim - len(shape))))
        tensordict.set(self.reward_key, torch.where(mask_r, new_reward, reward))
        self.last_relabelled = mask.view(shape)
        return tensordict

    def _env_error(self, *args, **kwargs):
        raise RuntimeError(
            "HindsightRelabel is a replay-buffer transform for offline data; append it to a "
            "replay buffer (before EquivariantAugment), not to an environment."
        )

    _call = _env_error
    _reset = _env_error
    _step = _env_error

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(ratio={self.ratio}, strategy={self.strategy.value!r}, "
            f"goal_key={key_str(self.goal_key)!r}, achieved_key={key_str(self.achieved_key)!r}, "
            f"trajectories={len(self._length)})"
        )
