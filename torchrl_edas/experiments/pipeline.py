"""The stages of an EDAS experiment as the examples run them, each cached by :class:`Stages`.

Steps 1 and 2 (:func:`learn_bounds`: dynamics model, then bounds, plus the entropy-only
ablation of Fig. 3a) and step 3 with evaluation (:func:`train_variants`: one offline policy
per :class:`Variant`, on the same data and seed, evaluated on train and test goals).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import multiprocessing.connection
import traceback
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.certify import certify_bounds
from torchrl_edas.dynamics import DynamicsModel
from torchrl_edas.experiments.evaluation import evaluate_splits
from torchrl_edas.experiments.results import history_from_json, history_to_json
from torchrl_edas.experiments.stages import Stages
from torchrl_edas.experiments.training import TrainConfig, load_policy, train_policy
from torchrl_edas.learner import BoundLearner
from torchrl_edas.utils import make_generator
from torchrl_edas.validity import ValidityCheck

__all__ = [
    "Variant",
    "calibrated_check",
    "certify_learned",
    "learn_bounds",
    "support_box",
    "train_variants",
]


def learn_bounds(
    stages: Stages,
    data: TensorDictBase,
    *,
    state_keys: Sequence[NestedKey],
    dynamics_steps: int,
    bound_steps: int,
    objective: str = "equivariance",
    lambda_e: float | None = None,
    scale_key: str | None = None,
    tolerance: str = "shared",
    ablation: str | None = "entropy",
    prefix: str = "",
    seed: int = 0,
    logger: Logger | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """EDAS steps 1 and 2 as the stages ``dynamics`` and ``bounds`` (and an ablation).

    Args:
        stages: where the results are cached.
        data: the offline transitions.

    Keyword Args:
        state_keys: the state entries (model inputs and translated keys).
        dynamics_steps, bound_steps: the fits' budgets.
        objective, lambda_e: the :class:`BoundLearner` objective and its weight
            (``None``: :class:`BoundLearner`'s default).
        scale_key: passed to both :class:`DynamicsModel` and :class:`BoundLearner`: the
            model also predicts its noise (the standard deviation of ``s'``, written at
            ``(scale_key, k)``) and the bound objective compares errors in those units, so a
            translation into a noisier region counts even when the noise has zero mean;
            ``None``: a model of the mean, squared errors.
        tolerance: :class:`BoundLearner`'s ``tolerance`` for the main fit (``"per_dim"``
            needs ``objective="relative"``); the ablation keeps one shared tolerance.
        ablation: also fit bounds with this other objective, as a comparison (stage
            ``bounds_<ablation>``): ``"entropy"`` is the paper's Fig. 3a ablation; ``None``
            skips it.
        prefix: put before every stage name, so a second fit on the same data (another
            model, say) has stages of its own.
        seed: seeds both fits. logger: a TorchRL logger. progress: tqdm bars.

    Returns:
        ``{"model", "bounds" (TranslationBounds), "history"}`` and, with an ``ablation``,
        ``"ablation_bounds"`` and ``"ablation_history"`` (histories as
        :attr:`BoundLearner.history`).

    Examples:
        >>> import tempfile
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> stages = Stages(tempfile.mkdtemp(), {})
        >>> out = learn_bounds(stages, point_mass_dataset(2, steps=30),
        ...                    state_keys=["position", "velocity"], dynamics_steps=5,
        ...                    bound_steps=3, progress=False)
        >>> sorted(stages.timings), out["bounds"].keys
        (['bounds', 'bounds_entropy', 'dynamics'], ['position', 'velocity'])
    """

    def fit_dynamics() -> DynamicsModel:
        model = DynamicsModel(state_keys=list(state_keys), scale_key=scale_key)
        model.fit(data, steps=dynamics_steps, seed=seed, logger=logger, progress=progress)
        return model

    model = stages.run(f"{prefix}dynamics", fit_dynamics, kind="torch")

    def fit_bounds(objective: str, logger: Logger | None, tolerance: str = "shared") -> dict:
        weight = {} if lambda_e is None else {"lambda_e": lambda_e}
        learner = BoundLearner(
            state_keys=list(state_keys),
            objective=objective,
            scale_key=scale_key,
            tolerance=tolerance,
            **weight,
        )
        bounds = learner.fit(
            data, model, steps=bound_steps, seed=seed, logger=logger, progress=progress
        )
        return {"bounds": bounds.to_dict(), "history": history_to_json(learner.history)}

    learned = stages.run(f"{prefix}bounds", lambda: fit_bounds(objective, logger, tolerance))
    out = {
        "model": model,
        "bounds": TranslationBounds(**learned["bounds"]),
        "history": history_from_json(learned["history"]),
    }
    if ablation is not None:
        other = stages.run(f"{prefix}bounds_{ablation}", lambda: fit_bounds(ablation, None))
        out["ablation_bounds"] = TranslationBounds(**other["bounds"])
        out["ablation_history"] = history_from_json(other["history"])
    return out


def certify_learned(
    stages: Stages,
    held_out: TensorDictBase,
    bounds: TranslationBounds,
    model: DynamicsModel,
    data: TensorDictBase,
    *,
    ensemble: int = 4,
    dynamics_steps: int,
    periods: Mapping[NestedKey, Sequence[float | None]] | None = None,
    support_dims: Sequence[int] | None = None,
    support_width: float = 0.25,
    support_goals: Mapping[NestedKey, Sequence[int]] | None = None,
    seed: int = 0,
    prefix: str = "",
    progress: bool = True,
) -> dict[str, Any]:
    """An ensemble of dynamics models (stage ``ensemble``), calibrated on ``held_out``, and the
    learned bounds certified with it (stage ``certified``).

    The ensemble is ``model`` (step 1's) and ``ensemble - 1`` more fitted on ``data`` like it
    (``dynamics_steps``, seeds drawn from ``seed``); :class:`~torchrl_edas.ValidityCheck` is
    calibrated and :func:`~torchrl_edas.certify_bounds` run on ``held_out``, transitions the
    models never saw; with ``support_dims`` the check also keeps translated states inside
    the region ``data`` occupies over those state features (``ValidityCheck``'s
    ``support_dims``, ``support_width`` and ``support_goals``). The check is rebuilt around
    the stage's models each time (calibrating takes a second), so its settings can change
    without refitting them.

    Returns:
        ``{"check": ValidityCheck, "certificate": dict (Certificate.to_dict()),
        "bounds": TranslationBounds (the certified ones)}``.

    Examples:
        >>> import tempfile
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> stages = Stages(tempfile.mkdtemp(), {})
        >>> data = point_mass_dataset(2, steps=30)
        >>> fit = learn_bounds(stages, data, state_keys=["position", "velocity"],
        ...                    dynamics_steps=5, bound_steps=3, ablation=None, progress=False)
        >>> out = certify_learned(stages, point_mass_dataset(1, steps=30, seed=1), fit["bounds"],
        ...                       fit["model"], data, ensemble=2, dynamics_steps=5,
        ...                       progress=False)
        >>> len(out["check"].models), out["bounds"].keys
        (2, ['position', 'velocity'])
    """
    if not (isinstance(ensemble, int) and ensemble >= 1):
        raise ValueError(f"ensemble must be a positive integer, got {ensemble!r}")
    state_keys = bounds.keys

    def fit_ensemble() -> ValidityCheck:
        models = [model]
        if ensemble > 1:
            more = ValidityCheck.fit(
                data,
                state_keys=state_keys,
                size=ensemble - 1,
                seed=seed,
                steps=dynamics_steps,
                progress=progress,
            )
            models += list(more.models)
        return ValidityCheck(models, state_keys=state_keys)

    models = list(stages.run(f"{prefix}ensemble", fit_ensemble, kind="torch").models)
    check = calibrated_check(
        models,
        held_out,
        data,
        state_keys=state_keys,
        periods=periods,
        support_dims=support_dims,
        support_width=support_width,
        support_goals=support_goals,
    )

    def certify() -> dict:
        return certify_bounds(bounds, held_out, check, seed=seed).to_dict()

    certificate = stages.run(f"{prefix}certified", certify)
    return {
        "check": check,
        "certificate": certificate,
        "bounds": TranslationBounds(**certificate["bounds"]),
    }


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
    """The :class:`~torchrl_edas.ValidityCheck` of an ensemble, calibrated on ``held_out``,
    its support (with ``support_dims``) the states of ``data``: what :func:`certify_learned`
    returns, rebuilt from the ensemble's models alone (a sweep's cells read them from the
    shared stages).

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
    """What sets one trained policy apart from the others of a run.

    Examples:
        >>> Variant(learner="bc", relabel_ratio=0.0).bounds is None
        True
    """

    bounds: TranslationBounds | None = None
    """Translate every sample by offsets from these bounds; None: no augmentation."""
    validity: ValidityCheck | None = None
    """Keep only the translations this check accepts (EquivariantAugment's validity)."""
    redraws: int = 1
    """Fresh offsets a rejected translation gets before it stays untranslated."""
    augment_p: float = 1.0
    """The share of samples translated (EquivariantAugment's ``p``)."""
    learner: str = "crr"
    """The learner (:data:`~torchrl_edas.experiments.training.LEARNERS`)."""
    relabel_ratio: float | None = None
    """Hindsight relabelling share; None: the run's."""

    def training(self, base: TrainConfig) -> TrainConfig:
        """``base`` with this variant's learner and relabelling."""
        ratio = base.relabel_ratio if self.relabel_ratio is None else self.relabel_ratio
        return dataclasses.replace(base, learner=self.learner, relabel_ratio=ratio)


