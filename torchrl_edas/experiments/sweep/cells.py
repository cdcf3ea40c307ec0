"""The work of one sweep: a task and seed's shared stages (:func:`run_shared`) and one
cell's training and evaluation (:func:`run_cell`), each in the process that calls it."""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from pathlib import Path

import torch
from torchrl.record.loggers import get_logger

from torchrl_edas.augment import EquivariantAugment
from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.certify import certify_bounds
from torchrl_edas.dynamics import DynamicsModel
from torchrl_edas.experiments.files import write_json
from torchrl_edas.experiments.pipeline import (
    Variant,
    certify,
    fit_bounds,
    fit_dynamics,
    fit_ensemble,
    support_box,
    train_variants,
)
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.experiments.stages import (
    MANIFEST,
    Stages,
    atomic_folder,
    load_stage,
    seed_everything,
    write_manifest,
)
from torchrl_edas.experiments.sweep.config import (
    _IMITATION,
    RESULT,
    Busy,
    Cell,
    SweepConfig,
    _cell_config,
    _defaults,
    _read_result,
    _settings,
    _shared_folder,
)
from torchrl_edas.learner import BoundLearner

__all__ = ["run_cell", "run_shared"]


def run_shared(cfg: SweepConfig, task: str, seed: int) -> float:
    """The stages a task and seed share (dataset, dynamics, bounds, and their certificate
    where the task certifies), computed or loaded; returns the seconds spent computing them
    (0 when every one was loaded).

    The same steps as an example's, from the task's recipe
    (:class:`~torchrl_edas.experiments.recipes.TaskRecipe`): ``fit_dynamics``,
    ``fit_bounds``, and where the task certifies ``fit_ensemble`` and ``certify``
    (:mod:`~torchrl_edas.experiments.pipeline`). They live in ``Cell.shared``'s folder; the
    bounds EDAS cells translate by are its stage ``edas_bounds``, the held-out trajectories
    that certify them (and calibrate the edas_valid cells' check) its stage ``held_out``.
    """
    torch.set_num_threads(cfg.num_threads)
    seed_everything(seed)
    recipe = RECIPES[task]
    keys = list(recipe.state_keys)
    folder = _shared_folder(cfg.output_dir, task, seed)
    stages = _stages(
        folder, {"task": task, **_settings(cfg, cfg.SHARED)}, seed=seed, defaults=_defaults(cfg)
    )
    data = stages.run(
        "dataset", lambda: recipe.dataset(cfg.num_trajectories, seed=seed), kind="tensordict"
    )
    fit = {"seed": seed, "progress": False}
    model = fit_dynamics(
        stages, DynamicsModel(state_keys=keys, scale_key=recipe.scale_key), data,
        steps=cfg.dynamics_steps, **fit,
    )  # fmt: skip
    learner = BoundLearner(
        state_keys=keys, objective=recipe.objective, scale_key=recipe.scale_key,
        tolerance=recipe.tolerance, lambda_e=cfg.lambda_e,
    )  # fmt: skip
    learned = bounds = fit_bounds(stages, learner, data, model, steps=cfg.bound_steps, **fit).bounds
    stages.run("learned_bounds", bounds.to_dict)
    if recipe.certify:
        # A stage, so that the edas_valid cells calibrate their check on these trajectories
        # without collecting them again (and a resumed sweep does not either).
        held_out = stages.run(
            "held_out", lambda: recipe.held_out(cfg.held_out, Seeds(seed)), kind="tensordict"
        )
        models = fit_ensemble(
            stages, model, data, size=cfg.ensemble or recipe.ensemble, steps=cfg.dynamics_steps,
            **fit,
        )  # fmt: skip
        check = recipe.validity_check(models, held_out, data)
        certificate = certify(stages, lambda: certify_bounds(learned, held_out, check, seed=seed))
        bounds = certificate.bounds
    stages.run("edas_bounds", bounds.to_dict)
    if recipe.support_dims is not None:
        stages.run("valid_bounds", support_box(learned, bounds, recipe.support_dims).to_dict)
    return sum(t for name, t in stages.timings.items() if name not in stages.resumed)


