"""Critic Regularized Regression (CRR) as a TorchRL ``LossModule``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch.compiler import is_compiling
from torchrl.modules.distributions import TanhNormal
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import (
    ValueEstimators,
    _cache_values,
    _vmap_func,
    dispatch_value_estimator,
    distance_loss,
)
from torchrl.objectives.value import ValueEstimatorBase

from torchrl_edas.utils import floating_as

_NETWORKS = (
    "actor_network_params",
    "qvalue_network_params",
    "target_actor_network_params",
    "target_qvalue_network_params",
)


class CRRLoss(LossModule):
    r"""Critic Regularized Regression (CRR) loss.

    CRR (Wang et al. 2020) is weighted behaviour cloning: the policy imitates the dataset
    actions, each weighted by how much better the critic thinks it is than the policy itself.
    With a critic ensemble :math:`Q_1 .. Q_E` and :math:`n` = ``n_action_samples`` actions
    :math:`a_j \sim \pi(\cdot|s)`,

    .. math::
        A(s, a) = \bar Q(s, a) - b(s), \qquad
        b(s) = \frac{1}{n} \sum_j \bar Q(s, a_j) \;\; (\text{"mean"}) \quad \text{or} \quad
        \max_j \bar Q(s, a_j) \;\; (\text{"max"}),

    where :math:`\bar Q` is the ensemble mean of the online critics (as in d3rlpy). The weight
    is :math:`w = \min(\exp(A / \beta), w_{max})` (``"exp"``) or :math:`w = 1[A > 0]`
    (``"binary"``), held constant (no gradient), and

    .. math::
        L_\pi = -\mathbb{E}_{(s, a) \sim D}[w(s, a) \log \pi(a|s)], \qquad
        L_Q = \sum_e \mathbb{E}[\ell(Q_e(s, a) - y)], \quad
        y = r + \gamma (1 - d) \min_e Q^{targ}_e(s', a'), \; a' \sim \pi^{targ}(\cdot|s').

    Target networks (critics, and the policy when ``delay_actor``) are created inside the loss;
    update them with :class:`~torchrl.objectives.SoftUpdate` or
    :class:`~torchrl.objectives.HardUpdate`. The discount is set with
    ``make_value_estimator(gamma=...)`` (TorchRL's TD(0) default, ``gamma=0.99``).

    Policy actions are always drawn from the actor's distribution, so the loss is the same
    under any exploration type (TorchRL's losses are often called under deterministic
    exploration, where ``actor(td)`` would return the mode). Floating-point inputs are cast to
    the networks' dtype on entry (dm_control data is float64). Dataset actions of a
    :class:`~torchrl.modules.TanhNormal` policy are scored at most ``action_eps`` (relative to
    the half-width) inside the bounds, where ``atanh`` is finite; actions outside the bounds
    raise. The critics are evaluated one after the other in a Python loop, faster on a CPU
    than :func:`torch.vmap` over the ensemble (``benchmarks/speed/vs_d3rlpy.py``);
    ``deactivate_vmap=False`` runs them under ``vmap`` with the loss's ``vmap_randomness``
    (``"different"`` when a critic has dropout), TorchRL's default for its losses. Both
    compute the same loss, rounded differently (float32 rounding, not bit for bit).

    The exp weight is only as informative as A is large against ``beta`` and accurate against
    the critic's error. With ``beta = 1`` and values of tens to hundreds, a one-step action gap
    of a fraction of a unit leaves every weight near 1 (behaviour cloning); a smaller ``beta``,
    ``normalize_advantage=True`` (A divided by its batch std, which makes ``beta`` unitless) or
    binary weights amplify A, including the critic's errors. On the goal-conditioned Point
    Mass the critic's advantage does not carry the true one; see ``docs/design-notes.md``
    ("CRR on Point Mass: does the critic matter?") for the numbers.

    Args:
        actor_network (ProbabilisticTensorDictSequential): the policy, e.g. a
            :class:`~torchrl.modules.ProbabilisticActor` with a TanhNormal distribution.
        qvalue_network (TensorDictModule or list of them): Q(s, a), writing the
            ``state_action_value`` key; copied into ``num_qvalue_nets`` independently
            initialised members when a single module is given.

    Keyword Args:
        num_qvalue_nets (int): critic ensemble size. Defaults to ``2``.
        beta (float): temperature of the exp weight. Defaults to ``1.0``.
        n_action_samples (int): policy actions per state for the baseline. Defaults to ``4``.
        advantage_type (str): ``"mean"`` or ``"max"`` baseline. Defaults to ``"mean"``.
        weight_type (str): ``"exp"`` or ``"binary"``. Defaults to ``"exp"``.
        max_weight (float): clip of the exp weight. Defaults to ``20.0``.
        normalize_advantage (bool): divide A by its standard deviation over the batch
            before the exp weight, so that ``beta`` is in units of the advantage's spread
            instead of the reward's. Not in the paper; see the class notes. Defaults to
            ``False``.
        loss_function (str): critic distance, ``"l2"``, ``"l1"`` or ``"smooth_l1"``.
            Defaults to ``"l2"`` (d3rlpy's mean-squared TD error).
        delay_actor (bool): draw next actions from a target copy of the policy. Defaults
            to ``True`` (d3rlpy's CRR).
        action_eps (float): margin inside the TanhNormal bounds, in half-widths, for scoring
            dataset actions. Defaults to ``1e-6``.
        separate_losses (bool): parameters shared by actor and critic are trained by the
            actor loss only. Defaults to ``False``.
        reduction (str): ``"mean"``, ``"sum"`` or ``"none"``. Defaults to ``"mean"``.
        deactivate_vmap (bool): loop over the critics instead of vmap. Defaults to ``True``
            (the faster on a CPU); ``False`` is TorchRL's vmap path.

    References:
        Z. Wang, A. Novikov, K. Zolna, et al. "Critic Regularized Regression". NeurIPS 2020,
        https://arxiv.org/abs/2006.15134. Defaults follow d3rlpy's ``CRRConfig``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_edas.objectives import CRRLoss
        >>> _ = torch.manual_seed(0)
        >>> mlp = MLP(in_features=3, out_features=4, num_cells=[8])
        >>> net = torch.nn.Sequential(mlp, NormalParamExtractor())
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> qvalue = ValueOperator(MLP(in_features=5, out_features=1, num_cells=[8]),
        ...     in_keys=["observation", "action"])
        >>> loss = CRRLoss(actor, qvalue)
        >>> loss.make_value_estimator(gamma=0.9)
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> data = TensorDict({
        ...     "observation": torch.randn(5, 3), "action": torch.rand(5, 2) * 2 - 1,
        ...     ("next", "observation"): torch.randn(5, 3), ("next", "reward"): torch.randn(5, 1),
        ...     ("next", "done"): torch.zeros(5, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(5, 1, dtype=torch.bool)}, [5])
        >>> out = loss(data)
        >>> (out["loss_actor"] + out["loss_qvalue"]).backward()
        >>> updater.step()
        >>> sorted(k for k in out.keys() if k.startswith("loss"))
        ['loss_actor', 'loss_qvalue']
        >>> data["td_error"].shape
        torch.Size([5])
        >>> loss.deactivate_vmap, CRRLoss(actor, qvalue, deactivate_vmap=False).deactivate_vmap
        (True, False)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (set with ``set_keys(name=key)``).

        Attributes:
            action (NestedKey): dataset action. Defaults to ``"action"``.
            state_action_value (NestedKey): the critic's output. Defaults to
                ``"state_action_value"``.
            priority (NestedKey): where the TD error is written for prioritized replay.
                Defaults to ``"td_error"``.
            priority_weight (NestedKey): importance weights of a prioritized buffer.
                Defaults to ``"priority_weight"``.
            reward (NestedKey): reward, read under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): done flag, read under ``"next"``. Defaults to ``"done"``.
            terminated (NestedKey): termination flag, read under ``"next"``. Defaults to
                ``"terminated"``.
        """

        action: NestedKey = "action"
        state_action_value: NestedKey = "state_action_value"
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)
    out_keys: ClassVar[list[str]] = [
        "loss_actor",
        "loss_qvalue",
        "advantage",
        "weight_mean",
        "weight_max",
        "weight_clip_fraction",
        "log_prob",
        "pred_value",
        "target_value",
    ]

    actor_network: TensorDictModule
    qvalue_network: TensorDictModule
    actor_network_params: TensorDictParams
    qvalue_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        qvalue_network: TensorDictModule | list[TensorDictModule],
        *,
        num_qvalue_nets: int = 2,
        beta: float = 1.0,
        n_action_samples: int = 4,
        advantage_type: str = "mean",
        weight_type: str = "exp",
        max_weight: float = 20.0,
        normalize_advantage: bool = False,
        loss_function: str = "l2",
        delay_actor: bool = True,
        action_eps: float = 1e-6,
        separate_losses: bool = False,
        reduction: str = "mean",
        deactivate_vmap: bool = True,
    ) -> None:
        _check_hyperparameters(
            num_qvalue_nets=num_qvalue_nets,
            beta=beta,
            n_action_samples=n_action_samples,
            advantage_type=advantage_type,
            weight_type=weight_type,
            max_weight=max_weight,
            loss_function=loss_function,
            action_eps=action_eps,
            reduction=reduction,
        )
        if not hasattr(actor_network, "get_dist"):
            raise TypeError(
                "actor_network must be a probabilistic actor with get_dist() (e.g. a "
                f"ProbabilisticActor), got {type(actor_network).__name__}."
            )
        super().__init__()
        self._in_keys = None
        self.num_qvalue_nets = num_qvalue_nets
        self.beta = beta
        self.n_action_samples = n_action_samples
        self.advantage_type = advantage_type
        self.weight_type = weight_type
        self.max_weight = max_weight
        self.normalize_advantage = normalize_advantage
        self.loss_function = loss_function
        self.delay_actor = delay_actor
        self.action_eps = action_eps
        self.reduction = reduction
        self.deactivate_vmap = deactivate_vmap
        self.convert_to_functional(actor_network, "actor_network", create_target_params=delay_actor)
        shared = list(actor_network.parameters()) if separate_losses else None
        self.convert_to_functional(
            qvalue_network,
            "qvalue_network",
            num_qvalue_nets,
            create_target_params=True,
            compare_against=shared,
        )
        self._make_vmap()
        self._set_in_keys()

    def _make_vmap(self) -> None:
        # One input for every critic, a stack of parameters: vmap over the parameters only.
        self._vmap_qvalue_networkN0 = _vmap_func(
            self.qvalue_network,
            (None, 0),
            randomness=self.vmap_randomness,
            pseudo_vmap=self.deactivate_vmap,
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                value=self.tensor_keys.state_action_value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = [
            self.tensor_keys.action,
            ("next", self.tensor_keys.reward),
            ("next", self.tensor_keys.done),
            ("next", self.tensor_keys.terminated),
            *self.actor_network.in_keys,
            *[("next", key) for key in self.actor_network.in_keys],
            *[key for key in self.qvalue_network.in_keys if key != self.tensor_keys.action],
        ]
        self._in_keys = list(dict.fromkeys(keys))

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    @property
    @_cache_values
    def _cached_detach_qvalue_network_params(self) -> TensorDictBase:
        return self.qvalue_network_params.detach()

    def _inputs(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The keys the loss reads, floating point cast to the networks' dtype."""
        dtype = next(iter(self.qvalue_network_params.values(True, True))).dtype
        td = tensordict.select(*self.in_keys, strict=False)
        # select() already gives a TensorDict of our own: copy it again only to cast.
        if all(x.dtype == dtype for x in td.values(True, True) if x.is_floating_point()):
            return td
        return floating_as(td, dtype)

    def _qvalues(self, tensordict: TensorDictBase, params: TensorDictBase) -> torch.Tensor:
        """Q of every critic, shape [num_qvalue_nets, *batch]."""
        td = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        key = self.tensor_keys.state_action_value
        if not self.deactivate_vmap:
            return self._vmap_qvalue_networkN0(td, params).get(key).squeeze(-1)
        # A plain loop over the members: TorchRL's pseudo-vmap costs about 0.3 ms more per
        # ensemble call on CPU (pytree unbinding, and stacking every key of every output).
        q = []
        for member in params.unbind(0):
            with member.to_module(self.qvalue_network, preserve_module_state=False):
                q.append(self.qvalue_network(td).get(key))
        return torch.stack(q).squeeze(-1)

    def _scored_action(self, dist: torch.distributions.Distribution, action: torch.Tensor):
        """The dataset action where the policy can score it (finite atanh for TanhNormal)."""
        if not isinstance(dist, TanhNormal):
            return action
        low, high = dist.low.to(action.dtype), dist.high.to(action.dtype)
        if not is_compiling() and ((action < low) | (action > high)).any():
            raise ValueError(
                f"Dataset actions at key {self.tensor_keys.action!r} lie outside the policy's "
                f"TanhNormal bounds [{low.min().item()}, {high.max().item()}]: "
                f"min {action.min().item()}, max {action.max().item()}."
            )
        margin = self.action_eps * (high - low) / 2
        return torch.minimum(torch.maximum(action, low + margin), high - margin)

    def advantage(self, tensordict: TensorDictBase) -> torch.Tensor:
        """A(s, a) of the dataset actions against the policy baseline (no gradient).

        Args:
            tensordict (TensorDictBase): a batch with the keys in ``in_keys``.

        Returns:
            The advantage, shape ``tensordict.batch_size``, before any normalization.
        """
        td = self._inputs(tensordict)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            return self._advantage(td, self.actor_network.get_dist(td))

    def _advantage(self, td: TensorDictBase, dist, q_data: torch.Tensor | None = None):
        """``q_data``: the ensemble-mean Q of the dataset actions, when already computed."""
        with torch.no_grad():
            actions = dist.sample((self.n_action_samples,))
            if q_data is None:
                # The dataset action goes through the critics with the policy's actions.
                actions = torch.cat([td.get(self.tensor_keys.action).unsqueeze(0), actions], 0)
            td_q = td.select(*self.qvalue_network.in_keys, strict=False)
            td_q = td_q.expand(actions.shape[0], *td.batch_size).clone(False)
            td_q.set(self.tensor_keys.action, actions)
            q = self._qvalues(td_q, self._cached_detach_qvalue_network_params).mean(0)
            if q_data is None:
                q_data, q = q[0], q[1:]
            baseline = q.mean(0) if self.advantage_type == "mean" else q.amax(0)
            return q_data - baseline

    def _weight(self, advantage: torch.Tensor) -> torch.Tensor:
        if self.weight_type == "binary":
            return (advantage > 0).to(advantage.dtype)
        return torch.exp(self._scaled(advantage)).clamp_max(self.max_weight)

    def _scaled(self, advantage: torch.Tensor) -> torch.Tensor:
        """A / beta, or A / (beta * std(A)) with ``normalize_advantage``."""
        if self.normalize_advantage:
            advantage = advantage / advantage.std().clamp_min(1e-6)
        return advantage / self.beta

    def _clipped(self, advantage: torch.Tensor) -> torch.Tensor:
        if self.weight_type == "binary":
            return torch.zeros_like(advantage, dtype=torch.bool)
        return self._scaled(advantage) >= math.log(self.max_weight)

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Advantage-weighted log-likelihood of the dataset actions.

        Args:
            tensordict (TensorDictBase): a batch with the keys in ``in_keys``.

        Returns:
            The loss and detached per-element metadata: ``advantage``, ``weight`` and
            ``log_prob`` of the dataset actions.
        """
        return self._actor_loss(self._inputs(tensordict), tensordict)

    def _actor_loss(self, td, tensordict, q_data=None) -> tuple[torch.Tensor, dict]:
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            dist = self.actor_network.get_dist(td)
        advantage = self._advantage(td, dist, q_data)
        weight = self._weight(advantage)
        log_prob = dist.log_prob(self._scored_action(dist, td.get(self.tensor_keys.action)))
        if log_prob.shape != weight.shape:
            raise RuntimeError(
                f"log_prob shape {tuple(log_prob.shape)} does not match the batch "
                f"{tuple(weight.shape)}: the actor's distribution needs event_dims covering "
                "the action dimensions."
            )
        loss = self._reduce_loss(
            -weight * log_prob, td, weights=self._maybe_get_priority_weight(tensordict)
        )
        metadata = {"advantage": advantage, "weight": weight, "log_prob": log_prob.detach()}
        self._clear_weakrefs(tensordict, *_NETWORKS)
        return loss, metadata

    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """TD error of every critic against the target critics and target policy.

        Args:
            tensordict (TensorDictBase): a batch with the keys in ``in_keys``.

        Returns:
            The loss summed over critics, and metadata: ``td_error`` (|Q - y| per critic,
            shape [num_qvalue_nets, *batch]), ``pred_value`` (same shape) and ``target_value``
            (shape of the batch), all detached.
        """
        return self._qvalue_loss(self._inputs(tensordict), tensordict)

    def _qvalue_loss(self, td, tensordict) -> tuple[torch.Tensor, dict]:
        with torch.no_grad():
            next_td = td.get("next").select(*self.actor_network.in_keys, strict=False)
            with self.target_actor_network_params.to_module(
                self.actor_network, preserve_module_state=False
            ):
                next_action = self.actor_network.get_dist(next_td).sample()
            next_td.set(self.tensor_keys.action, next_action)
            next_q = self._qvalues(next_td, self.target_qvalue_network_params).amin(0)
            td.set(("next", self.tensor_keys.state_action_value), next_q.unsqueeze(-1))
            target = self.value_estimator.value_estimate(td).squeeze(-1)
        pred = self._qvalues(td, self.qvalue_network_params)
        loss = distance_loss(pred, target.expand_as(pred), self.loss_function).sum(0)
        loss = self._reduce_loss(loss, td, weights=self._maybe_get_priority_weight(tensordict))
        metadata = {
            "td_error": (pred - target).abs().detach(),
            "pred_value": pred.detach(),
            "target_value": target,
        }
        self._clear_weakrefs(tensordict, *_NETWORKS)
        return loss, metadata

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Both losses; writes the max-over-critics TD error at the ``priority`` key.

        The critic's Q of the dataset actions is reused for the advantage, so ``forward``
        costs one critic pass less than ``qvalue_loss()`` + ``actor_loss()``.

        Args:
            tensordict (TensorDictBase): a batch with the keys in ``in_keys``.

        Returns:
            A TensorDict of ``loss_actor``, ``loss_qvalue`` and detached scalars to log: the
            batch means of ``advantage``, ``log_prob``, ``pred_value`` and ``target_value``,
            and ``weight_mean``, ``weight_max``, ``weight_clip_fraction``.
        """
        td = self._inputs(tensordict)
        loss_qvalue, critic = self._qvalue_loss(td, tensordict)
        q_data = critic["pred_value"].mean(0)
        loss_actor, actor = self._actor_loss(td, tensordict, q_data)
        tensordict.set(self.tensor_keys.priority, critic["td_error"].amax(0))
        weight = actor["weight"]
        out = TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_qvalue": loss_qvalue,
                "advantage": actor["advantage"].mean(),
                "weight_mean": weight.mean(),
                "weight_max": weight.max(),
                "weight_clip_fraction": self._clipped(actor["advantage"]).to(weight.dtype).mean(),
                "log_prob": actor["log_prob"].mean(),
                "pred_value": critic["pred_value"].mean(),
                "target_value": critic["target_value"].mean(),
            }
        )
        self._clear_weakrefs(tensordict, out, *_NETWORKS)
        return out

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Sets the TD estimator of the critic target, e.g. ``make_value_estimator(gamma=0.9)``.

        Only TD(0) is supported: batches from an offline replay buffer are single
        transitions, so there is no sequence for TD(lambda).
        """
        value_type = self.default_value_estimator if value_type is None else value_type
        if isinstance(value_type, ValueEstimatorBase) or (
            isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase)
        ):
            return LossModule.make_value_estimator(self, value_type, **hyperparams)
        # The next-state value is computed by the loss and read from the batch.
        dispatch_value_estimator(
            self,
            value_type,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={
                "value": self.tensor_keys.state_action_value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            value_network=None,
            **hyperparams,
        )


def _check_hyperparameters(**hp) -> None:
    choices = {
        "advantage_type": ("mean", "max"),
        "weight_type": ("exp", "binary"),
        "loss_function": ("l2", "l1", "smooth_l1"),
        "reduction": ("mean", "sum", "none"),
    }
    for name, allowed in choices.items():
        if hp[name] not in allowed:
            raise ValueError(f"{name} must be one of {allowed}, got {hp[name]!r}.")
    for name in ("num_qvalue_nets", "n_action_samples"):
        if isinstance(hp[name], bool) or not isinstance(hp[name], int) or hp[name] < 1:
            raise ValueError(f"{name} must be a positive int, got {hp[name]!r}.")
    for name in ("beta", "max_weight"):
        if not hp[name] > 0:
            raise ValueError(f"{name} must be > 0, got {hp[name]!r}.")
    if not 0 <= hp["action_eps"] < 1:
        raise ValueError(f"action_eps must be in [0, 1), got {hp['action_eps']!r}.")
