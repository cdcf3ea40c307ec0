"""Offline goal-conditioned training as the examples run it: learner, buffer, loop.

The learner is chosen by name (:data:`LEARNERS`): ``"crr"`` (:class:`~torchrl_edas.CRRLoss`)
and TorchRL's own losses, ``"bc"`` (``BCLoss``), ``"iql"``, ``"td3bc"``, ``"cql"``, on
networks from :mod:`torchrl_edas.networks`. The buffer relabels goals in hindsight first and
translates second, so relabelled goals move with the state they came from.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Mapping, Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import BCLoss, CQLLoss, IQLLoss, LossModule, SoftUpdate, TD3BCLoss
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_edas.augment import EquivariantAugment
from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.networks import (
    goal_conditioned_actor,
    goal_conditioned_qvalue,
    goal_conditioned_value,
)
from torchrl_edas.objectives import CRRLoss
from torchrl_edas.relabel import HindsightRelabel
from torchrl_edas.utils import floating_as, make_generator

__all__ = [
    "LEARNERS",
    "TrainConfig",
    "make_loss",
    "offline_buffer",
    "train_offline",
    "train_policy",
]

LEARNERS = ("crr", "bc", "iql", "td3bc", "cql")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How an offline goal-conditioned policy is trained: the learner and its settings."""

    learner: str = "crr"
    """One of crr, bc (behaviour cloning, TorchRL's BCLoss, no critic), iql, td3bc, cql."""
    steps: int = 3000
    """Gradient steps."""
    batch_size: int = 256
    """Transitions per gradient step."""
    num_cells: tuple[int, ...] = (256, 256)
    """Hidden layers of the policy and of each critic."""
    normalize: bool = True
    """Standardize the networks' inputs with the dataset's statistics (goals like the state
    they live in)."""
    beta: float = 1.0
    """CRR temperature (the paper uses 1)."""
    gamma: float = 0.99
    """Discount."""
    lr: float = 3e-4
    """Adam learning rate of policy and critics."""
    tau: float = 0.005
    """Rate of the soft (Polyak) target updates."""
    relabel_ratio: float = 0.0
    """Share of sampled transitions whose goal is relabelled in hindsight (needs a reward
    function)."""
    iql_temperature: float = 3.0
    """IQL's inverse temperature of the advantage weights."""
    expectile: float = 0.7
    """IQL's expectile of the value regression."""
    td3bc_alpha: float = 2.5
    """TD3+BC's weight of the critic term against behaviour cloning."""
    cql_min_q_weight: float = 1.0
    """CQL's weight of the conservative term."""

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {self.learner!r}")
        if not 0.0 <= self.relabel_ratio <= 1.0:
            raise ValueError(f"relabel_ratio must be in [0, 1], got {self.relabel_ratio}")


