"""Goal-conditioned actors and critics for offline losses, with inputs standardized from data.

Networks read the raw state and the goal, concatenated (never ``goal - position``: that
input would make the policy translation-invariant by construction and hide what the
augmentation does), standardized with the dataset's statistics, a goal with those of the
state it lives in, so that ``goal - position`` stays a difference after standardization.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

from torchrl_edas.data import RunningMoments, chunks, first_nonfinite
from torchrl_edas.goals import check_goal_keys, goal_source
from torchrl_edas.utils import key_str

__all__ = [
    "Standardized",
    "goal_conditioned_actor",
    "goal_conditioned_qvalue",
    "goal_conditioned_value",
    "input_statistics",
    "standardize_inputs",
]


def _features(data: TensorDictBase, keys: Sequence[NestedKey]) -> int:
    return sum(data.get(k).shape[-1] for k in keys)


def input_statistics(
    data: TensorDictBase,
    in_keys: Sequence[NestedKey],
    *,
    goal_keys: Mapping[NestedKey, NestedKey | tuple[NestedKey, Sequence[int] | slice]]
    | None = None,
    min_std: float = 1e-6,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and standard deviation of the concatenated ``in_keys`` over ``data``.

    A goal key in ``goal_keys`` gets the statistics of the state coordinates it lives in
    (``{"goal": "position"}``, or ``{"goal": ("observation", [0, 1])}`` for some coordinates
    of a flat state): an offline goal-reaching dataset often has a single goal, whose own
    spread is zero, and one shared scale keeps ``goal - position`` a difference after
    standardization. Features whose standard deviation is below ``min_std`` (constant in
    the data) keep the scale 1.

    Args:
        data: the offline transitions, ``[N]``.
        in_keys: the network's inputs, in the order they are concatenated.

    Keyword Args:
        goal_keys: ``{goal_key: state_key}`` or ``{goal_key: (state_key, dims)}``.
        min_std: the smallest standard deviation taken as a scale.

    Returns:
        ``(loc, scale)``, float32, one entry per input feature.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"position": torch.tensor([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0]]),
        ...                  "goal": torch.zeros(3, 2)}, [3])
        >>> loc, scale = input_statistics(td, ["position", "goal"],
        ...                               goal_keys={"goal": "position"})
        >>> loc.tolist(), scale.tolist()
        ([1.0, 2.0, 1.0, 2.0], [1.0, 2.0, 1.0, 2.0])
    """
    goals = {unravel_key(g): s for g, s in (goal_keys or {}).items()}
    locs, scales = [], []
    for key in in_keys:
        source = goals.get(unravel_key(key))
        dims = None
        if source is None:
            value = data.get(key)
        else:
            state, dims = goal_source(source)
            value = data.get(state)
            if dims is not None and not isinstance(dims, slice):
                dims = list(dims)
            width = value[:1, ..., dims].shape[-1] if dims is not None else value.shape[-1]
            if width != data.get(key).shape[-1]:
                raise ValueError(
                    f"goal_keys maps {key_str(key)!r} ({data.get(key).shape[-1]} features) to "
                    f"{key_str(state)!r} with {width} features"
                )
        if not value.is_floating_point():
            raise TypeError(f"input {key_str(key)!r} has dtype {value.dtype}, not floating point")
        moments = RunningMoments()
        start = 0
        for part in chunks(value):
            # The goal's coordinates are picked chunk by chunk: never a copy of all N.
            part = part if dims is None else part[..., dims]
            _check_finite(part, key if source is None else state, start)
            if source is not None:  # the goal's own values, which its statistics do not read
                _check_finite(data.get(key)[start : start + len(part)], key, start)
            moments.update(part.reshape(-1, part.shape[-1]))
            start += len(part)
        locs.append(moments.mean)
        std = moments.std
        scales.append(torch.where(std < min_std, torch.ones_like(std), std))
    return torch.cat(locs).float(), torch.cat(scales).float()


def _check_finite(part: torch.Tensor, key: NestedKey, start: int) -> None:
    """NaN or inf would reach the network (as a NaN scale, or as an input): named here, with
    the row (``part`` holds the rows from ``start`` on)."""
    row = first_nonfinite(part)
    if row is not None:
        raise ValueError(
            f"data[{key_str(key)!r}] holds non-finite values (NaN or inf), first in transition "
            f"{start + row}: the inputs' statistics would be NaN"
        )


