"""The learners, chosen by name (:data:`LEARNERS`), and the losses they train.

``"crr"`` (:class:`~torchrl_edas.CRRLoss`) and TorchRL's own losses, ``"bc"`` (``BCLoss``, the
log-likelihood of a TanhNormal policy), ``"bc_mse"`` (``BCLoss``, regression of a
deterministic policy's action), ``"iql"``, ``"td3bc"``, ``"cql"``, on networks from
:mod:`torchrl_edas.networks`.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping, Sequence
from typing import Literal

from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded
from torchrl.objectives import BCLoss, CQLLoss, IQLLoss, LossModule, TD3BCLoss

from torchrl_edas.networks import (
    goal_conditioned_actor,
    goal_conditioned_qvalue,
    goal_conditioned_value,
)
from torchrl_edas.objectives import CRRLoss

__all__ = ["DETERMINISTIC", "LEARNERS", "TrainConfig", "learner_name", "make_loss"]

LEARNERS = ("crr", "bc", "bc_mse", "iql", "td3bc", "cql")
# Learners whose policy is a deterministic actor (the others: a TanhNormal, its mode at test).
DETERMINISTIC = ("bc_mse", "td3bc")
# The loss class of each learner whose class names it alone (bc_mse is BCLoss too, by name).
_LOSSES = {CRRLoss: "crr", BCLoss: "bc", IQLLoss: "iql", TD3BCLoss: "td3bc", CQLLoss: "cql"}


def learner_name(learner: str | type) -> str:
    """The name in :data:`LEARNERS` of ``learner``: a name, or the loss class it trains.

    Examples:
        >>> learner_name(CRRLoss), learner_name("bc_mse")
        ('crr', 'bc_mse')
        >>> learner_name(LossModule)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: learner must be one of ('crr', ...), got LossModule
    """
    if isinstance(learner, str) and learner in LEARNERS:
        return learner
    if isinstance(learner, type) and learner in _LOSSES:
        return _LOSSES[learner]
    classes = ", ".join(c.__name__ for c in _LOSSES)
    got = learner.__name__ if isinstance(learner, type) else repr(learner)
    raise ValueError(
        f"learner must be one of {LEARNERS} or the loss class of one ({classes}), got {got}"
    )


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
    num_cells: tuple[int, ...] = (128, 128)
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
    fast: bool = True
    """The fastest eager settings measured on a CPU: CRR's critics evaluated in a loop
    (``CRRLoss(deactivate_vmap=True)``, its default) and Adam's fused kernel, for every
    learner. ``False`` (``--train.no-fast``): CRR's critics under ``vmap`` and Adam's
    multi-tensor kernel. The same algorithm, rounded differently: the networks agree to
    float32 rounding, not bit for bit (docs/design-notes-lab.md, "Fast by default")."""
    compile: bool | Literal["auto"] = "auto"
    """``torch.compile`` the loss's forward (its backward through AOT autograd); the
    optimizer and the target update stay eager. ``"auto"``: compile when the run's steps
    pass the measured break-even of the compile warm-up against the per-step saving
    (:func:`~torchrl_edas.experiments.training.loop.compile_pays`: CRR from about 10,000 steps
    at batch 256 on a CPU; the learners without a measured saving stay eager). torch keeps
    the compiled kernels in its on-disk cache (``TORCHINDUCTOR_CACHE_DIR``), so a second run
    of the same shapes warms up faster (docs/api/training.md, "Compiling")."""
    loss_kwargs: dict = dataclasses.field(default_factory=dict)
    """Further keyword arguments of the learner's loss, passed as they are (e.g. CRRLoss's
    ``n_action_samples``, ``advantage_type``, ``weight_type``, ``max_weight``,
    ``num_qvalue_nets``; TorchRL's losses' own)."""

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {self.learner!r}")
        if not 0.0 <= self.relabel_ratio <= 1.0:
            raise ValueError(f"relabel_ratio must be in [0, 1], got {self.relabel_ratio}")
        if not (isinstance(self.compile, bool) or self.compile == "auto"):
            raise ValueError(f"compile must be True, False or 'auto', got {self.compile!r}")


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
        hp = {"beta": config.beta, "deactivate_vmap": config.fast, **extra}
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