def make_loss(
    data: TensorDictBase,
    config: TrainConfig,
    *,
    in_keys: Sequence[NestedKey],
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
    action_key: NestedKey = "action",
) -> tuple[LossModule, TensorDictModuleBase]:
    """The loss of ``config.learner`` on networks sized from ``data``, and the policy it trains.

    Networks are built in a fixed order (actor, then critics) from torch's global generator:
    seed it first. The policy is the loss's actor: a TanhNormal
    :class:`~torchrl.modules.ProbabilisticActor` (deterministic at evaluation: its mode) for
    every learner but TD3+BC, whose actor is deterministic.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"x": torch.randn(8, 2), "goal": torch.zeros(8, 2),
        ...                  "action": torch.zeros(8, 2)}, [8])
        >>> for learner in LEARNERS:
        ...     loss, policy = make_loss(td, TrainConfig(learner=learner, num_cells=(8,)),
        ...                              in_keys=["x", "goal"], goal_keys={"goal": "x"})
        ...     print(learner, type(loss).__name__)
        crr CRRLoss
        bc BCLoss
        iql IQLLoss
        td3bc TD3BCLoss
        cql CQLLoss
    """
    nets = {
        "in_keys": in_keys,
        "num_cells": config.num_cells,
        "normalize": config.normalize,
        "goal_keys": goal_keys,
    }
    learner = config.learner
    actor = goal_conditioned_actor(
        data, action_key=action_key, deterministic=learner == "td3bc", **nets
    )
    if learner == "bc":
        with warnings.catch_warnings():
            # BCLoss has no target networks, which TorchRL's LossModule warns about.
            warnings.filterwarnings("ignore", "The name target_actor_network_params")
            return BCLoss(actor), actor
    qvalue = goal_conditioned_qvalue(data, action_key=action_key, **nets)
    spec = Bounded(-1.0, 1.0, data.get(action_key).shape[-1:])
    if learner == "crr":
        loss = CRRLoss(actor, qvalue, beta=config.beta)
    elif learner == "iql":
        value = goal_conditioned_value(data, **nets)
        loss = IQLLoss(
            actor, qvalue, value, temperature=config.iql_temperature, expectile=config.expectile
        )
    elif learner == "td3bc":
        loss = TD3BCLoss(actor, qvalue, action_spec=spec, alpha=config.td3bc_alpha)
    else:
        loss = CQLLoss(actor, qvalue, action_spec=spec, min_q_weight=config.cql_min_q_weight)
    loss.make_value_estimator(gamma=config.gamma)
    return loss, actor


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
        >>> from torchrl_edas.experiments.tasks import PointMassTask, point_mass_dataset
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
        generator=None if sampler_seed is None else make_generator(seed=sampler_seed),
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
    ignore: Sequence[str] = (),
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
        ignore: ``loss_*`` entries logged but not minimized (CQL's ``loss_actor_bc``, the
            loss of its optional behaviour-cloning warm-up).

    Returns:
        the loss outputs of the last logged interval, averaged, plus ``"steps"``.

    Examples:
        >>> import torch
        >>> from torchrl_edas import CRRLoss, goal_conditioned_actor, goal_conditioned_qvalue
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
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
        total = sum(v for k, v in out.items() if k.startswith("loss_") and k not in ignore)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        if updater is not None:
            updater.step()
        out = out.detach()
        sums, count = (out if sums is None else sums + out), count + 1
        if step % log_interval == 0 or step == steps:
            # Some losses return per-sample diagnostics (TD3BCLoss's values): their batch mean.
            metrics = {k: v.float().mean().item() for k, v in (sums / count).items()}
            bar.set_postfix({k: f"{v:.3g}" for k, v in metrics.items() if k.startswith("loss_")})
            if logger is not None:
                for name, value in metrics.items():
                    logger.log_scalar(f"{prefix}/{name}", value, step=step)
            sums, count = None, 0
    return {**metrics, "steps": steps}


def train_policy(
    data: TensorDictBase,
    config: TrainConfig,
    *,
    in_keys: Sequence[NestedKey],
    bounds: TranslationBounds | None = None,
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
    reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    generator: torch.Generator | None = None,
    logger: Logger | None = None,
    prefix: str = "train",
    progress: bool = True,
) -> TensorDictModuleBase:
    """Trains a goal-conditioned policy on ``data``, with or without EDAS; returns the policy.

    :func:`make_loss` builds the learner, :func:`offline_buffer` the batches (hindsight
    relabelling when ``config.relabel_ratio > 0``, then translation by ``bounds`` when
    given), :func:`train_offline` runs the loop. Every learner but CRR gets the data cast to
    its networks' dtype (``CRRLoss`` casts each batch itself, so relabelling and
    translation run in the data's own precision). Initialization draws from torch's global
    generator: seed it first.

    Examples:
        >>> import torch
        >>> from torchrl_edas.experiments.tasks import PointMassTask, point_mass_dataset
        >>> _ = torch.manual_seed(0)
        >>> cfg = TrainConfig(steps=2, batch_size=4, num_cells=(8,), relabel_ratio=0.5)
        >>> actor = train_policy(point_mass_dataset(2, steps=20), cfg,
        ...                      in_keys=["position", "velocity", "goal"],
        ...                      reward_fn=PointMassTask().reward, progress=False)
        >>> type(actor).__name__
        'ProbabilisticActor'
    """
    loss, policy = make_loss(data, config, in_keys=in_keys, goal_keys=goal_keys)
    if config.learner != "crr":
        data = floating_as(data, next(policy.parameters()).dtype)
    buffer = offline_buffer(
        data,
        batch_size=config.batch_size,
        bounds=bounds,
        goal_keys=goal_keys,
        reward_fn=reward_fn,
        relabel_ratio=config.relabel_ratio,
        generator=generator,
    )
    train_offline(
        loss,
        buffer,
        steps=config.steps,
        lr=config.lr,
        tau=config.tau,
        logger=logger,
        prefix=prefix,
        progress=progress,
        ignore=("loss_actor_bc",) if config.learner == "cql" else (),
    )
    return policy
