"""Offline goal-conditioned training as the examples run it: networks, buffer, loop.

Networks read the raw state and the goal, concatenated (never ``goal - position``: that
input would make the policy translation-invariant by construction and hide what the
augmentation does), standardized with the dataset's statistics, a goal with those of the
state it lives in. The buffer relabels goals in hindsight first and translates second, so
relabelled goals move with the state they came from.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import BCLoss, LossModule, SoftUpdate
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_edas.augment import EquivariantAugment, _goal_source
from torchrl_edas.bounds import TranslationBounds, key_str
from torchrl_edas.objectives import CRRLoss
from torchrl_edas.objectives.crr import floating_as
from torchrl_edas.relabel import HindsightRelabel

__all__ = [
    "Standardized",
    "evaluate_splits",
    "goal_conditioned_actor",
    "goal_conditioned_qvalue",
    "input_statistics",
    "offline_buffer",
    "train_crr",
    "train_offline",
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
        if source is None:
            value = data.get(key)
        else:
            state, dims = _goal_source(source)
            value = data.get(state)
            if dims is not None:
                value = value[..., dims if isinstance(dims, slice) else list(dims)]
            if value.shape[-1] != data.get(key).shape[-1]:
                raise ValueError(
                    f"goal_keys maps {key_str(key)!r} ({data.get(key).shape[-1]} features) to "
                    f"{key_str(state)!r} with {value.shape[-1]} features"
                )
        if not value.is_floating_point():
            raise TypeError(f"input {key_str(key)!r} has dtype {value.dtype}, not floating point")
        flat = value.reshape(-1, value.shape[-1]).double()
        locs.append(flat.mean(0))
        std = flat.std(0) if flat.shape[0] > 1 else torch.zeros_like(flat[0])
        scales.append(torch.where(std < min_std, torch.ones_like(std), std))
    return torch.cat(locs).float(), torch.cat(scales).float()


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


def _mlp(data, in_keys, out_features, num_cells, normalize, goal_keys, raw_keys=()):
    """TorchRL's MLP on ``in_keys`` (``raw_keys``, appended, are not standardized)."""
    keys = [*in_keys, *raw_keys]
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
) -> ProbabilisticActor:
    """A TanhNormal policy on ``[-1, 1]^a`` reading ``in_keys``, sized from ``data``.

    Args:
        data: a batch with ``in_keys`` and ``action_key`` (their last dimensions set the
            network's sizes, their statistics the input standardization).

    Keyword Args:
        in_keys: the observation entries, concatenated in this order.
        action_key: where the action goes.
        num_cells: hidden layer sizes of TorchRL's MLP.
        normalize: standardize the inputs with ``data``'s statistics
            (:class:`Standardized`, :func:`input_statistics`). Point Mass positions span
            +-0.3 and the data's actions switch sign within 0.02 of the goal: on raw inputs
            an MLP resolves that too slowly once the goal varies (docs/design-notes.md,
            "Standardized inputs").
        goal_keys: ``{goal_key: state_key}``: goals standardized like their state.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"x": torch.randn(3, 2), "goal": torch.ones(3, 2),
        ...                  "action": torch.zeros(3, 1)}, [3])
        >>> actor = goal_conditioned_actor(td, in_keys=["x", "goal"], num_cells=(8,),
        ...                                goal_keys={"goal": "x"})
        >>> actor(td)["action"].shape
        torch.Size([3, 1])
    """
    action_dim = data.get(action_key).shape[-1]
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


def offline_buffer(
    data: TensorDictBase,
    *,
    batch_size: int,
    bounds: TranslationBounds | None = None,
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
    reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    relabel_ratio: float = 0.0,
    achieved_key: NestedKey = "position",
    goal_key: NestedKey = "goal",
    generator: torch.Generator | None = None,
) -> TensorDictReplayBuffer:
    """A replay buffer over ``data``: hindsight relabelling, then EDAS translation.

    Args:
        data: transitions ``[N]``, the offline dataset (float64 is fine: the losses cast
            batches to their networks' dtype).

    Keyword Args:
        batch_size: transitions per ``sample()``.
        bounds: translate every sample by an offset drawn from these bounds
            (:class:`EquivariantAugment`); ``None``: no augmentation.
        goal_keys: ``{goal_key: state_key}`` for the augmentation.
        reward_fn: the task's reward, needed when ``relabel_ratio > 0``.
        relabel_ratio: the share of samples whose goal is relabelled (``"future"``).
        achieved_key, goal_key: the relabelling's entries.
        generator: seeds sampling, relabelling and translation.

    Examples:
        >>> import torch
        >>> from torchrl_edas import TranslationBounds
        >>> from torchrl_edas.tasks import PointMassTask, point_mass_dataset
        >>> data = point_mass_dataset(2, steps=20)
        >>> rb = offline_buffer(data, batch_size=8, bounds=TranslationBounds(
        ...     {"position": ([-0.2, -0.2], [0.2, 0.2])}), goal_keys={"goal": "position"},
        ...     reward_fn=PointMassTask().reward, relabel_ratio=0.5,
        ...     generator=torch.Generator().manual_seed(0))
        >>> [type(t).__name__ for t in rb.transform]
        ['HindsightRelabel', 'EquivariantAugment']
        >>> rb.sample()["goal"].abs().max() > 0
        tensor(True)
    """
    sampler_seed = None if generator is None else int(torch.randint(2**62, (), generator=generator))
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(len(data)),
        batch_size=batch_size,
        generator=None if sampler_seed is None else torch.Generator().manual_seed(sampler_seed),
    )
    rb.extend(data)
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
    if bounds is not None:
        rb.append_transform(EquivariantAugment(bounds, goal_keys=goal_keys, generator=generator))
    return rb


