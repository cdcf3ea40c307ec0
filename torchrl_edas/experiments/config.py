"""The examples' settings as dataclasses, and their command line (tyro).

Each field's docstring is its ``--help``; ``--quick`` applies the class's ``QUICK`` budgets to
every field not given on the command line.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import tyro

from torchrl_edas.experiments.training import TrainConfig

__all__ = [
    "CertifiedConfig",
    "EDASConfig",
    "ExperimentConfig",
    "parse_config",
    "resolve_workers",
]

C = TypeVar("C")


@dataclasses.dataclass
class ExperimentConfig:
    """Settings every example has; each script's config adds its own fields."""

    output_dir: str = "runs/example"
    """Folder for results.json, figures, logs and the cached stages (a re-run resumes)."""
    seed: int = 0
    """Seeds everything: data, networks, sampling, augmentation, evaluation starts."""
    quick: bool = False
    """Tiny budgets (seconds, for tests): checks that everything runs, not that it learns."""
    logger: str = "csv"
    """TorchRL logger for the metrics: csv, tensorboard, wandb or mlflow ('' for none)."""
    num_threads: int = 1
    """torch threads per process (the variants train in parallel processes, one per core by
    default: docs/design-notes.md, "One torch thread per process")."""
    progress: bool = True
    """Show tqdm progress bars."""

    QUICK: ClassVar[dict[str, Any]] = {}


@dataclasses.dataclass
class EDASConfig(ExperimentConfig):
    """The budgets and hyperparameters of an EDAS + offline RL example (steps 1 to 3)."""

    num_trajectories: int = 100
    """Trajectories in the dataset."""
    dynamics_steps: int = 3000
    """Gradient steps of the dynamics model (step 1)."""
    bound_steps: int = 1500
    """Adam steps of the bound learner (step 2), also for the comparison fit."""

    lambda_e: float | None = None
    """Weight of the bound objective's entropy term (tolerance, for Eq. 4), dimensionless;
    None: BoundLearner's default (docs/design-notes.md says how it was chosen)."""
    crr_steps: int = 3000
    """Gradient steps of each offline policy."""
    batch_size: int = 256
    """Transitions per gradient step (policy and critics)."""
    num_cells: tuple[int, ...] = (128, 128)
    """Hidden layers of the policy and of each critic."""
    normalize: bool = True
    """Standardize the networks' inputs with the dataset's statistics (goals like the
    state they live in; docs/design-notes.md, "Standardized inputs")."""
    beta: float = 1.0
    """CRR temperature (the paper uses 1)."""
    gamma: float = 0.99
    """Discount."""
    lr: float = 3e-4
    """Adam learning rate of policy and critics."""
    fast: bool = False
    """Train with the fastest settings measured on a CPU (TrainConfig.fast: CRR's critics in
    a loop, Adam's fused kernel), which round differently: networks equal to float32
    rounding, not bit for bit."""
    relabel_ratio: float = 0.5
    """Share of sampled transitions whose goal is relabelled in hindsight (CRR variants)."""
    eval_episodes: int = 100
    """Episodes per split (train goals, test goals), one goal each."""
    eval_steps: int = 300
    """Steps per evaluation episode."""
    train_seed: int | None = None
    """Seeds the policies alone (networks, batch draws, relabelling, translations), with the
    data, the bounds and the evaluation episodes still drawn from seed; None: seed. Runs that
    differ only in it measure how much a result moves with the training's own randomness."""
    workers: int = 0
    """Variants trained at once, one process each with num_threads torch threads (0: one per
    CPU core this process may use; 1: one after another, here). Results do not depend on it."""

    QUICK: ClassVar[dict[str, Any]] = {
        "num_trajectories": 4,
        "dynamics_steps": 20,
        "bound_steps": 10,
        "crr_steps": 5,
        "batch_size": 32,
        "num_cells": (16,),
        "eval_episodes": 4,
        "eval_steps": 200,
    }

    def training(self) -> TrainConfig:
        """The offline training these settings describe, as CRR (variants pick the learner).

        Examples:
            >>> EDASConfig(crr_steps=10).training().steps
            10
        """
        return TrainConfig(
            learner="crr",
            steps=self.crr_steps,
            batch_size=self.batch_size,
            num_cells=tuple(self.num_cells),
            normalize=self.normalize,
            beta=self.beta,
            gamma=self.gamma,
            lr=self.lr,
            relabel_ratio=self.relabel_ratio,
            fast=self.fast,
        )

    def variant_workers(self) -> int:
        """``workers``, with 0 resolved to the CPU cores this process may use.

        Examples:
            >>> EDASConfig(workers=3).variant_workers()
            3
        """
        return resolve_workers(self.workers)


@dataclasses.dataclass
class CertifiedConfig(EDASConfig):
    """An EDAS example whose learned bounds are certified on held-out data before use."""

    bounds: str = "certified"
    """Which bounds EDAS translates by: certified (the learned ones, each dimension cut to the
    width held-out data support: torchrl_edas.certify_bounds) or learned (Eq. 2 as fitted)."""
    held_out: int = 20
    """Held-out trajectories (seed 1000 + seed) that certify the bounds."""
    ensemble: int = 4
    """Dynamics models that certify the bounds: step 1's and this many minus one more."""

    QUICK: ClassVar[dict[str, Any]] = {**EDASConfig.QUICK, "held_out": 2, "ensemble": 2}


def resolve_workers(workers: int) -> int:
    """``workers``, with 0 resolved to the CPU cores this process may use.

    Examples:
        >>> resolve_workers(3), resolve_workers(0) >= 1
        (3, True)
    """
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if workers:
        return workers
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity else os.cpu_count() or 1


def parse_config(cls: type[C], argv: Sequence[str] | None = None) -> C:
    """Builds ``cls`` (a dataclass) from the command line with tyro.

    One ``--flag`` per field, its docstring as its help; booleans get ``--flag/--no-flag``,
    tuples take several values, a field that may be ``None`` takes ``None``. If ``cls`` has
    a class attribute ``QUICK`` (a dict of field values) and a boolean field ``quick``,
    ``--quick`` applies those values to every field not given on the command line.

    Examples:
        >>> parse_config(EDASConfig, ["--quick"]).crr_steps
        5
        >>> parse_config(EDASConfig, ["--quick", "--crr-steps", "7"]).crr_steps
        7
        >>> parse_config(EDASConfig, ["--lambda-e", "None"]).lambda_e is None
        True
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    description = inspect.cleandoc(cls.__doc__ or "")
    cfg = tyro.cli(cls, args=argv, description=description)
    quick = getattr(cls, "QUICK", {})
    if getattr(cfg, "quick", False) and quick:
        # Parsed again over quick defaults, so that what the command line gives still wins.
        default = dataclasses.replace(cls(), quick=True, **quick)
        cfg = tyro.cli(cls, args=argv, default=default, description=description)
    return cfg