class Standardized(nn.Module):
    """``net((cat(inputs) - loc) / scale)``: a network that standardizes its own inputs.

    The statistics are buffers, saved with the network and moved with it, so a policy
    carries its normalization into evaluation and deployment; TorchRL's MLP concatenates
    several inputs the same way.

    Args:
        net: the network on the standardized features.
        loc: the features' means, one entry per feature (see :func:`input_statistics`).
        scale: their standard deviations, all > 0.

    Examples:
        >>> import torch
        >>> loc, scale = torch.tensor([1.0, 0.0]), torch.tensor([2.0, 1.0])
        >>> net = Standardized(torch.nn.Identity(), loc, scale)
        >>> net(torch.tensor([[3.0]]), torch.tensor([[5.0]]))
        tensor([[1., 5.]])
    """

    def __init__(self, net: nn.Module, loc: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__()
        if loc.shape != scale.shape or loc.ndim != 1:
            raise ValueError(
                f"loc and scale must be 1-D of one shape, got {tuple(loc.shape)} and "
                f"{tuple(scale.shape)}"
            )
        if not bool((scale > 0).all()):
            raise ValueError(f"scale must be > 0, got {scale.tolist()}")
        self.net = net
        self.register_buffer("loc", loc)
        self.register_buffer("scale", scale)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, -1)
        if x.shape[-1] != self.loc.shape[0]:
            raise ValueError(
                f"{x.shape[-1]} input features, but the statistics have {self.loc.shape[0]}"
            )
        return self.net((x - self.loc) / self.scale)


def standardize_inputs(
    module: TensorDictModule,
    data: TensorDictBase,
    *,
    goal_keys: Mapping[NestedKey, NestedKey | tuple[NestedKey, Sequence[int] | slice]]
    | None = None,
    raw_keys: Sequence[NestedKey] = ("action",),
) -> TensorDictModule:
    """``module`` (any TorchRL network on concatenated inputs: an MLP's actor, critic or
    value) with its inputs standardized by ``data``'s statistics, goals like their state.

    The project's own networks do this (:func:`goal_conditioned_actor`'s ``normalize``);
    this gives the same to networks built elsewhere (TorchRL's ``sota-implementations``, a
    user's own). Why EDAS needs it: translated states and goals leave the range the raw
    inputs had, and a goal at ``(0, 0)`` in every transition has no spread of its own;
    docs/how-to/standardize-inputs.md measures IQL with and without it. The returned module
    reads and writes the same keys; its statistics are buffers (saved, moved and exported
    with it). ``raw_keys`` among the inputs (the action, by default) are passed through.

    Args:
        module: a ``TensorDictModule`` whose inner module takes its ``in_keys`` as tensors,
            in order, and concatenates them (TorchRL's ``MLP`` does).
        data: the offline transitions (the statistics' source).

    Keyword Args:
        goal_keys: ``{goal_key: state_key}`` or ``{goal_key: (state_key, dims)}``
            (:func:`input_statistics`).
        raw_keys: inputs left as they are.

    Warns (:func:`~torchrl_edas.goals.check_goal_keys`) when a goal does not track the state
    it is mapped to, and raises on NaN or inf in the inputs, naming the key and row.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> td = TensorDict({"position": torch.tensor([[0.0], [1.0], [2.0]]),
        ...                  "goal": torch.zeros(3, 1), "action": torch.ones(3, 1)}, [3])
        >>> class Cat(torch.nn.Module):  # stands for TorchRL's MLP, which concatenates too
        ...     def forward(self, *x):
        ...         return torch.cat(x, -1)
        >>> net = TensorDictModule(Cat(), in_keys=["position", "goal", "action"],
        ...                        out_keys=["out"])
        >>> net = standardize_inputs(net, td, goal_keys={"goal": "position"})
        >>> net(td)["out"].tolist()
        [[-1.0, -1.0, 1.0], [0.0, -1.0, 1.0], [1.0, -1.0, 1.0]]
    """
    if not isinstance(module, TensorDictModule) or not isinstance(module.module, nn.Module):
        raise TypeError(f"module must be a TensorDictModule around an nn.Module, got {module!r}")
    raw = {unravel_key(k) for k in raw_keys}
    check_goal_keys(data, goal_keys)
    locs, scales = [], []
    for key in module.in_keys:
        if unravel_key(key) in raw:
            width = data.get(key).shape[-1]
            locs.append(torch.zeros(width))
            scales.append(torch.ones(width))
        else:
            loc, scale = input_statistics(data, [key], goal_keys=goal_keys)
            locs.append(loc)
            scales.append(scale)
    sizes = [len(x) for x in locs]
    return TensorDictModule(
        Standardized(_Split(module.module, sizes), torch.cat(locs), torch.cat(scales)),
        in_keys=list(module.in_keys),
        out_keys=list(module.out_keys),
    )


class _Split(nn.Module):
    """Splits the standardized features back into the inputs ``net`` takes one by one."""

    def __init__(self, net: nn.Module, sizes: list[int]) -> None:
        super().__init__()
        self.net, self.sizes = net, sizes

    def forward(self, x: torch.Tensor):
        return self.net(*x.split(self.sizes, -1))


