"""Step 3 of EDAS: translate sampled transitions by offsets drawn from the learned bounds."""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from torchrl.envs.transforms import Transform

from torchrl_edas.bounds import TranslationBounds, uniform_offsets
from torchrl_edas.data import flatten, unflatten
from torchrl_edas.goals import (
    GOAL_CHECK_MIN_ROWS,
    check_goal_keys,
    check_sampling,
    checked_goal,
    dims_count,
    dims_list,
)
from torchrl_edas.utils import key_str
from torchrl_edas.validity import ValidityCheck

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
            (a list of indices or a ``slice``). ``{}``: the data's goals, if any, stay
            where they are. Left unset, a batch with an entry whose name contains ``goal``
            is refused, naming it: translating the states of a goal-conditioned dataset
            and not its goals breaks it, so that takes an explicit ``{}``. The first batch
            of 64 rows or more is checked for goals that track other coordinates than those
            they are mapped to (a warning with the numbers:
            :func:`~torchrl_edas.goals.check_goal_keys`).
        p: the probability that an element is translated; the others pass through unchanged.
        traj_key: when given, all elements of the batch that share a value of this key (a
            trajectory id, e.g. ``("collector", "traj_ids")`` for a ``SliceSampler``) share one
            offset and one ``p`` decision.
        generator: a ``torch.Generator`` for reproducible draws. Offsets are drawn on the
            generator's device, then moved to the data's device; without a generator they are
            drawn on the data's device. They always have the data's dtype.
        offset_key: where each batch records the offsets it was translated by, one entry per
            state key: ``batch[offset_key, k]`` (default ``("edas", "offset")``; ``None``
            records nothing). They travel with their batch, so they stay right under
            prefetching (``ReplayBuffer(prefetch=...)``), several workers or a remote
            buffer; a batch translated twice records the sum.
        validity: a calibrated :class:`~torchrl_edas.ValidityCheck`: every translated
            element is judged by its dynamics models; a rejected one gets a fresh offset
            (up to ``redraws`` times) and, rejected still, is left untranslated. Where the
            symmetry holds only in places (a maze's walls), this keeps the translations the
            models accept and drops the others. Not with ``traj_key`` (it judges elements,
            not trajectories).
        redraws: fresh draws a rejected element gets before it falls back to no offset.
        valid_key: with ``validity``, where each batch records ``[*batch, 1]`` whether the
            element was translated (its offset drawn and accepted); ``None``: not recorded.

    Like TorchRL's transforms, ``forward`` writes the translated entries into the
    tensordict it receives (entries are replaced, never written into, so a replay buffer's
    storage is untouched) and returns it.

    ``t(td, offsets=batch["edas", "offset"])`` applies given offsets instead of drawing new
    ones, so a call can be replayed.

    With TorchRL's ``OfflineToOnlineReplayBuffer``, which concatenates a sample of its
    offline dataset with one of its online buffer: append the transform to the offline
    dataset and :meth:`untranslated` to ``rb.online_buffer``, so the online rows pass
    untranslated and record a zero offset, and both halves carry the same entries (without
    it the concatenation fails with ``KeyError: got keys ... which are incompatible``: the
    online rows lack ``offset_key``). Passed as the mixed buffer's own ``transform=``
    instead, it translates every row, online ones too: the mixed batch does not say which
    rows came from where.

    The state dict (what ``rb.dumps()`` saves and ``rb.loads()`` restores) holds the bounds
    and the keys they belong to: the state keys, their shapes and the goal mapping. Loading
    it into a transform with other keys, shapes or goals raises an error naming both sides.

    Sequence batches get one offset per element unless ``traj_key`` is given: a batch with
    a time dimension (``[B, T]``), or a flat batch of a ``SliceSampler`` (whose trajectory
    ids run in slices), is warned about once, at the first batch, with the key to pass.
    Data in float16 or bfloat16 are refused: an offset added in half precision changes
    ``next - state`` by more than a typical step (cast them, e.g. ``td.float()``).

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
        offset_key: NestedKey | None = ("edas", "offset"),
        validity: ValidityCheck | None = None,
        redraws: int = 1,
        valid_key: NestedKey | None = ("edas", "valid"),
    ) -> None:
        if not isinstance(bounds, TranslationBounds):
            raise TypeError(f"bounds must be a TranslationBounds, got {type(bounds)}")
        check_sampling(p, generator, goal_keys)
        if validity is not None:
            if not isinstance(validity, ValidityCheck):
                raise TypeError(f"validity must be a ValidityCheck, got {type(validity)}")
            if validity.state_keys != bounds.keys:
                raise ValueError(
                    f"validity judges the state keys {[key_str(k) for k in validity.state_keys]}"
                    f", the bounds translate {[key_str(k) for k in bounds.keys]}: they must match"
                )
            if traj_key is not None:
                raise ValueError(
                    "validity judges each element on its own, traj_key gives whole "
                    "trajectories one offset: use one or the other"
                )
        if not (isinstance(redraws, int) and redraws >= 0):
            raise ValueError(f"redraws must be a non-negative integer, got {redraws!r}")
        state_keys = bounds.keys
        goal_keys_given = goal_keys
        goal_keys = {
            unravel_key(g): checked_goal(g, s, bounds) for g, s in (goal_keys or {}).items()
        }
        # Every entry a draw moves, as (key, required, dims, index of its state key): the
        # state, its next value, then its goals; ("next", goal) is optional because offline
        # data often stores the goal once per transition. dims selects the coordinates a goal
        # shares, or None.
        self._targets = []
        for i, k in enumerate(state_keys):
            self._targets += [(k, True, None, i), (_next(k), True, None, i)]
            for g, (s, dims) in goal_keys.items():
                if s == k:
                    self._targets += [(g, True, dims, i), (_next(g), False, dims, i)]
        keys = [t[0] for t in self._targets]
        super().__init__(in_keys=keys, out_keys=keys)
        self.state_keys = state_keys
        self.goal_keys = goal_keys
        self._goals_unset = not goal_keys and goal_keys_given is None
        self.p = float(p)
        self.traj_key = None if traj_key is None else unravel_key(traj_key)
        self.generator = generator
        self.offset_key = None if offset_key is None else unravel_key(offset_key)
        self.validity, self.redraws = validity, redraws
        self.valid_key = None if valid_key is None else unravel_key(valid_key)
        self._shapes = bounds.shapes
        # Flat buffers, so that rb.dumps()/loads() save and restore them with the state_dict.
        low, high = bounds.flat()
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self._sequences_checked = False
        # The first batch of at least GOAL_CHECK_MIN_ROWS rows is checked for goals that do
        # not track their state (once: a check reads every row it is given).
        self._goals_given, self._goals_checked = goal_keys_given, False
        # augment() translates whole datasets, stored trajectory after trajectory by nature.
        self._check_slices = True

    def get_extra_state(self) -> dict:
        """The keys the bounds belong to, saved in the state dict next to them."""
        return {
            "state_keys": [_key_list(k) for k in self.state_keys],
            "shapes": [list(s) for s in self._shapes],
            "goal_keys": [
                [_key_list(g), _key_list(s), None if d is None else dims_list(d)]
                for g, (s, d) in self.goal_keys.items()
            ],
        }

    def set_extra_state(self, state: dict) -> None:
        mine = self.get_extra_state()
        if state != mine:
            raise ValueError(
                "EquivariantAugment: the saved bounds belong to other keys: saved "
                f"{_describe(state)}, this transform {_describe(mine)}; build the transform "
                "with the keys the bounds were learned for"
            )

    def untranslated(self) -> Transform:
        """A replay-buffer transform for rows this one must not translate (an
        ``OfflineToOnlineReplayBuffer``'s online buffer): they pass unchanged and record a
        zero offset per state key at ``offset_key`` (the key's dtype) and, where this
        transform has a validity check, ``False`` at ``valid_key``. Entries already there
        are kept; a state key missing from the batch or of another shape is an error.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl.data import LazyTensorStorage, OfflineToOnlineReplayBuffer
            >>> from torchrl.data import ReplayBuffer
            >>> from torchrl_edas import EquivariantAugment, TranslationBounds
            >>> def rows(x):
            ...     x = torch.full((9, 1), x)
            ...     return TensorDict({"x": x, "next": {"x": x + 1}}, [9])
            >>> t = EquivariantAugment(TranslationBounds({"x": ([5.0], [6.0])}), goal_keys={})
            >>> offline = ReplayBuffer(storage=LazyTensorStorage(9), transform=t)
            >>> _ = offline.extend(rows(0.0))
            >>> rb = OfflineToOnlineReplayBuffer(offline, online_capacity=9, batch_size=4)
            >>> _ = rb.online_buffer.append_transform(t.untranslated())
            >>> _ = rb.extend(rows(-1.0))
            >>> batch = rb.sample()  # two offline rows, then two online ones
            >>> (batch["x"] - batch["edas", "offset", "x"]).squeeze(-1)
            tensor([ 0.,  0., -1., -1.])
        """
        return _Untranslated(self)

    @property
    def bounds(self) -> TranslationBounds:
        """The bounds in use (restored from the state dict after ``rb.loads``)."""
        return TranslationBounds.from_flat(
            self.low, self.high, keys=self.state_keys, shapes=self._shapes
        )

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
        flat = self._uniform(n, like)
        if self.p < 1.0:
            gen = self.generator
            keep = torch.rand((n, 1), generator=gen, device=flat.device, dtype=like.dtype) < self.p
            flat = flat * keep
        if groups is not None:
            flat = flat[groups.to(flat.device)]
        if flat.device != like.device:
            flat = flat.to(like.device)
        return flat.reshape(*batch_shape, self.low.shape[0])

    def _uniform(self, n: int, like: torch.Tensor) -> torch.Tensor:
        """``n`` flat offsets on the generator's device (``like``'s without one)."""
        gen = self.generator
        device = gen.device if gen is not None else like.device
        low, high = self.low, self.high
        if low.device != device or low.dtype != like.dtype:
            low, high = low.to(device, like.dtype), high.to(device, like.dtype)
        return uniform_offsets(low, high, n, gen)

    def _validated(self, tensordict: TensorDictBase, flat: torch.Tensor):
        """The offsets with rejected ones redrawn, then zeroed; and which were kept."""
        batch_shape = tensordict.batch_size
        flat = flat.reshape(-1, flat.shape[-1]).clone()
        view = tensordict.select(*self.validity.in_keys).reshape(-1)
        pending = (flat != 0).any(-1).nonzero().squeeze(-1)
        for attempt in range(self.redraws + 1):
            if not len(pending):
                break
            ok = self.validity(view[pending], flat[pending]).to(pending.device)
            pending = pending[~ok]
            if attempt < self.redraws:
                flat[pending] = self._uniform(len(pending), flat).to(flat.device)
        flat[pending] = 0
        kept = (flat != 0).any(-1, keepdim=True)
        return flat.reshape(*batch_shape, -1), kept.reshape(*batch_shape, 1)

    def forward(
        self, tensordict: TensorDictBase, offsets: TensorDictBase | None = None
    ) -> TensorDictBase:
        """Translates ``tensordict`` by fresh offsets, or by ``offsets`` when given."""
        batch_shape = tensordict.batch_size
        # Read and check every target before anything is written: a bad batch fails whole.
        values = [
            self._read(tensordict, key, required, dims, i)
            for key, required, dims, i in self._targets
        ]
        if self._goals_unset:
            self._refuse_unmapped_goals(tensordict)
        if self.traj_key is None and not self._sequences_checked:
            self._warn_if_sequences(tensordict)
        if not self._goals_checked and tensordict.numel() >= GOAL_CHECK_MIN_ROWS:
            check_goal_keys(tensordict.reshape(-1), self._goals_given)
            self._goals_checked = True
        kept = None
        if offsets is None:
            flat = self._draw(tensordict, values[0])
            if self.validity is not None:
                flat, kept = self._validated(tensordict, flat)
        else:
            flat = flatten(
                [
                    self._offset(offsets, k, batch_shape + s)
                    for k, s in zip(self.state_keys, self._shapes)
                ],
                batch_shape,
            )
        per_key = unflatten(flat, self._shapes)
        for (key, _, dims, i), x in zip(self._targets, values):
            if x is not None:
                u = per_key[i] if dims is None else per_key[i][..., dims]
                if u.dtype != x.dtype:
                    u = u.to(x.dtype)
                # Replaced, never written into: the replay buffer's storage stays untouched.
                tensordict.set(key, x + u)
        if self.offset_key is not None:
            for k, u in zip(self.state_keys, per_key):
                key = unravel_key((self.offset_key, k))
                before = tensordict.get(key, None)
                tensordict.set(key, u if before is None else before + u)
        if kept is not None and self.valid_key is not None:
            tensordict.set(self.valid_key, kept)
        return tensordict

    def _refuse_unmapped_goals(self, tensordict: TensorDictBase) -> None:
        skip = () if self.offset_key is None else _tuple(self.offset_key)
        goals = sorted(
            key_str(k)
            for k in tensordict.keys(include_nested=True, leaves_only=True)
            if "goal" in _tuple(k)[-1].lower() and not (skip and _tuple(k)[: len(skip)] == skip)
        )
        if goals:
            raise ValueError(
                f"EquivariantAugment: the batch holds goal-like entries {goals} and goal_keys "
                "is not set, so the states would move and the goals would not; map each goal "
                "to the state key it lives in (goal_keys={'goal': 'position'}), or pass "
                "goal_keys={} to leave them where they are"
            )
        self._goals_unset = False  # checked once: a buffer's batches share their keys

    def _warn_if_sequences(self, tensordict: TensorDictBase) -> None:
        """Warns when the first batch looks like trajectories cut into slices; a buffer's
        sampler makes every batch alike, so later ones are not looked at."""
        self._sequences_checked = True
        ids = {k: tensordict.get(k, None) for k in _TRAJ_KEYS}
        found = next((k for k, v in ids.items() if v is not None), None)
        if tensordict.batch_dims > 1:
            why = f"the batch has {tensordict.batch_dims} dimensions {tuple(tensordict.batch_size)}"
        elif found is not None and len(ids[found]) > 2 and self._check_slices:
            traj = ids[found].reshape(len(ids[found]), -1)[:, 0]
            # A uniform sample of a dataset rarely draws two steps of one trajectory in a
            # row; a SliceSampler's batch is made of such runs.
            if (traj[1:] == traj[:-1]).float().mean() < 0.5:
                return
            why = f"consecutive elements share their {key_str(found)!r}, as slices do"
        else:
            return
        name = key_str(found) if found is not None else "your trajectory id"
        warnings.warn(
            f"EquivariantAugment: {why}, but traj_key is not set, so every step gets its own "
            f"offset and trajectories are torn apart; pass traj_key={name!r} (one offset per "
            "trajectory) if the batch holds sequences",
            stacklevel=3,
        )

    def _read(self, tensordict, key, required, dims, i) -> torch.Tensor | None:
        x = tensordict.get(key, None)
        if x is None:
            if required:
                raise KeyError(
                    f"EquivariantAugment: {key_str(key)!r} not found in the sampled batch "
                    f"(keys: {_keys(tensordict)})"
                )
            return None
        shape = self._shapes[i] if dims is None else torch.Size([dims_count(dims)])
        expected = tensordict.batch_size + shape
        if x.shape != expected:
            state = self.state_keys[i]
            what = "" if state == key else f" (it moves with {key_str(state)!r})"
            raise ValueError(
                f"EquivariantAugment: {key_str(key)!r}{what} has shape {tuple(x.shape)}, "
                f"expected {tuple(expected)} (batch {tuple(tensordict.batch_size)} + the "
                "bounds' feature shape)"
            )
        if not x.is_floating_point():
            raise TypeError(
                f"EquivariantAugment: {key_str(key)!r} is {x.dtype}; translations need floats"
            )
        if x.dtype in (torch.float16, torch.bfloat16):
            raise TypeError(
                f"EquivariantAugment: {key_str(key)!r} is {x.dtype}: an offset added in half "
                "precision changes next - state by more than a typical step; cast the data "
                "to float32 first (td.float())"
            )
        return x

    def _offset(self, offsets: TensorDictBase, key: NestedKey, expected: torch.Size):
        u = offsets.get(key, None) if isinstance(offsets, TensorDictBase) else None
        if u is None:
            raise KeyError(f"offsets must be a TensorDict with an entry {key_str(key)!r}")
        if u.shape != expected:
            raise ValueError(
                f"offsets[{key_str(key)!r}] has shape {tuple(u.shape)}, expected {tuple(expected)}"
            )
        return u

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
            key_str(g): key_str(s) if dims is None else (key_str(s), dims_list(dims))
            for g, (s, dims) in self.goal_keys.items()
        }
        return (
            f"{type(self).__name__}(state_keys={[key_str(k) for k in self.state_keys]}, "
            f"goal_keys={goals}, p={self.p}, traj_key="
            f"{None if self.traj_key is None else key_str(self.traj_key)!r})"
        )