def train_offline(
    loss: LossModule,
    buffer: TensorDictReplayBuffer,
    *,
    steps: int,
    lr: float = 3e-4,
    tau: float = 0.005,
    logger: Logger | None = None,
    prefix: str = "train",
    log_interval: int = 100,
    progress: bool = True,
) -> dict[str, float]:
    """Adam on ``loss_*`` of ``loss`` over ``steps`` buffer samples, Polyak targets.

    Target networks, where the loss has them (TorchRL's ``target_*_params``), follow the
    online ones through ``SoftUpdate``; a loss without them (``BCLoss``) trains as it is.

    Every ``log_interval`` steps the batch-averaged outputs of the loss are logged as
    ``<prefix>/<name>``.

    Args:
        loss: a TorchRL loss (``CRRLoss``, ``IQLLoss``, ...).
        buffer: where batches come from (augmented on the fly, if it has the transform).

    Keyword Args:
        steps: gradient steps. lr: Adam's learning rate. tau: ``SoftUpdate``'s rate.
        logger: a TorchRL logger. prefix: the metrics' namespace.
        progress: show a tqdm progress bar.

    Returns:
        the loss outputs of the last logged interval, averaged, plus ``"steps"``.

    Examples:
        >>> import torch
        >>> from torchrl_edas import CRRLoss
        >>> from torchrl_edas.tasks import point_mass_dataset
        >>> _ = torch.manual_seed(0)
        >>> data = point_mass_dataset(1, steps=20)
        >>> keys = ["position", "velocity", "goal"]
        >>> loss = CRRLoss(goal_conditioned_actor(data, in_keys=keys, num_cells=(8,)),
        ...                goal_conditioned_qvalue(data, in_keys=keys, num_cells=(8,)))
        >>> out = train_offline(loss, offline_buffer(data, batch_size=4), steps=3,
        ...                     progress=False)
        >>> out["steps"], "loss_actor" in out
        (3, True)
    """
    if steps < 1 or log_interval < 1:
        raise ValueError(f"steps and log_interval must be >= 1, got {steps}, {log_interval}")
    optimizer = torch.optim.Adam(loss.parameters(), lr=lr)
    # TorchRL's own test for target networks (SoftUpdate raises without them).
    has_targets = any(
        name.startswith("target_") and name.endswith("_params") for name, _ in loss.named_children()
    )
    updater = SoftUpdate(loss, tau=tau) if has_targets else None
    sums, count, metrics = None, 0, {}
    bar = tqdm(range(1, steps + 1), desc=prefix, disable=not progress)
    for step in bar:
        out = loss(buffer.sample())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        if updater is not None:
            updater.step()
        out = out.detach()
        sums, count = (out if sums is None else sums + out), count + 1
        if step % log_interval == 0 or step == steps:
            metrics = {k: v.item() for k, v in (sums / count).items()}
            bar.set_postfix({k: f"{v:.3g}" for k, v in metrics.items() if k.startswith("loss_")})
            if logger is not None:
                for name, value in metrics.items():
                    logger.log_scalar(f"{prefix}/{name}", value, step=step)
            sums, count = None, 0
    return {**metrics, "steps": steps}


