"""The steps of Algorithm 1, each a cached stage with a typed result.

An example (and a sweep's shared stages and cells) calls these in the algorithm's order,
with the library's classes built in its own lines: :func:`fit_dynamics` (step 1, a
:class:`~torchrl_edas.DynamicsModel`), :func:`fit_bounds` (step 2, a
:class:`~torchrl_edas.BoundLearner`), :func:`fit_ensemble` and :func:`certify` (the
certificate of :func:`~torchrl_edas.certify_bounds`), then :func:`train_variants` (step 3:
one offline policy per :class:`Variant`, each with its augmentation passed whole, evaluated
on every split). Every step is a stage of a :class:`~torchrl_edas.experiments.stages.Stages`,
which seeds it from its name and resumes it from disk.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data.replay_buffers import ReplayBuffer
from torchrl.envs.transforms import Transform
from torchrl.record.loggers import Logger

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.certify import Certificate
from torchrl_edas.dynamics import DynamicsModel
from torchrl_edas.experiments.evaluation import evaluate_splits
from torchrl_edas.experiments.results import history_from_json, history_to_json
from torchrl_edas.experiments.stages import Stages, load_stage
from torchrl_edas.experiments.training import (
    TrainConfig,
    learner_name,
    load_policy,
    train_policy,
)
from torchrl_edas.experiments.workers import Scalars, fork_available, forked
from torchrl_edas.learner import BoundLearner
from torchrl_edas.utils import make_generator
from torchrl_edas.validity import ValidityCheck

__all__ = [
    "FittedBounds",
    "Trained",
    "Variant",
    "calibrated_check",
    "certify",
    "fit_bounds",
    "fit_dynamics",
    "fit_ensemble",
    "support_box",
    "train_variants",
]

Augment = Transform | Callable[..., Transform]


def fit_dynamics(
    stages: Stages,
    model: DynamicsModel,
    data: TensorDictBase,
    *,
    steps: int,
    seed: int,
    logger: Logger | None = None,
    progress: bool = True,
    name: str = "dynamics",
) -> DynamicsModel:
    """Step 1: ``model`` fitted on ``data`` (``DynamicsModel.fit``), as stage ``name``.

    Returns the fitted model (loaded from the stage when it finished before).

    Examples:
        >>> import tempfile
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> stages = Stages(tempfile.mkdtemp(), {})
        >>> model = fit_dynamics(stages, DynamicsModel(state_keys=["position", "velocity"]),
        ...                      point_mass_dataset(2, steps=30), steps=5, seed=0,
        ...                      progress=False)
        >>> model.state_keys, list(stages.timings)
        (['position', 'velocity'], ['dynamics'])
    """

    def fit() -> DynamicsModel:
        model.fit(data, steps=steps, seed=seed, logger=logger, progress=progress)
        return model

    return stages.run(name, fit, kind="torch")


@dataclasses.dataclass(frozen=True)
class FittedBounds:
    """What step 2 leaves: the learned bounds and the fit's history (for Fig. 3)."""

    bounds: TranslationBounds
    """The learned translation bounds."""
    history: list[dict]
    """:attr:`~torchrl_edas.BoundLearner.history`: the bounds and losses over the fit."""


def fit_bounds(
    stages: Stages,
    learner: BoundLearner,
    data: TensorDictBase,
    model: DynamicsModel,
    *,
    steps: int,
    seed: int,
    logger: Logger | None = None,
    progress: bool = True,
    name: str = "bounds",
) -> FittedBounds:
    """Step 2: ``learner.fit(data, model)``, as stage ``name``.

    Examples:
        >>> import tempfile
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> stages, data = Stages(tempfile.mkdtemp(), {}), point_mass_dataset(2, steps=30)
        >>> keys = ["position", "velocity"]
        >>> model = fit_dynamics(stages, DynamicsModel(state_keys=keys), data, steps=5, seed=0,
        ...                      progress=False)
        >>> fit = fit_bounds(stages, BoundLearner(state_keys=keys), data, model, steps=3,
        ...                  seed=0, progress=False)
        >>> fit.bounds.keys, len(fit.history) > 0
        (['position', 'velocity'], True)
    """

    def fit() -> dict:
        bounds = learner.fit(data, model, steps=steps, seed=seed, logger=logger, progress=progress)
        return {"bounds": bounds.to_dict(), "history": history_to_json(learner.history)}

    out = stages.run(name, fit)
    return FittedBounds(TranslationBounds(**out["bounds"]), history_from_json(out["history"]))