def _mlp(data, in_keys, out_features, num_cells, normalize, goal_keys, raw_keys=()):
    """TorchRL's MLP on ``in_keys`` (``raw_keys``, appended, are not standardized)."""
    keys = [*in_keys, *raw_keys]
    check_goal_keys(data, goal_keys)
    mlp = MLP(in_features=_features(data, keys), out_features=out_features, num_cells=num_cells)
    if not normalize:
        return mlp
    loc, scale = input_statistics(data, in_keys, goal_keys=goal_keys)
    raw = _features(data, raw_keys)
    return Standardized(
        mlp, torch.cat([loc, torch.zeros(raw)]), torch.cat([scale, torch.ones(raw)])
    )


def goal_conditioned_actor(
    data: TensorDictBase,
    *,
    in_keys: Sequence[NestedKey],
    action_key: NestedKey = "action",
    num_cells: Sequence[int] = (256, 256),
    normalize: bool = True,
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
    deterministic: bool = False,
) -> ProbabilisticActor | TensorDictSequential:
    """A TanhNormal policy on ``[-1, 1]^a`` reading ``in_keys``, sized from ``data``.

    Args:
        data: a batch with ``in_keys`` and ``action_key`` (their last dimensions set the
            network's sizes, their statistics the input standardization).

    Keyword Args:
        in_keys: the observation entries, concatenated in this order.
        action_key: where the action goes.
        num_cells: hidden layer sizes of TorchRL's MLP.
        normalize: standardize the inputs with ``data``'s statistics
            (:class:`Standardized`, :func:`input_statistics`); ``False`` feeds them raw.
            Why it matters for EDAS: docs/design-notes.md, "Standardized inputs".
        goal_keys: ``{goal_key: state_key}``: goals standardized like their state (and
            checked to track it: :func:`~torchrl_edas.goals.check_goal_keys`).
        deterministic: a deterministic policy instead, ``tanh(MLP(inputs))`` (TD3+BC's
            actor), a :class:`~tensordict.nn.TensorDictSequential` writing ``action_key``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"x": torch.randn(3, 2), "goal": torch.ones(3, 2),
        ...                  "action": torch.zeros(3, 1)}, [3])
        >>> actor = goal_conditioned_actor(td, in_keys=["x", "goal"], num_cells=(8,),
        ...                                goal_keys={"goal": "x"})
        >>> actor(td)["action"].shape
        torch.Size([3, 1])
        >>> policy = goal_conditioned_actor(td, in_keys=["x"], num_cells=(8,), deterministic=True)
        >>> bool(policy(td)["action"].abs().max() < 1)
        True
    """
    action_dim = data.get(action_key).shape[-1]
    if deterministic:
        net = _mlp(data, in_keys, action_dim, num_cells, normalize, goal_keys)
        return TensorDictSequential(
            TensorDictModule(net, in_keys=list(in_keys), out_keys=["param"]),
            TensorDictModule(nn.Tanh(), in_keys=["param"], out_keys=[action_key]),
        )
    net = _mlp(data, in_keys, 2 * action_dim, num_cells, normalize, goal_keys)
    # TorchRL's MLP concatenates its inputs; the extractor splits its output into loc/scale.
    module = TensorDictSequential(
        TensorDictModule(net, in_keys=list(in_keys), out_keys=["params"]),
        TensorDictModule(NormalParamExtractor(), in_keys=["params"], out_keys=["loc", "scale"]),
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        distribution_class=TanhNormal,
        return_log_prob=False,
    )


def goal_conditioned_qvalue(
    data: TensorDictBase,
    *,
    in_keys: Sequence[NestedKey],
    action_key: NestedKey = "action",
    num_cells: Sequence[int] = (256, 256),
    normalize: bool = True,
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
) -> ValueOperator:
    """Q(observation, action) as a ValueOperator writing ``"state_action_value"``.

    ``normalize`` and ``goal_keys`` as :func:`goal_conditioned_actor`; the action, already
    in ``[-1, 1]``, enters as it is.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"x": torch.randn(3, 2), "action": torch.zeros(3, 1)}, [3])
        >>> goal_conditioned_qvalue(td, in_keys=["x"], num_cells=(8,))(td)[
        ...     "state_action_value"].shape
        torch.Size([3, 1])
    """
    net = _mlp(data, in_keys, 1, num_cells, normalize, goal_keys, raw_keys=[action_key])
    return ValueOperator(net, in_keys=[*in_keys, action_key])


def goal_conditioned_value(
    data: TensorDictBase,
    *,
    in_keys: Sequence[NestedKey],
    num_cells: Sequence[int] = (256, 256),
    normalize: bool = True,
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
) -> ValueOperator:
    """V(observation) as a ValueOperator writing ``"state_value"`` (IQL's value network).

    ``normalize`` and ``goal_keys`` as :func:`goal_conditioned_actor`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"x": torch.randn(3, 2)}, [3])
        >>> goal_conditioned_value(td, in_keys=["x"], num_cells=(8,))(td)["state_value"].shape
        torch.Size([3, 1])
    """
    net = _mlp(data, in_keys, 1, num_cells, normalize, goal_keys)
    return ValueOperator(net, in_keys=list(in_keys), out_keys=["state_value"])