def train_crr(
    data: TensorDictBase,
    *,
    in_keys: Sequence[NestedKey],
    steps: int,
    bounds: TranslationBounds | None = None,
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
    reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    relabel_ratio: float = 0.5,
    num_cells: Sequence[int] = (256, 256),
    normalize: bool = True,
    beta: float = 1.0,
    gamma: float = 0.99,
    batch_size: int = 256,
    lr: float = 3e-4,
    generator: torch.Generator | None = None,
    logger: Logger | None = None,
    prefix: str = "crr",
    progress: bool = True,
) -> ProbabilisticActor:
    """Goal-conditioned CRR on ``data``, with or without EDAS; returns the trained policy.

    Networks from :func:`goal_conditioned_actor` / :func:`goal_conditioned_qvalue` on
    ``in_keys`` (standardized unless ``normalize=False``, goals like their state);
    :class:`~torchrl_edas.CRRLoss` with temperature ``beta``; ``beta=float("inf")``, CRR's
    limit where every weight is 1, is behaviour cloning and trains the actor alone with
    TorchRL's :class:`~torchrl.objectives.BCLoss` (a critic would train but have no effect)
    on the data cast to the networks' dtype; batches from :func:`offline_buffer`
    (hindsight relabelling, then translation by ``bounds`` when given); the loop is
    :func:`train_offline`. Initialization draws from torch's global generator: seed it first.

    Examples:
        >>> import torch
        >>> from torchrl_edas.tasks import PointMassTask, point_mass_dataset
        >>> _ = torch.manual_seed(0)
        >>> actor = train_crr(point_mass_dataset(2, steps=20), steps=2, batch_size=4,
        ...                   in_keys=["position", "velocity", "goal"], num_cells=(8,),
        ...                   reward_fn=PointMassTask().reward, progress=False)
        >>> type(actor).__name__
        'ProbabilisticActor'
    """
    nets = {"in_keys": in_keys, "num_cells": num_cells, "normalize": normalize}
    actor = goal_conditioned_actor(data, goal_keys=goal_keys, **nets)
    if math.isinf(beta):
        with warnings.catch_warnings():
            # BCLoss has no target networks, which TorchRL's LossModule warns about.
            warnings.filterwarnings("ignore", "The name target_actor_network_params")
            loss = BCLoss(actor)
        # BCLoss does not cast batches to the networks' dtype (CRRLoss does): cast the data.
        dtype = next(actor.parameters()).dtype
        data = floating_as(data, dtype)
    else:
        qvalue = goal_conditioned_qvalue(data, goal_keys=goal_keys, **nets)
        loss = CRRLoss(actor, qvalue, beta=beta)
        loss.make_value_estimator(gamma=gamma)
    buffer = offline_buffer(
        data,
        batch_size=batch_size,
        bounds=bounds,
        goal_keys=goal_keys,
        reward_fn=reward_fn,
        relabel_ratio=relabel_ratio,
        generator=generator,
    )
    train_offline(loss, buffer, steps=steps, lr=lr, logger=logger, prefix=prefix, progress=progress)
    return actor


def evaluate_splits(
    policy, evaluators: Mapping[str, Callable], *, distance_bins: Sequence[float] = ()
) -> dict[str, dict[str, Any]]:
    """``{split: {"success", "normalized_return"}}`` of ``policy`` under each evaluator.

    With ``distance_bins`` (edges, in the task's distance units) each split also gets
    ``"by_start_distance"``: the episodes grouped by the distance from their start to their
    goal, with each group's count, success and normalized return, so train and test goals
    can be compared at equal distances.

    Args:
        policy: a TensorDictModule writing the action.
        evaluators: ``{split: Evaluator}`` (see :class:`~torchrl_edas.tasks.Evaluator`).

    Keyword Args:
        distance_bins: inner bin edges, increasing.

    Examples:
        >>> import torch
        >>> from torchrl_edas.tasks import Evaluator, PointMassTask, scripted_policy
        >>> task = PointMassTask()
        >>> evaluators = {"train": Evaluator(task, task.sample_goals(2), steps=200)}
        >>> evaluate_splits(scripted_policy(task), evaluators)
        {'train': {'success': 1.0, 'normalized_return': 1.0}}
        >>> out = evaluate_splits(scripted_policy(task), evaluators, distance_bins=[0.2])
        >>> out["train"]["by_start_distance"]["bins"]
        ['[0, 0.2)', '[0.2, inf)']
    """
    edges = [0.0, *map(float, distance_bins), float("inf")]
    if any(b <= a for a, b in itertools.pairwise(edges)):
        raise ValueError(f"distance_bins must be increasing and > 0, got {list(distance_bins)}")
    out = {}
    for split, evaluator in evaluators.items():
        result = evaluator(policy)
        out[split] = {
            "success": result["success_rate"],
            "normalized_return": result["normalized_return"],
        }
        if len(edges) > 2:
            episodes, start = result["episodes"], evaluator.initial
            position, goal = evaluator.env.position_key, evaluator.env.goal_key
            distance = evaluator.task.distance(
                start[position].to(torch.float64), start[goal].to(torch.float64)
            )
            groups = [(distance >= lo) & (distance < hi) for lo, hi in itertools.pairwise(edges)]
            out[split]["by_start_distance"] = {
                "bins": [f"[{lo:g}, {hi:g})" for lo, hi in itertools.pairwise(edges)],
                "count": [int(m.sum()) for m in groups],
                "success": [_mean(episodes["success"], m) for m in groups],
                "normalized_return": [_mean(episodes["normalized_return"], m) for m in groups],
            }
    return out


def _mean(values: torch.Tensor, mask: torch.Tensor) -> float | None:
    return values[mask].double().mean().item() if mask.any() else None
