"""Reading transitions for steps 1 and 2, and the one flat layout of several state keys.

Steps 1 to 3 all work on one vector per transition, the state keys' features concatenated in
the order the caller gives: :func:`flatten` builds it and :func:`unflatten` splits it back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import ReplayBuffer

from torchrl_edas.utils import key_str

__all__ = ["flatten", "split_indices", "transitions", "unflatten"]


def flatten(values: Sequence[torch.Tensor], batch_shape: Sequence[int]) -> torch.Tensor:
    """The features of ``values`` concatenated: ``[*batch_shape, D]``.

    Each value has ``batch_shape`` in front of its own feature shape; :func:`unflatten` with
    those feature shapes is the inverse.

    Examples:
        >>> x, y = torch.zeros(4, 2), torch.ones(4, 3, 1)
        >>> flat = flatten([x, y], (4,))
        >>> flat.shape
        torch.Size([4, 5])
        >>> [t.shape for t in unflatten(flat, [(2,), (3, 1)])]
        [torch.Size([4, 2]), torch.Size([4, 3, 1])]
    """
    return torch.cat([v.reshape(*batch_shape, -1) for v in values], dim=-1)


def unflatten(flat: torch.Tensor, shapes: Sequence[Sequence[int]]) -> list[torch.Tensor]:
    """Splits the last dimension of ``flat`` into one tensor per feature shape in ``shapes``."""
    batch = flat.shape[:-1]
    sizes = [math.prod(s) for s in shapes]
    if sum(sizes) != flat.shape[-1]:
        raise ValueError(
            f"cannot split {flat.shape[-1]} features into shapes {[tuple(s) for s in shapes]}"
        )
    return [
        part.reshape((*batch, *shape))
        for part, shape in zip(flat.split(sizes, dim=-1), shapes, strict=True)
    ]


def transitions(data: TensorDictBase | ReplayBuffer, keys: Sequence[NestedKey]) -> TensorDictBase:
    """The transitions of ``data`` restricted to ``keys``, batch ``[N]``, checked.

    A replay buffer is read from its storage, so its transforms (an augmentation, say) are
    not applied: the dynamics and the bounds are learned from the data as collected.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"x": torch.zeros(3, 1), "action": torch.zeros(3, 1)}, [3])
        >>> transitions(td, ["x"]).batch_size
        torch.Size([3])
        >>> transitions(td, ["y"])
        Traceback (most recent call last):
        ...
        KeyError: "data has no entry ['y']; it holds ['action', 'x']"
    """
    if isinstance(data, ReplayBuffer):
        if len(data) == 0:
            raise ValueError("the replay buffer is empty")
        data = data.storage[: len(data)]
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"data must be a TensorDict or a TorchRL ReplayBuffer, got {type(data)}")
    if data.batch_dims != 1:
        raise ValueError(
            "data must have one batch dimension [N] of transitions, "
            f"got batch_size {data.batch_size}"
        )
    present = set(data.keys(include_nested=True, leaves_only=True))
    missing = [key_str(k) for k in keys if k not in present]
    if missing:
        raise KeyError(f"data has no entry {missing}; it holds {sorted(map(key_str, present))}")
    out = data.select(*keys)
    for key in keys:
        value = out.get(key)
        if not value.is_floating_point():
            raise TypeError(f"data[{key_str(key)!r}] must be floating point, got {value.dtype}")
        bad = ~torch.isfinite(value)
        if bad.any():
            row = int(torch.nonzero(bad.reshape(len(value), -1).any(-1))[0])
            raise ValueError(
                f"data[{key_str(key)!r}] holds {int(bad.sum())} non-finite values "
                f"(NaN or inf), first in transition {row}"
            )
    return out


def split_indices(
    n: int, val_fraction: float, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """A seeded random split of ``range(n)`` into (train, validation) indices.

    Examples:
        >>> train, val = split_indices(10, 0.2, torch.Generator().manual_seed(0))
        >>> len(train), len(val), sorted(torch.cat([train, val]).tolist()) == list(range(10))
        (8, 2, True)
    """
    perm = torch.randperm(n, generator=generator)
    n_val = round(n * val_fraction)
    if n - n_val < 1 or (val_fraction > 0 and n_val < 1):
        raise ValueError(
            f"cannot split {n} transitions with val_fraction={val_fraction}: "
            "each side needs at least one"
        )
    return perm[n_val:], perm[:n_val]
