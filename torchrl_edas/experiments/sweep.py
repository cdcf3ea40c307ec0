"""Sweeps: every task x variant x learner x seed, one cached run per cell, on Ray.

A **cell** is one offline policy: a task's data, its bounds (or none: the variant), a learner,
a seed. Cells of the same task and seed share one dataset, dynamics model and bounds,
computed once by that pair's **shared** stages; each cell then trains, evaluates, and writes
``result.json`` in its own folder. A cell with a ``result.json`` is done and is never computed
again, so an interrupted sweep resumes where it stopped, and every stage seeds itself
(:class:`~torchrl_edas.experiments.stages.Stages`), so a cell computed twice (its worker
killed, say) gives the same numbers::

    <output_dir>/<task>/seed-<s>/shared/                  dataset, dynamics, bounds, ...
    <output_dir>/<task>/seed-<s>/<learner>-<variant>/     train, eval stages; result.json
    <output_dir>/sweep.json                               the grid, wall time, failures

:func:`run_sweep` runs the cells as Ray tasks (``engine="ray"``: a local Ray instance, or
the cluster at ``address``; a task whose worker dies is retried) or one after another in
this process (``engine="serial"``, no Ray needed). Ray is an optional extra
(``pip install "torchrl_edas[sweep]"``); the aggregates are
:mod:`torchrl_edas.experiments.aggregate`'s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torchrl.record.loggers import get_logger
from tqdm.auto import tqdm

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.experiments.config import ExperimentConfig, resolve_workers
from torchrl_edas.experiments.evaluation import split_evaluators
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
    config_differences,
    field_defaults,
    load_stage,
    seed_everything,
)
from torchrl_edas.experiments.tasks import (
    GoalTask,
    MazeTask,
    PointMassTask,
    ReacherTask,
    maze_dataset,
    maze_split_evaluators,
    noisy_point_mass_dataset,
    point_mass_dataset,
    reacher_dataset,
)
from torchrl_edas.experiments.training import LEARNERS, TrainConfig

__all__ = [
    "STATE_KEYS",
    "SWEEP_TASKS",
    "VARIANTS",
    "Cell",
    "SweepConfig",
    "SweepTask",
    "grid",
    "ray_init",
    "run_cell",
    "run_shared",
    "run_sweep",
]

STATE_KEYS = ["position", "velocity"]
GOAL_KEYS = {"goal": "position"}
OBS_KEYS = ["position", "velocity", "goal"]  # state and goal, as the examples' networks read
VARIANTS = ("none", "edas", "edas_learned", "edas_valid", "oracle")
# A maze's observation is [x, y, vx, vy]; its goals are positions.
_MAZE_GOALS = {"desired_goal": ("observation", [0, 1]), "achieved_goal": ("observation", [0, 1])}
# Learners whose policy imitates the data's actions toward the data's goals: relabelled goals
# would ask them to imitate moving at the goal itself (the examples' bc_relabel_ratio).
_IMITATION = ("bc", "bc_mse")
RESULT = "result.json"


@dataclasses.dataclass(frozen=True)
class SweepTask:
    """How a sweep builds one task's data, bounds and evaluation: the examples' recipe.

    Examples:
        >>> task = SWEEP_TASKS["reacher"]
        >>> [round(w, 4) for w in task.oracle.width["position"].tolist()], task.certify
        ([6.2832, 0.0], True)
    """

    task: Callable[[], GoalTask]
    """The goal task (reward, goals, evaluation episodes)."""
    dataset: Callable[..., TensorDictBase]
    """``dataset(num_trajectories, seed=...)``: the offline data (and the held-out data that
    certifies the bounds, seed ``1000 + seed``)."""
    eval_steps: int | None
    """Steps per evaluation episode (the example's; None: the env's episode length)."""
    objective: str = "equivariance"
    """The bound objective (BoundLearner's)."""
    scale_key: str | None = None
    """Fit a model of the noise too (noisy data: the relative objective's model)."""
    tolerance: str = "shared"
    """BoundLearner's tolerance."""
    certify: bool = True
    """Translate by the certified bounds (``certify_bounds`` on held-out data); False: the
    learned ones (noisy Point Mass, whose example does not certify)."""
    periods: dict | None = None
    """Periods of wrapping state dimensions (angles), for the certification."""
    oracle: TranslationBounds | None = None
    """The known symmetry, where there is one (variant ``oracle``)."""
    test_starts: str = "uniform"
    """split_evaluators' test starts."""
    distance_bins: tuple[float, ...] = ()
    """evaluate_splits' distance bins."""
    state_keys: tuple[str, ...] = tuple(STATE_KEYS)
    """The translated state entries (the bounds' keys)."""
    obs_keys: tuple[str, ...] = tuple(OBS_KEYS)
    """What the networks read: the state and the goal."""
    goal_keys: Mapping[str, Any] = dataclasses.field(default_factory=lambda: dict(GOAL_KEYS))
    """``{goal_key: state_key}`` (or ``(state_key, dims)``): goals translated with their state."""
    achieved_key: str = "position"
    """The entry hindsight relabelling reads the reached goal from."""
    goal_key: str = "goal"
    """The goal entry relabelling rewrites."""
    evaluators: Callable[..., dict] | None = None
    """``evaluators(task, episodes=, steps=, seed=)``: ``{split: evaluator}`` of the task
    (a maze's :func:`maze_split_evaluators`); None: ``split_evaluators`` with
    ``test_starts``."""
    support_dims: tuple[int, ...] | None = None
    """Flat state features whose visited region the validity check holds translations in
    (a maze's positions); tasks with them also run the variant ``edas_valid``: the box of
    Eq. 2's bounds on these dimensions and the certified ones elsewhere, each translation
    judged by the check (the maze example's)."""
    support_width: float = 0.15
    """The check's support grid, in standard deviations (the maze example's)."""
    redraws: int = 6
    """Fresh offsets for a translation the check rejects (the maze example's)."""


def _box(position: list[tuple[float, float]]) -> TranslationBounds:
    """Offsets of the positions within ``position`` (per dimension), none of the velocities."""
    low, high = zip(*position)
    zero = [0.0] * len(position)
    return TranslationBounds({"position": (list(low), list(high)), "velocity": (zero, zero)})


def _maze(env_id: str) -> SweepTask:
    """A Point Maze as ``examples/point_maze.py`` builds it (needs gymnasium-robotics)."""
    return SweepTask(
        task=lambda: MazeTask(env_id),
        dataset=lambda n, seed: maze_dataset(env_id, n, seed=seed),
        eval_steps=None,
        state_keys=("observation",),
        obs_keys=("observation", "desired_goal"),
        goal_keys=_MAZE_GOALS,
        achieved_key="achieved_goal",
        goal_key="desired_goal",
        evaluators=maze_split_evaluators,
        support_dims=(0, 1),
    )


SWEEP_TASKS: dict[str, SweepTask] = {
    "point_mass": SweepTask(
        task=PointMassTask,
        dataset=point_mass_dataset,
        eval_steps=300,
        oracle=_box([(-PointMassTask.arena, PointMassTask.arena)] * 2),
        test_starts="matched",
        distance_bins=(0.2, 0.35),
    ),
    "noisy_point_mass": SweepTask(
        task=PointMassTask,
        dataset=lambda n, seed: noisy_point_mass_dataset(n, seed=seed, settle_steps=30),
        eval_steps=300,
        objective="relative",
        scale_key="next_scale",
        tolerance="per_dim",
        certify=False,
        test_starts="matched",
        distance_bins=(0.2, 0.35),
    ),
    "reacher": SweepTask(
        task=ReacherTask,
        dataset=reacher_dataset,
        eval_steps=100,
        periods={"position": [2 * math.pi, None]},
        oracle=_box([(-math.pi, math.pi), (0.0, 0.0)]),
        distance_bins=(1.5, 3.0),
    ),
    "maze_open": _maze("PointMaze_Open-v3"),
    "maze_umaze": _maze("PointMaze_UMaze-v3"),
    "maze_medium": _maze("PointMaze_Medium-v3"),
}
"""The examples' tasks as the sweep builds them (``crr_point_mass.py``,
``noisy_point_mass.py``, ``crr_reacher.py``, ``point_maze.py`` on three Gymnasium-Robotics
mazes)."""


@dataclasses.dataclass
class SweepConfig(ExperimentConfig):
    """A grid of offline policies: tasks x variants x learners x seeds (docs/results.md)."""

    output_dir: str = "runs/sweep"
    """Folder of the cells, the shared stages and the aggregates (a re-run resumes)."""
    tasks: tuple[str, ...] = ("point_mass", "noisy_point_mass", "reacher")
    """Tasks, among point_mass, noisy_point_mass, reacher and the mazes maze_open, maze_umaze,
    maze_medium (gymnasium-robotics)."""
    variants: tuple[str, ...] = ("none", "edas")
    """Variants: none (no augmentation), edas (the task's EDAS bounds: certified where the
    task certifies), edas_learned (the bounds as learned, uncertified; only for tasks that
    certify, the others' edas is that already), edas_valid (a wider box, each translation
    judged by the validity check: the mazes only), oracle (the known symmetry; tasks without
    one skip it)."""
    learners: tuple[str, ...] = LEARNERS
    """Learners (TrainConfig's): crr, bc, bc_mse, iql, td3bc, cql."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds: each seeds its own data, bounds, networks, batches and evaluation."""
    engine: str = "ray"
    """ray (cells as Ray tasks, in parallel) or serial (one after another, here; no Ray)."""
    address: str | None = None
    """A running Ray cluster to use (ray.init's address, e.g. 127.0.0.1:6379); None: a
    local Ray instance of `workers` CPUs, bound to 127.0.0.1, started and stopped here."""
    workers: int = 0
    """CPUs of the local Ray instance, one cell each (0: the CPU cores this process may use)."""
    retries: int = 3
    """Times a cell whose worker died (killed, node lost) is run again; a cell that raises is
    not retried (it would raise again): it is reported as a failure."""
    num_trajectories: int = 100
    """Trajectories in each dataset."""
    dynamics_steps: int = 3000
    """Gradient steps of each dynamics model (step 1, and the certifying ensemble)."""
    bound_steps: int = 1500
    """Adam steps of the bound learner (step 2)."""
    held_out: int = 20
    """Held-out trajectories (seed 1000 + seed) that certify the bounds."""
    ensemble: int = 4
    """Dynamics models that certify the bounds."""
    steps: int = 1500
    """Gradient steps of each policy (Point Mass's example budget, for every task: Reacher's
    example trains 3,000 steps at 256 x 256)."""
    batch_size: int = 256
    """Transitions per gradient step."""
    lr: float = 3e-4
    """Adam's learning rate, of every network."""
    num_cells: tuple[int, ...] = (128, 128)
    """Hidden layers of every policy and critic (every task and learner alike)."""
    relabel_ratio: float = 0.5
    """Hindsight relabelling share of the learners with a critic (crr, iql, td3bc, cql);
    bc and bc_mse imitate the data's own goals (0)."""
    eval_episodes: int = 50
    """Evaluation episodes per split."""
    augment_p: float = 1.0
    """The share of each batch that EDAS cells translate (EquivariantAugment's p; the rest
    passes as stored, as training on original + augmented data does)."""
    fast: bool = False
    """Train with TrainConfig.fast (CRR's critics in a loop, Adam's fused kernel): faster
    on a CPU, rounded differently (networks equal to float32 rounding, not bit for bit)."""

    QUICK: ClassVar[dict[str, Any]] = {
        "num_trajectories": 4,
        "dynamics_steps": 20,
        "bound_steps": 10,
        "held_out": 2,
        "ensemble": 2,
        "steps": 5,
        "batch_size": 32,
        "num_cells": (16,),
        "eval_episodes": 2,
    }

    # The fields a cell's numbers depend on, by stage: what its folder's config records.
    SHARED: ClassVar[tuple[str, ...]] = (
        "num_trajectories",
        "dynamics_steps",
        "bound_steps",
        "held_out",
        "ensemble",
    )
    TRAINING: ClassVar[tuple[str, ...]] = (
        "steps",
        "batch_size",
        "num_cells",
        "relabel_ratio",
        "eval_episodes",
        "augment_p",
        "fast",
        "lr",
    )

    def check(self) -> None:
        """Raises a ValueError naming the first unknown task, variant, learner or engine.

        Examples:
            >>> SweepConfig(learners=("crr", "ppo")).check()  # doctest: +ELLIPSIS
            Traceback (most recent call last):
            ...
            ValueError: unknown learners ['ppo']; choose from ('crr', 'bc', ...)
        """
        for name, given, known in (
            ("tasks", self.tasks, tuple(SWEEP_TASKS)),
            ("variants", self.variants, VARIANTS),
            ("learners", self.learners, LEARNERS),
        ):
            if unknown := [g for g in given if g not in known]:
                raise ValueError(f"unknown {name} {unknown}; choose from {known}")
        if self.engine not in ("ray", "serial"):
            raise ValueError(f"engine must be 'ray' or 'serial', got {self.engine!r}")
        if self.engine == "serial" and self.address is not None:
            raise ValueError(f"address={self.address!r} needs engine='ray'")
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")


@dataclasses.dataclass(frozen=True, order=True)
class Cell:
    """One offline policy of a sweep.

    Examples:
        >>> cell = Cell("reacher", 1, "iql", "edas")
        >>> cell.name, cell.folder("runs/sweep").as_posix()
        ('reacher/seed-1/iql-edas', 'runs/sweep/reacher/seed-1/iql-edas')
    """

    task: str
    seed: int
    learner: str
    variant: str

    @property
    def name(self) -> str:
        return f"{self.task}/seed-{self.seed}/{self.learner}-{self.variant}"

    def folder(self, root: str | Path) -> Path:
        """Where the cell's stages and ``result.json`` live."""
        return Path(root) / self.name

    def shared(self, root: str | Path) -> Path:
        """Where the stages it shares with its task and seed live."""
        return _shared_folder(root, self.task, self.seed)


def _shared_folder(root: str | Path, task: str, seed: int) -> Path:
    return Path(root) / task / f"seed-{seed}" / "shared"


def grid(cfg: SweepConfig) -> list[Cell]:
    """Every cell of ``cfg``'s grid, task by task (an oracle only where the task has one,
    ``edas_learned`` only where the task certifies its bounds).

    Examples:
        >>> cells = grid(SweepConfig(tasks=("point_mass", "noisy_point_mass"),
        ...                          variants=("none", "oracle"), learners=("crr",), seeds=(0,)))
        >>> for cell in cells:
        ...     print(cell.name)
        point_mass/seed-0/crr-none
        point_mass/seed-0/crr-oracle
        noisy_point_mass/seed-0/crr-none
    """
    cfg.check()
    return [
        Cell(task, seed, learner, variant)
        for task in cfg.tasks
        for seed in cfg.seeds
        for learner in cfg.learners
        for variant in cfg.variants
        if variant != "oracle" or SWEEP_TASKS[task].oracle is not None
        if variant != "edas_learned" or SWEEP_TASKS[task].certify
        if variant != "edas_valid" or SWEEP_TASKS[task].support_dims is not None
    ]


def _settings(cfg: SweepConfig, fields: tuple[str, ...]) -> dict:
    return {f: getattr(cfg, f) for f in fields}


def _cell_config(cfg: SweepConfig, cell: Cell) -> dict:
    """What a cell's numbers depend on, as its folder and its ``result.json`` record it."""
    config = {**dataclasses.asdict(cell), **_settings(cfg, cfg.SHARED + cfg.TRAINING)}
    return json.loads(json.dumps(config))  # tuples as the lists a file gives back


def _check_done(cfg: SweepConfig, cells: list[Cell]) -> list[Cell]:
    """The cells of ``cells`` that have a ``result.json`` of this config; raises naming the
    fields if one was made with other settings (a sweep never mixes two configs)."""
    done = []
    for cell in cells:
        path = cell.folder(cfg.output_dir) / RESULT
        if not path.exists():
            continue
        # Results written before the config was recorded in them carry none to compare.
        old = json.loads(path.read_text()).get("config")
        new = _cell_config(cfg, cell)
        if old is not None and (differ := config_differences(old, new, field_defaults(cfg))):
            raise ValueError(
                f"{path} was computed with other settings (fields {differ} differ); choose "
                "another --output-dir or delete that folder"
            )
        done.append(cell)
    return done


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
    tmp = folder / f".{RESULT}.{os.getpid()}"
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, folder / RESULT)  # whole or not at all: the mark of a finished cell
    return result


