"""Offline goal-conditioned training as the examples run it: learner, buffer, loop.

The learner is chosen by name (:data:`LEARNERS`): ``"crr"`` (:class:`~torchrl_edas.CRRLoss`)
and TorchRL's own losses, ``"bc"`` (``BCLoss``, the log-likelihood of a TanhNormal policy),
``"bc_mse"`` (``BCLoss``, regression of a deterministic policy's action), ``"iql"``,
``"td3bc"``, ``"cql"``, on
networks from :mod:`torchrl_edas.networks`. The buffer relabels goals in hindsight first and
translates second, so relabelled goals move with the state they came from.

The parts: :mod:`.learners` (:data:`LEARNERS`, :class:`TrainConfig`, :func:`make_loss`),
:mod:`.buffer` (:func:`offline_buffer`), :mod:`.loop` (:func:`adam`,
:class:`ForeachSoftUpdate`, :func:`soft_update`, :func:`train_offline`), :mod:`.checkpoints`
(the checkpoint format, :func:`load_policy`; the policy a checkpoint carries also reloads with
the library alone, :func:`torchrl_edas.load_policy`), :mod:`.policy` (:func:`train_policy`,
:class:`TrainResult`) and :mod:`.batched` (:func:`train_policies`: K seeds of the same shapes
as one stacked model).
"""

from torchrl_edas.experiments.training.batched import BATCHED_LEARNERS, train_policies
from torchrl_edas.experiments.training.buffer import offline_buffer
from torchrl_edas.experiments.training.checkpoints import load_policy
from torchrl_edas.experiments.training.learners import (
    DETERMINISTIC,
    LEARNERS,
    TrainConfig,
    learner_name,
    make_loss,
)
from torchrl_edas.experiments.training.loop import (
    ForeachSoftUpdate,
    adam,
    soft_update,
    train_offline,
)
from torchrl_edas.experiments.training.policy import TrainResult, train_policy

__all__ = [
    "BATCHED_LEARNERS",
    "DETERMINISTIC",
    "LEARNERS",
    "ForeachSoftUpdate",
    "TrainConfig",
    "TrainResult",
    "adam",
    "learner_name",
    "load_policy",
    "make_loss",
    "offline_buffer",
    "soft_update",
    "train_offline",
    "train_policies",
    "train_policy",
]
