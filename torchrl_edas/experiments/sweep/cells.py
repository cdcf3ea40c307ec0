"""The work of one sweep: a task and seed's shared stages (:func:`run_shared`) and one
cell's training and evaluation (:func:`run_cell`), each in the process that calls it."""

from __future__ import annotations

import dataclasses
import json
import os
import time

import torch
from torchrl.record.loggers import get_logger

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.experiments.evaluation import split_evaluators
from torchrl_edas.experiments.files import write_json
from torchrl_edas.experiments.pipeline import (
    Variant,
    calibrated_check,
    certify_learned,
    learn_bounds,
    support_box,
    train_variants,
)
from torchrl_edas.experiments.stages import (
    Stages,
    field_defaults,
    load_stage,
    seed_everything,
)
from torchrl_edas.experiments.sweep.config import (
    Cell,
    SweepConfig,
    _cell_config,
    _settings,
    _shared_folder,
)
from torchrl_edas.experiments.sweep.recipes import _IMITATION, RESULT, SWEEP_TASKS
from torchrl_edas.experiments.training import TrainConfig

__all__ = ["run_cell", "run_shared"]


def run_shared(cfg: SweepConfig, task: str, seed: int) -> float:
    """The stages a task and seed share (dataset, dynamics, bounds, and their certificate
    where the task certifies), computed or loaded; returns the seconds spent computing them
    (0 when every one was loaded).

    They live in ``Cell.shared``'s folder; the bounds EDAS cells translate by are its stage
    ``edas_bounds``.
    """
    torch.set_num_threads(cfg.num_threads)
    seed_everything(seed)
    spec = SWEEP_TASKS[task]
    folder = _shared_folder(cfg.output_dir, task, seed)
    stages = Stages(
        folder,
        {"task": task, **_settings(cfg, cfg.SHARED)},
        seed=seed,
        defaults=field_defaults(cfg),
    )
    data = stages.run(
        "dataset", lambda: spec.dataset(cfg.num_trajectories, seed=seed), kind="tensordict"
    )
    fit = learn_bounds(
        stages,
        data,
        state_keys=list(spec.state_keys),
        dynamics_steps=cfg.dynamics_steps,
        bound_steps=cfg.bound_steps,
        objective=spec.objective,
        scale_key=spec.scale_key,
        tolerance=spec.tolerance,
        ablation=None,
        seed=seed,
        progress=False,
    )
    learned = bounds = fit["bounds"]
    stages.run("learned_bounds", bounds.to_dict)
    if spec.certify:
        bounds = certify_learned(
            stages,
            spec.dataset(cfg.held_out, seed=1000 + seed),
            bounds,
            fit["model"],
            data,
            ensemble=cfg.ensemble,
            dynamics_steps=cfg.dynamics_steps,
            periods=spec.periods,
            support_dims=spec.support_dims,
            support_width=spec.support_width,
            seed=seed,
            progress=False,
        )["bounds"]
    stages.run("edas_bounds", bounds.to_dict)
    if spec.support_dims is not None:
        stages.run("valid_bounds", support_box(learned, bounds, spec.support_dims).to_dict)
    return sum(t for name, t in stages.timings.items() if name not in stages.resumed)


def run_cell(cfg: SweepConfig, cell: Cell) -> dict:
    """Trains and evaluates one cell (its shared stages must have finished: :func:`run_shared`)
    and writes its ``result.json``; a cell that has one is returned as it is.

    Returns:
        ``{"cell", "returns": {split: {"success", "normalized_return"}}, "seconds",
        "timings", "pid", "config"}``.
    """
    folder = cell.folder(cfg.output_dir)
    if (folder / RESULT).exists():
        return json.loads((folder / RESULT).read_text())
    start = time.perf_counter()
    torch.set_num_threads(cfg.num_threads)
    seed_everything(cell.seed)
    spec = SWEEP_TASKS[cell.task]
    shared = cell.shared(cfg.output_dir)
    data = load_stage(shared, "dataset", kind="tensordict")
    stage = {"edas": "edas_bounds", "edas_learned": "learned_bounds", "edas_valid": "valid_bounds"}
    bounds = spec.oracle if cell.variant == "oracle" else None
    if cell.variant in stage:
        bounds = TranslationBounds(**load_stage(shared, stage[cell.variant]))
    check = None
    if cell.variant == "edas_valid":
        # The shared ensemble, calibrated as the shared stages calibrated it to certify.
        check = calibrated_check(
            load_stage(shared, "ensemble", kind="torch").models,
            spec.dataset(cfg.held_out, seed=1000 + cell.seed),
            data,
            state_keys=list(spec.state_keys),
            periods=spec.periods,
            support_dims=spec.support_dims,
            support_width=spec.support_width,
        )
    ratio = 0.0 if cell.learner in _IMITATION else cfg.relabel_ratio
    config = _cell_config(cfg, cell)
    stages = Stages(folder, config, seed=cell.seed, defaults=field_defaults(cfg))
    task = spec.task()
    if spec.evaluators is None:
        evaluators = split_evaluators(
            task,
            episodes=cfg.eval_episodes,
            steps=spec.eval_steps,
            seed=cell.seed,
            test_starts=spec.test_starts,
        )
    else:
        evaluators = spec.evaluators(
            task, episodes=cfg.eval_episodes, steps=spec.eval_steps, seed=cell.seed
        )
    logger = get_logger(
        cfg.logger, logger_name=str(folder / "logs"), experiment_name=cell.name.replace("/", "_")
    ) if cfg.logger else None  # fmt: skip
    returns = train_variants(
        stages,
        data,
        {
            cell.variant: Variant(
                bounds=bounds,
                learner=cell.learner,
                relabel_ratio=ratio,
                augment_p=cfg.augment_p,
                validity=check,
                redraws=spec.redraws if check is not None else 1,
            )
        },
        evaluators,
        training=TrainConfig(
            steps=cfg.steps,
            batch_size=cfg.batch_size,
            lr=cfg.lr,
            num_cells=tuple(cfg.num_cells),
            fast=cfg.fast,
        ),
        in_keys=list(spec.obs_keys),
        goal_keys=dict(spec.goal_keys),
        reward_fn=task.reward,
        achieved_key=spec.achieved_key,
        goal_key=spec.goal_key,
        seed=cell.seed,
        logger=logger,
        distance_bins=spec.distance_bins,
        progress=False,
    )[cell.variant]
    for evaluator in evaluators.values():
        if hasattr(evaluator, "close"):  # a maze's vector of envs
            evaluator.close()
    result = {
        "cell": dataclasses.asdict(cell),
        "returns": returns,
        "seconds": time.perf_counter() - start,
        "timings": stages.timings,
        "pid": os.getpid(),
        "config": config,
    }
    write_json(folder / RESULT, result)  # whole or not at all: the mark of a finished cell
    return result