class _Untranslated(Transform):
    """:meth:`EquivariantAugment.untranslated`'s transform: zero offsets, nothing moved."""

    def __init__(self, augment: EquivariantAugment) -> None:
        prefix = augment.offset_key
        offsets = [] if prefix is None else [unravel_key((prefix, k)) for k in augment.state_keys]
        super().__init__(in_keys=list(augment.state_keys), out_keys=offsets)
        self._shapes = augment._shapes
        # Translated rows record validity only where a check judged them.
        self.valid_key = augment.valid_key if augment.validity is not None else None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        zeros = []
        for key, shape in zip(self.in_keys, self._shapes):
            x = tensordict.get(key, None)
            if x is None or x.shape != batch + shape:
                got = "missing" if x is None else f"of shape {tuple(x.shape)}"
                raise (KeyError if x is None else ValueError)(
                    f"EquivariantAugment.untranslated: {key_str(key)!r} is {got} in the sampled "
                    f"batch, expected {tuple(batch + shape)} (keys: {_keys(tensordict)})"
                )
            zeros.append(torch.zeros_like(x))
        for key, zero in zip(self.out_keys, zeros):
            if tensordict.get(key, None) is None:
                tensordict.set(key, zero)
        if self.valid_key is not None and tensordict.get(self.valid_key, None) is None:
            untranslated = torch.zeros(*batch, 1, dtype=torch.bool, device=zeros[0].device)
            tensordict.set(self.valid_key, untranslated)
        return tensordict

    _call = _reset = _step = EquivariantAugment._env_error


