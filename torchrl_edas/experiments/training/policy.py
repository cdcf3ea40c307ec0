"""Offline goal-conditioned training as the examples run it: :func:`train_policy` builds the
learner (:mod:`.learners`), the buffer (:mod:`.buffer`) and runs the loop (:mod:`.loop`),
saving checkpoints (:mod:`.checkpoints`) on the way."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import ReplayBuffer
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule
from torchrl.record.loggers import Logger

from torchrl_edas.checkpoint import policy_checkpoint
from torchrl_edas.data import stored
from torchrl_edas.experiments.training.buffer import offline_buffer
from torchrl_edas.experiments.training.checkpoints import (
    _CHECKPOINT_FORMAT,
    _plain,
    _read_checkpoint,
    _save,
)
from torchrl_edas.experiments.training.learners import TrainConfig, make_loss
from torchrl_edas.experiments.training.loop import adam, soft_update, train_offline
from torchrl_edas.objectives import CRRLoss
from torchrl_edas.utils import key_str, make_generator

__all__ = ["TrainResult", "train_policy"]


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
    path: ``torch.save`` it, :func:`load_policy` (or the library's
    :func:`torchrl_edas.load_policy`) reads it back."""


def train_policy(
    data: TensorDictBase | ReplayBuffer,
    config: TrainConfig | None = None,
    *,
    in_keys: Sequence[NestedKey],
    augment: Transform | Callable[..., Transform] | None = None,
    goal_keys: Mapping[NestedKey, Any] | None = None,
    reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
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
    ``config.relabel_ratio > 0``, then ``augment``, the augmentation passed whole: an
    :class:`~torchrl_edas.EquivariantAugment` or a factory of one, see
    :func:`offline_buffer`), :func:`train_offline` runs the loop; ``goal_keys`` tells the
    networks which state each goal is standardized like. ``data`` is a TensorDict ``[N]`` or
    a TorchRL replay buffer (its storage, read in place: a ``LazyMemmapStorage`` trains
    without being loaded). Every learner but CRR gets each batch cast to its networks' dtype
    before relabelling (``CRRLoss`` casts each batch itself, so relabelling and translation
    run in the data's own precision).
    Initialization draws from torch's global generator: seed it first; sampling, relabelling
    and translation draw from ``generator`` (a fresh one, seeded from the global generator,
    if not given; an ``augment`` passed as a ready transform draws from its own, which a
    checkpoint does not hold: pass a factory to resume a run bit for bit).

    **Checkpoints.** With ``checkpoint`` (a path), every ``checkpoint_every`` steps and at
    the end the run is saved there (atomically, a dict of tensors, lists and strings that
    ``torch.load(..., weights_only=True)`` reads): the config, the input shapes, the loss's
    state dict (actor, critics, targets), the optimizer's, the step and every generator's
    state, and under ``"policy"`` the policy in the library's format
    (:func:`torchrl_edas.policy_checkpoint`; absent when ``loss`` brings an actor that
    :func:`~torchrl_edas.goal_conditioned_actor` does not build).
    ``resume=path`` continues such a run to ``config.steps`` and ends with the same
    parameters as an uninterrupted run; :func:`torchrl_edas.load_policy` rebuilds the
    policy alone, with the library only (:func:`load_policy`, the lab's, also reads the
    checkpoints of format 1, which have no policy part).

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
        augment=augment,
        reward_fn=reward_fn,
        relabel_ratio=config.relabel_ratio,
        achieved_key=achieved_key,
        goal_key=goal_key,
        generator=generator,
        sampler_generator=sampler,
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
    try:  # the policy part, in the library's format, when the actor is one it rebuilds
        policy_part = policy_checkpoint(policy, data)  # its spec checked once, here
    except (TypeError, KeyError):  # a ready loss's own actor: load_policy rebuilds the loss
        policy_part = None

    def state(step: int) -> dict:
        part = {}
        if policy_part is not None:  # the spec stays; the weights are this step's
            weights = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
            part = {"policy": {**policy_part, "state_dict": weights}}
        return {
            **meta,
            **part,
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
        _save(state(step), checkpoint)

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