def fit_ensemble(
    stages: Stages,
    model: DynamicsModel,
    data: TensorDictBase,
    *,
    size: int,
    steps: int,
    seed: int,
    progress: bool = True,
    name: str = "ensemble",
) -> list[DynamicsModel]:
    """``model`` (step 1's) and ``size - 1`` more dynamics models fitted on ``data`` like it
    (:meth:`~torchrl_edas.ValidityCheck.fit`, seeds drawn from ``seed``), as stage ``name``:
    the ensemble a :class:`~torchrl_edas.ValidityCheck` judges translations with.

    Examples:
        >>> import tempfile
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> stages, data = Stages(tempfile.mkdtemp(), {}), point_mass_dataset(2, steps=30)
        >>> model = fit_dynamics(stages, DynamicsModel(state_keys=["position"]), data,
        ...                      steps=5, seed=0, progress=False)
        >>> len(fit_ensemble(stages, model, data, size=2, steps=5, seed=0, progress=False))
        2
    """
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ValueError(f"ensemble size must be a positive integer, got {size!r}")
    state_keys = model.state_keys

    def fit() -> ValidityCheck:
        models = [model]
        if size > 1:
            more = ValidityCheck.fit(
                data, state_keys=state_keys, size=size - 1, seed=seed, steps=steps,
                progress=progress,
            )  # fmt: skip
            models += list(more.models)
        return ValidityCheck(models, state_keys=state_keys)

    return list(stages.run(name, fit, kind="torch").models)


def calibrated_check(
    models: Sequence[DynamicsModel],
    held_out: TensorDictBase,
    data: TensorDictBase,
    *,
    state_keys: Sequence[NestedKey],
    periods: Mapping[NestedKey, Sequence[float | None]] | None = None,
    support_dims: Sequence[int] | None = None,
    support_width: float = 0.25,
    support_goals: Mapping[NestedKey, Sequence[int]] | None = None,
) -> ValidityCheck:
    """The :class:`~torchrl_edas.ValidityCheck` of an ensemble, calibrated on ``held_out``
    (transitions the models never saw), its support (with ``support_dims``) the states of
    ``data``. Rebuilt around the models each time (calibrating takes a second), so its
    settings can change without refitting them.

    Examples:
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> data = point_mass_dataset(2, steps=30)
        >>> model = DynamicsModel(state_keys=["position", "velocity"], num_cells=(8,))
        >>> _ = model.fit(data, steps=3, progress=False)
        >>> check = calibrated_check([model], point_mass_dataset(1, steps=30, seed=1), data,
        ...                          state_keys=["position", "velocity"], support_dims=[0, 1])
        >>> check.support_dims, bool(check.max_error > 0)
        ([0, 1], True)
    """
    return ValidityCheck(
        list(models),
        state_keys=state_keys,
        periods=periods,
        support_dims=support_dims,
        support_width=support_width,
        support_goals=support_goals,
    ).calibrate(held_out, support=data)


def certify(
    stages: Stages, compute: Callable[[], Certificate], *, name: str = "certified"
) -> Certificate:
    """The :class:`~torchrl_edas.Certificate` ``compute()`` returns (a call of
    :func:`~torchrl_edas.certify_bounds`), as stage ``name``.

    Examples:
        >>> import tempfile
        >>> from torchrl_edas import certify_bounds
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> stages, data = Stages(tempfile.mkdtemp(), {}), point_mass_dataset(2, steps=30)
        >>> held_out = point_mass_dataset(1, steps=30, seed=1)
        >>> model = fit_dynamics(stages, DynamicsModel(state_keys=["position"]), data,
        ...                      steps=5, seed=0, progress=False)
        >>> check = calibrated_check([model], held_out, data, state_keys=["position"])
        >>> bounds = TranslationBounds({"position": ([-0.1, -0.1], [0.1, 0.1])})
        >>> certificate = certify(stages, lambda: certify_bounds(bounds, held_out, check, seed=0))
        >>> certificate.learned.keys
        ['position']
    """
    return Certificate.from_dict(stages.run(name, lambda: compute().to_dict()))


