"""What an example script needs around the algorithm: a run's seeds, cache, logger, results.

An example builds the library's classes in its own lines, step by step; :class:`Run`
caches each step as a stage (:mod:`~torchrl_edas.experiments.pipeline`) with the run's
seed, logger and progress bars, and writes ``results.json`` at the end.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tensordict import TensorDict, TensorDictBase

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.certify import Certificate
from torchrl_edas.dynamics import DynamicsModel
from torchrl_edas.experiments import pipeline
from torchrl_edas.experiments.config import EDASConfig
from torchrl_edas.experiments.pipeline import FittedBounds, Trained, Variant
from torchrl_edas.experiments.recipes import TaskRecipe
from torchrl_edas.experiments.results import results_document, write_results
from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.experiments.stages import start_run
from torchrl_edas.learner import BoundLearner

__all__ = ["Run"]


class Run:
    """One run of an example: its config, named seeds, cached stages, logger and results.

    Args:
        cfg: the example's settings; ``cfg.variants`` must name variants among ``known``.
        name: the run's name (logger experiment).

    Keyword Args:
        known: the variants the example can train.

    Examples:
        >>> import dataclasses, tempfile
        >>> @dataclasses.dataclass
        ... class Config(EDASConfig):
        ...     variants: tuple[str, ...] = ("none",)
        >>> run = Run(Config(output_dir=tempfile.mkdtemp()), "demo", known=("none",))
        >>> run.seeds, type(run.logger).__name__
        (Seeds(0), 'CSVLogger')
        >>> Run(Config(variants=("nope",)), "demo", known=("none",))
        Traceback (most recent call last):
        ...
        ValueError: unknown variants ['nope']; choose from ('none',)
    """

    def __init__(self, cfg: EDASConfig, name: str, *, known: Sequence[str]) -> None:
        if unknown := set(cfg.variants) - set(known):
            raise ValueError(f"unknown variants {sorted(unknown)}; choose from {tuple(known)}")
        self.cfg = cfg
        self.output_dir = Path(cfg.output_dir)
        self.seeds = Seeds(cfg.seed)
        self.stages, self.logger = start_run(cfg, name)
        self._start = time.perf_counter()

    def _fit_args(self, log: bool) -> dict:
        logger = self.logger if log else None
        return {"seed": self.cfg.seed, "logger": logger, "progress": self.cfg.progress}

    def dataset(self, build: Callable[[], TensorDictBase], name: str = "dataset") -> TensorDict:
        """The TensorDict ``build()`` makes, built once (a memory-mapped stage)."""
        return self.stages.run(name, build, kind="tensordict")

    def fit_dynamics(
        self,
        model: DynamicsModel,
        data: TensorDictBase,
        *,
        steps: int,
        name: str = "dynamics",
        log: bool = True,
    ) -> DynamicsModel:
        """Step 1 (:func:`~torchrl_edas.experiments.pipeline.fit_dynamics`); ``log=False``
        keeps a comparison fit out of the logger."""
        return pipeline.fit_dynamics(
            self.stages, model, data, steps=steps, name=name, **self._fit_args(log)
        )

    def fit_bounds(
        self,
        learner: BoundLearner,
        data: TensorDictBase,
        model: DynamicsModel,
        *,
        steps: int,
        name: str = "bounds",
        log: bool = True,
    ) -> FittedBounds:
        """Step 2 (:func:`~torchrl_edas.experiments.pipeline.fit_bounds`); ``log=False``
        keeps a comparison fit out of the logger."""
        return pipeline.fit_bounds(
            self.stages, learner, data, model, steps=steps, name=name, **self._fit_args(log)
        )

    def fit_ensemble(
        self, model: DynamicsModel, data: TensorDictBase, *, size: int, steps: int
    ) -> list[DynamicsModel]:
        """The certifying ensemble (:func:`~torchrl_edas.experiments.pipeline.fit_ensemble`)."""
        cfg = self.cfg
        return pipeline.fit_ensemble(
            self.stages, model, data, size=size, steps=steps, seed=cfg.seed, progress=cfg.progress
        )

    def certify(self, compute: Callable[[], Certificate]) -> Certificate:
        """The certificate ``compute()`` returns (a ``certify_bounds`` call), as a stage
        (:func:`~torchrl_edas.experiments.pipeline.certify`)."""
        return pipeline.certify(self.stages, compute)

    def train(
        self,
        data: TensorDictBase,
        variants: Mapping[str, Variant],
        evaluators: Mapping[str, Callable],
        recipe: TaskRecipe,
        *,
        reward_fn: Callable,
    ) -> dict[str, Trained]:
        """Step 3 for the variants ``cfg.variants`` names, in that order, with the recipe's
        keys, then evaluation (:func:`~torchrl_edas.experiments.pipeline.train_variants`)."""
        cfg = self.cfg
        return pipeline.train_variants(
            self.stages,
            data,
            {name: variants[name] for name in cfg.variants},
            evaluators,
            training=cfg.train,
            in_keys=list(recipe.obs_keys),
            goal_keys=dict(recipe.goal_keys),
            reward_fn=reward_fn,
            achieved_key=recipe.achieved_key,
            goal_key=recipe.goal_key,
            seed=cfg.seed,
            train_seed=cfg.train_seed,
            logger=self.logger,
            distance_bins=recipe.distance_bins,
            workers=cfg.variant_workers(),
            progress=cfg.progress,
        )

    def finish(
        self, *, trained: Mapping[str, Trained], bounds: TranslationBounds, **extra: Any
    ) -> dict:
        """Writes ``results.json`` (:func:`~torchrl_edas.experiments.results.results_document`
        of the variants' evaluations, plus ``extra``), prints the table and the claims, and
        returns the document."""
        results = results_document(
            variants={name: t.evaluation for name, t in trained.items()},
            bounds=bounds.to_dict(),
            timings={**self.stages.timings, "total": time.perf_counter() - self._start},
            config=dataclasses.asdict(self.cfg),
            seed=self.cfg.seed,
            resumed=self.stages.resumed,
            **extra,
        )
        write_results(self.output_dir, results)
        return results
