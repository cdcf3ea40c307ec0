"""Step 2 of EDAS: learn the largest set of translations under which the dynamics model is
equivariant, and report it."""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import ReplayBuffer
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_edas.bounds import TranslationBounds, uniform_offsets
from torchrl_edas.data import RunningMoments, chunks, flatten, transitions, unflatten
from torchrl_edas.utils import check_positive, key_str, make_generator

__all__ = ["BoundLearner"]

OBJECTIVES = ("equivariance", "relative", "entropy")
MODEL_CHECK_ROWS = 4096
"""Transitions on which :meth:`BoundLearner.fit` measures its model's one-step error."""
POOR_MODEL_SHARE = 0.5
"""A model whose one-step error exceeds this share of the error of ``s' = s`` is warned about:
it explains less than half of the data's change (docs/reliability.md, "The usual
mistakes")."""
TOLERANCES = ("shared", "per_dim")


class BoundLearner(nn.Module):
    r"""Learns the bounds of the uniform distribution of translations ``U[low, high]`` (step 2).

    Offsets are reparameterized, ``u = low + (high - low) * eps`` with ``eps ~ U[0, 1]``
    per dimension, so the equivariance error of the dynamics model under ``u`` is
    differentiable in the bounds. The terms, for a batch of transitions ``(s, a, s')``:

    - ``loss_eq``: ``mean((f(s + u, a) - (s' + u))^2)``, the equivariance error (Eq. 2);
    - ``loss_dyn``: ``mean((f(s, a) - s')^2)``, the model's own one-step error;
    - ``entropy``: :math:`H(U) = \sum_d \log(\mathrm{relu}(w_d) + \delta)` over every
      state dimension ``d``, with widths ``w = high - low``;
    - ``validity``: :math:`\sum_d \mathrm{relu}(low_d - high_d)`.

    and the objectives (``objective=``):

    - ``"equivariance"`` (paper Eq. 2): ``loss_eq - lambda_e * entropy + lambda_v * validity``;
    - ``"relative"`` (paper Eq. 4, made sign-safe): with the gap
      ``g = loss_eq - loss_dyn``, ``g + sg(g - lambda_e) * entropy + lambda_v * validity``
      where ``sg`` stops the gradient. The entropy is pushed up while translated
      predictions are at most ``lambda_e`` worse than untranslated ones, and pulled down
      once they are worse by more; ``g`` itself is always minimized. Eq. 4 as written,
      ``entropy * (g - lambda_e)``, also differentiates ``entropy`` times ``g``: the entropy
      of a uniform distribution is negative whenever widths are below one unit, and then
      that term *maximizes* the error and the bounds diverge. See ``docs/design-notes.md``;
    - ``"entropy"``: ``-entropy + lambda_v * validity``, the paper's ablation (Fig. 3a):
      nothing stops the bounds, they grow for as long as one trains.

    **One tolerance, or one per dimension** (``tolerance=``, relative objective only). With
    ``"shared"`` (Eq. 4) a single gap ``g`` over the joint offset decides for every
    dimension at once, so one dimension that must not move (a velocity, the noisy x axis)
    spends the tolerance for all: the others shrink with it. ``"per_dim"`` translates
    ``D`` copies of the batch, copy ``d`` along dimension ``d`` only, and gives each
    dimension its own gap: ``sum_d g_d + sg(g_d - lambda_e) * log(w_d + delta)``. It costs
    ``D + 1`` model evaluations per step instead of 2 and judges each dimension alone, not
    the joint box the augmentation draws from.

    **The interval contains 0** (``contain_identity=True``): after every step of :meth:`fit`
    ``low`` is clipped to at most 0 and ``high`` to at least 0. The untranslated data are valid by
    definition, and an interval that excludes 0 would move every sample away from its own
    state: the relative objective minimizes ``g`` itself, whose slope can slide a narrow
    interval off 0 (docs/design-notes.md, "The interval contains 0"). The validity
    term cannot act then (``low <= 0 <= high``); ``contain_identity=False`` gives the paper's
    unconstrained bounds, with the validity term.

    **Noise.** Zero-mean noise leaves the *mean* dynamics equivariant: a model of the mean
    cannot tell a translation into a noisy region from one along it (the errors it makes
    there are the same both ways, on average). A model that also predicts its noise can.
    With ``scale_key`` (a :class:`DynamicsModel` built with the same ``scale_key``, or any
    model writing ``(scale_key, k)``, the standard deviation of ``s'``), ``loss_eq`` compares
    the model's Gaussian prediction for the translated input with its prediction for the
    untranslated one, ``f * 2 KL(N(m, v) || N(m_u, v_u))`` per dimension, i.e.
    ``f * ((m_u - m)^2 / v_u + v / v_u - 1 - log(v / v_u))`` with variances ``v = sigma^2 + f``
    in the units above and ``f = scale_floor``; ``loss_dyn`` is then 0 (an untranslated
    prediction does not differ from itself). Where the predicted noise is far below ``f``
    this is the squared difference of the predictions (``lambda_e`` keeps its meaning);
    moving a clean sample into a noisy region costs about ``f * log(sigma^2 / f)``, a noisy
    one into a clean region about ``sigma^2``, a move along a region nothing. It is never
    negative, so no translation can look better than none. Use it with
    ``objective="relative"``: that objective compares the *level* of this cost with
    ``lambda_e``, whereas Eq. 2 follows only its slope and happily moves every sample into a
    noisy region, where the cost is high but flat.

    **No units to know.** Everything is measured in units of the data itself: the bounds
    are learned in units of each state dimension's standard deviation, and errors in units
    of the standard deviation of that dimension's delta ``s' - s``. An error of 1 is
    the size of a typical one-step change; ``lambda_e`` is a dimensionless trade-off and
    multiplying a state dimension by ``c`` multiplies its learned bounds by about ``c``.

    **Zero widths.** The guard ``delta`` (``entropy_floor``, in units of the state's
    standard deviation) keeps the entropy and its gradient finite where a width reaches
    zero; a width below zero contributes ``log(delta)`` and only the validity term acts on
    it. A dimension whose bounds have crossed (``low > high``) at the end of the fit is
    returned as a zero-width interval at its midpoint: it is not translatable.

    Keyword Args:
        state_keys: the state entries to translate, e.g. ``["position", "velocity"]``.
        objective: ``"equivariance"`` (default), ``"relative"`` or ``"entropy"``.
        lambda_e: the entropy weight (``"equivariance"``), or the tolerated excess error of
            translated predictions (``"relative"``), both in the dimensionless units above.
        lambda_v: the weight of the validity term.
        init_width: the initial width of every dimension, in standard deviations of the
            data, centred on zero.
        entropy_floor: the guard ``delta`` above.
        next_key: where next states live: ``(next_key, k)``. Default ``"next"``.
        scale_key: where the model writes the standard deviation of its prediction,
            ``(scale_key, k)``; ``None`` (default) measures squared errors.
        scale_floor: ``f`` above: the noise level, in units of the delta's variance, below
            which predictions are compared as squared differences. Default ``1e-2``.
        tolerance: ``"shared"`` (default, Eq. 4) or ``"per_dim"``, see above; only for
            ``objective="relative"``.
        contain_identity: keep ``low <= 0 <= high`` (default ``True``), see above.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_edas import BoundLearner, DynamicsModel
        >>> g = torch.Generator().manual_seed(0)
        >>> x, v, a = (torch.rand(1000, 1, generator=g) * 2 - 1 for _ in range(3))
        >>> data = TensorDict({"x": x, "v": v, "action": a,
        ...                    "next": {"x": x + 0.1 * v, "v": 0.9 * v + 0.1 * a}}, [1000])
        >>> model = DynamicsModel(state_keys=["x", "v"], num_cells=(32,))
        >>> _ = model.fit(data, steps=300, seed=0, progress=False)
        >>> learner = BoundLearner(state_keys=["x", "v"])
        >>> bounds = learner.fit(data, model, steps=200, seed=0, progress=False)
        >>> bool(bounds.width["x"] > 10 * bounds.width["v"])
        True
    """

    def __init__(
        self,
        *,
        state_keys: Sequence[NestedKey],
        objective: str = "equivariance",
        lambda_e: float = 3e-3,
        lambda_v: float = 1.0,
        init_width: float = 0.1,
        entropy_floor: float = 1e-6,
        next_key: str = "next",
        scale_key: str | None = None,
        scale_floor: float = 1e-2,
        tolerance: str = "shared",
        contain_identity: bool = True,
    ) -> None:
        super().__init__()
        if isinstance(state_keys, (str, tuple)) or not state_keys:
            raise ValueError(f"state_keys must be a non-empty list of keys, got {state_keys!r}")
        self.state_keys = [unravel_key(k) for k in state_keys]
        if len(set(self.state_keys)) != len(self.state_keys):
            raise ValueError(f"state_keys has duplicates: {[key_str(k) for k in state_keys]}")
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
        check_positive(
            lambda_e=lambda_e,
            init_width=init_width,
            entropy_floor=entropy_floor,
            scale_floor=scale_floor,
        )
        if tolerance not in TOLERANCES:
            raise ValueError(f"tolerance must be one of {TOLERANCES}, got {tolerance!r}")
        if tolerance == "per_dim" and objective != "relative":
            raise ValueError(
                f"tolerance='per_dim' applies to objective='relative' only, not {objective!r}"
            )
        if not lambda_v >= 0:
            raise ValueError(f"lambda_v must be >= 0, got {lambda_v}")
        self.objective = objective
        self.lambda_e, self.lambda_v = float(lambda_e), float(lambda_v)
        self.init_width, self.entropy_floor = float(init_width), float(entropy_floor)
        self.next_keys = [unravel_key((next_key, k)) for k in self.state_keys]
        self.scale_keys = (
            [unravel_key((scale_key, k)) for k in self.state_keys] if scale_key else []
        )
        self.scale_floor = float(scale_floor)
        self.tolerance = tolerance
        self.contain_identity = bool(contain_identity)
        self.shapes: list[torch.Size] | None = None
        self.history: list[dict] = []

    def reset(self, data: TensorDictBase | ReplayBuffer) -> None:
        """Measures the data's scales and sets the bounds to their initial width.

        :meth:`fit` calls it; call it yourself to use :meth:`loss` in your own loop.
        """
        data = transitions(data, [*self.state_keys, *self.next_keys])
        n = data.batch_size[0]
        if n < 2:
            raise ValueError(f"need at least 2 transitions to measure the data's spread, got {n}")
        self.shapes = [data.get(k).shape[1:] for k in self.state_keys]
        states, deltas = RunningMoments(), RunningMoments()
        for part in chunks(data):
            s = self._flat(part, self.state_keys).double()
            states.update(s)
            deltas.update(self._flat(part, self.next_keys).double() - s)
        # Relative floors: a constant dimension gets a tiny scale in the data's own units.
        typical = states.abs_mean.mean().clamp_min(torch.finfo(torch.float64).tiny)
        self.register_buffer("state_scale", states.std.clamp_min(1e-6 * typical).float())
        self.register_buffer("delta_scale", deltas.std.clamp_min(1e-6 * typical).float())
        half = torch.full_like(self.state_scale, self.init_width / 2)
        self.low = nn.Parameter(-half)
        self.high = nn.Parameter(half.clone())
        self.history = []

    def _flat(self, data: TensorDictBase, keys: Sequence[NestedKey]) -> torch.Tensor:
        return flatten([data.get(k) for k in keys], data.batch_size)

    def _require_reset(self) -> None:
        if self.shapes is None:
            raise RuntimeError(
                "BoundLearner has no bounds yet: call fit(data, model) or reset(data)"
            )

    def _predict(self, batch: TensorDictBase, model: TensorDictModuleBase, u: torch.Tensor):
        """The predicted delta ``f(s + u, a) - (s + u)`` and, with ``scale_key``, its variance
        plus the floor, both in units of the delta's spread."""
        inputs = batch.select(*model.in_keys, strict=False)
        for key, offset in zip(self.state_keys, unflatten(u, self.shapes), strict=True):
            inputs.set(key, batch.get(key) + offset.to(batch.get(key).dtype))
        out = model(inputs)
        moved = self._flat(inputs, self.state_keys)
        delta = (self._flat(out, self.next_keys) - moved).to(torch.float32) / self.delta_scale
        if not self.scale_keys:
            return delta, None
        std = self._flat(out, self.scale_keys).to(torch.float32) / self.delta_scale
        return delta, std.pow(2) + self.scale_floor

    def loss(
        self,
        batch: TensorDictBase,
        model: TensorDictModuleBase,
        *,
        generator: torch.Generator | None = None,
    ) -> TensorDictBase:
        """The terms of the objective on one batch, with one offset drawn per element.

        Gradients reach the model's parameters too unless they are frozen (:meth:`fit`
        freezes them for its duration).

        Args:
            batch: transitions ``[B]`` with the state keys and their ``("next", k)``.
            model: the dynamics model, a TensorDictModule writing ``("next", k)``.

        Keyword Args:
            generator: a ``torch.Generator`` for the offsets.

        Returns:
            a TensorDict with ``loss`` (to minimize), ``loss_eq``, ``loss_dyn``, ``entropy``
            (dimensionless, see the class docstring) and ``validity``.
        """
        self._require_reset()
        _check_model(model, [*self.next_keys, *self.scale_keys])
        width = self.high - self.low
        u = uniform_offsets(self.low, self.high, len(batch), generator) * self.state_scale
        target = (self._flat(batch, self.next_keys) - self._flat(batch, self.state_keys)).to(
            torch.float32
        ) / self.delta_scale
        with torch.no_grad():
            still, var_still = self._predict(batch, model, torch.zeros_like(u))
        copies = width.numel() if self.tolerance == "per_dim" else 1
        if copies > 1:
            # Copy d of the batch moves along dimension d only: [D * B] elements.
            u = (torch.eye(copies, device=u.device, dtype=u.dtype)[:, None, :] * u).reshape(
                -1, copies
            )
            batch = batch.expand(copies, len(batch)).reshape(-1)
            target, still = target.repeat(copies, 1), still.repeat(copies, 1)
            var_still = None if var_still is None else var_still.repeat(copies, 1)
        moved, var = self._predict(batch, model, u)
        if var is None:
            err_eq = (moved - target).pow(2)
            loss_dyn = (still - target).pow(2).mean()
        else:
            # 2 f KL(untranslated || translated) between the Gaussian predictions.
            ratio = var_still / var
            err_eq = self.scale_floor * ((moved - still).pow(2) / var + ratio - 1 - ratio.log())
            loss_dyn = torch.zeros((), device=err_eq.device)
        loss_eq = err_eq.mean()
        log_width = (width.relu() + self.entropy_floor).log()
        entropy = log_width.sum()
        validity = (self.low - self.high).relu().sum()
        if self.objective == "equivariance":
            loss = loss_eq - self.lambda_e * entropy
        elif self.objective == "relative":
            # One gap per copy: the joint gap, or one per dimension.
            gap = err_eq.reshape(copies, -1).mean(-1) - loss_dyn
            loss = (
                gap + (gap - self.lambda_e).detach() * (log_width if copies > 1 else entropy)
            ).sum()
        else:
            loss = -entropy
        return TensorDict(
            {
                "loss": loss + self.lambda_v * validity,
                "loss_eq": loss_eq,
                "loss_dyn": loss_dyn,
                "entropy": entropy,
                "validity": validity,
            },
            batch_size=[],
        )

    def bounds(self) -> TranslationBounds:
        """The current bounds in the data's units; crossed bounds become zero-width."""
        self._require_reset()
        low, high = self.low.detach(), self.high.detach()
        mid = (low + high) / 2
        crossed = low > high
        low, high = torch.where(crossed, mid, low), torch.where(crossed, mid, high)
        scale = self.state_scale
        return TranslationBounds.from_flat(
            low * scale, high * scale, keys=self.state_keys, shapes=self.shapes
        )

    def fit(
        self,
        data: TensorDictBase | ReplayBuffer,
        model: TensorDictModuleBase,
        *,
        steps: int = 1500,
        batch_size: int = 256,
        lr: float = 3e-2,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        logger: Logger | None = None,
        log_interval: int = 25,
        progress: bool = True,
    ) -> TranslationBounds:
        """Learns the bounds with Adam; the model's parameters are left untouched.

        Args:
            data: transitions, a TensorDict with batch ``[N]`` or a TorchRL replay buffer
                (read from its storage, untransformed).
            model: the fitted dynamics model (:class:`DynamicsModel` or any TensorDictModule
                writing ``("next", k)`` for every state key).

        Keyword Args:
            steps: Adam steps. batch_size: transitions per step. lr: Adam's learning rate,
                in standard deviations of the data per step.
            generator: a ``torch.Generator`` for minibatches and offsets, or ``seed`` to
                make one; either gives bit-for-bit repeatable fits.
            logger: a TorchRL logger: the loss terms (``bounds/loss``, ...) and each
                dimension's ``bounds/low/<key>[i]`` and ``bounds/high/<key>[i]``.
            log_interval: steps between log entries and :attr:`history` entries.
            progress: show a tqdm progress bar.

        Returns:
            the learned :class:`TranslationBounds`. :attr:`history` holds, for step 0 and
            every ``log_interval`` steps, ``{"step", "bounds", "loss", "loss_eq",
            "loss_dyn", "entropy", "validity"}`` (the terms averaged since the last entry).
        """
        check_positive(steps=steps, batch_size=batch_size, lr=lr, log_interval=log_interval)
        _check_model(model, [*self.next_keys, *self.scale_keys])
        data = transitions(
            data, list(dict.fromkeys([*model.in_keys, *self.state_keys, *self.next_keys]))
        )
        self.reset(data)
        self._check_model_error(data, model)
        gen = make_generator(generator, seed)
        optim = torch.optim.Adam([self.low, self.high], lr=lr)
        frozen = [p for p in model.parameters() if p.requires_grad]
        for p in frozen:
            p.requires_grad_(False)
        try:
            self._record(0, None, logger)
            sums, count = None, 0
            bar = tqdm(range(1, steps + 1), desc=f"bounds ({self.objective})", disable=not progress)
            for step in bar:
                idx = torch.randint(len(data), (batch_size,), generator=gen)
                terms = self.loss(data[idx], model, generator=gen)
                optim.zero_grad(set_to_none=True)
                terms["loss"].backward()
                optim.step()
                if self.contain_identity:
                    with torch.no_grad():
                        self.low.clamp_(max=0.0)
                        self.high.clamp_(min=0.0)
                terms = terms.detach()
                sums, count = (terms if sums is None else sums + terms), count + 1
                if step % log_interval == 0 or step == steps:
                    self._record(step, sums / count, logger)
                    bar.set_postfix(loss=f"{self.history[-1]['loss']:.3e}")
                    sums, count = None, 0
        finally:
            for p in frozen:
                p.requires_grad_(True)
        return self.bounds()

    def model_error(self, data: TensorDictBase, model: TensorDictModuleBase) -> tuple[float, float]:
        """The model's one-step error on ``data`` and that of predicting ``s' = s``.

        Both are mean squared errors of ``s' - s`` in units of its spread (the units of
        ``loss_dyn``), over at most :data:`MODEL_CHECK_ROWS` evenly spaced transitions (no
        random draw: a fit's draws stay what they were). With ``scale_key`` the variance
        the model predicts for its noise is taken off both: what is left is what neither
        its mean nor its noise explains. :meth:`fit` warns when the first is more than
        :data:`POOR_MODEL_SHARE` of the second.
        """
        self._require_reset()
        rows = torch.linspace(0, len(data) - 1, min(len(data), MODEL_CHECK_ROWS)).long()
        batch = data[rows]
        target = (self._flat(batch, self.next_keys) - self._flat(batch, self.state_keys)).to(
            torch.float32
        ) / self.delta_scale
        with torch.no_grad():
            still, var = self._predict(batch, model, torch.zeros_like(target))
        error, change = (still - target).pow(2).mean().item(), target.pow(2).mean().item()
        if var is not None:
            noise = (var - self.scale_floor).clamp_min(0).mean().item()
            error, change = max(error - noise, 0.0), max(change - noise, 0.0)
        return error, change

    def _check_model_error(self, data: TensorDictBase, model: TensorDictModuleBase) -> None:
        error, change = self.model_error(data, model)
        if error > POOR_MODEL_SHARE * change:
            explained = max(1 - error / change, 0.0) if change > 0 else 0.0
            noise = " and its noise" if self.scale_keys else ""
            warnings.warn(
                f"BoundLearner: the dynamics model's one-step error on these transitions is "
                f"{error:.3g}, against {change:.3g} for predicting s' = s (mean squared "
                f"s' - s in units of its spread): it explains {explained:.0%} of the "
                f"data's one-step change{noise}, so the equivariance error measures mostly "
                "what it does not know and the bounds follow that; fit it longer or larger, "
                "or, on noisy data, give it a model of its noise (scale_key)",
                UserWarning,
                stacklevel=3,
            )

    def _record(self, step: int, terms: TensorDictBase | None, logger: Logger | None) -> None:
        bounds = self.bounds()
        entry = {"step": step, "bounds": bounds}
        if terms is not None:
            entry.update({k: v.item() for k, v in terms.items()})
        self.history.append(entry)
        if logger is None:
            return
        for name, value in entry.items():
            if name not in ("step", "bounds"):
                logger.log_scalar(f"bounds/{name}", value, step=step)
        for which, td in (("low", bounds.low), ("high", bounds.high)):
            for key in bounds.keys:
                for i, v in enumerate(td.get(key).flatten().tolist()):
                    logger.log_scalar(f"bounds/{which}/{key_str(key)}[{i}]", v, step=step)


def _check_model(model: TensorDictModuleBase, next_keys: list[NestedKey]) -> None:
    if not isinstance(model, TensorDictModuleBase):
        raise TypeError(f"model must be a TensorDictModule, got {type(model)}")
    out_keys = {unravel_key(k) for k in model.out_keys}
    missing = [key_str(k) for k in next_keys if k not in out_keys]
    if missing:
        raise ValueError(
            f"the model's out_keys {sorted(map(key_str, out_keys))} lack {missing}: the "
            "dynamics model must predict the next value (and, with scale_key, the noise) of "
            "every state key"
        )