def support_box(
    learned: TranslationBounds, certified: TranslationBounds, dims: Sequence[int]
) -> TranslationBounds:
    """The box a per-sample check filters: ``learned``'s bounds (Eq. 2, as wide as it makes
    them) on the flat dimensions ``dims`` where the check's support test judges each
    translation (a maze's positions), ``certified``'s on the others (whose translations no
    per-sample test can judge: a maze's velocities, cut globally).

    Examples:
        >>> learned = TranslationBounds({"x": ([-2.0, -0.5], [2.0, 0.5])})
        >>> certified = TranslationBounds({"x": ([-1.0, 0.0], [1.0, 0.0])})
        >>> support_box(learned, certified, [0]).flat()
        (tensor([-2.,  0.]), tensor([2., 0.]))
    """
    if learned.keys != certified.keys or learned.shapes != certified.shapes:
        raise ValueError(
            f"learned and certified bounds must have the same keys and shapes, got "
            f"{learned.keys} {learned.shapes} and {certified.keys} {certified.shapes}"
        )
    low, high = (b.clone() for b in certified.flat())
    wide_low, wide_high = learned.flat()
    dims = list(dims)
    low[dims], high[dims] = wide_low[dims], wide_high[dims]
    return TranslationBounds.from_flat(low, high, keys=learned.keys, shapes=learned.shapes)


@dataclasses.dataclass(frozen=True)
class Variant:
    """What sets one trained policy apart from the others of a run: its loss and its
    augmentation.

    Examples:
        >>> from functools import partial
        >>> from torchrl_edas import CRRLoss, EquivariantAugment
        >>> bounds = TranslationBounds({"position": ([-0.3, -0.3], [0.3, 0.3])})
        >>> edas = Variant(CRRLoss, augment=partial(EquivariantAugment, bounds))
        >>> edas.learner, Variant("bc").augment is None
        ('crr', True)
        >>> Variant(CRRLoss, augment=bounds)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        TypeError: augment must be a Transform or a factory of one (...), got TranslationBounds
    """

    learner: str | type = "crr"
    """The loss it trains: a name of :data:`~torchrl_edas.experiments.training.LEARNERS` or
    the loss class (``CRRLoss``, TorchRL's ``BCLoss``, ``IQLLoss``, ``TD3BCLoss``,
    ``CQLLoss``), kept as its name."""
    augment: Augment | None = None
    """The augmentation, passed whole: a replay-buffer transform, or a factory of one
    called with ``generator=`` (the buffer's, so that sampling, relabelling and translation
    draw from one seeded stream), e.g. ``partial(EquivariantAugment, bounds,
    goal_keys=...)``; None: no augmentation."""
    relabel_ratio: float | None = None
    """Hindsight relabelling share; None: the run's (``TrainConfig.relabel_ratio``)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "learner", learner_name(self.learner))
        if self.augment is not None and not (
            isinstance(self.augment, Transform)
            or (callable(self.augment) and not isinstance(self.augment, torch.nn.Module))
        ):
            raise TypeError(
                "augment must be a Transform or a factory of one (called with generator=), "
                f"got {type(self.augment).__name__}"
            )

    def training(self, base: TrainConfig) -> TrainConfig:
        """``base`` with this variant's learner and relabelling."""
        ratio = base.relabel_ratio if self.relabel_ratio is None else self.relabel_ratio
        return dataclasses.replace(base, learner=self.learner, relabel_ratio=ratio)


@dataclasses.dataclass(frozen=True)
class Trained:
    """What step 3 leaves for one variant: the policy, its checkpoint and its evaluation."""

    policy: TensorDictModuleBase
    """The trained policy (deterministic at evaluation: its mode)."""
    checkpoint: dict
    """The training run's checkpoint (:func:`~torchrl_edas.experiments.training.load_policy`
    reads it; ``torch.save`` it to keep it)."""
    evaluation: dict[str, dict]
    """``{split: {"success", "normalized_return", ...}}``
    (:func:`~torchrl_edas.experiments.evaluation.evaluate_splits`)."""


