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
from torchrl_edas.learner import BoundLearner

__all__ = [
    "CertifiedConfig",
    "EDASConfig",
    "ExperimentConfig",
    "example_training",
    "parse_config",
    "resolve_workers",
    "with_values",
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
    default: docs/design-notes-lab.md, "One torch thread per process")."""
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

    lambda_e: float = inspect.signature(BoundLearner).parameters["lambda_e"].default
    """Weight of the bound objective's entropy term (tolerance, for Eq. 4), dimensionless;
    the default is BoundLearner's (docs/design-notes.md says how it was chosen)."""
    train: TrainConfig = dataclasses.field(default_factory=lambda: example_training())
    """Step 3's training, shared by every variant (each picks its loss and relabelling):
    ``--train.steps``, ``--train.num-cells``, ``--train.relabel-ratio``, ... (TrainConfig's
    fields). The examples relabel half their goals in hindsight."""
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
        "train.steps": 5,
        "train.batch_size": 32,
        "train.num_cells": (16,),
        "eval_episodes": 4,
        "eval_steps": 200,
    }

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
    """Held-out trajectories (the seed tree's ``held_out`` child) that certify the bounds."""
    ensemble: int | None = None
    """Dynamics models that certify the bounds: step 1's and this many minus one more
    (None: the task recipe's)."""

    QUICK: ClassVar[dict[str, Any]] = {**EDASConfig.QUICK, "held_out": 2, "ensemble": 2}


def example_training(**changes: Any) -> TrainConfig:
    """The examples' training: :class:`TrainConfig`'s defaults, with half the goals
    relabelled in hindsight (``TrainConfig`` relabels none unless told, since relabelling
    needs the task's reward), and ``changes``.

    Examples:
        >>> example_training(steps=1500).relabel_ratio, example_training().steps
        (0.5, 3000)
    """
    return TrainConfig(**{"relabel_ratio": 0.5, **changes})


def with_values(config: C, values: dict[str, Any]) -> C:
    """``config`` with ``values`` set, a nested dataclass field named with dots.

    Examples:
        >>> with_values(EDASConfig(), {"seed": 3, "train.steps": 7}).train.steps
        7
        >>> with_values(EDASConfig(), {"train.nope": 1})
        Traceback (most recent call last):
        ...
        ValueError: EDASConfig has no field 'train.nope'
    """
    nested: dict[str, dict[str, Any]] = {}
    flat = {}
    for name, value in values.items():
        head, _, rest = name.partition(".")
        if head not in {f.name for f in dataclasses.fields(config)}:
            raise ValueError(f"{type(config).__name__} has no field {name!r}")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[name] = value
    for head, inner in nested.items():
        try:
            flat[head] = with_values(getattr(config, head), inner)
        except ValueError:
            raise ValueError(
                f"{type(config).__name__} has no field {head + '.' + next(iter(inner))!r}"
            ) from None
    return dataclasses.replace(config, **flat)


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

    One ``--flag`` per field, its docstring as its help (a nested config's fields as
    ``--train.steps``); booleans get ``--flag/--no-flag``, tuples take several values, a
    field that may be ``None`` takes ``None``. If ``cls`` has a class attribute ``QUICK``
    (field values, a nested field named with a dot: ``"train.steps"``) and a boolean field
    ``quick``, ``--quick`` applies those values to every field not given on the command line.

    Examples:
        >>> parse_config(EDASConfig, ["--quick"]).train.steps
        5
        >>> parse_config(EDASConfig, ["--quick", "--train.steps", "7"]).train
        TrainConfig(learner='crr', steps=7, batch_size=32, num_cells=(16,), ...)
        >>> parse_config(EDASConfig, ["--lambda-e", "0.01"]).lambda_e
        0.01
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    description = inspect.cleandoc(cls.__doc__ or "")
    cfg = tyro.cli(cls, args=argv, description=description)
    quick = getattr(cls, "QUICK", {})
    if getattr(cfg, "quick", False) and quick:
        # Parsed again over quick defaults, so that what the command line gives still wins.
        default = with_values(dataclasses.replace(cls(), quick=True), quick)
        cfg = tyro.cli(cls, args=argv, default=default, description=description)
    return cfg
