"""Per-sample validity of translated transitions: does the dynamics model say ``s + u`` works?

The bounds of step 2 are one box for the whole state space. Where the physics is
translation-equivariant only in places (a maze: free space, but walls), some offsets of the
box move a transition into or through a wall. :class:`ValidityCheck` judges each translated
transition ``(s + u, a) -> s' + u`` on its own, with an ensemble of dynamics models: it is
kept when the models' error on it stays within what they make on the data itself, and when
they agree on it (where they disagree, the data never told them what happens there).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import ReplayBuffer

from torchrl_edas.data import flatten, transitions, unflatten
from torchrl_edas.dynamics import DynamicsModel
from torchrl_edas.utils import key_str, make_generator

__all__ = ["ValidityCheck", "equivariance_errors"]


def equivariance_errors(
    models: Sequence[TensorDictModuleBase],
    data: TensorDictBase,
    offsets: torch.Tensor,
    *,
    state_keys: Sequence[NestedKey],
    delta_scale: torch.Tensor,
    next_key: str = "next",
    periods: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each model's error on every transition translated by its offset, and its prediction.

    For transition ``i`` and model ``m``: the predicted step ``f_m(s + u, a) - (s + u)``
    against the observed one ``s' - s``, squared and averaged over the state dimensions in
    units of ``delta_scale`` (the spread of ``s' - s`` per dimension). Translating by ``u``
    leaves the observed step unchanged, so a large error means the model expects something
    else to happen at ``s + u``: the translated transition is not what the physics does there.

    Args:
        models: dynamics models, TensorDictModules reading the state keys and the action and
            writing ``(next_key, k)`` for every state key (e.g. :class:`DynamicsModel`).
        data: transitions ``[N]`` with the state keys, the models' other inputs and
            ``(next_key, k)``.
        offsets: ``[N, D]``, the state keys' features flattened in order (``D`` in all).

    Keyword Args:
        state_keys: the translated entries. delta_scale: ``[D]``. next_key: as the models'.
        periods: ``[D]``, the period of each coordinate (``inf`` where it has none): a
            translated angle is wrapped into ``[-period / 2, period / 2)`` before the models
            see it, so a shoulder turned past pi is the state it is, not an input the data
            never held. ``None``: no coordinate wraps.

    Returns:
        ``(errors [M, N], steps [M, N, D])``: the errors and the predicted steps in units of
        ``delta_scale``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> drift = TensorDictModule(lambda x: x + 0.1, in_keys=["x"], out_keys=[("next", "x")])
        >>> data = TensorDict({"x": torch.zeros(3, 1), "next": {"x": torch.full((3, 1), 0.1)}}, [3])
        >>> errors, steps = equivariance_errors([drift], data, torch.ones(3, 1),
        ...                                     state_keys=["x"], delta_scale=torch.ones(1))
        >>> errors.abs().max() < 1e-12, steps.shape
        (tensor(True), torch.Size([1, 3, 1]))
    """
    state_keys = [unravel_key(k) for k in state_keys]
    next_keys = [unravel_key((next_key, k)) for k in state_keys]
    n = data.batch_size
    states = [data.get(k) for k in state_keys]
    shapes = [s.shape[len(n) :] for s in states]
    if offsets.shape != (*n, sum(s.numel() for s in shapes)):
        raise ValueError(
            f"offsets must be [{', '.join(map(str, n))}, D] with D the state keys' "
            f"{sum(s.numel() for s in shapes)} features, got {tuple(offsets.shape)}"
        )
    observed = flatten([data.get(k) for k in next_keys], n) - flatten(states, n)
    moved_flat = flatten(states, n) + offsets.to(states[0].dtype)
    if periods is not None:
        periods = periods.to(moved_flat)
        wrapped = torch.remainder(moved_flat + periods / 2, periods) - periods / 2
        moved_flat = torch.where(torch.isfinite(periods), wrapped, moved_flat)
    moved = unflatten(moved_flat, shapes)
    given = dict(zip(state_keys, moved, strict=True))
    errors, steps = [], []
    for model in models:
        step = flatten(_predict(model, data, given, next_keys), n) - moved_flat
        step = step.to(torch.float32)
        step = step / delta_scale
        steps.append(step)
        errors.append((step - observed.to(torch.float32) / delta_scale).pow(2).mean(-1))
    return torch.stack(errors), torch.stack(steps)