def run_sweep(cfg: SweepConfig) -> dict:
    """Runs every cell of ``cfg``'s grid that has no ``result.json`` yet; writes and returns
    ``sweep.json``. A ``result.json`` made with other settings (``--steps``, say) is refused,
    naming the fields, before anything runs.

    ``sweep.json`` holds the grid, ``stage_seconds`` (the compute time of every stage its
    cells and shared stages hold, whichever run computed them: what one process would take
    for the grid) and one record per call of a grid in that folder (a resumed sweep adds
    one): its wall time, each cell's seconds (the sum over the cells and
    shared stages it computed is what one process would have taken for them, measured while
    the others ran beside them), the cells it computed and the ones it found done, and its
    failures: ``{cell name: the error}``, also printed. A failure stops no other cell.
    """
    cells = grid(cfg)
    root = Path(cfg.output_dir)
    root.mkdir(parents=True, exist_ok=True)
    done = _check_done(cfg, cells)
    todo = [c for c in cells if c not in done]
    start = time.perf_counter()
    run = _serial if cfg.engine == "serial" or not todo else _on_ray  # nothing to do: no Ray
    results, shared_seconds, failures = run(cfg, todo)
    wall = time.perf_counter() - start
    record = {
        "engine": cfg.engine,
        "address": cfg.address,
        "workers": None if cfg.engine == "serial" or cfg.address else resolve_workers(cfg.workers),
        "computed": sorted(c.name for c in todo if c.name in results),
        "found_done": sorted(c.name for c in done),
        "wall_seconds": wall,
        "cell_seconds": {name: r["seconds"] for name, r in sorted(results.items())},
        "shared_seconds": shared_seconds,
        "single_process_seconds": sum(r["seconds"] for r in results.values())
        + sum(shared_seconds.values()),
        "failures": failures,
    }
    summary = {
        "grid": {f: list(getattr(cfg, f)) for f in ("tasks", "variants", "learners", "seeds")},
        "cells": len(cells),
        "stage_seconds": _stage_seconds(root, cells),
    }
    record["grid"] = summary["grid"]
    path = root / "sweep.json"
    earlier = json.loads(path.read_text()) if path.exists() else {}
    # Every run is kept, each with the grid it ran: a wider grid's run adds to the record of
    # the narrower one's (its wall time and compute stay quoted), it does not replace it.
    runs = [{"grid": earlier.get("grid"), **r} for r in earlier.get("runs", [])]
    summary["runs"] = [*runs, record]
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, path)
    if failures:
        print(f"{len(failures)} of {len(todo)} cells failed:", file=sys.stderr)
        for name, error in failures.items():
            print(f"  {name}: {error.strip().splitlines()[-1]}", file=sys.stderr)
    return summary