def run_cell(cfg: SweepConfig, cell: Cell) -> dict:
    """Trains and evaluates one cell (its shared stages must have finished: :func:`run_shared`)
    and writes its ``result.json`` with a ``manifest.json`` of it (:func:`_write_result`); a
    cell whose result is whole is returned as it is, a damaged one is computed again (its
    stages load: the same numbers).

    Raises:
        Busy: another run holds the cell's folder (or its shared stages' folder).

    Returns:
        ``{"cell", "returns": {split: {"success", "normalized_return"}}, "seconds",
        "timings", "pid", "config"}``.
    """
    folder = cell.folder(cfg.output_dir)
    if (done := _read_result(cell, cfg.output_dir)[0]) is not None:
        return done
    start = time.perf_counter()
    torch.set_num_threads(cfg.num_threads)
    seed_everything(cell.seed)
    recipe = RECIPES[cell.task]
    shared = cell.shared(cfg.output_dir)
    data = load_stage(shared, "dataset", kind="tensordict")
    stage = {"edas": "edas_bounds", "edas_learned": "learned_bounds", "edas_valid": "valid_bounds"}
    bounds = recipe.oracle if cell.variant == "oracle" else None
    if cell.variant in stage:
        bounds = TranslationBounds(**load_stage(shared, stage[cell.variant]))
    augment = None
    if bounds is not None:
        # edas_valid: the shared ensemble, calibrated on the shared held-out trajectories, as
        # the shared stages calibrated it.
        check = None
        if cell.variant == "edas_valid":
            models = load_stage(shared, "ensemble", kind="torch").models
            held_out = load_stage(shared, "held_out", kind="tensordict")
            check = recipe.validity_check(models, held_out, data)
        augment = functools.partial(
            EquivariantAugment, bounds, goal_keys=dict(recipe.goal_keys), p=cfg.augment_p,
            validity=check, redraws=recipe.redraws if check is not None else 1,
        )  # fmt: skip
    ratio = 0.0 if cell.learner in _IMITATION else cfg.train.relabel_ratio
    config = _cell_config(cfg, cell)
    stages = _stages(folder, config, seed=cell.seed, defaults=_defaults(cfg))
    # Under the lock: a run that held it may have finished the cell meanwhile.
    if (done := _read_result(cell, cfg.output_dir)[0]) is not None:
        return done
    for name in (MANIFEST, RESULT):  # a damaged result goes before anything is recomputed
        (folder / name).unlink(missing_ok=True)
    task = recipe.task()
    evaluators = recipe.evaluators(
        task, episodes=cfg.eval_episodes, steps=cfg.eval_steps, seed=cell.seed
    )
    logger = get_logger(
        cfg.logger, logger_name=str(folder / "logs"), experiment_name=cell.name.replace("/", "_")
    ) if cfg.logger else None  # fmt: skip
    returns = train_variants(
        stages,
        data,
        {cell.variant: Variant(cell.learner, augment=augment, relabel_ratio=ratio)},
        evaluators,
        training=cfg.train,  # each cell's learner and relabelling: its Variant's
        in_keys=list(recipe.obs_keys),
        goal_keys=dict(recipe.goal_keys),
        reward_fn=task.reward,
        achieved_key=recipe.achieved_key,
        goal_key=recipe.goal_key,
        seed=cell.seed,
        logger=logger,
        distance_bins=recipe.distance_bins,
        progress=False,
    )[cell.variant].evaluation
    for evaluator in evaluators.values():
        evaluator.close()  # every Evaluator has one (a maze's holds a vector of envs)
    result = {
        "cell": dataclasses.asdict(cell),
        "returns": returns,
        "seconds": time.perf_counter() - start,
        "timings": stages.timings,
        "pid": os.getpid(),
        "config": config,
    }
    _write_result(folder, result)
    return result


def _stages(folder: Path, config: dict, **kwargs) -> Stages:
    """:class:`Stages` of ``folder``; a folder another run holds (the RuntimeError of its
    lock, the only one Stages raises) is :class:`Busy`."""
    try:
        return Stages(folder, config, **kwargs)
    except RuntimeError as err:
        raise Busy(str(err)) from None


def _write_result(folder: Path, result: dict) -> None:
    """Writes ``folder/result.json`` and its ``manifest.json`` (the stages'
    :func:`write_manifest`), made together in a temporary folder (:func:`atomic_folder`),
    then moved in, the manifest last: each file is whole or absent, and a result that
    lost its manifest still parses (read as a result from before cells had one)."""
    staging = folder / ".result"
    with atomic_folder(staging) as tmp:
        write_json(tmp / RESULT, result)
        write_manifest(tmp)
    os.replace(staging / RESULT, folder / RESULT)
    os.replace(staging / MANIFEST, folder / MANIFEST)
    staging.rmdir()