def train_variants(
    stages: Stages,
    data: TensorDictBase | ReplayBuffer,
    variants: Mapping[str, Variant],
    evaluators: Mapping[str, Callable],
    *,
    training: TrainConfig,
    in_keys: Sequence[NestedKey],
    goal_keys: Mapping[NestedKey, Any] | None = None,
    reward_fn: Callable | None = None,
    achieved_key: NestedKey = "position",
    goal_key: NestedKey = "goal",
    seed: int = 0,
    train_seed: int | None = None,
    logger: Logger | None = None,
    distance_bins: Sequence[float] = (),
    workers: int = 1,
    progress: bool = True,
) -> dict[str, Trained]:
    """Step 3: one policy per variant (stage ``train_<name>``), then its evaluation
    (stage ``eval_<name>``).

    Every variant starts from the same networks and batch draws (one seed key), so its
    :class:`Variant` is the only difference. With ``workers > 1`` that many variants train
    at once, each in a process forked from this one (where there is no ``fork``, one after
    another, with a warning): the results are the same as one after another (each stage
    seeds itself), the metrics reach ``logger`` when a variant finishes, and a progress bar
    counts variants instead of steps.

    Args:
        stages: where the policies and their evaluations are cached.
        data: the offline transitions.
        variants: ``{name: Variant}``.
        evaluators: ``{split: Evaluator}``.

    Keyword Args:
        training: the shared training settings; each variant sets its learner and
            relabelling (:meth:`Variant.training`).
        in_keys, goal_keys: what the networks read, and the state each goal is standardized
            like (:func:`~torchrl_edas.experiments.training.make_loss`).
        reward_fn, achieved_key, goal_key: hindsight relabelling's.
        seed: seeds the buffers' sampling, relabelling and translations.
        train_seed: when given, seeds the networks, sampling, relabelling and translations in
            place of ``seed`` (stage seed key ``train/<train_seed>``, batches from the
            run's seed of ``batches/<train_seed>``); the stages before training are
            untouched.
        logger: a TorchRL logger (training metrics under ``<name>/``, evaluation under
            ``eval/<name>/``).
        distance_bins: passed to :func:`~torchrl_edas.experiments.evaluation.evaluate_splits`.
        workers: variants trained at once (``1``: here, one after another).
        progress: tqdm bars.

    Returns:
        ``{name: Trained}``, in the order of ``variants``.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    if workers > 1 and not fork_available():
        warnings.warn(
            f"workers={workers} needs the 'fork' start method, which this platform lacks: "
            "training the variants one after another",
            stacklevel=2,
        )
        workers = 1
    seed_key = "train"
    if train_seed is not None:
        if isinstance(train_seed, bool) or not isinstance(train_seed, int):
            raise ValueError(f"train_seed must be an int or None, got {train_seed!r}")
        seed_key = f"train/{train_seed}"
        seed = stages.seed_of(f"batches/{train_seed}")

    def checkpoint(name: str, log: Logger | None, bars: bool) -> dict:
        variant = variants[name]

        def train() -> dict:
            return train_policy(
                data,
                variant.training(training),
                in_keys=in_keys,
                augment=variant.augment,
                goal_keys=goal_keys,
                reward_fn=reward_fn,
                achieved_key=achieved_key,
                goal_key=goal_key,
                generator=make_generator(seed=seed),
                logger=log,
                prefix=name,
                progress=bars,
            ).checkpoint

        return stages.run(f"train_{name}", train, kind="checkpoint", seed_key=seed_key)

    def evaluation(name: str, policy: TensorDictModuleBase) -> dict:
        return stages.run(
            f"eval_{name}", lambda: evaluate_splits(policy, evaluators, distance_bins=distance_bins)
        )

    if workers == 1 or len(variants) == 1:
        out = {}
        for name in variants:
            state = checkpoint(name, logger, progress)
            policy = load_policy(state)
            out[name] = Trained(policy, state, evaluation(name, policy))
    else:
        threads = torch.get_num_threads()

        def job(name: str) -> Callable[[], tuple]:
            def in_worker() -> tuple:
                torch.set_num_threads(threads)
                stages.timings, stages.resumed = {}, []  # this process's copy: this variant's
                recorder = None if logger is None else Scalars()
                metrics = evaluation(name, load_policy(checkpoint(name, recorder, False)))
                calls = [] if recorder is None else recorder.calls
                return metrics, stages.timings, stages.resumed, calls

            return in_worker

        done = forked({name: job(name) for name in variants}, workers, progress)
        out = {}
        for name in variants:  # in the variants' order, as one after another would record
            metrics, timings, resumed, calls = done[name]
            stages.timings.update(timings)
            stages.resumed.extend(resumed)
            for call in calls:
                logger.log_scalar(*call)
            state = load_stage(stages.output_dir, f"train_{name}", kind="checkpoint")
            out[name] = Trained(load_policy(state), state, metrics)
    if logger is not None:
        for name, trained in out.items():
            for split, values in trained.evaluation.items():
                for metric in ("success", "normalized_return"):
                    logger.log_scalar(
                        f"eval/{name}/{split}_{metric}", values[metric], step=training.steps
                    )
    return out