# Where TorchRL's collectors and samplers keep trajectory ids.
_TRAJ_KEYS = (("collector", "traj_ids"), "episode", "traj_ids")


def _tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _key_list(key: NestedKey) -> list[str]:
    return [key] if isinstance(key, str) else list(key)


def _describe(state: dict) -> str:
    keys = ", ".join(
        f"{'.'.join(k)} {tuple(s)}" for k, s in zip(state["state_keys"], state["shapes"])
    )
    goals = {
        ".".join(g): ".".join(s) + ("" if d is None else str(d)) for g, s, d in state["goal_keys"]
    }
    return f"[{keys}] with goals {goals}"


def _next(key: NestedKey) -> NestedKey:
    return unravel_key(("next", key))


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
    offset_key: NestedKey | None = None,
) -> TensorDictBase:
    """The paper's materialized augmented dataset D' = the union of ``copies`` translated copies.

    Each copy translates every element of ``data`` by its own fresh offset (or every
    trajectory, with ``traj_key``), exactly as :class:`EquivariantAugment` does at sample
    time. ``data`` is left untouched. The result holds ``copies * len(data)`` elements
    (concatenated along the first batch dimension, copy after copy): prefer the
    on-the-fly transform when memory matters. ``goal_keys`` as for the transform (unset, a
    dataset with goal-like entries is refused); ``offset_key`` records each element's offset
    in the result (default ``None``: not stored, it would add the states' size again).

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
        bounds, goal_keys=goal_keys, traj_key=traj_key, generator=generator, offset_key=offset_key
    )
    transform._check_slices = False
    return torch.cat([transform(data.copy()) for _ in range(copies)], dim=0)