def train_variants(
    stages: Stages,
    data: TensorDictBase,
    variants: Mapping[str, Variant],
    evaluators: Mapping[str, Callable],
    *,
    training: TrainConfig,
    in_keys: Sequence[NestedKey],
    goal_keys: Mapping[NestedKey, NestedKey] | None = None,
    reward_fn: Callable | None = None,
    achieved_key: NestedKey = "position",
    goal_key: NestedKey = "goal",
    seed: int = 0,
    train_seed: int | None = None,
    logger: Logger | None = None,
    distance_bins: Sequence[float] = (),
    workers: int = 1,
    progress: bool = True,
) -> dict[str, dict[str, dict[str, float]]]:
    """EDAS step 3: one policy per variant (stage ``train_<name>``), then its evaluation.

    Every variant starts from the same networks and batch draws (one ``seed_key``), so its
    :class:`Variant` is the only difference. With ``workers > 1`` that many variants train
    at once, each in a process forked from this one (with its torch thread count; where
    there is no ``fork``, one after another, with a warning): the results are the same as
    one after another (each stage seeds itself), the metrics reach ``logger`` when a
    variant finishes, and a progress bar counts variants instead of steps.

    Args:
        stages: where the policies and their metrics are cached.
        data: the offline transitions.
        variants: ``{name: Variant}``.
        evaluators: ``{split: Evaluator}``.

    Keyword Args:
        training: the shared training settings; each variant sets its learner and
            relabelling (:meth:`Variant.training`).
        in_keys, goal_keys, reward_fn, achieved_key, goal_key: passed to
            :func:`~torchrl_edas.experiments.training.train_policy`.
        seed: seeds the buffers' sampling, relabelling and translations.
        train_seed: when given, seeds the networks, sampling, relabelling and translations in
            place of ``seed`` and the run's seed (both drawn from a hash of it, neither equal
            to what ``None`` gives); the stages before training are untouched.
        logger: a TorchRL logger (training metrics under ``<name>/``, evaluation under
            ``eval/<name>/``).
        distance_bins: passed to :func:`~torchrl_edas.experiments.evaluation.evaluate_splits`.
        workers: variants trained at once (``1``: here, one after another).
        progress: tqdm bars.

    Returns:
        ``{name: {split: {"success", "normalized_return"}}}``.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    if workers > 1 and "fork" not in multiprocessing.get_all_start_methods():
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

    def run(name: str, log: Logger | None, bars: bool) -> dict:
        variant = variants[name]

        def train():
            run = train_policy(
                data,
                variant.training(training),
                in_keys=in_keys,
                bounds=variant.bounds,
                validity=variant.validity,
                redraws=variant.redraws,
                augment_p=variant.augment_p,
                goal_keys=goal_keys,
                reward_fn=reward_fn,
                achieved_key=achieved_key,
                goal_key=goal_key,
                generator=make_generator(seed=seed),
                logger=log,
                prefix=name,
                progress=bars,
            )
            return run.checkpoint

        checkpoint = stages.run(f"train_{name}", train, kind="checkpoint", seed_key=seed_key)
        policy = load_policy(checkpoint)
        return stages.run(
            f"eval_{name}", lambda: evaluate_splits(policy, evaluators, distance_bins=distance_bins)
        )

    if workers == 1 or len(variants) == 1:
        out = {name: run(name, logger, progress) for name in variants}
    else:
        threads = torch.get_num_threads()

        def job(name: str) -> Callable[[], tuple]:
            def in_worker() -> tuple:
                torch.set_num_threads(threads)
                stages.timings, stages.resumed = {}, []  # this process's copy: this variant's
                recorder = None if logger is None else _Scalars()
                metrics = run(name, recorder, False)  # one bar counting variants
                calls = [] if recorder is None else recorder.calls
                return metrics, stages.timings, stages.resumed, calls

            return in_worker

        done = _forked({name: job(name) for name in variants}, workers, progress)
        out = {}
        for name in variants:  # in the variants' order, as one after another would record
            out[name], timings, resumed, calls = done[name]
            stages.timings.update(timings)
            stages.resumed.extend(resumed)
            for call in calls:
                logger.log_scalar(*call)
    if logger is not None:
        for name, metrics in out.items():
            for split, values in metrics.items():
                for metric in ("success", "normalized_return"):
                    logger.log_scalar(
                        f"eval/{name}/{split}_{metric}", values[metric], step=training.steps
                    )
    return out


class _Scalars:
    """Records ``log_scalar`` calls in a worker, for the parent's logger to replay."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, float, int | None]] = []

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        self.calls.append((name, value, step))


