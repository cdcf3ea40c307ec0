"""Reading transitions for steps 1 and 2, and the one flat layout of several state keys.

Steps 1 to 3 all work on one vector per transition, the state keys' features concatenated in
the order the caller gives: :func:`flatten` builds it and :func:`unflatten` splits it back.

Whatever reads a whole dataset (checks, statistics) reads it in :func:`chunks` of at most
:data:`CHUNK_ROWS` transitions and keeps running sums (:class:`RunningMoments`): a dataset on
a memory-mapped storage (TorchRL's ``LazyMemmapStorage``) is then never copied into memory
whole, and one in memory is not copied at all.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import ReplayBuffer

from torchrl_edas.utils import key_str

__all__ = [
    "CHUNK_ROWS",
    "RunningMoments",
    "chunks",
    "flatten",
    "split_indices",
    "stored",
    "transitions",
    "unflatten",
]

CHUNK_ROWS = 1 << 16
"""Transitions read at once by the whole-dataset passes: a few MB for typical states."""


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


def stored(data: TensorDictBase | ReplayBuffer) -> TensorDictBase:
    """The transitions ``data`` holds: a TensorDict itself, or a replay buffer's storage.

    A buffer's storage is returned as a view of its first ``len(buffer)`` rows (memory-mapped
    for ``LazyMemmapStorage``), its transforms not applied.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(10))
        >>> _ = rb.extend(TensorDict({"x": torch.arange(4.0)}, [4]))
        >>> stored(rb)["x"].tolist()
        [0.0, 1.0, 2.0, 3.0]
    """
    if isinstance(data, ReplayBuffer):
        if len(data) == 0:
            raise ValueError("the replay buffer is empty")
        data = data.storage[: len(data)]
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"data must be a TensorDict or a TorchRL ReplayBuffer, got {type(data)}")
    return data


def transitions(data: TensorDictBase | ReplayBuffer, keys: Sequence[NestedKey]) -> TensorDictBase:
    """The transitions of ``data`` restricted to ``keys``, batch ``[N]``, checked.

    A replay buffer is read from its storage, so its transforms (an augmentation, say) are
    not applied: the dynamics and the bounds are learned from the data as collected. The
    result is a view of the data (of a memory-mapped storage, say), not a copy; the checks
    read it in :func:`chunks`.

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
    data = stored(data)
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
        if not out.get(key).is_floating_point():
            raise TypeError(
                f"data[{key_str(key)!r}] must be floating point, got {out.get(key).dtype}"
            )
    found: dict[NestedKey, list[int]] = {}  # key -> [count, first row]
    start = 0
    for part in chunks(out):
        for key in keys:
            row = first_nonfinite(part.get(key))
            if row is not None:
                bad = int((~torch.isfinite(part.get(key))).sum())
                found.setdefault(key, [0, start + row])[0] += bad
        start += len(part)
    if found:
        key, (count, row) = next(iter(found.items()))
        raise ValueError(
            f"data[{key_str(key)!r}] holds {count} non-finite values (NaN or inf), first in "
            f"transition {row}"
        )
    return out


def first_nonfinite(values: torch.Tensor) -> int | None:
    """The first row of ``values`` (``[N, ...]``) holding a NaN or an inf, or ``None``.

    Examples:
        >>> first_nonfinite(torch.tensor([[0.0], [float("nan")], [float("inf")]]))
        1
        >>> first_nonfinite(torch.zeros(3, 2)) is None
        True
    """
    bad = ~torch.isfinite(values)
    if not bad.any():
        return None
    return int(torch.nonzero(bad.reshape(len(values), -1).any(-1))[0])


def chunks(
    data: TensorDictBase | torch.Tensor, rows: int | None = None
) -> Iterator[TensorDictBase | torch.Tensor]:
    """``data`` (a TensorDict with batch ``[N, ...]``, or a tensor ``[N, ...]``) as
    consecutive slices of at most ``rows`` transitions (default :data:`CHUNK_ROWS`).

    Slices are views: a memory-mapped dataset is read one slice at a time.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"x": torch.arange(5.0)}, [5])
        >>> [part["x"].tolist() for part in chunks(td, rows=2)]
        [[0.0, 1.0], [2.0, 3.0], [4.0]]
        >>> [part.tolist() for part in chunks(torch.arange(3), rows=2)]
        [[0, 1], [2]]
    """
    rows = CHUNK_ROWS if rows is None else rows
    for start in range(0, len(data), rows):
        yield data[start : start + rows]


class RunningMoments:
    """Per-feature count, mean, standard deviation and mean absolute value, chunk by chunk.

    :meth:`update` takes rows ``[n, D]``; the result is that of the rows concatenated (in
    float64, up to rounding), from Chan et al.'s pairwise update of the centred sums, so a
    dataset is summarized without ever being held whole. The standard deviation is the
    unbiased one (``n - 1``, as ``torch.std``), zero for a single row.

    Examples:
        >>> x = torch.tensor([[1.0, -2.0], [2.0, 0.0], [6.0, 2.0]])
        >>> m = RunningMoments()
        >>> m.update(x[:1]); m.update(x[1:])
        >>> m.count, m.mean.tolist(), m.std.tolist(), m.abs_mean.tolist()
        (3, [3.0, 0.0], [2.6457513110645907, 2.0], [3.0, 1.3333333333333333])
    """

    def __init__(self) -> None:
        self.count = 0
        self._mean = self._m2 = self._abs = None

    def update(self, rows: torch.Tensor) -> None:
        rows = rows.double()
        k = len(rows)
        if k == 0:
            return
        mean = rows.mean(0)
        m2 = (rows - mean).pow(2).sum(0)
        absolute = rows.abs().sum(0)
        if self.count == 0:
            self._mean, self._m2, self._abs = mean, m2, absolute
        else:
            total = self.count + k
            delta = mean - self._mean
            self._mean = self._mean + delta * (k / total)
            self._m2 = self._m2 + m2 + delta.pow(2) * (self.count * k / total)
            self._abs = self._abs + absolute
        self.count += k

    def _require(self) -> None:
        if self.count == 0:
            raise ValueError("no rows were given: the moments of nothing are undefined")

    @property
    def mean(self) -> torch.Tensor:
        self._require()
        return self._mean

    @property
    def std(self) -> torch.Tensor:
        self._require()
        if self.count == 1:
            return torch.zeros_like(self._m2)
        return (self._m2 / (self.count - 1)).sqrt()

    @property
    def abs_mean(self) -> torch.Tensor:
        self._require()
        return self._abs / self.count


def split_indices(
    n: int, val_fraction: float, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """A seeded random split of ``range(n)`` into (train, validation) indices.

    Examples:
        >>> train, val = split_indices(10, 0.2, torch.Generator().manual_seed(0))
        >>> len(train), len(val), sorted(torch.cat([train, val]).tolist()) == list(range(10))
        (8, 2, True)
    """
    # int32 halves the index of a large dataset; the permutation drawn is the same as int64's.
    dtype = torch.int32 if n < 2**31 else torch.int64
    perm = torch.randperm(n, generator=generator, dtype=dtype)
    n_val = round(n * val_fraction)
    if n - n_val < 1 or (val_fraction > 0 and n_val < 1):
        raise ValueError(
            f"cannot split {n} transitions with val_fraction={val_fraction}: "
            "each side needs at least one"
        )
    return perm[n_val:], perm[:n_val]
