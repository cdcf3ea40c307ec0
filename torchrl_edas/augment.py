"""Step 3 of EDAS: translate sampled transitions by offsets drawn from the learned bounds."""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from torchrl.envs.transforms import Transform

from torchrl_edas.bounds import TranslationBounds, key_str

__all__ = ["EquivariantAugment", "augment"]


class EquivariantAugment(Transform):
    """Translates every sampled transition by an offset ``u ~ U[low, high]`` (EDAS, step 3).

    A replay-buffer transform: on ``rb.sample()`` it draws one offset per sampled element
    and adds it to every state key ``k`` of the bounds, to ``("next", k)``, and to every
    goal key mapped to ``k`` (and to ``("next", goal)`` where the data has it). All linked
    keys share the same draw, so ``("next", k) - k`` and ``goal - k`` are unchanged: for
    translation-equivariant dynamics the translated transition is as valid as the original,
    and rewards that depend on goal-state distances are unchanged. On ``rb.extend()`` it is
    the identity, so the storage keeps the raw data and costs nothing extra.

    Args:
        bounds: the offsets' bounds, one entry per state key.

    Keyword Args:
        goal_keys: ``{goal_key: state_key}``: goal entries that live in the coordinates of a
            state key and must move with it, e.g. ``{"goal": "position"}``. When the goal
            shares only some coordinates of a flat state (gym-style ``"observation"`` =
            positions then velocities), name them: ``{"goal": ("observation", [0, 1])}``
            (a list of indices or a ``slice``).
        p: the probability that an element is translated; the others pass through unchanged.
        traj_key: when given, all elements of the batch that share a value of this key (a
            trajectory id, e.g. ``("collector", "traj_ids")`` for a ``SliceSampler``) share one
            offset and one ``p`` decision.
        generator: a ``torch.Generator`` for reproducible draws. Offsets are drawn on the
            generator's device, then moved to the data's device; without a generator they are
            drawn on the data's device. They always have the data's dtype.

    Like TorchRL's transforms, ``forward`` writes the translated entries into the
    tensordict it receives (entries are replaced, never written into, so a replay buffer's
    storage is untouched) and returns it.

    The offsets of the last call are in :attr:`last_offsets`; ``t(td, offsets=...)`` applies
    given offsets instead of drawing new ones, so a call can be replayed.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_edas import EquivariantAugment, TranslationBounds
        >>> data = TensorDict(
        ...     {"position": torch.zeros(100, 2), "goal": torch.ones(100, 2),
        ...      "next": {"position": torch.full((100, 2), 0.1)}},
        ...     batch_size=[100],
        ... )
        >>> bounds = TranslationBounds({"position": ([-0.3, -0.3], [0.3, 0.3])})
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
        >>> _ = rb.extend(data)
        >>> _ = rb.append_transform(
        ...     EquivariantAugment(bounds, goal_keys={"goal": "position"},
        ...                        generator=torch.Generator().manual_seed(0)))
        >>> batch = rb.sample()
        >>> delta = batch["next", "position"] - batch["position"]
        >>> torch.allclose(delta, torch.full((8, 2), 0.1))
        True
        >>> torch.allclose(batch["goal"] - batch["position"], torch.ones(8, 2))
        True
        >>> bool((batch["position"] != 0).all())
        True
    """

    def __init__(
        self,
        bounds: TranslationBounds,
        *,
        goal_keys: Mapping[NestedKey, NestedKey | tuple[NestedKey, list[int] | slice]]
        | None = None,
        p: float = 1.0,
        traj_key: NestedKey | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        if not isinstance(bounds, TranslationBounds):
            raise TypeError(f"bounds must be a TranslationBounds, got {type(bounds)}")
        if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
            raise ValueError(f"p must be a probability in [0, 1], got {p!r}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator)}")
        state_keys = bounds.keys
        goal_keys = {
            unravel_key(g): _parse_goal(g, s, bounds) for g, s in (goal_keys or {}).items()
        }
        # Every entry a draw moves, as (key, required, dims, index of its state key): the
        # state, its next value, then its goals; ("next", goal) is optional because offline
        # data often stores the goal once per transition. dims selects the coordinates a goal
        # shares, or None.
        self._targets = []
        for i, k in enumerate(state_keys):
            self._targets += [(_tuple(k), True, None, i), (_next(k), True, None, i)]
            for g, (s, dims) in goal_keys.items():
                if s == k:
                    self._targets += [(_tuple(g), True, dims, i), (_next(g), False, dims, i)]
        keys = [unravel_key(t[0]) for t in self._targets]
        super().__init__(in_keys=keys, out_keys=keys)
        self.state_keys = state_keys
        self.goal_keys = goal_keys
        self.p = float(p)
        self.traj_key = None if traj_key is None else unravel_key(traj_key)
        self.generator = generator
        self._shapes = [bounds.low.get(k).shape for k in state_keys]
        self._numels = [math.prod(s) for s in self._shapes]
        self._target_shapes = [
            self._shapes[i] if dims is None else torch.Size([_count(dims)])
            for _, _, dims, i in self._targets
        ]
        # Each target is read and written in the tensordict that holds it (the root, "next"),
        # found once per call: a nested key looked up from the root costs a lookup per level.
        self._parents = list(dict.fromkeys(t[0][:-1] for t in self._targets))
        self._parent_of = [self._parents.index(t[0][:-1]) for t in self._targets]
        # Flat buffers: one random draw per call covers every dimension of every key, and
        # rb.dumps()/loads() save and restore them with the transform's state_dict.
        self.register_buffer("low", torch.cat([bounds.low.get(k).reshape(-1) for k in state_keys]))
        self.register_buffer(
            "high", torch.cat([bounds.high.get(k).reshape(-1) for k in state_keys])
        )
        self._last: tuple[torch.Tensor, torch.Size] | None = None
        self._cache: dict = {}
        # One state key with a flat feature shape: the flat draw is already its offset.
        self._flat_is_key = len(state_keys) == 1 and len(self._shapes[0]) == 1

    @property
    def bounds(self) -> TranslationBounds:
        """The bounds in use (restored from the state dict after ``rb.loads``)."""
        lows = self.low.split(self._numels)
        highs = self.high.split(self._numels)
        return TranslationBounds(
            low={k: v.reshape(s) for k, v, s in zip(self.state_keys, lows, self._shapes)},
            high={k: v.reshape(s) for k, v, s in zip(self.state_keys, highs, self._shapes)},
        )

    @property
    def last_offsets(self) -> TensorDictBase | None:
        """The offsets applied by the last call, one entry per state key (``None`` before)."""
        if self._last is None:
            return None
        flat, batch_shape = self._last
        return TensorDict(
            dict(zip(self.state_keys, self._split(flat, batch_shape))), batch_size=batch_shape
        )

    def _split(self, flat: torch.Tensor, batch_shape: torch.Size) -> list[torch.Tensor]:
        return [
            u.reshape(batch_shape + shape)
            for u, shape in zip(flat.split(self._numels, dim=-1), self._shapes)
        ]

    def _bounds_as(self, device: torch.device, dtype: torch.dtype):
        # Cached per device and dtype: converting the bounds at every call would cost as much
        # as the translation itself.
        cached = self._cache.get((device, dtype))
        if cached is None:
            cached = self._cache[(device, dtype)] = (
                self.low.to(device, dtype),
                self.high.to(device, dtype),
            )
        return cached

    def _apply(self, fn, recurse=True):
        self._cache = {}
        return super()._apply(fn, recurse)

    def _load_from_state_dict(self, *args, **kwargs):
        self._cache = {}
        return super()._load_from_state_dict(*args, **kwargs)

    def _draw(self, tensordict: TensorDictBase, like: torch.Tensor) -> torch.Tensor:
        """Flat offsets ``[*batch, D]`` in the dtype and on the device of ``like``."""
        batch_shape = tensordict.batch_size
        groups = None
        if self.traj_key is not None:
            traj = tensordict.get(self.traj_key, None)
            if traj is None:
                raise KeyError(
                    f"traj_key {key_str(self.traj_key)!r} not found in the sampled batch "
                    f"(keys: {_keys(tensordict)})"
                )
            if traj.shape != batch_shape:
                raise ValueError(
                    f"traj_key {key_str(self.traj_key)!r} has shape {tuple(traj.shape)}, "
                    f"expected the batch shape {tuple(batch_shape)}"
                )
            _, groups = torch.unique(traj.reshape(-1), return_inverse=True)
            n = int(groups.max()) + 1 if groups.numel() else 0
        else:
            n = batch_shape.numel()
        gen = self.generator
        device = gen.device if gen is not None else like.device
        low, high = self._bounds_as(device, like.dtype)
        # Sizes as separate ints: a size tuple costs torch's argument parser more than the
        # draw of a Point Mass batch.
        eps = torch.rand(n, low.shape[0], generator=gen, device=device, dtype=like.dtype)
        # lerp computes high - (high - low) * (1 - eps) for eps >= 0.5, so draws never
        # round past high (low + width * eps can, by one ulp).
        flat = torch.lerp(low, high, eps)
        if self.p < 1.0:
            keep = torch.rand((n, 1), generator=gen, device=device, dtype=like.dtype) < self.p
            flat = flat * keep
        if groups is not None:
            flat = flat[groups.to(device)]
        if gen is not None and flat.device != like.device:
            flat = flat.to(like.device)
        return flat if len(batch_shape) == 1 else flat.view(batch_shape + low.shape)

    def forward(
        self, tensordict: TensorDictBase, offsets: TensorDictBase | None = None
    ) -> TensorDictBase:
        """Translates ``tensordict`` by fresh offsets, or by ``offsets`` when given."""
        batch_shape = tensordict.batch_size
        parents = [_parent(tensordict, path) for path in self._parents]
        # Read and check every target before anything is written: a bad batch fails whole.
        # tensordict's private getters and setters skip the checks that ours make redundant
        # (the sum of a batch entry and its offset has the entry's shape and device); TorchRL's
        # step_mdp takes the same route. The public ones cost more than the translation.
        values = []
        for (key, required, _, i), j, shape in zip(
            self._targets, self._parent_of, self._target_shapes
        ):
            parent = parents[j]
            x = None if parent is None else parent._get_str(key[-1], None)
            if x is None:
                if required:
                    self._missing(tensordict, key)
            else:
                expected = batch_shape + shape
                if x.shape != expected or not x.is_floating_point():
                    self._check(tensordict, key, x, expected, self.state_keys[i])
            values.append(x)
        if offsets is None:
            flat = self._draw(tensordict, values[0])
            per_key = [flat] if self._flat_is_key else self._split(flat, batch_shape)
        else:
            per_key = [
                self._offset(offsets, k, batch_shape + s)
                for k, s in zip(self.state_keys, self._shapes)
            ]
            flat = torch.cat([u.reshape(*batch_shape, -1) for u in per_key], dim=-1)
        for (key, _, dims, i), j, x in zip(self._targets, self._parent_of, values):
            if x is not None:
                u = per_key[i] if dims is None else per_key[i][..., dims]
                if u.dtype != x.dtype:
                    u = u.to(x.dtype)
                parents[j]._set_str(key[-1], x + u, inplace=False, validated=True)
        # Straight into __dict__: nn.Module.__setattr__ costs more than the rest of this line.
        self.__dict__["_last"] = (flat, batch_shape)
        return tensordict

    def _offset(self, offsets: TensorDictBase, key: NestedKey, expected: torch.Size):
        u = offsets.get(key, None) if isinstance(offsets, TensorDictBase) else None
        if u is None:
            raise KeyError(f"offsets must be a TensorDict with an entry {key_str(key)!r}")
        if u.shape != expected:
            raise ValueError(
                f"offsets[{key_str(key)!r}] has shape {tuple(u.shape)}, expected {tuple(expected)}"
            )
        return u

    def _missing(self, tensordict: TensorDictBase, key: tuple[str, ...]) -> None:
        raise KeyError(
            f"EquivariantAugment: {key_str(key)!r} not found in the sampled batch "
            f"(keys: {_keys(tensordict)})"
        )

    def _check(
        self,
        tensordict: TensorDictBase,
        key: tuple[str, ...],
        x: torch.Tensor,
        expected: torch.Size,
        state: NestedKey,
    ) -> None:
        if x.shape != expected:
            what = "" if _tuple(state) == key else f" (it moves with {key_str(state)!r})"
            raise ValueError(
                f"EquivariantAugment: {key_str(key)!r}{what} has shape {tuple(x.shape)}, "
                f"expected {tuple(expected)} (batch {tuple(tensordict.batch_size)} + the "
                "bounds' feature shape)"
            )
        raise TypeError(
            f"EquivariantAugment: {key_str(key)!r} is {x.dtype}; translations need floats"
        )

    def _env_error(self, *args, **kwargs):
        raise RuntimeError(
            "EquivariantAugment is a replay-buffer transform: it translates sampled "
            "transitions (state, next state and goal together) and cannot run inside an "
            "environment (TransformedEnv). Append it to a replay buffer instead: "
            "rb.append_transform(EquivariantAugment(...))."
        )

    _call = _env_error
    _reset = _env_error
    _step = _env_error

    def __repr__(self) -> str:
        goals = {
            key_str(g): key_str(s) if dims is None else (key_str(s), _dims_list(dims))
            for g, (s, dims) in self.goal_keys.items()
        }
        return (
            f"{type(self).__name__}(state_keys={[key_str(k) for k in self.state_keys]}, "
            f"goal_keys={goals}, p={self.p}, traj_key="
            f"{None if self.traj_key is None else key_str(self.traj_key)!r})"
        )


def _goal_source(value) -> tuple[NestedKey, list[int] | slice | None]:
    """A ``goal_keys`` value as (state key, dims): ``"position"`` -> (``"position"``, None),
    ``("observation", [0, 1])`` -> (``"observation"``, [0, 1]); a tuple of strings is a
    nested key."""
    if isinstance(value, tuple) and len(value) == 2 and not isinstance(value[1], str):
        return unravel_key(value[0]), value[1]
    return unravel_key(value), None


def _parse_goal(goal, value, bounds: TranslationBounds):
    """The checked (state key, dims) of one ``goal_keys`` entry; dims a slice or an index."""
    state, dims = _goal_source(value)
    if state not in bounds.keys:
        raise ValueError(
            f"goal_keys maps {key_str(goal)!r} to {key_str(state)!r}, which has no "
            f"bounds; state keys are {[key_str(k) for k in bounds.keys]}"
        )
    if unravel_key(goal) in bounds.keys:
        raise ValueError(f"{key_str(goal)!r} is a state key; it cannot also be a goal key")
    if dims is None:
        return state, None
    shape = bounds.low.get(state).shape
    if len(shape) != 1:
        raise ValueError(
            f"goal_keys[{key_str(goal)!r}] selects dims of {key_str(state)!r}, which needs a "
            f"flat feature shape, not {tuple(shape)}"
        )
    dims = list(range(*dims.indices(shape[0])) if isinstance(dims, slice) else dims)
    if (
        not dims
        or not all(isinstance(d, int) and 0 <= d < shape[0] for d in dims)
        or len(set(dims)) != len(dims)
    ):
        raise ValueError(
            f"goal_keys[{key_str(goal)!r}]: dims {dims!r} must be distinct integers in "
            f"[0, {shape[0]}) of {key_str(state)!r}"
        )
    if dims == list(range(dims[0], dims[-1] + 1)):
        return state, slice(dims[0], dims[-1] + 1)
    return state, torch.tensor(dims)


def _count(dims) -> int:
    return dims.stop - dims.start if isinstance(dims, slice) else dims.numel()


def _dims_list(dims) -> list[int]:
    return list(range(dims.start, dims.stop)) if isinstance(dims, slice) else dims.tolist()


def _parent(tensordict: TensorDictBase, path: tuple[str, ...]) -> TensorDictBase | None:
    """The tensordict at ``path`` inside ``tensordict``, or None where there is none."""
    for part in path:
        tensordict = tensordict._get_str(part, None)
        if not isinstance(tensordict, TensorDictBase):
            return None
    return tensordict


def _tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _next(key: NestedKey) -> tuple[str, ...]:
    return ("next", *_tuple(key))


def _keys(tensordict: TensorDictBase) -> list[str]:
    return sorted(key_str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))