def _forked(jobs: Mapping[str, Callable[[], Any]], workers: int, progress: bool) -> dict:
    """``{name: job()}``, each job in a process forked from this one, ``workers`` at once.

    A forked child inherits the jobs (closures over the data and the evaluators, whose
    MuJoCo states are costly to pickle: docs/design-notes.md, "Variants train in parallel");
    only the results travel back, pickled.
    """
    ctx = multiprocessing.get_context("fork")
    pending, running, results = list(jobs), {}, {}
    bar = tqdm(total=len(jobs), desc="variants", disable=not progress)
    try:
        while pending or running:
            while pending and len(running) < workers:
                name = pending.pop(0)
                receive, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_child, args=(jobs[name], send), daemon=True)
                proc.start()
                send.close()
                running[receive] = (name, proc)
            for conn in multiprocessing.connection.wait(list(running)):
                name, proc = running.pop(conn)
                try:
                    ok, value = conn.recv()
                except EOFError:
                    ok, value = False, "the worker died without a result"
                proc.join()
                if not ok:
                    raise RuntimeError(f"variant {name!r} failed in its worker process:\n{value}")
                results[name] = value
                bar.set_postfix_str(f"{name} done")
                bar.update()
    finally:
        for _, proc in running.values():
            proc.kill()
        bar.close()
    return results


def _child(job: Callable[[], Any], conn) -> None:
    try:
        conn.send((True, job()))
    except BaseException:
        conn.send((False, traceback.format_exc()))
    finally:
        conn.close()
