"""The stages of an EDAS experiment as the examples run them, each cached by :class:`Stages`.

Steps 1 and 2 (:func:`learn_bounds`: dynamics model, then bounds, plus the entropy-only
ablation of Fig. 3a) and step 3 with evaluation (:func:`train_variants`: one offline policy
per variant, on the same data and seed, evaluated on train and test goals).
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.dynamics import DynamicsModel
from torchrl_edas.experiment import Stages
from torchrl_edas.learner import BoundLearner
from torchrl_edas.results import history_from_json, history_to_json
from torchrl_edas.tasks import Evaluator, GoalTask
from torchrl_edas.training import evaluate_splits, train_crr

__all__ = ["learn_bounds", "split_evaluators", "train_variants"]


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
        >>> from torchrl_edas.tasks import point_mass_dataset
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


def train_variants(
    stages: Stages,
    data: TensorDictBase,
    settings: Mapping[str, Mapping[str, Any]],
    evaluators: Mapping[str, Callable],
    *,
    seed: int = 0,
    logger: Logger | None = None,
    distance_bins: Sequence[float] = (),
    workers: int = 1,
    **crr: Any,
) -> dict[str, dict[str, dict[str, float]]]:
    """EDAS step 3: one CRR policy per variant (stage ``train_<name>``), then its evaluation.

    Every variant starts from the same networks and batch draws (one ``seed_key``), so its
    ``settings`` are the only differences. With ``workers > 1`` that many variants train at
    once, each in a process forked from this one (with its torch thread count; where there
    is no ``fork``, one after another, with a warning): the results are the same as one
    after another (each stage seeds itself), the metrics reach ``logger`` when a variant
    finishes, and a progress bar counts variants instead of steps.

    Args:
        stages: where the policies and their metrics are cached.
        data: the offline transitions.
        settings: ``{name: {argument: value}}``, what sets a variant apart, passed to
            :func:`~torchrl_edas.training.train_crr` over the shared ``crr`` arguments:
            ``bounds`` (``None``: no augmentation), ``beta`` (``inf``: behaviour cloning),
            ``relabel_ratio``, ...
        evaluators: ``{split: Evaluator}``.

    Keyword Args:
        seed: seeds the buffers' sampling, relabelling and translations.
        distance_bins: passed to :func:`~torchrl_edas.training.evaluate_splits`.
        logger: a TorchRL logger (training metrics under ``<name>/``, evaluation under
            ``eval/<name>/``).
        workers: variants trained at once (``1``: here, one after another).
        crr: the rest of :func:`~torchrl_edas.training.train_crr`'s arguments (``in_keys``,
            ``steps``, ``goal_keys``, ``reward_fn``, ...).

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
    if workers == 1 or len(settings) == 1:
        variants = {
            name: _train_and_evaluate(
                stages, data, name, own, evaluators, seed, distance_bins, crr, logger
            )
            for name, own in settings.items()
        }
    else:
        variants = _in_processes(
            stages, data, settings, evaluators, seed, distance_bins, crr, logger, workers
        )
    if logger is not None:
        step = crr["steps"]
        for name, metrics in variants.items():
            for split, values in metrics.items():
                for metric in ("success", "normalized_return"):
                    logger.log_scalar(f"eval/{name}/{split}_{metric}", values[metric], step=step)
    return variants


def _train_and_evaluate(stages, data, name, own, evaluators, seed, distance_bins, crr, logger):
    """Stages ``train_<name>`` and ``eval_<name>``; returns the evaluation's metrics."""

    def train():
        generator = torch.Generator().manual_seed(seed)
        kwargs = {**crr, **own}
        return train_crr(data, generator=generator, logger=logger, prefix=name, **kwargs)

    policy = stages.run(f"train_{name}", train, kind="torch", seed_key="train")
    return stages.run(
        f"eval_{name}", lambda: evaluate_splits(policy, evaluators, distance_bins=distance_bins)
    )


class _Scalars:
    """Records ``log_scalar`` calls in a worker, for the parent's logger to replay."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, float, int | None]] = []

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        self.calls.append((name, value, step))


# A worker's copy of what every variant shares, inherited through fork. Sent through the
# pool instead, it would be pickled (an evaluator's 100 MuJoCo states take 1.2 GB), or put
# by torch's reducers in memory all workers share (two evaluations stepping one env).
_SHARED: dict[str, Any] = {}


def _adopt(shared: dict[str, Any]) -> None:
    _SHARED.update(shared)
    torch.set_num_threads(shared["num_threads"])


def _worker(name: str):
    """Variant ``name`` in a worker: its metrics, and what this worker's ``stages`` recorded."""
    ctx = _SHARED
    stages = ctx["stages"]
    stages.timings, stages.resumed = {}, []  # this process's copy: only this variant's
    logger = _Scalars() if ctx["record"] else None
    args = (ctx["evaluators"], ctx["seed"], ctx["distance_bins"], ctx["crr"], logger)
    metrics = _train_and_evaluate(stages, ctx["data"], name, ctx["settings"][name], *args)
    return metrics, stages.timings, stages.resumed, [] if logger is None else logger.calls


