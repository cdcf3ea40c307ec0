"""Offline goal-conditioned training as the examples run it: learner, buffer, loop.

The learner is chosen by name (:data:`LEARNERS`): ``"crr"`` (:class:`~torchrl_edas.CRRLoss`)
and TorchRL's own losses, ``"bc"`` (``BCLoss``, the log-likelihood of a TanhNormal policy),
``"bc_mse"`` (``BCLoss``, regression of a deterministic policy's action), ``"iql"``,
``"td3bc"``, ``"cql"``, on
networks from :mod:`torchrl_edas.networks`. The buffer relabels goals in hindsight first and
translates second, so relabelled goals move with the state they came from.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, ReplayBuffer, TensorDictReplayBuffer, TensorStorage
from torchrl.envs.transforms import DTypeCastTransform
from torchrl.objectives import BCLoss, CQLLoss, IQLLoss, LossModule, SoftUpdate, TD3BCLoss
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_edas.augment import EquivariantAugment
from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.data import stored
from torchrl_edas.networks import (
    goal_conditioned_actor,
    goal_conditioned_qvalue,
    goal_conditioned_value,
)
from torchrl_edas.objectives import CRRLoss
from torchrl_edas.relabel import HindsightRelabel
from torchrl_edas.utils import key_str, make_generator
from torchrl_edas.validity import ValidityCheck

__all__ = [
    "DETERMINISTIC",
    "LEARNERS",
    "ForeachSoftUpdate",
    "TrainConfig",
    "TrainResult",
    "adam",
    "load_policy",
    "make_loss",
    "offline_buffer",
    "soft_update",
    "train_offline",
    "train_policy",
]

LEARNERS = ("crr", "bc", "bc_mse", "iql", "td3bc", "cql")
# Learners whose policy is a deterministic actor (the others: a TanhNormal, its mode at test).
DETERMINISTIC = ("bc_mse", "td3bc")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How an offline goal-conditioned policy is trained: the learner and its settings."""

    learner: str = "crr"
    """One of crr, bc (behaviour cloning, TorchRL's BCLoss: log-likelihood, no critic), bc_mse
    (BCLoss: squared error of a deterministic action), iql, td3bc, cql."""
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
    fast: bool = False
    """The fastest settings measured on a CPU: CRR's critics evaluated in a loop instead of
    under ``vmap`` (``CRRLoss(deactivate_vmap=True)``) and Adam's fused kernel, for every
    learner. The same algorithm, rounded differently: the networks agree with the default's
    to float32 rounding, not bit for bit (on the Point Mass main job, seed 0, to 2.7e-7
    after 1,500 steps, every evaluated return equal to the last digit). Off by default, so a
    seeded run of the documented settings stays bit-identical (benchmarks/speed/vs_d3rlpy.py,
    docs/design-notes.md "Fast settings")."""
    compile: bool = False
    """``torch.compile`` the loss's forward (its backward through AOT autograd); the
    optimizer and the target update stay eager. Costs a warm-up of tens of seconds on a CPU
    and then saves about 7.7 ms a CRR step with ``fast`` (benchmarks/speed/vs_d3rlpy.py): worth it
    for runs of more than a few thousand steps."""
    loss_kwargs: dict = dataclasses.field(default_factory=dict)
    """Further keyword arguments of the learner's loss, passed as they are (e.g. CRRLoss's
    ``n_action_samples``, ``advantage_type``, ``weight_type``, ``max_weight``,
    ``num_qvalue_nets``; TorchRL's losses' own)."""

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
    every learner but those of :data:`DETERMINISTIC` (TD3+BC, regression BC), whose actor is
    deterministic.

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
        bc_mse BCLoss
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
        data, action_key=action_key, deterministic=learner in DETERMINISTIC, **nets
    )
    extra = dict(config.loss_kwargs)
    if learner in ("bc", "bc_mse"):
        if learner == "bc_mse":
            extra = {"loss_function": "l2", **extra}
        with warnings.catch_warnings():
            # BCLoss has no target networks, which TorchRL's LossModule warns about.
            warnings.filterwarnings("ignore", "The name target_actor_network_params")
            return BCLoss(actor, **extra), actor
    qvalue = goal_conditioned_qvalue(data, action_key=action_key, **nets)
    spec = Bounded(-1.0, 1.0, data.get(action_key).shape[-1:])
    if learner == "crr":
        hp = {"beta": config.beta, **({"deactivate_vmap": True} if config.fast else {}), **extra}
        loss = CRRLoss(actor, qvalue, **hp)
    elif learner == "iql":
        value = goal_conditioned_value(data, **nets)
        hp = {"temperature": config.iql_temperature, "expectile": config.expectile, **extra}
        loss = IQLLoss(actor, qvalue, value, **hp)
    elif learner == "td3bc":
        loss = TD3BCLoss(
            actor, qvalue, **{"action_spec": spec, "alpha": config.td3bc_alpha, **extra}
        )
    else:
        hp = {"action_spec": spec, "min_q_weight": config.cql_min_q_weight, **extra}
        loss = CQLLoss(actor, qvalue, **hp)
    loss.make_value_estimator(gamma=config.gamma)
    return loss, actor


