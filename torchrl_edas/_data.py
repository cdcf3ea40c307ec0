"""Reading transitions for steps 1 and 2: from a TensorDict or a TorchRL replay buffer."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import ReplayBuffer

from torchrl_edas.bounds import key_str


def transitions(data: TensorDictBase | ReplayBuffer, keys: Sequence[NestedKey]) -> TensorDictBase:
    """The transitions of ``data`` restricted to ``keys``, batch ``[N]``, checked.

    A replay buffer is read from its storage, so its transforms (an augmentation, say) are
    not applied: the dynamics and the bounds are learned from the data as collected.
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
    """A seeded random split of ``range(n)`` into (train, validation) indices."""
    perm = torch.randperm(n, generator=generator)
    n_val = round(n * val_fraction)
    if n - n_val < 1 or (val_fraction > 0 and n_val < 1):
        raise ValueError(
            f"cannot split {n} transitions with val_fraction={val_fraction}: "
            "each side needs at least one"
        )
    return perm[n_val:], perm[:n_val]


def make_generator(generator: torch.Generator | None, seed: int | None) -> torch.Generator:
    """The generator to draw with: the one given, one seeded with ``seed``, or a fresh one."""
    if generator is not None and seed is not None:
        raise ValueError("pass either generator= or seed=, not both")
    if generator is not None:
        return generator
    gen = torch.Generator()
    gen.manual_seed(seed) if seed is not None else gen.seed()
    return gen


def check_positive(**values: float) -> None:
    """Raises a ValueError naming the first hyperparameter that is not > 0."""
    for name, value in values.items():
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value}")
