"""What the example scripts share: a config from a dataclass, seeding, cached stages.

The scripts in ``examples/`` read top to bottom as the algorithm; this module holds the
plumbing they would otherwise copy: the ``--help`` built from a config dataclass's field
docstrings, one place that seeds everything, and stages whose results are cached in the
output folder (a re-run resumes where the last one stopped). What they write is in
:mod:`torchrl_edas.results`.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import hashlib
import inspect
import json
import os
import random
import shutil
import tempfile
import textwrap
import time
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.record.loggers import Logger, get_logger

__all__ = [
    "EDASConfig",
    "ExperimentConfig",
    "Stages",
    "field_docs",
    "parse_config",
    "seed_everything",
    "start_run",
]

C = TypeVar("C")
T = TypeVar("T")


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
    """torch threads (small MLPs: 1 is as fast as more, and kinder to shared machines)."""
    progress: bool = True
    """Show tqdm progress bars."""

    QUICK: ClassVar[dict[str, Any]] = {}


@dataclasses.dataclass
class EDASConfig(ExperimentConfig):
    """The budgets and hyperparameters of an EDAS + offline CRR example (steps 1 to 3)."""

    num_trajectories: int = 100
    """Trajectories in the dataset."""
    dynamics_steps: int = 3000
    """Gradient steps of the dynamics model (step 1)."""
    bound_steps: int = 1500
    """Adam steps of the bound learner (step 2), also for the comparison fit."""
    lambda_e: float | None = None
    """Weight of the bound objective's entropy term (tolerance, for Eq. 4), dimensionless;
    unset: BoundLearner's default (chosen from measurements, docs/design-notes.md)."""
    crr_steps: int = 3000
    """Gradient steps of each offline policy."""
    batch_size: int = 256
    """Transitions per gradient step (policy and critics)."""
    num_cells: tuple[int, ...] = (128, 128)
    """Hidden layers of the policy and of each critic."""
    normalize: bool = True
    """Standardize the networks' inputs with the dataset's statistics (goals like the
    state they live in); without it EDAS policies on Point Mass lose the goal (design notes)."""
    beta: float = 1.0
    """CRR temperature (the paper uses 1)."""
    gamma: float = 0.99
    """Discount."""
    lr: float = 3e-4
    """Adam learning rate of policy and critics."""
    relabel_ratio: float = 0.5
    """Share of sampled transitions whose goal is relabelled in hindsight (CRR variants)."""
    eval_episodes: int = 100
    """Episodes per split (train goals, test goals), one goal each."""
    eval_steps: int = 300
    """Steps per evaluation episode."""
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

    def bound_kwargs(self) -> dict[str, Any]:
        """The arguments of :func:`~torchrl_edas.pipeline.learn_bounds` this config sets."""
        return {
            "dynamics_steps": self.dynamics_steps,
            "bound_steps": self.bound_steps,
            "lambda_e": self.lambda_e,
            "seed": self.seed,
            "progress": self.progress,
        }

    def variant_workers(self) -> int:
        """``workers``, with 0 resolved to the CPU cores this process may use.

        Examples:
            >>> EDASConfig(workers=3).variant_workers()
            3
        """
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        if self.workers:
            return self.workers
        affinity = getattr(os, "sched_getaffinity", None)
        return len(affinity(0)) if affinity else os.cpu_count() or 1

    def crr_kwargs(self) -> dict[str, Any]:
        """The arguments of :func:`~torchrl_edas.training.train_crr` this config sets.

        Examples:
            >>> sorted(EDASConfig().crr_kwargs())[:3]
            ['batch_size', 'beta', 'gamma']
        """
        return {
            "steps": self.crr_steps,
            "batch_size": self.batch_size,
            "num_cells": self.num_cells,
            "normalize": self.normalize,
            "beta": self.beta,
            "gamma": self.gamma,
            "lr": self.lr,
            "relabel_ratio": self.relabel_ratio,
            "progress": self.progress,
        }