def offline_buffer(
    data: TensorDictBase | ReplayBuffer,
    *,
    batch_size: int,
    dtype: torch.dtype | None = None,
    bounds: TranslationBounds | None = None,
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
    reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    relabel_ratio: float = 0.0,
    achieved_key: NestedKey = "position",
    goal_key: NestedKey = "goal",
    generator: torch.Generator | None = None,
    sampler_generator: torch.Generator | None = None,
    validity: ValidityCheck | None = None,
    redraws: int = 1,
    augment_p: float = 1.0,
) -> TensorDictReplayBuffer:
    """A replay buffer over ``data``: hindsight relabelling, then EDAS translation.

    The buffer reads ``data`` where it lives (a :class:`~torchrl.data.TensorStorage` over
    it, no copy): a dataset in memory is not duplicated, one on TorchRL's
    ``LazyMemmapStorage`` is read batch by batch from disk.

    Args:
        data: transitions ``[N]``, the offline dataset (float64 is fine: the losses cast
            batches to their networks' dtype), or a TorchRL replay buffer holding them (its
            storage is read, its transforms are not applied).

    Keyword Args:
        batch_size: transitions per ``sample()``.
        dtype: cast each sample's floating-point entries to it first (TorchRL's
            ``DTypeCastTransform``), before relabelling and translation; ``None`` keeps the
            data's own.
        bounds: translate every sample by an offset drawn from these bounds
            (:class:`EquivariantAugment`); ``None``: no augmentation.
        goal_keys: ``{goal_key: state_key}`` for the augmentation.
        reward_fn: the task's reward, needed when ``relabel_ratio > 0``.
        relabel_ratio: the share of samples whose goal is relabelled (``"future"``).
        achieved_key, goal_key: the relabelling's entries.
        generator: seeds sampling, relabelling and translation.
        sampler_generator: draws the sampled indices (default: one seeded from
            ``generator``).
        validity: keep only the translations this :class:`~torchrl_edas.ValidityCheck`
            accepts (see :class:`EquivariantAugment`), after ``redraws`` fresh draws.
        augment_p: the share of samples translated (``EquivariantAugment``'s ``p``); the
            others pass through as stored, as in training on original + augmented data.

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
    data = stored(data)
    if sampler_generator is None and generator is not None:
        sampler_generator = make_generator(seed=int(torch.randint(2**62, (), generator=generator)))
    rb = TensorDictReplayBuffer(
        storage=TensorStorage(data), batch_size=batch_size, generator=sampler_generator
    )
    floating = {v.dtype for v in data.values(True, True) if v.is_floating_point()}
    for source in sorted(floating - {dtype} if dtype is not None else (), key=str):
        rb.append_transform(DTypeCastTransform(source, dtype))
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
        rb.append_transform(
            EquivariantAugment(
                bounds,
                goal_keys=goal_keys,
                p=augment_p,
                generator=generator,
                validity=validity,
                redraws=redraws,
            )
        )
    elif validity is not None:
        raise ValueError("validity judges translations: it needs bounds to draw them from")
    return rb


def adam(loss: LossModule, lr: float, *, fused: bool = False) -> torch.optim.Adam:
    """Adam over ``loss``'s parameters with its multi-tensor (``foreach``) kernels, or with
    its ``fused`` kernel.

    torch picks the per-tensor loop on a CPU by default; the multi-tensor one computes the
    same numbers, one kernel per operation for all parameters instead of one per parameter
    (docs/design-notes.md, "CRRLoss against d3rlpy's CRR"). The fused one does every
    operation in one kernel, faster again, but rounds differently (``TrainConfig.fast``).
    """
    kernel = {"fused": True} if fused else {"foreach": True}
    return torch.optim.Adam(loss.parameters(), lr=lr, **kernel)


class ForeachSoftUpdate(SoftUpdate):
    """TorchRL's :class:`~torchrl.objectives.SoftUpdate`, without its per-step copies.

    ``SoftUpdate`` lerps ``target.data`` towards ``source.data``: two ``.data`` views of each
    parameter TensorDict, rebuilt at every step, cost about 0.6 ms of a 14 ms CRR update
    (128 x 128 networks, one thread; docs/design-notes.md, "Fast settings, target
    updates"). This lerps the parameter TensorDicts themselves under ``no_grad``: the same
    multi-tensor kernel on the same tensors, so the same numbers, bit for bit.

    Examples:
        >>> import torch
        >>> from torchrl.modules import MLP, ValueOperator
        >>> from torchrl.objectives import DQNLoss
        >>> loss = DQNLoss(ValueOperator(MLP(in_features=3, out_features=2, num_cells=[4]),
        ...                              in_keys=["observation"]), action_space="one-hot")
        >>> updater = ForeachSoftUpdate(loss, tau=0.5)
        >>> with torch.no_grad():
        ...     _ = loss.value_network_params.apply(lambda p: p.add_(1.0))
        >>> updater.step()
        >>> target, online = loss.target_value_network_params, loss.value_network_params
        >>> torch.allclose(target["module", "0", "bias"], online["module", "0", "bias"] - 0.5)
        True
    """

    def _step(self, p_source, p_target) -> None:
        with torch.no_grad():
            p_target.lerp_(p_source, 1 - self.eps)


def soft_update(loss: LossModule, tau: float) -> SoftUpdate | None:
    """A :class:`ForeachSoftUpdate` of ``loss``'s targets at rate ``tau``, or None if it has
    none."""
    # TorchRL's own test for target networks (SoftUpdate raises without them).
    has_targets = any(
        name.startswith("target_") and name.endswith("_params") for name, _ in loss.named_children()
    )
    return ForeachSoftUpdate(loss, tau=tau) if has_targets else None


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
    optimizer: torch.optim.Optimizer | None = None,
    start: int = 0,
    callbacks: Mapping[str, Callable[[int], Mapping[str, float]]] | None = None,
    callback_every: int | None = None,
    after_step: Callable[[int, torch.optim.Optimizer], None] | None = None,
    updater: SoftUpdate | None = None,
    compile: bool = False,
) -> dict[str, float]:
    """Adam on ``loss_*`` of ``loss`` over ``steps`` buffer samples, Polyak targets.

    Target networks, where the loss has them (TorchRL's ``target_*_params``), follow the
    online ones through ``SoftUpdate``; a loss without them (``BCLoss``) trains as it is.

    Every ``log_interval`` steps the batch-averaged outputs of the loss are logged as
    ``<prefix>/<name>``, with the mean milliseconds of ``buffer.sample()`` (sampling and the
    buffer's transforms: relabelling, translation) as ``<prefix>/sample_ms`` and of the
    update (loss, backward, optimizer, targets) as ``<prefix>/update_ms``. Every
    ``callback_every`` steps each callback ``name: fn(step) -> {metric: value}`` runs (an
    evaluation, say: :func:`evaluation_callback`) and its metrics are logged as
    ``<prefix>/<name>/<metric>``.

    Args:
        loss: a TorchRL loss (``CRRLoss``, ``IQLLoss``, ...).
        buffer: where batches come from (augmented on the fly, if it has the transform).

    Keyword Args:
        steps: gradient steps. lr: Adam's learning rate. tau: ``SoftUpdate``'s rate.
        logger: a TorchRL logger. prefix: the metrics' namespace.
        progress: show a tqdm progress bar.
        ignore: ``loss_*`` entries logged but not minimized (CQL's ``loss_actor_bc``, the
            loss of its optional behaviour-cloning warm-up).
        optimizer: the optimizer to step (default: :func:`adam` at ``lr``); pass one to
            resume with its state.
        start: steps already done (a resumed run continues from ``start + 1``).
        callbacks, callback_every: see above.
        after_step: called as ``after_step(step, optimizer)`` after each update (a
            checkpoint writer, say).
        compile: run the loss's forward through ``torch.compile``.
        updater: the target updater (default: a ``SoftUpdate`` at ``tau`` where the loss
            has targets). TorchRL's updaters copy the online networks into the targets when
            built, so a resumed run passes the one it built before loading its targets.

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
    if not 0 <= start <= steps:
        raise ValueError(f"start must be in [0, steps={steps}], got {start}")
    if callbacks and (callback_every is None or callback_every < 1):
        raise ValueError(f"callbacks need callback_every >= 1, got {callback_every!r}")
    if optimizer is None:
        optimizer = adam(loss, lr)
    if updater is None:
        updater = soft_update(loss, tau)
    forward = torch.compile(loss) if compile else loss
    sums, count, metrics = None, 0, {}
    sampling = updating = 0.0
    bar = tqdm(range(start + 1, steps + 1), desc=prefix, disable=not progress)
    for step in bar:
        begin = time.perf_counter()
        batch = buffer.sample()
        sampled = time.perf_counter()
        out = forward(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_") and k not in ignore)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        if updater is not None:
            updater.step()
        sampling, updating = sampling + sampled - begin, updating + time.perf_counter() - sampled
        if after_step is not None:
            after_step(step, optimizer)
        out = out.detach()
        sums, count = (out if sums is None else sums + out), count + 1
        if step % log_interval == 0 or step == steps:
            # Some losses return per-sample diagnostics (TD3BCLoss's values): their batch mean.
            metrics = {k: v.float().mean().item() for k, v in (sums / count).items()}
            metrics |= {"sample_ms": 1e3 * sampling / count, "update_ms": 1e3 * updating / count}
            bar.set_postfix({k: f"{v:.3g}" for k, v in metrics.items() if k.startswith("loss_")})
            if logger is not None:
                for name, value in metrics.items():
                    logger.log_scalar(f"{prefix}/{name}", value, step=step)
            sums, count, sampling, updating = None, 0, 0.0, 0.0
        if callbacks and step % callback_every == 0:
            for name, callback in callbacks.items():
                for metric, value in callback(step).items():
                    metrics[f"{name}/{metric}"] = value
                    if logger is not None:
                        logger.log_scalar(f"{prefix}/{name}/{metric}", value, step=step)
    return {**metrics, "steps": steps}


@dataclasses.dataclass
class TrainResult:
    """What a training run leaves: enough to evaluate, save, export or continue it."""

    policy: TensorDictModuleBase
    """The trained policy (the loss's actor)."""
    loss: LossModule
    """The loss, with the actor, the critics and their target networks."""
    optimizer: torch.optim.Optimizer
    """The optimizer, with its state."""
    step: int
    """Gradient steps done."""
    metrics: dict[str, float]
    """The loss outputs and timings of the last logged interval (and callbacks' metrics)."""
    checkpoint: dict
    """The run's final checkpoint (see :func:`train_policy`), also without a ``checkpoint``
    path: ``torch.save`` it, :func:`load_policy` reads it back."""


def train_policy(
    data: TensorDictBase | ReplayBuffer,
    config: TrainConfig | None = None,
    *,
    in_keys: Sequence[NestedKey],
    bounds: TranslationBounds | None = None,
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
    reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    validity: ValidityCheck | None = None,
    redraws: int = 1,
    augment_p: float = 1.0,
    achieved_key: NestedKey = "position",
    goal_key: NestedKey = "goal",
    generator: torch.Generator | None = None,
    logger: Logger | None = None,
    prefix: str = "train",
    progress: bool = True,
    loss: LossModule | None = None,
    callbacks: Mapping[str, Callable[[int, TensorDictModuleBase], Mapping[str, float]]]
    | None = None,
    callback_every: int | None = None,
    checkpoint: str | Path | None = None,
    checkpoint_every: int | None = None,
    resume: str | Path | None = None,
) -> TrainResult:
    """Trains a goal-conditioned policy on ``data``, with or without EDAS.

    :func:`make_loss` builds the learner ``config.learner`` (or ``loss``, a ready TorchRL
    ``LossModule`` with an ``actor_network``, is trained instead), :func:`offline_buffer` the
    batches (hindsight relabelling of ``goal_key`` from ``achieved_key`` when
    ``config.relabel_ratio > 0``, then translation by ``bounds`` when given, keeping only
    what ``validity`` accepts after ``redraws`` fresh draws when given; a share ``augment_p``
    of the samples), :func:`train_offline`
    runs the loop. ``data`` is a TensorDict ``[N]`` or a TorchRL replay buffer (its storage,
    read in place: a ``LazyMemmapStorage`` trains without being loaded). Every learner but
    CRR gets each batch cast to its networks' dtype before relabelling (``CRRLoss`` casts each
    batch itself, so relabelling and translation run in the data's own precision).
    Initialization draws from torch's global generator: seed it first; sampling, relabelling
    and translation draw from ``generator`` (a fresh one, seeded from the global generator,
    if not given).

    **Checkpoints.** With ``checkpoint`` (a path), every ``checkpoint_every`` steps and at
    the end the run is saved there (atomically, a dict of tensors, lists and strings that
    ``torch.load(..., weights_only=True)`` reads): the config, the input shapes, the loss's
    state dict (actor, critics, targets), the optimizer's, the step and every generator's
    state. ``resume=path`` continues such a run to ``config.steps`` and ends with the same
    parameters as an uninterrupted run; :func:`load_policy` rebuilds the policy alone.

    Examples:
        >>> import torch
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> _ = torch.manual_seed(0)
        >>> cfg = TrainConfig(steps=2, batch_size=4, num_cells=(8,))
        >>> run = train_policy(point_mass_dataset(2, steps=20), cfg,
        ...                    in_keys=["position", "velocity", "goal"],
        ...                    goal_keys={"goal": "position"}, progress=False)
        >>> type(run.policy).__name__, run.step, "update_ms" in run.metrics
        ('ProbabilisticActor', 2, True)
    """
    config = TrainConfig() if config is None else config
    data = stored(data)
    if checkpoint is not None and checkpoint_every is not None and checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be >= 1, got {checkpoint_every}")
    if loss is None:
        loss, policy = make_loss(data, config, in_keys=in_keys, goal_keys=goal_keys)
    elif isinstance(loss, LossModule) and hasattr(loss, "actor_network"):
        policy = loss.actor_network
    else:
        raise TypeError(f"loss must be a TorchRL LossModule with an actor_network, got {loss!r}")
    # Every learner but CRR gets its batches cast (CRRLoss casts each batch itself).
    dtype = None
    if config.learner != "crr" or not isinstance(loss, CRRLoss):
        dtype = next(policy.parameters()).dtype
    if generator is None:
        generator = make_generator(seed=int(torch.randint(2**62, ())))
    sampler = make_generator(seed=int(torch.randint(2**62, (), generator=generator)))
    buffer = offline_buffer(
        data,
        batch_size=config.batch_size,
        dtype=dtype,
        bounds=bounds,
        goal_keys=goal_keys,
        reward_fn=reward_fn,
        relabel_ratio=config.relabel_ratio,
        achieved_key=achieved_key,
        goal_key=goal_key,
        generator=generator,
        sampler_generator=sampler,
        validity=validity,
        redraws=redraws,
        augment_p=augment_p,
    )
    optimizer = adam(loss, config.lr, fused=config.fast)
    updater = soft_update(loss, config.tau)  # before the targets load: it copies into them
    generators = {"transforms": generator, "sampler": sampler}
    start = 0
    if resume is not None:
        state = _read_checkpoint(resume)
        loss.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"]["torch"])
        for name, gen in generators.items():
            gen.set_state(state["rng"][name])
        start = state["step"]
    shapes = {
        key_str(k): list(data.get(k).shape[1:]) for k in [*policy.in_keys, "action"]
        if data.get(k, None) is not None
    }  # fmt: skip
    meta = {"config": dataclasses.asdict(config), "in_keys": [key_str(k) for k in in_keys]}
    meta |= {"goal_keys": {key_str(g): _plain(s) for g, s in (goal_keys or {}).items()}}
    meta |= {"shapes": shapes}

    def state(step: int) -> dict:
        return {
            **meta,
            "format": _CHECKPOINT_FORMAT,
            "step": step,
            "loss": loss.state_dict(),
            "optimizer": optimizer.state_dict(),
            "rng": {"torch": torch.get_rng_state()}
            | {name: gen.get_state() for name, gen in generators.items()},
        }

    def save(step: int, optimizer: torch.optim.Optimizer) -> None:
        if checkpoint is None:
            return
        if step != config.steps and (checkpoint_every is None or step % checkpoint_every):
            return
        path = Path(checkpoint)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        torch.save(state(step), tmp)
        os.replace(tmp, path)

    metrics = train_offline(
        loss,
        buffer,
        steps=config.steps,
        lr=config.lr,
        tau=config.tau,
        logger=logger,
        prefix=prefix,
        progress=progress,
        ignore=("loss_actor_bc",) if config.learner == "cql" else (),
        optimizer=optimizer,
        start=start,
        callbacks={n: functools.partial(cb, policy=policy) for n, cb in (callbacks or {}).items()},
        callback_every=callback_every,
        after_step=save,
        updater=updater,
        compile=config.compile,
    )
    return TrainResult(policy, loss, optimizer, config.steps, metrics, state(config.steps))


_CHECKPOINT_FORMAT = 1


def _plain(value):
    """A goal_keys value as lists and strings (what weights_only loading accepts)."""
    if isinstance(value, tuple) and len(value) == 2 and not isinstance(value[1], str):
        dims = value[1]
        dims = [dims.start, dims.stop] if isinstance(dims, slice) else list(dims)
        return {"state": key_str(value[0]), "dims": dims}
    return key_str(value)


def _read_checkpoint(path: str | Path | dict) -> dict:
    state = path if isinstance(path, dict) else _load_file(path)
    if not isinstance(state, dict) or state.get("format") != _CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a train_policy checkpoint of format {_CHECKPOINT_FORMAT}")
    return state


def _load_file(path: str | Path) -> dict:
    try:
        state = torch.load(Path(path), weights_only=True)
    except Exception as err:
        raise ValueError(
            f"{path} is not a readable checkpoint: {type(err).__name__}: {err}"
        ) from err
    return state


def load_policy(path: str | Path | dict) -> TensorDictModuleBase:
    """The policy of a :func:`train_policy` checkpoint (a file, or the dict itself: a
    :attr:`TrainResult.checkpoint`), rebuilt from its config and loaded.

    Reads the file with ``torch.load(..., weights_only=True)``; the networks are built from
    the saved config and input shapes (so no data is needed), then take the saved
    parameters and input statistics.

    Examples:
        >>> import tempfile, torch
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> _ = torch.manual_seed(0)
        >>> data, path = point_mass_dataset(2, steps=20), tempfile.mkdtemp() + "/run.pt"
        >>> run = train_policy(data, TrainConfig(steps=2, batch_size=4, num_cells=(8,)),
        ...                    in_keys=["position", "velocity", "goal"],
        ...                    goal_keys={"goal": "position"}, checkpoint=path, progress=False)
        >>> policy = load_policy(path)
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     same = torch.equal(policy(data[:5].float())["action"],
        ...                        run.policy(data[:5].float())["action"])
        >>> same
        True
    """
    state = _read_checkpoint(path)
    hp = dict(state["config"])
    hp["num_cells"] = tuple(hp["num_cells"])
    config = TrainConfig(**hp)
    keys = [_key(k) for k in state["shapes"]]
    example = TensorDict(
        {k: torch.zeros(2, *shape) for k, shape in zip(keys, state["shapes"].values())}, [2]
    )
    goal_keys = {
        _key(g): _key(s) if isinstance(s, str) else (_key(s["state"]), s["dims"])
        for g, s in state["goal_keys"].items()
    }
    loss, policy = make_loss(
        example, config, in_keys=[_key(k) for k in state["in_keys"]], goal_keys=goal_keys
    )
    loss.load_state_dict(state["loss"])
    return policy


def _key(name: str) -> NestedKey:
    parts = tuple(name.split("."))
    return parts[0] if len(parts) == 1 else parts