def _in_processes(stages, data, settings, evaluators, seed, distance_bins, crr, logger, workers):
    shared = {
        "stages": stages, "data": data, "settings": settings, "evaluators": evaluators,
        "seed": seed, "distance_bins": distance_bins, "record": logger is not None,
        "crr": {**crr, "progress": False},  # one bar counting variants, not several at once
        "num_threads": torch.get_num_threads(),
    }  # fmt: skip
    done = {}
    with concurrent.futures.ProcessPoolExecutor(
        min(workers, len(settings)),
        mp_context=multiprocessing.get_context("fork"),
        initializer=_adopt,
        initargs=(shared,),
    ) as pool:
        futures = {pool.submit(_worker, name): name for name in settings}
        bar = tqdm(total=len(futures), desc="variants", disable=crr.get("progress") is False)
        for future in concurrent.futures.as_completed(futures):
            done[futures[future]] = future.result()
            bar.set_postfix_str(f"{futures[future]} done")
            bar.update()
        bar.close()
    variants = {}
    for name in settings:  # in the settings' order, as one after another would record them
        variants[name], timings, resumed, scalars = done[name]
        stages.timings.update(timings)
        stages.resumed.extend(resumed)
        for call in scalars:
            logger.log_scalar(*call)
    return variants


def split_evaluators(
    task: GoalTask,
    *,
    episodes: int,
    steps: int,
    seed: int = 0,
    test_starts: str = "uniform",
) -> dict[str, Evaluator]:
    """``{"train": Evaluator, "test": Evaluator}``: ``episodes`` seeded goals of each split.

    Train episodes start from ``task.sample_starts``. With ``test_starts="uniform"`` so do
    the test episodes, wherever their goals are; on Point Mass that makes them longer (the
    train goal is the centre of the arena, test goals are off-centre, so uniform starts are
    farther from them) and test returns then mix generalization with difficulty. With
    ``"matched"`` test episode ``i`` starts at ``test_goal_i + (train_start_i -
    train_goal_i)``, the train episode's displacement translated to the new goal, so both
    splits ask for the same journeys. Where that start leaves ``[-task.start_range,
    task.start_range]`` along an axis, the displacement is reflected along that axis: the
    start moves to the other side of the goal, at the same distance. (Redrawing the
    displacement from further train-like starts instead keeps only those that fit, short
    ones and ones pointing at the centre: on Point Mass about 45 of 100 need it, and the
    mean start-goal distance fell from 0.21 to 0.18, an easier test split.) The
    uniform-start test episodes are then kept as a third split, ``"test_uniform"``, so
    those numbers are still reported.

    Keyword Args:
        episodes: episodes (goals) per split.
        steps: episode length.
        seed: seeds goals and starts.
        test_starts: ``"uniform"`` or ``"matched"`` (needs ``task.start_range``: positions
            that start uniformly in a box, like :class:`~torchrl_edas.tasks.PointMassTask`).

    Examples:
        >>> from torchrl_edas.tasks import PointMassTask
        >>> task = PointMassTask()
        >>> evaluators = split_evaluators(task, episodes=3, steps=200)
        >>> [len(e.reference_return) for e in evaluators.values()]
        [3, 3]
        >>> matched = split_evaluators(task, episodes=3, steps=200, test_starts="matched")
        >>> list(matched)
        ['train', 'test', 'test_uniform']
        >>> train, test = (matched[s].initial for s in ("train", "test"))
        >>> distance = [(e["position"] - e["goal"]).norm(dim=-1) for e in (train, test)]
        >>> torch.allclose(*distance)
        True
    """
    if test_starts not in ("uniform", "matched"):
        raise ValueError(f"test_starts must be 'uniform' or 'matched', got {test_starts!r}")
    if test_starts == "matched" and not hasattr(task, "start_range"):
        raise ValueError(f"test_starts='matched' needs task.start_range; {task} has none")
    goals = {
        split: task.sample_goals(
            episodes, split=split, generator=torch.Generator().manual_seed(seed + i)
        )
        for i, split in enumerate(("train", "test"))
    }
    starts = task.sample_starts(episodes, generator=torch.Generator().manual_seed(seed + 10))
    out = {"train": Evaluator(task, goals["train"], starts=starts, steps=steps, seed=seed + 10)}
    uniform = Evaluator(task, goals["test"], steps=steps, seed=seed + 11)
    if test_starts == "uniform":
        return {**out, "test": uniform}
    displacement = starts[0] - goals["train"]
    position = goals["test"] + displacement
    outside = position.abs() > task.start_range
    position = torch.where(outside, goals["test"] - displacement, position)
    if (still := (position.abs() > task.start_range).any(-1)).any():
        raise ValueError(
            f"{int(still.sum())} matched test starts leave [-{task.start_range}, "
            f"{task.start_range}] on both sides of their goal (e.g. goal "
            f"{goals['test'][still][0].tolist()}, train displacement "
            f"{displacement[still][0].tolist()})"
        )
    test = Evaluator(task, goals["test"], starts=(position, starts[1]), steps=steps, seed=seed + 11)
    return {**out, "test": test, "test_uniform": uniform}
