"""A sweep's grid: its settings (:class:`SweepConfig`), its cells (:class:`Cell`,
:func:`grid`), and what each cell's numbers depend on, as its folder records it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, ClassVar

from torchrl_edas.experiments.config import ExperimentConfig
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.stages import config_differences, field_defaults
from torchrl_edas.experiments.training import LEARNERS

VARIANTS = ("none", "edas", "edas_learned", "edas_valid", "oracle")
# Learners whose policy imitates the data's actions toward the data's goals: relabelled goals
# would ask them to imitate moving at the goal itself (the examples' bc_relabel_ratio).
_IMITATION = ("bc", "bc_mse")
RESULT = "result.json"

__all__ = ["VARIANTS", "Cell", "SweepConfig", "grid"]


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
    """Held-out trajectories (the seed tree's ``held_out`` child) that certify the bounds."""
    ensemble: int | None = None
    """Dynamics models that certify the bounds (None: each task recipe's)."""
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
            ("tasks", self.tasks, tuple(RECIPES)),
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
        if variant != "oracle" or RECIPES[task].oracle is not None
        if variant != "edas_learned" or RECIPES[task].certify
        if variant != "edas_valid" or RECIPES[task].support_dims is not None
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