def start_run(cfg: ExperimentConfig, name: str) -> tuple[Stages, Logger | None]:
    """Threads, seeds, the cached stages of ``cfg.output_dir`` and the TorchRL logger.

    Examples:
        >>> import tempfile
        >>> stages, logger = start_run(ExperimentConfig(output_dir=tempfile.mkdtemp()), "demo")
        >>> type(logger).__name__, stages.seed
        ('CSVLogger', 0)
    """
    torch.set_num_threads(cfg.num_threads)
    seed_everything(cfg.seed)
    stages = Stages(
        cfg.output_dir,
        dataclasses.asdict(cfg),
        seed=cfg.seed,
        ignore=("output_dir", "logger", "progress", "num_threads", "workers"),
    )
    logdir = str(Path(cfg.output_dir) / "logs")
    return stages, get_logger(cfg.logger, logger_name=logdir, experiment_name=name)


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass (and of its bases).

    Examples:
        >>> field_docs(ExperimentConfig)["seed"]
        'Seeds everything: data, networks, sampling, augmentation, evaluation starts.'
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__[:-1]):
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        node = next(n for n in ast.walk(ast.parse(source)) if isinstance(n, ast.ClassDef))
        for field, doc in zip(node.body, node.body[1:]):
            if (
                isinstance(field, ast.AnnAssign)
                and isinstance(field.target, ast.Name)
                and isinstance(doc, ast.Expr)
                and isinstance(doc.value, ast.Constant)
                and isinstance(doc.value.value, str)
            ):
                docs[field.target.id] = inspect.cleandoc(doc.value.value)
    return docs


def _optional(kind: type, value: str) -> Any:
    return None if value.lower() == "none" else kind(value)


