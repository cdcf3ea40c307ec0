"""The offline replay buffer: hindsight relabelling first, EDAS translation second, so
relabelled goals move with the state they came from."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import ReplayBuffer, TensorDictReplayBuffer, TensorStorage
from torchrl.envs.transforms import DTypeCastTransform, Transform

from torchrl_edas.data import stored
from torchrl_edas.relabel import HindsightRelabel
from torchrl_edas.utils import make_generator

__all__ = ["offline_buffer"]


def offline_buffer(
    data: TensorDictBase | ReplayBuffer,
    *,
    batch_size: int,
    dtype: torch.dtype | None = None,
    augment: Transform | Callable[..., Transform] | None = None,
    reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    relabel_ratio: float = 0.0,
    achieved_key: NestedKey = "position",
    goal_key: NestedKey = "goal",
    generator: torch.Generator | None = None,
    sampler_generator: torch.Generator | None = None,
) -> TensorDictReplayBuffer:
    """A replay buffer over ``data``: hindsight relabelling, then EDAS translation.

    The buffer reads ``data`` where it lives (a :class:`~torchrl.data.TensorStorage` over
    it, no copy): a dataset in memory is not duplicated, one on TorchRL's
    ``LazyMemmapStorage`` is read batch by batch from disk.

    Args:
        data: transitions ``[N]``, the offline dataset (float64 is fine: the losses cast
            batches to their networks' dtype), or a TorchRL replay buffer holding them (its
            storage is read, its transforms are not applied).

    Keyword Args:
        batch_size: transitions per ``sample()``.
        dtype: cast each sample's floating-point entries to it first (TorchRL's
            ``DTypeCastTransform``), before relabelling and translation; ``None`` keeps the
            data's own.
        augment: the augmentation, passed whole and applied after relabelling: a
            replay-buffer transform (an :class:`~torchrl_edas.EquivariantAugment`), or a
            factory of one that the buffer calls with ``generator=generator``, so that
            sampling, relabelling and translation draw from one seeded stream (e.g.
            ``partial(EquivariantAugment, bounds, goal_keys=...)``); ``None``: none.
        reward_fn: the task's reward, needed when ``relabel_ratio > 0``.
        relabel_ratio: the share of samples whose goal is relabelled (``"future"``).
        achieved_key, goal_key: the relabelling's entries.
        generator: seeds sampling, relabelling and translation.
        sampler_generator: draws the sampled indices (default: one seeded from
            ``generator``).

    Examples:
        >>> import functools, torch
        >>> from torchrl_edas import EquivariantAugment, TranslationBounds
        >>> from torchrl_edas.experiments.tasks import PointMassTask, point_mass_dataset
        >>> data = point_mass_dataset(2, steps=20)
        >>> bounds = TranslationBounds({"position": ([-0.2, -0.2], [0.2, 0.2])})
        >>> rb = offline_buffer(data, batch_size=8, augment=functools.partial(
        ...     EquivariantAugment, bounds, goal_keys={"goal": "position"}),
        ...     reward_fn=PointMassTask().reward, relabel_ratio=0.5,
        ...     generator=torch.Generator().manual_seed(0))
        >>> [type(t).__name__ for t in rb.transform]
        ['HindsightRelabel', 'EquivariantAugment']
        >>> rb.sample()["goal"].abs().max() > 0
        tensor(True)
    """
    data = stored(data)
    if sampler_generator is None and generator is not None:
        sampler_generator = make_generator(seed=int(torch.randint(2**62, (), generator=generator)))
    rb = TensorDictReplayBuffer(
        storage=TensorStorage(data), batch_size=batch_size, generator=sampler_generator
    )
    floating = {v.dtype for v in data.values(True, True) if v.is_floating_point()}
    for source in sorted(floating - {dtype} if dtype is not None else (), key=str):
        rb.append_transform(DTypeCastTransform(source, dtype))
    if relabel_ratio > 0:
        if reward_fn is None:
            raise ValueError("relabel_ratio > 0 needs the task's reward_fn")
        rb.append_transform(
            HindsightRelabel(
                data,
                reward_fn=reward_fn,
                ratio=relabel_ratio,
                achieved_key=achieved_key,
                goal_key=goal_key,
                generator=generator,
            )
        )
    if augment is not None:
        if not isinstance(augment, Transform):
            augment = augment(generator=generator)
            if not isinstance(augment, Transform):
                raise TypeError(
                    f"augment's factory must return a Transform, got {type(augment).__name__}"
                )
        rb.append_transform(augment)
    return rb
