"""Mirrored samples on ``rb.sample()``: each transition mapped by one :class:`Mirror`."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from torchrl.envs.transforms import Transform

from torchrl_edas.data import flatten, unflatten
from torchrl_edas.goals import check_sampling, goal_source
from torchrl_edas.mirror import Mirror
from torchrl_edas.utils import key_str
from torchrl_edas.validity import ValidityCheck

__all__ = ["MirrorAugment"]


class MirrorAugment(Transform):
    """Maps every sampled transition by a mirror drawn from ``mirrors`` (or leaves it).

    A replay-buffer transform: on ``rb.sample()`` each element gets, with probability
    ``p``, one of ``mirrors`` (uniformly), else the identity. The mirror maps the state keys
    (their features concatenated in order: the flat vector a :class:`Mirror` acts on), the
    next states ``(next_key, k)``, the goals mapped to them and the action, all rows by
    their own element. ``next - state`` and ``goal - state`` map by the mirror's signed
    permutation, so a goal-distance reward is unchanged; for mirror-equivariant dynamics
    the mirrored transition is as valid as the original. Entries are replaced, never
    written into: the storage keeps the raw data.

    Each batch records the element each row got at ``mirror_key`` (``[*batch]`` int64, an
    index into :attr:`elements`, whose entry 0 is the identity); ``t(td, elements=...)``
    applies given indices instead of drawing, so a call can be replayed. With translations,
    compose the two in a ``Compose``, mirror first: ``Compose(MirrorAugment(...),
    EquivariantAugment(...))`` gives ``M(s) + u``, and the batch records both the element
    and the offset.

    Args:
        mirrors: one mirror or a sequence of them, over the flat state of ``state_keys``.

    Keyword Args:
        state_keys: the mirrored state entries, in the order of the mirrors' coordinates
            (the bounds' keys, for a translation composed after).
        action_key: the action, mapped by the mirrors' action permutation and signs.
        goal_keys: ``{goal_key: state_key}`` or ``{goal_key: (state_key, dims)}`` as for
            :class:`~torchrl_edas.EquivariantAugment`: the goal lives in those coordinates
            and is mirrored with them, which needs every mirror to map them among
            themselves (checked at the first batch). ``{}``: goals stay; left unset, a
            batch with a goal-like entry is refused.
        p: the probability that an element is mirrored.
        traj_key: when given, the elements sharing a value of this key share one mirror.
        generator: a ``torch.Generator`` for the draws (made on its device).
        next_key: where next states live: ``(next_key, k)``.
        mirror_key: where the batch records each row's element (``None``: not recorded).
        validity: a calibrated :class:`~torchrl_edas.ValidityCheck` over the same state
            keys: a mirrored element it rejects (:meth:`~torchrl_edas.ValidityCheck.accepts`)
            is left unmirrored (index 0). Not with ``traj_key``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_edas import Mirror, MirrorAugment
        >>> data = TensorDict(
        ...     {"position": torch.full((100, 2), 0.25), "action": torch.ones(100, 2),
        ...      "goal": torch.full((100, 2), 0.5),
        ...      "next": {"position": torch.full((100, 2), 0.375)}}, batch_size=[100])
        >>> flip_x = Mirror.reflection(2, 2, state_dims=[0], centre=0.0, action_dims=[0])
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=6)
        >>> _ = rb.extend(data)
        >>> _ = rb.append_transform(MirrorAugment(flip_x, state_keys=["position"],
        ...     goal_keys={"goal": "position"}, p=0.5, generator=torch.Generator().manual_seed(0)))
        >>> batch = rb.sample()
        >>> batch["edas", "mirror"].tolist()
        [1, 0, 1, 0, 1, 1]
        >>> batch["position"][:, 0].tolist(), batch["action"][:, 0].tolist()
        ([-0.25, 0.25, -0.25, 0.25, -0.25, -0.25], [-1.0, 1.0, -1.0, 1.0, -1.0, -1.0])
        >>> (batch["goal"] - batch["position"])[:2].tolist()  # goal - state mirrored
        [[-0.25, 0.25], [0.25, 0.25]]
        >>> bool((rb.storage[:]["position"] == 0.25).all())  # the storage is untouched
        True
    """

    def __init__(
        self,
        mirrors: Mirror | Sequence[Mirror],
        *,
        state_keys: Sequence[NestedKey],
        action_key: NestedKey = "action",
        goal_keys: Mapping[NestedKey, NestedKey | tuple] | None = None,
        p: float = 1.0,
        traj_key: NestedKey | None = None,
        generator: torch.Generator | None = None,
        next_key: str = "next",
        mirror_key: NestedKey | None = ("edas", "mirror"),
        validity: ValidityCheck | None = None,
    ) -> None:
        mirrors = [mirrors] if isinstance(mirrors, Mirror) else list(mirrors)
        if not mirrors or not all(isinstance(m, Mirror) for m in mirrors):
            raise TypeError(
                "mirrors must be a Mirror or a non-empty sequence of them, got "
                f"{[type(m).__name__ for m in mirrors]}"
            )
        dims = {(m.state_dim, m.action_dim) for m in mirrors}
        if len(dims) > 1:
            raise ValueError(
                f"mirrors act on different (state, action) sizes {sorted(dims)}: one flat "
                "state and action for all of them"
            )
        if isinstance(state_keys, (str, tuple)) or not state_keys:
            raise ValueError(f"state_keys must be a non-empty list of keys, got {state_keys!r}")
        check_sampling(p, generator, goal_keys)
        state_keys = [unravel_key(k) for k in state_keys]
        goals = {}
        for g, value in (goal_keys or {}).items():
            s, d = goal_source(value)
            if s not in state_keys:
                raise ValueError(
                    f"goal_keys maps {key_str(g)!r} to {key_str(s)!r}, which is not among "
                    f"the state keys {[key_str(k) for k in state_keys]}"
                )
            if unravel_key(g) in state_keys:
                raise ValueError(f"{key_str(g)!r} is a state key; it cannot also be a goal key")
            goals[unravel_key(g)] = (s, d)
        if validity is not None:
            if not isinstance(validity, ValidityCheck):
                raise TypeError(f"validity must be a ValidityCheck, got {type(validity)}")
            if validity.state_keys != state_keys:
                raise ValueError(
                    f"validity judges the state keys {[key_str(k) for k in validity.state_keys]}"
                    f", the mirrors map {[key_str(k) for k in state_keys]}: they must match"
                )
            if traj_key is not None:
                raise ValueError(
                    "validity judges each element on its own, traj_key gives whole "
                    "trajectories one mirror: use one or the other"
                )
        self.state_keys, self.goal_keys = state_keys, goals
        self.next_key = next_key
        self.action_key = unravel_key(action_key)
        keys = [*state_keys, *(unravel_key((next_key, k)) for k in state_keys), self.action_key]
        keys += [k for g in goals for k in (g, unravel_key((next_key, g)))]
        super().__init__(in_keys=keys, out_keys=keys)
        self.mirrors = mirrors
        self._goals_unset = goal_keys is None
        self.p = float(p)
        self.traj_key = None if traj_key is None else unravel_key(traj_key)
        self.generator = generator
        self.mirror_key = None if mirror_key is None else unravel_key(mirror_key)
        self.validity = validity
        self._layout = None  # (shapes, goal flat indices), from the first batch

    @property
    def elements(self) -> tuple[Mirror, ...]:
        """The identity, then the mirrors: what the recorded indices point into."""
        m = self.mirrors[0]
        return (Mirror.identity(m.state_dim, m.action_dim, m.centre), *self.mirrors)

    def get_extra_state(self) -> dict:
        """The mirrors and the keys they map, saved with ``rb.dumps()``."""
        return {
            "mirrors": [m.to_dict() for m in self.mirrors],
            "state_keys": [key_str(k) for k in self.state_keys],
            "action_key": key_str(self.action_key),
        }

    def set_extra_state(self, state: dict) -> None:
        mine = self.get_extra_state()
        if (state["state_keys"], state["action_key"]) != (mine["state_keys"], mine["action_key"]):
            raise ValueError(
                f"MirrorAugment: the saved mirrors map the state keys {state['state_keys']} "
                f"and action {state['action_key']!r}, this transform {mine['state_keys']} "
                f"and {mine['action_key']!r}"
            )
        self.mirrors = [Mirror.from_dict(d) for d in state["mirrors"]]
        self._layout = None

    def _tables(self, like: torch.Tensor):
        """Per element ``[K + 1, ...]``: state perm, sign, centre; action perm, sign."""
        el = self.elements
        dev, dt = like.device, like.dtype

        def t(name, dtype):
            return torch.tensor([getattr(m, name) for m in el], dtype=dtype, device=dev)

        return (
            t("state_perm", torch.long),
            t("state_sign", dt),
            t("centre", dt),
            t("action_perm", torch.long).reshape(len(el), -1),
            t("action_sign", dt).reshape(len(el), -1),
        )

    def _draw(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[*batch]`` element indices: 0 (identity) or 1..K, uniform, with probability p."""
        shape = tensordict.batch_size
        groups = None
        if self.traj_key is not None:
            traj = tensordict.get(self.traj_key, None)
            if traj is None or traj.shape != shape:
                got = "missing" if traj is None else f"of shape {tuple(traj.shape)}"
                raise (KeyError if traj is None else ValueError)(
                    f"MirrorAugment: traj_key {key_str(self.traj_key)!r} is {got} in the "
                    f"sampled batch, expected the batch shape {tuple(shape)}"
                )
            _, groups = torch.unique(traj.reshape(-1), return_inverse=True)
            n = int(groups.max()) + 1 if groups.numel() else 0
        else:
            n = shape.numel()
        gen = self.generator
        device = gen.device if gen is not None else tensordict.device or torch.device("cpu")
        index = torch.randint(1, len(self.mirrors) + 1, (n,), generator=gen, device=device)
        if self.p < 1.0:
            index = index * (torch.rand(n, generator=gen, device=device) < self.p)
        if groups is not None:
            index = index[groups.to(device)]
        return index.reshape(shape)

    def forward(
        self, tensordict: TensorDictBase, elements: torch.Tensor | None = None
    ) -> TensorDictBase:
        """Mirrors ``tensordict`` by fresh draws, or by the indices ``elements`` given."""
        batch = tensordict.batch_size
        states = [self._read(tensordict, k) for k in self.state_keys]
        nexts = [self._read(tensordict, (self.next_key, k)) for k in self.state_keys]
        action = self._read(tensordict, self.action_key)
        shapes = [x.shape[len(batch) :] for x in states]
        layout = self._check_layout(shapes, tensordict)
        for k, x, nx in zip(self.state_keys, states, nexts):
            if nx.shape != x.shape:
                raise ValueError(
                    f"MirrorAugment: {key_str((self.next_key, k))!r} has shape "
                    f"{tuple(nx.shape)}, {key_str(k)!r} {tuple(x.shape)}: they must match"
                )
        act = action.reshape(*batch, -1)
        if act.shape[-1] != self.mirrors[0].action_dim:
            raise ValueError(
                f"MirrorAugment: {key_str(self.action_key)!r} has shape {tuple(action.shape)}, "
                f"{self.mirrors[0].action_dim} features after the batch {tuple(batch)} expected"
            )
        goals = {}
        for g in self.goal_keys:
            for key, required in ((g, True), (unravel_key((self.next_key, g)), False)):
                value = self._read(tensordict, key, required)
                if value is not None:
                    goals[key] = (value, layout[g])
        if self._goals_unset:
            self._refuse_unmapped_goals(tensordict)
        index = self._draw(tensordict) if elements is None else self._given(elements, batch)
        flat, flat_next = flatten(states, batch), flatten(nexts, batch)
        index = index.to(flat.device)
        perm, sign, centre, aperm, asign = self._tables(flat)

        def apply(index):  # every row by its own element
            p, s, c = perm[index], sign[index], centre[index]

            def mirror(x):
                return c + s * (x.gather(-1, p) - c.gather(-1, p))

            new_goals = {}
            for key, (value, idx) in goals.items():
                # The goal in place of its coordinates of the state: each mirror maps them
                # among themselves (checked), so the mirrored coordinates are the goal's.
                as_state = flat.clone()
                as_state[..., idx] = value.reshape(*batch, -1).to(flat.dtype)
                new_goals[key] = mirror(as_state)[..., idx].to(value.dtype).reshape(value.shape)
            new_action = asign[index].to(act.dtype) * act.gather(-1, aperm[index])
            return mirror(flat), mirror(flat_next), new_action, new_goals

        new_state, new_next, new_action, new_goals = apply(index)
        if self.validity is not None and elements is None:
            index = self._validated(tensordict, index, new_state, new_next, new_action, new_goals)
            new_state, new_next, new_action, new_goals = apply(index)
        # Replaced, never written into: the replay buffer's storage stays untouched.
        for k, x, v in zip(self.state_keys, states, unflatten(new_state, shapes)):
            tensordict.set(k, v.to(x.dtype))
        for k, x, v in zip(self.state_keys, nexts, unflatten(new_next, shapes)):
            tensordict.set((self.next_key, k), v.to(x.dtype))
        tensordict.set(self.action_key, new_action.reshape(action.shape))
        for key, value in new_goals.items():
            tensordict.set(key, value)
        if self.mirror_key is not None:
            if tensordict.get(self.mirror_key, None) is not None:
                raise ValueError(
                    f"MirrorAugment: the batch already records mirrors at "
                    f"{key_str(self.mirror_key)!r}: a batch mirrored twice has no one index "
                    "per row; give the second transform another mirror_key"
                )
            tensordict.set(self.mirror_key, index)
        return tensordict

    def _validated(self, tensordict, index, new_state, new_next, new_action, new_goals):
        """``index`` with the mirrored rows the check rejects set to 0 (unmirrored)."""
        batch = tensordict.batch_size
        rows = index.reshape(-1).nonzero().squeeze(-1)
        if not len(rows):
            return index
        view = tensordict.select(*self.validity.in_keys, strict=False).reshape(-1)[rows].clone()
        shapes = [tensordict.get(k).shape[len(batch) :] for k in self.state_keys]
        n = new_state.shape[-1]
        for k, v in zip(self.state_keys, unflatten(new_state.reshape(-1, n)[rows], shapes)):
            view.set(k, v)
        for k, v in zip(self.state_keys, unflatten(new_next.reshape(-1, n)[rows], shapes)):
            view.set((self.next_key, k), v)
        if self.action_key in view.keys(include_nested=True):
            a = new_action.reshape(-1, new_action.shape[-1])[rows]
            view.set(self.action_key, a.reshape(view.get(self.action_key).shape))
        for key, value in new_goals.items():
            if key in view.keys(include_nested=True):
                view.set(key, value.reshape(-1, *value.shape[len(batch) :])[rows])
        ok = self.validity.accepts(view).to(index.device)
        flat_index = index.reshape(-1).clone()
        flat_index[rows[~ok]] = 0
        return flat_index.reshape(batch)

    def _check_layout(self, shapes, tensordict) -> dict:
        """Goal -> flat state indices; checks the state's size and that each mirror maps
        each goal's coordinates among themselves (once per layout of shapes)."""
        key = tuple(tuple(s) for s in shapes)
        if self._layout is not None and self._layout[0] == key:
            return self._layout[1]
        sizes = [int(torch.Size(s).numel()) for s in shapes]
        n = self.mirrors[0].state_dim
        if sum(sizes) != n:
            described = {key_str(k): tuple(s) for k, s in zip(self.state_keys, shapes)}
            raise ValueError(
                f"MirrorAugment: the state keys {described} hold {sum(sizes)} features, the "
                f"mirrors act on {n}"
            )
        starts = dict(zip(self.state_keys, [sum(sizes[:i]) for i in range(len(sizes))]))
        layout = {}
        for g, (s, dims) in self.goal_keys.items():
            size = sizes[self.state_keys.index(s)]
            local = list(range(size)) if dims is None else _dims(dims, size, g, s)
            idx = [starts[s] + d for d in local]
            for i, m in enumerate(self.mirrors):
                outside = [j for j in idx if m.state_perm[j] not in idx]
                if outside:
                    raise ValueError(
                        f"MirrorAugment: mirror {i} fills state coordinate {outside[0]}, where "
                        f"goal {key_str(g)!r} lives, from coordinate "
                        f"{m.state_perm[outside[0]]}, where it does not: the goal cannot follow"
                    )
            layout[g] = torch.tensor(idx, dtype=torch.long)
        self._layout = (key, layout)
        return layout

    def _given(self, elements, batch) -> torch.Tensor:
        if not isinstance(elements, torch.Tensor) or elements.shape != batch:
            got = type(elements).__name__ if not isinstance(elements, torch.Tensor) else ""
            got = got or f"shape {tuple(elements.shape)}"
            raise ValueError(f"elements must be a tensor of the batch shape {tuple(batch)}: {got}")
        if elements.dtype.is_floating_point or elements.dtype == torch.bool:
            raise TypeError(f"elements must hold integer indices, got {elements.dtype}")
        bad = (elements < 0) | (elements > len(self.mirrors))
        if bad.any():
            raise ValueError(
                f"elements holds {int(elements[bad][0])}, outside 0..{len(self.mirrors)} "
                "(0: the identity, then the mirrors)"
            )
        return elements.long()

    def _read(self, tensordict, key, required=True):
        key = unravel_key(key)
        x = tensordict.get(key, None)
        if x is None:
            if required:
                keys = sorted(key_str(k) for k in tensordict.keys(True, True))
                raise KeyError(
                    f"MirrorAugment: {key_str(key)!r} not found in the sampled batch (keys: {keys})"
                )
            return None
        if not x.is_floating_point():
            raise TypeError(f"MirrorAugment: {key_str(key)!r} is {x.dtype}; mirrors need floats")
        if x.shape[: tensordict.batch_dims] != tensordict.batch_size:
            raise ValueError(
                f"MirrorAugment: {key_str(key)!r} has shape {tuple(x.shape)}, not the batch's "
                f"{tuple(tensordict.batch_size)} in front"
            )
        return x

    def _refuse_unmapped_goals(self, tensordict: TensorDictBase) -> None:
        skip = () if self.mirror_key is None else self.mirror_key[:1]
        goals = sorted(
            key_str(k)
            for k in tensordict.keys(include_nested=True, leaves_only=True)
            if "goal" in (k if isinstance(k, str) else k[-1]).lower()
            and not (isinstance(k, tuple) and skip and k[:1] == skip)
        )
        if goals:
            raise ValueError(
                f"MirrorAugment: the batch holds goal-like entries {goals} and goal_keys is not "
                "set, so the states would be mirrored and the goals would not; map each goal to "
                "the state key it lives in (goal_keys={'goal': 'position'}), or pass "
                "goal_keys={} to leave them where they are"
            )
        self._goals_unset = False

    def _env_error(self, *args, **kwargs):
        raise RuntimeError(
            "MirrorAugment is a replay-buffer transform: it mirrors sampled transitions "
            "(state, next state, goal and action together) and cannot run inside an "
            "environment (TransformedEnv); append it to a replay buffer: "
            "rb.append_transform(MirrorAugment(...))."
        )

    _call = _env_error
    _reset = _env_error
    _step = _env_error

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(mirrors={len(self.mirrors)}, state_keys="
            f"{[key_str(k) for k in self.state_keys]}, action_key={key_str(self.action_key)!r}, "
            f"goal_keys={ {key_str(g): key_str(s) for g, (s, _) in self.goal_keys.items()} }, "
            f"p={self.p})"
        )


def _dims(dims, size: int, goal, state) -> list[int]:
    out = list(range(*dims.indices(size))) if isinstance(dims, slice) else [int(d) for d in dims]
    if not out or len(set(out)) != len(out) or not all(0 <= d < size for d in out):
        raise ValueError(
            f"goal_keys[{key_str(goal)!r}]: dims {out!r} must be distinct integers in "
            f"[0, {size}) of {key_str(state)!r}"
        )
    return out