def _predict(model, data: TensorDictBase, given: dict, keys: list) -> list[torch.Tensor]:
    """``model``'s outputs ``keys`` on ``data`` with the entries ``given`` replaced."""
    if type(model) is TensorDictModule or isinstance(model, DynamicsModel):
        # A TensorDictModule's contract: its module maps the in_keys' tensors to the
        # out_keys' outputs. Calling it directly skips the tensordict round trip, which
        # costs more than these small networks (inside rb.sample(), at every batch).
        inputs = [given[k] if k in given else data.get(k) for k in map(unravel_key, model.in_keys)]
        out = model.module(*inputs)
        out = dict(zip(map(unravel_key, model.out_keys), (out,) if torch.is_tensor(out) else out))
        return [out[k] for k in keys]
    inputs = data.select(*model.in_keys, strict=False)
    for key, value in given.items():
        inputs.set(key, value)
    out = model(inputs)
    return [out.get(k) for k in keys]


class ValidityCheck(nn.Module):
    """Tells, per translated transition, whether an ensemble of dynamics models accepts it.

    A translated transition ``(s + u, a) -> s' + u`` is **valid** when both

    - the error of the models' mean prediction on it (:func:`equivariance_errors`) is at
      most ``max_error``,
    - and, with two models or more, their disagreement there (the variance of their
      predicted steps, averaged over dimensions, in the same units) is at most
      ``max_disagreement``: where they disagree, the data never told them what happens;
    - and, with ``support_dims``, the translated state lies where the data have been: in a
      cell, of a grid over those dimensions (``support_cell`` wide in their own units, or
      else ``support_width`` standard deviations of each), that holds a state of the support
      data (with ``support_next``, the translated
      next state too; with ``support_goals``, each translated goal too). Models that agree
      can still both be wrong where no data ever was: inside a maze's walls, which free
      corridors surround, they interpolate free motion.

    :meth:`calibrate` sets both thresholds to the ``quantile`` of the same statistics on
    untranslated transitions: a translation is kept when it looks like the data itself to
    the models. Held-out transitions (not those the models were fitted on) calibrate
    honestly; the training data give lower errors, hence stricter thresholds.

    Use it through :class:`~torchrl_edas.EquivariantAugment` (``validity=``), which redraws
    rejected offsets and falls back to the untranslated transition; or call it on a batch and
    its flat offsets ``[N, D]`` to get the mask ``[N]``.

    Args:
        models: one or more fitted dynamics models (:meth:`fit` fits an ensemble).

    Keyword Args:
        state_keys: the translated state entries (the bounds' keys, in their order).
        next_key: where next states live: ``(next_key, k)``.
        quantile: the calibration quantile of both thresholds. Default ``0.99``.
        periods: ``{state_key: [period or None per feature]}`` for coordinates that are
            angles (e.g. ``{"position": [2 * math.pi, None]}``): translated values are
            wrapped into ``[-period / 2, period / 2)`` before the models see them.
        support_dims: flat indices of the state features whose occupied region a translated
            state must stay in (e.g. ``[0, 1]``, a maze's position); ``None``: no such test.
        support_width: the grid's cell size, in standard deviations of each support feature
            (when ``support_cell`` is None). The data's spread is no length of the space:
            in a maze it grows with the maze while the corridors do not.
        support_cell: the grid's cell size in the support features' own units, one number
            or one per support feature (e.g. a quarter of a maze's cell), instead of
            ``support_width``.
        support_anchor: a point ``[len(support_dims)]`` the grid's lines go through (e.g. a
            corner of a maze's cells, whose walls then fall on cell boundaries, so no grid
            cell straddles a wall's face); needs ``support_cell``. Default: the grid starts
            one cell below the data's smallest value.
        support_next: test the translated next state ``s' + u`` against the support too.
            Default ``False`` (docs/design-notes.md, "The next state in the support").
        support_goals: ``{goal_key: dims}``, goals that must land in the support too: the
            goal's coordinates are the flat state features ``dims`` and move by the state's
            offset on them (as :class:`~torchrl_edas.EquivariantAugment`'s ``goal_keys``
            map them; e.g. ``{"desired_goal": [0, 1]}`` for a maze's position). ``dims`` must
            cover ``support_dims``. A state translated into free space can carry its goal
            into a wall (docs/design-notes.md, "Goals in the support").

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> g = torch.Generator().manual_seed(0)
        >>> x, a = torch.rand(2000, 1, generator=g) * 2 - 1, torch.rand(2000, 1, generator=g)
        >>> # A wall at x = 1: the mass moves by 0.1 * a, but never beyond it.
        >>> data = TensorDict({"x": x, "action": a,
        ...                    "next": {"x": (x + 0.1 * a).clamp(max=1.0)}}, [2000])
        >>> check = ValidityCheck.fit(data, state_keys=["x"], size=2, steps=800, seed=0)
        >>> check = check.calibrate(data)
        >>> # Twice the same free move, translated by 0.2 (still free) and by 1.45 (into the wall).
        >>> moves = TensorDict({"x": torch.full((2, 1), -0.5), "action": torch.ones(2, 1),
        ...                     "next": {"x": torch.full((2, 1), -0.4)}}, [2])
        >>> check(moves, torch.tensor([[0.2], [1.45]])).tolist()
        [True, False]
        >>> # A support grid of cells 0.5 wide whose lines pass through 0 (the data: -1 to 1).
        >>> grid = ValidityCheck(list(check.models), state_keys=["x"], support_dims=[0],
        ...                      support_cell=0.5, support_anchor=[0.0]).calibrate(data)
        >>> grid.support_cell.tolist(), grid.support_origin.tolist()
        ([0.5], [-1.5])
    """

    def __init__(
        self,
        models: Sequence[TensorDictModuleBase],
        *,
        state_keys: Sequence[NestedKey],
        next_key: str = "next",
        quantile: float = 0.99,
        periods: Mapping[NestedKey, Sequence[float | None]] | None = None,
        support_dims: Sequence[int] | None = None,
        support_width: float = 0.25,
        support_next: bool = False,
        support_goals: Mapping[NestedKey, Sequence[int]] | None = None,
        support_cell: float | Sequence[float] | None = None,
        support_anchor: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        models = list(models)
        if not models or not all(isinstance(m, TensorDictModuleBase) for m in models):
            raise TypeError(
                "models must be a non-empty list of TensorDictModules, got "
                f"{[type(m).__name__ for m in models]}"
            )
        if isinstance(state_keys, (str, tuple)) or not state_keys:
            raise ValueError(f"state_keys must be a non-empty list of keys, got {state_keys!r}")
        if not 0 < quantile < 1:
            raise ValueError(f"quantile must be in (0, 1), got {quantile}")
        self.state_keys = [unravel_key(k) for k in state_keys]
        self.next_key = next_key
        self.next_keys = [unravel_key((next_key, k)) for k in self.state_keys]
        for i, model in enumerate(models):
            missing = set(self.next_keys) - {unravel_key(k) for k in model.out_keys}
            if missing:
                raise ValueError(
                    f"model {i} does not predict {sorted(map(key_str, missing))}: every model "
                    "must write (next_key, k) for every state key"
                )
        # The periods as given, per key; calibrate flattens them into the buffer ``periods``.
        self.periods_by_key = {unravel_key(k): list(v) for k, v in (periods or {}).items()}
        if unknown := [key_str(k) for k in self.periods_by_key if k not in self.state_keys]:
            raise ValueError(f"periods names {unknown}, not among the state keys")
        if support_dims is not None:
            support_dims = [int(d) for d in support_dims]
            if not support_dims or len(set(support_dims)) != len(support_dims):
                raise ValueError(f"support_dims must be distinct flat indices, got {support_dims}")
        if not support_width > 0:
            raise ValueError(f"support_width must be > 0, got {support_width}")
        self.support_dims, self.support_width = support_dims, float(support_width)
        self.support_cell_size, self.support_anchor = _grid(
            support_dims, support_cell, support_anchor
        )
        self.support_next = bool(support_next)
        self.support_goals = {
            unravel_key(k): [int(d) for d in v] for k, v in (support_goals or {}).items()
        }
        if self.support_goals and support_dims is None:
            raise ValueError("support_goals needs support_dims: the grid the goals must land in")
        for key, dims in self.support_goals.items():
            if not set(support_dims) <= set(dims):
                raise ValueError(
                    f"support_goals[{key_str(key)!r}] = {dims} must cover support_dims "
                    f"{support_dims}: the goal is tested on the support's features"
                )
        self.models = nn.ModuleList(models)
        self.quantile = float(quantile)
        self.register_buffer("delta_scale", torch.empty(0))
        self.register_buffer("periods", torch.empty(0))
        self.register_buffer("max_error", torch.tensor(float("nan")))
        self.register_buffer("max_disagreement", torch.tensor(float("nan")))
        # The occupied cells of a grid over the support dimensions (sorted cell ids), its
        # origin, cell size and shape.
        self.register_buffer("support_cells", torch.empty(0, dtype=torch.long))
        self.register_buffer("support_origin", torch.empty(0))
        self.register_buffer("support_cell", torch.empty(0))
        self.register_buffer("support_shape", torch.empty(0, dtype=torch.long))

    @classmethod
    def fit(
        cls,
        data: TensorDictBase | ReplayBuffer,
        *,
        state_keys: Sequence[NestedKey],
        size: int = 4,
        seed: int = 0,
        progress: bool = False,
        check_kwargs: Mapping | None = None,
        **fit_kwargs,
    ) -> ValidityCheck:
        """Fits ``size`` :class:`DynamicsModel` s on ``data``, each from its own seed
        (initialization, held-out split and minibatches differ); ``fit_kwargs`` go to
        :meth:`DynamicsModel.fit` (``steps``, ``batch_size``, ...), ``check_kwargs`` to the
        constructor. Calibrate the result with :meth:`calibrate` before use."""
        if not (isinstance(size, int) and size >= 1):
            raise ValueError(f"size must be a positive integer, got {size!r}")
        seeds = torch.randint(2**62, (size,), generator=make_generator(seed=seed)).tolist()
        models = []
        for member_seed in seeds:
            model = DynamicsModel(state_keys=list(state_keys))
            model.fit(data, seed=member_seed, progress=progress, **fit_kwargs)
            models.append(model)
        return cls(models, state_keys=state_keys, **(check_kwargs or {}))

    @property
    def in_keys(self) -> list[NestedKey]:
        """Every entry the check reads: the models' inputs, the states and next states, and
        the ``support_goals``."""
        return list(dict.fromkeys([*self._transition_keys(), *self.support_goals]))

    def _transition_keys(self) -> list[NestedKey]:
        """What calibration reads: the models' inputs, the states and next states."""
        inputs = [unravel_key(k) for m in self.models for k in m.in_keys]
        return list(dict.fromkeys([*inputs, *self.state_keys, *self.next_keys]))

    def _transitions(self, data: TensorDictBase | ReplayBuffer) -> TensorDictBase:
        return transitions(data, self._transition_keys())

    @torch.no_grad()
    def statistics(
        self, data: TensorDictBase, offsets: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(error [N], disagreement [N])`` of the translated transitions: the error of the
        models' mean prediction and the variance of their predictions, both averaged over
        dimensions in units of the calibration data's step spread."""
        if not len(self.delta_scale):
            raise RuntimeError("ValidityCheck is not calibrated: call check.calibrate(data) first")
        _, steps = equivariance_errors(
            list(self.models),
            data,
            offsets,
            state_keys=self.state_keys,
            delta_scale=self.delta_scale,
            next_key=self.next_key,
            periods=self.periods if torch.isfinite(self.periods).any() else None,
        )
        n = data.batch_size
        observed = flatten([data.get(k) for k in self.next_keys], n) - flatten(
            [data.get(k) for k in self.state_keys], n
        )
        error = (steps.mean(0) - observed.to(torch.float32) / self.delta_scale).pow(2).mean(-1)
        disagreement = steps.var(0).mean(-1) if len(steps) > 1 else torch.zeros_like(error)
        return error, disagreement

    def calibrate(
        self,
        data: TensorDictBase | ReplayBuffer,
        *,
        support: TensorDictBase | ReplayBuffer | None = None,
    ) -> ValidityCheck:
        """Sets the units and thresholds from ``data`` (transitions ``[N]``, ideally held
        out) and, with ``support_dims``, the occupied grid from the states of ``support``
        (default ``data``; the whole training set covers more); returns ``self``."""
        if self.support_dims is not None:
            self._occupy(self._transitions(data if support is None else support))
        data = self._transitions(data)
        n = data.batch_size
        states = flatten([data.get(k) for k in self.state_keys], n)
        step = flatten([data.get(k) for k in self.next_keys], n) - states
        typical = states.abs().mean().clamp_min(torch.finfo(torch.float64).tiny)
        self.delta_scale = step.double().std(0).clamp_min(1e-6 * typical).float()
        periods = []
        for key in self.state_keys:
            size = data.get(key)[0].numel()
            given = self.periods_by_key.get(key, [None] * size)
            if len(given) != size:
                raise ValueError(
                    f"periods[{key_str(key)!r}] has {len(given)} entries, the key {size} features"
                )
            periods += [math.inf if p is None else float(p) for p in given]
        self.periods = torch.tensor(periods)
        error, disagreement = self.statistics(data, torch.zeros_like(states))
        self.max_error = torch.quantile(error.double(), self.quantile).float()
        self.max_disagreement = torch.quantile(disagreement.double(), self.quantile).float()
        return self

    @torch.no_grad()
    def forward(self, data: TensorDictBase, offsets: torch.Tensor) -> torch.Tensor:
        """``[N]`` bool: which transitions of ``data`` stay valid translated by ``offsets``
        (``[N, D]``, the state keys' features flattened in order)."""
        error, disagreement = self.statistics(data, offsets)
        valid = (error <= self.max_error) & (disagreement <= self.max_disagreement)
        if self.support_dims is not None:
            n = data.batch_size
            moved = flatten([data.get(k) for k in self.state_keys], n) + offsets
            valid &= self._occupied(moved)
            if self.support_next:
                moved_next = flatten([data.get(k) for k in self.next_keys], n) + offsets
                valid &= self._occupied(moved_next)
            for key, dims in self.support_goals.items():
                goal = data.get(key).reshape(*n, -1)
                if goal.shape[-1] != len(dims):
                    raise ValueError(
                        f"goal {key_str(key)!r} has {goal.shape[-1]} features, support_goals "
                        f"gives it {len(dims)} state features {dims}"
                    )
                # A state whose support features are the translated goal's: the grid test
                # reads those features only.
                as_state = moved.clone()
                as_state[..., dims] = goal.to(moved.dtype) + offsets[..., dims]
                valid &= self._occupied(as_state)
        return valid

    @torch.no_grad()
    def accepts(self, data: TensorDictBase) -> torch.Tensor:
        """``[N]`` bool: which transitions of ``data``, as they stand, the check accepts: the
        same tests as :meth:`forward` (model error, disagreement, support grid) with no
        offset. For transitions that another map moved, its states, next states, actions
        and goals together (a :class:`~torchrl_edas.Mirror`): the models are asked for the
        moved step, and the moved states (and goals) must lie in the support.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl_edas import Mirror
            >>> g = torch.Generator().manual_seed(0)
            >>> x, a = torch.rand(2000, 1, generator=g) * 2 - 1, torch.rand(2000, 1, generator=g)
            >>> a = 2 * a - 1  # pushes both ways, so a mirrored action is one the data hold
            >>> # A wall at x = 1: the mass moves by 0.1 * a, but never beyond it.
            >>> data = TensorDict({"x": x, "action": a,
            ...                    "next": {"x": (x + 0.1 * a).clamp(max=1.0)}}, [2000])
            >>> check = ValidityCheck.fit(data, state_keys=["x"], size=2, steps=800, seed=0)
            >>> check = check.calibrate(data)
            >>> # Two moves left, mirrored about 0.5: from 0.3 to 0.2 becomes 0.7 to 0.8 (free),
            >>> # from 0.05 to -0.05 becomes 0.95 to 1.05 (through the wall).
            >>> m = Mirror.reflection(1, 1, state_dims=[0], centre=0.5, action_dims=[0])
            >>> x = torch.tensor([[0.3], [0.05]])
            >>> left = -torch.ones(2, 1)
            >>> moves = TensorDict({"x": m.apply_state(x), "action": m.apply_action(left),
            ...                     "next": {"x": m.apply_state(x - 0.1)}}, [2])
            >>> check.accepts(moves).tolist()
            [True, False]
        """
        n = data.batch_size
        width = sum(data.get(k).reshape(*n, -1).shape[-1] for k in self.state_keys)
        dtype = data.get(self.state_keys[0]).dtype
        return self(data, torch.zeros(*n, width, dtype=dtype, device=data.device))

    def _cell_ids(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = states[..., self.support_dims].double()
        index = ((x - self.support_origin) / self.support_cell).floor().long()
        inside = ((index >= 0) & (index < self.support_shape)).all(-1)
        index = torch.minimum(index.clamp_min(0), self.support_shape - 1)
        strides = torch.cumprod(
            torch.cat([self.support_shape.new_ones(1), self.support_shape[:-1]]), 0
        )
        return (index * strides).sum(-1), inside

    def _occupy(self, data: TensorDictBase) -> None:
        states = flatten([data.get(k) for k in self.state_keys], data.batch_size)
        if max(self.support_dims) >= states.shape[-1] or min(self.support_dims) < 0:
            raise ValueError(
                f"support_dims {self.support_dims} name features beyond the state's "
                f"{states.shape[-1]}"
            )
        x = states[..., self.support_dims].double()
        if self.support_cell_size is None:
            cell = (x.std(0) * self.support_width).clamp_min(torch.finfo(torch.float64).tiny)
            self.support_origin = x.amin(0) - cell
        else:
            cell = self.support_cell_size.expand(len(self.support_dims))
            low = x.amin(0) - cell
            if self.support_anchor is not None:
                # The grid line at or below ``low`` that the anchor's lines include.
                anchor = self.support_anchor
                low = anchor + ((low - anchor) / cell).floor() * cell
            self.support_origin = low
        self.support_cell = cell
        self.support_shape = ((x.amax(0) + cell - self.support_origin) / cell).ceil().long() + 1
        if math.prod(self.support_shape.tolist()) >= 2**62:
            raise ValueError(
                f"a grid of {self.support_shape.tolist()} cells over support_dims "
                f"{self.support_dims} is too large: choose fewer dimensions or a wider "
                "support_width (support_cell)"
            )
        ids, _ = self._cell_ids(states)
        self.support_cells = torch.unique(ids)

    def _occupied(self, states: torch.Tensor) -> torch.Tensor:
        """Whether each state's grid cell holds a state of the support data."""
        ids, inside = self._cell_ids(states)
        where = torch.searchsorted(self.support_cells, ids).clamp_max(len(self.support_cells) - 1)
        return inside & (self.support_cells[where] == ids)

    def extra_repr(self) -> str:
        return (
            f"models={len(self.models)}, state_keys={[key_str(k) for k in self.state_keys]}, "
            f"quantile={self.quantile}, max_error={self.max_error.item():.3g}, "
            f"max_disagreement={self.max_disagreement.item():.3g}"
        )


def _grid(
    dims: list[int] | None,
    cell: float | Sequence[float] | None,
    anchor: Sequence[float] | None,
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """``support_cell`` and ``support_anchor`` checked against ``support_dims``, as float64
    tensors (``[1]`` or ``[len(dims)]``, and ``[len(dims)]``), or None where not given."""
    if cell is None:
        if anchor is not None:
            raise ValueError("support_anchor needs support_cell: the grid's lines it places")
        return None, None
    if dims is None:
        raise ValueError("support_cell needs support_dims: the features the grid covers")
    size = torch.as_tensor(cell, dtype=torch.float64).reshape(-1)
    if len(size) not in (1, len(dims)) or not (torch.isfinite(size) & (size > 0)).all():
        raise ValueError(
            f"support_cell must be one number > 0 or one per support dimension "
            f"({len(dims)}: {dims}), got {cell!r}"
        )
    if anchor is None:
        return size, None
    point = torch.as_tensor(anchor, dtype=torch.float64).reshape(-1)
    if len(point) != len(dims) or not torch.isfinite(point).all():
        raise ValueError(
            f"support_anchor must be a finite point with one coordinate per support "
            f"dimension ({len(dims)}: {dims}), got {anchor!r}"
        )
    return size, point
