"""What every example script does around the algorithm, in one place.

An example reads top to bottom as steps 1 to 3 and the comparison; :class:`ExampleRun` holds
the rest: the check of the variants asked for, the start of the run (threads, seeds, cached
stages, logger), the dataset stage, the fits of steps 1 and 2 with the run's budgets, the
training and evaluation of the variants, and the results document.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tensordict import NestedKey, TensorDict, TensorDictBase

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.experiments.config import CertifiedConfig, EDASConfig
from torchrl_edas.experiments.pipeline import (
    Variant,
    certify_learned,
    learn_bounds,
    train_variants,
)
from torchrl_edas.experiments.results import results_document, write_results
from torchrl_edas.experiments.stages import start_run

__all__ = ["ExampleRun"]


class ExampleRun:
    """One run of an example: its config, cached stages, logger and results document.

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
        >>> run = ExampleRun(Config(output_dir=tempfile.mkdtemp()), "demo", known=("none",))
        >>> run.stages.seed, type(run.logger).__name__
        (0, 'CSVLogger')
        >>> ExampleRun(Config(variants=("nope",)), "demo", known=("none",))
        Traceback (most recent call last):
        ...
        ValueError: unknown variants ['nope']; choose from ('none',)
    """

    def __init__(self, cfg: EDASConfig, name: str, *, known: Sequence[str]) -> None:
        if unknown := set(cfg.variants) - set(known):
            raise ValueError(f"unknown variants {sorted(unknown)}; choose from {tuple(known)}")
        self.cfg = cfg
        self.output_dir = Path(cfg.output_dir)
        self.stages, self.logger = start_run(cfg, name)
        self._start = time.perf_counter()

    def dataset(self, build: Callable[[], TensorDictBase]) -> TensorDict:
        """The offline dataset, built once (stage ``dataset``, memory-mapped)."""
        return self.stages.run("dataset", build, kind="tensordict")

    def learn_bounds(
        self,
        data: TensorDictBase,
        *,
        state_keys: Sequence[NestedKey],
        objective: str = "equivariance",
        scale_key: str | None = None,
        tolerance: str = "shared",
        ablation: str | None = "entropy",
        prefix: str = "",
        log: bool = True,
    ) -> dict[str, Any]:
        """Steps 1 and 2 with the run's budgets, seed and ``lambda_e``
        (:func:`~torchrl_edas.experiments.pipeline.learn_bounds`); ``log=False`` keeps the
        fit out of the logger (a comparison fit)."""
        cfg = self.cfg
        return learn_bounds(
            self.stages,
            data,
            state_keys=state_keys,
            dynamics_steps=cfg.dynamics_steps,
            bound_steps=cfg.bound_steps,
            objective=objective,
            lambda_e=cfg.lambda_e,
            scale_key=scale_key,
            tolerance=tolerance,
            ablation=ablation,
            prefix=prefix,
            seed=cfg.seed,
            logger=self.logger if log else None,
            progress=cfg.progress,
        )

    def certify(
        self,
        data: TensorDictBase,
        fit: Mapping[str, Any],
        held_out: Callable[[], TensorDictBase],
        *,
        periods: Mapping[NestedKey, Sequence[float | None]] | None = None,
        support_dims: Sequence[int] | None = None,
        support_width: float = 0.25,
        support_goals: Mapping[NestedKey, Sequence[int]] | None = None,
    ) -> dict[str, Any]:
        """The learned bounds of ``fit`` (:meth:`learn_bounds`' result) certified on the
        transitions ``held_out()`` builds, with an ensemble of ``cfg.ensemble`` dynamics models
        (:func:`~torchrl_edas.experiments.pipeline.certify_learned`); ``"use"`` holds the
        bounds ``cfg.bounds`` chooses (``cfg``: a :class:`CertifiedConfig`)."""
        cfg = self.cfg
        if not isinstance(cfg, CertifiedConfig):
            raise TypeError(f"certify needs a CertifiedConfig, got {type(cfg).__name__}")
        if cfg.bounds not in ("certified", "learned"):
            raise ValueError(f"bounds must be 'certified' or 'learned', got {cfg.bounds!r}")
        out = certify_learned(
            self.stages,
            held_out(),
            fit["bounds"],
            fit["model"],
            data,
            ensemble=cfg.ensemble,
            dynamics_steps=cfg.dynamics_steps,
            periods=periods,
            support_dims=support_dims,
            support_width=support_width,
            support_goals=support_goals,
            seed=cfg.seed,
            progress=cfg.progress,
        )
        return {**out, "use": out["bounds"] if cfg.bounds == "certified" else fit["bounds"]}

    def train(
        self,
        data: TensorDictBase,
        variants: Mapping[str, Variant],
        evaluators: Mapping[str, Callable],
        *,
        in_keys: Sequence[NestedKey],
        goal_keys: Mapping[NestedKey, NestedKey],
        reward_fn: Callable,
        distance_bins: Sequence[float] = (),
        **keys: NestedKey,
    ) -> dict[str, dict[str, dict[str, float]]]:
        """Step 3 for the variants ``cfg.variants`` names, in that order, then evaluation
        (``keys``: the relabelling's ``achieved_key`` and ``goal_key``)."""
        cfg = self.cfg
        return train_variants(
            self.stages,
            data,
            {name: variants[name] for name in cfg.variants},
            evaluators,
            training=cfg.training(),
            in_keys=in_keys,
            goal_keys=goal_keys,
            reward_fn=reward_fn,
            seed=cfg.seed,
            train_seed=cfg.train_seed,
            logger=self.logger,
            distance_bins=distance_bins,
            workers=cfg.variant_workers(),
            **keys,
            progress=cfg.progress,
        )

    def finish(
        self,
        *,
        variants: dict[str, dict[str, dict[str, float]]],
        bounds: TranslationBounds,
        **extra: Any,
    ) -> dict:
        """Writes ``results.json`` (:func:`~torchrl_edas.experiments.results.results_document`
        plus ``extra``), prints the table and the claims, and returns the document."""
        results = results_document(
            variants=variants,
            bounds=bounds.to_dict(),
            timings={**self.stages.timings, "total": time.perf_counter() - self._start},
            config=dataclasses.asdict(self.cfg),
            seed=self.cfg.seed,
            resumed=self.stages.resumed,
            **extra,
        )
        write_results(self.output_dir, results)
        return results