def _stage_seconds(root: Path, cells: list[Cell]) -> float:
    """The compute time of every stage the grid's cells and shared folders hold, as each
    stage recorded it when computed (in whichever run): what one process would take for the
    whole grid."""
    folders = {c.folder(root) for c in cells} | {c.shared(root) for c in cells}
    return sum(
        json.loads(p.read_text())
        for folder in folders
        for p in (folder / "stages").glob("*/seconds.json")
    )


def _serial(cfg: SweepConfig, todo: list[Cell]) -> tuple[dict, dict, dict]:
    results, shared, failures = {}, {}, {}
    for cell in tqdm(todo, desc="cells", disable=not cfg.progress):
        pair = (cell.task, cell.seed)
        try:
            if pair not in shared:
                shared[pair] = run_shared(cfg, *pair)
            results[cell.name] = run_cell(cfg, cell)
        except Exception:
            failures[cell.name] = traceback.format_exc()
    return results, {f"{t}/seed-{s}": v for (t, s), v in shared.items()}, failures


def ray_init(address: str | None = None, *, num_cpus: int | None = None) -> None:
    """Starts (or joins, at ``address``) Ray the project's way: no usage statistics, no
    dashboard, and a local instance listening on 127.0.0.1 only.

    ``RAY_USAGE_STATS_ENABLED=0`` and ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` are set unless
    the environment sets them (docs/design-notes.md, "Ray on loopback"): without them Ray
    binds its services to the machine's network interface and reports usage to its servers.
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
        from ray._private import ray_constants
    except ImportError as err:
        raise ImportError(
            'engine="ray" needs Ray: pip install "torchrl_edas[sweep]" (or engine="serial")'
        ) from err
    # Ray reads the second variable once, when it is imported, and torchrl imports Ray
    # whenever it is installed: by now it holds what the environment said before torchrl was
    # imported. What the variable says now is what Ray would have read had it come first.
    flag = os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"].lower()
    ray_constants.ENABLE_RAY_CLUSTER = flag in ("1", "true")  # Ray's own reading of it
    if ray.is_initialized():
        return
    if address is None:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)


def _on_ray(cfg: SweepConfig, todo: list[Cell]) -> tuple[dict, dict, dict]:
    import ray

    local = cfg.address is None
    ray_init(cfg.address, num_cpus=resolve_workers(cfg.workers) if local else None)
    try:
        options = {"num_cpus": 1, "max_retries": cfg.retries, "retry_exceptions": False}
        shared_task = ray.remote(**options)(run_shared)
        cell_task = ray.remote(**options)(_cell_after_shared)
        shared = {
            pair: shared_task.remote(cfg, *pair)
            for pair in dict.fromkeys((c.task, c.seed) for c in todo)
        }
        # A cell's shared stages are an argument: Ray starts the cell when they are done.
        pending = {cell_task.remote(cfg, c, shared[(c.task, c.seed)]): c for c in todo}
        results, failures = {}, {}
        bar = tqdm(total=len(todo), desc="cells", disable=not cfg.progress)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            cell = pending.pop(ready[0])
            try:
                results[cell.name] = ray.get(ready[0])
            except ray.exceptions.RayError as err:
                failures[cell.name] = str(err)
            bar.set_postfix_str(f"{len(failures)} failed" if failures else cell.name)
            bar.update()
        bar.close()
        shared_seconds = {}
        for (task, seed), ref in shared.items():
            with contextlib.suppress(ray.exceptions.RayError):  # its cells' failures say why
                shared_seconds[f"{task}/seed-{seed}"] = ray.get(ref)
        return results, shared_seconds, failures
    finally:
        if local:
            ray.shutdown()


def _cell_after_shared(cfg: SweepConfig, cell: Cell, shared_seconds: float) -> dict:
    """:func:`run_cell`, as a Ray task whose argument is its shared stages' task."""
    return run_cell(cfg, cell)