def parse_config(cls: type[C], argv: Sequence[str] | None = None) -> C:
    """Builds ``cls`` (a dataclass) from the command line, one ``--flag`` per field.

    Field docstrings are the ``--help``; booleans get ``--flag/--no-flag``; tuples take
    several values; a field that may be ``None`` takes ``none`` for it. If ``cls`` has a
    class attribute ``QUICK`` (a dict of field values) and a boolean field ``quick``,
    ``--quick`` applies those values to every field not given on the command line.

    Examples:
        >>> import dataclasses
        >>> @dataclasses.dataclass
        ... class Config:
        ...     steps: int = 1000
        ...     '''Gradient steps.'''
        ...     quick: bool = False
        ...     '''Tiny budgets.'''
        ...     settle: int | None = 30
        ...     '''Steps kept after the goal is reached (none: all).'''
        ...     QUICK = {"steps": 10}
        >>> parse_config(Config, ["--quick"]).steps, parse_config(Config, ["--steps", "5"]).steps
        (10, 5)
        >>> parse_config(Config, ["--settle", "none"]).settle, parse_config(Config, []).settle
        (None, 30)
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    docs, hints = field_docs(cls), typing.get_type_hints(cls)
    description = inspect.cleandoc(cls.__doc__ or "")
    parser = argparse.ArgumentParser(
        description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    fields = [f for f in dataclasses.fields(cls) if f.init]
    for f in fields:
        flag, kind = f"--{f.name.replace('_', '-')}", hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        kwargs: dict[str, Any] = {"help": docs.get(f.name, " "), "default": argparse.SUPPRESS}
        if kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(kind) is tuple:
            kwargs.update(nargs="+", type=typing.get_args(kind)[0], metavar="N")
        elif typing.get_origin(kind) in (typing.Union, types.UnionType):
            inner = next(a for a in typing.get_args(kind) if a is not type(None))
            optional = type(None) in typing.get_args(kind)
            kwargs["type"] = functools.partial(_optional, inner) if optional else inner
        else:
            kwargs["type"] = kind
        # argparse %-formats help strings: a literal % in a docstring must be doubled.
        kwargs["help"] = f"{kwargs['help']} (default: {default!r})".replace("%", "%%")
        parser.add_argument(flag, dest=f.name, **kwargs)
    given = vars(parser.parse_args(argv))
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}
    if values.get("quick", False):
        for name, value in getattr(cls, "QUICK", {}).items():
            values.setdefault(name, value)
    return cls(**values)


def seed_everything(seed: int) -> torch.Generator:
    """Seeds Python, NumPy and torch; returns a ``torch.Generator`` seeded with ``seed``.

    Examples:
        >>> g = seed_everything(3); x = torch.rand(1); _ = seed_everything(3)
        >>> torch.equal(x, torch.rand(1)), g.initial_seed()
        (True, 3)
    """
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - the global state is what libraries draw from
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


class Stages:
    """Runs named stages once: each result is saved in ``output_dir/stages/<name>``.

    A stage that finished in an earlier run is loaded instead of recomputed, so a re-run,
    or a run killed midway, resumes without redoing finished stages. Results are written
    to a temporary folder and renamed into place, so a killed stage leaves nothing behind.
    The config of the first run is kept in ``output_dir/config.json``; a later run with a
    different config in the same folder is refused (naming the fields that differ) rather
    than mixing results of two configs.

    Seeding happens here: before a stage computes, torch's global generator is seeded from
    ``seed`` and the stage's ``seed_key`` (its name by default), so a stage draws the same
    numbers whether the stages before it were computed or loaded. Stages that must start
    from the same initialization (variants trained on the same data and seed) share a
    ``seed_key``.

    Args:
        output_dir: the run's folder.
        config: the run's settings, a JSON-able dict.

    Keyword Args:
        seed: the run's seed.
        ignore: config entries that may change between runs (output folder, logger...).

    Examples:
        >>> import tempfile
        >>> stages = Stages(tempfile.mkdtemp(), {"seed": 0})
        >>> stages.run("answer", lambda: {"x": 42})
        {'x': 42}
        >>> stages.run("answer", lambda: {"x": 0}), stages.resumed
        ({'x': 42}, ['answer'])
    """

    KINDS = ("json", "torch", "tensordict")

    def __init__(
        self,
        output_dir: str | Path,
        config: dict,
        *,
        seed: int = 0,
        ignore: Sequence[str] = (),
    ) -> None:
        self.output_dir = Path(output_dir)
        self.root = self.output_dir / "stages"
        self.root.mkdir(parents=True, exist_ok=True)
        self.seed = seed
        self.timings: dict[str, float] = {}
        self.resumed: list[str] = []
        # Through JSON and back, so tuples compare equal to the lists a file gives back.
        kept = json.loads(json.dumps({k: v for k, v in config.items() if k not in ignore}))
        path = self.output_dir / "config.json"
        if path.exists() and any(self.root.iterdir()):
            old = json.loads(path.read_text())
            differ = sorted(k for k in set(old) | set(kept) if old.get(k) != kept.get(k))
            if differ:
                raise ValueError(
                    f"{self.output_dir} holds stages of a run with another config (fields "
                    f"{differ} differ); choose another --output-dir or delete that folder"
                )
        path.write_text(json.dumps(kept, indent=2))

    def seed_of(self, key: str) -> int:
        """The seed of stages with ``seed_key=key``: a hash of the run's seed and ``key``."""
        digest = hashlib.sha256(f"{self.seed}/{key}".encode()).hexdigest()
        return int(digest[:15], 16)

    def run(
        self,
        name: str,
        compute: Callable[[], T],
        *,
        kind: str = "json",
        seed_key: str | None = None,
    ) -> T:
        """The result of stage ``name``: loaded if it finished before, else computed and saved.

        Args:
            name: the stage's name (and folder).
            compute: makes the result.

        Keyword Args:
            kind: how the result is stored: ``"json"`` (JSON-able values), ``"torch"``
                (anything ``torch.save`` pickles, e.g. a trained module) or
                ``"tensordict"`` (a TensorDict, memory-mapped).
            seed_key: seeds torch's global generator before ``compute`` (default ``name``).
        """
        if kind not in self.KINDS:
            raise ValueError(f"kind must be one of {self.KINDS}, got {kind!r}")
        path = self.root / name
        timing = path / "seconds.json"
        if timing.exists():
            self.resumed.append(name)
            self.timings[name] = json.loads(timing.read_text())
            return _load(path, kind)
        torch.manual_seed(self.seed_of(seed_key or name))
        start = time.perf_counter()
        result = compute()
        seconds = time.perf_counter() - start
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=self.root))
        try:
            _save(result, tmp, kind)
            (tmp / "seconds.json").write_text(json.dumps(seconds))
            # What a killed run left of this stage (no seconds.json) makes way for the result.
            shutil.rmtree(path, ignore_errors=True)
            os.replace(tmp, path)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        self.timings[name] = seconds
        return _load(path, kind) if kind == "tensordict" else result


def _save(result: Any, folder: Path, kind: str) -> None:
    if kind == "json":
        (folder / "result.json").write_text(json.dumps(result, indent=2))
    elif kind == "torch":
        torch.save(result, folder / "result.pt")
    else:
        result.memmap(folder / "result")


def _load(folder: Path, kind: str) -> Any:
    if kind == "json":
        return json.loads((folder / "result.json").read_text())
    if kind == "torch":
        # Our own files, written by _save: full unpickling is what restores a module.
        return torch.load(folder / "result.pt", weights_only=False)
    return TensorDict.load_memmap(folder / "result")