def augment(
    data: TensorDictBase,
    bounds: TranslationBounds,
    *,
    copies: int = 1,
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
    traj_key: NestedKey | None = None,
    generator: torch.Generator | None = None,
) -> TensorDictBase:
    """The paper's materialized augmented dataset D' = the union of ``copies`` translated copies.

    Each copy translates every element of ``data`` by its own fresh offset (or every
    trajectory, with ``traj_key``), exactly as :class:`EquivariantAugment` does at sample
    time. ``data`` is left untouched. The result holds ``copies * len(data)`` elements
    (concatenated along the first batch dimension, copy after copy): prefer the
    on-the-fly transform when memory matters.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_edas import TranslationBounds, augment
        >>> data = TensorDict({"x": torch.zeros(4, 1), "next": {"x": torch.ones(4, 1)}}, [4])
        >>> out = augment(data, TranslationBounds({"x": ([-1.0], [1.0])}), copies=3,
        ...               generator=torch.Generator().manual_seed(0))
        >>> out.batch_size, bool((data["x"] == 0).all())
        (torch.Size([12]), True)
        >>> torch.allclose(out["next", "x"] - out["x"], torch.ones(12, 1))
        True
    """
    if not isinstance(copies, int) or copies < 1:
        raise ValueError(f"copies must be a positive integer, got {copies!r}")
    if not isinstance(data, TensorDictBase) or not data.batch_dims:
        raise ValueError("data must be a TensorDict with at least one batch dimension")
    transform = EquivariantAugment(
        bounds, goal_keys=goal_keys, traj_key=traj_key, generator=generator
    )
    return torch.cat([transform(data.copy()) for _ in range(copies)], dim=0)
