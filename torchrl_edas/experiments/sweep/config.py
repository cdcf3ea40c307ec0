"""A sweep's grid: its settings (:class:`SweepConfig`), its cells (:class:`Cell`,
:func:`grid`), and what each cell's numbers depend on, as its folder records it."""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
from pathlib import Path
from typing import Any, ClassVar

from torchrl_edas.experiments.config import CertifiedConfig, example_training
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.stages import MANIFEST, check_manifest, config_differences
from torchrl_edas.experiments.sweep.cluster import check_address
from torchrl_edas.experiments.training import LEARNERS, TrainConfig

VARIANTS = ("none", "edas", "edas_learned", "edas_valid", "oracle")
# Learners whose policy imitates the data's actions toward the data's goals: relabelled goals
# would ask them to imitate moving at the goal itself (the examples' bc_relabel_ratio).
_IMITATION = ("bc", "bc_mse")
RESULT = "result.json"

__all__ = ["REFUSED", "VARIANTS", "Busy", "Cell", "SweepConfig", "grid", "sweep_training"]


def sweep_training(**changes: Any) -> TrainConfig:
    """The sweep's training: the examples' (:func:`example_training`: half the goals
    relabelled) at 1,500 steps (Point Mass's example budget, for every task: Reacher's
    example trains 3,000 steps at 256 x 256), with ``changes``. The grid's learners set each
    cell's ``learner``; bc and bc_mse relabel none (they imitate the data's own goals).

    Examples:
        >>> sweep_training().steps, sweep_training(lr=1e-3).relabel_ratio
        (1500, 0.5)
    """
    return example_training(**{"steps": 1500, **changes})


@dataclasses.dataclass
class SweepConfig(CertifiedConfig):
    """A grid of offline policies: tasks x variants x learners x seeds (docs/results.md).

    The examples' settings (:class:`~torchrl_edas.experiments.config.CertifiedConfig`), each
    with one home: the budgets of steps 1 and 2 and the certification at the top
    (``--dynamics-steps``, ``--held-out``, ...), the policies' training in ``train``
    (``--train.steps``, ``--train.num-cells``, ``--train.fast``, ...), with the sweep's own
    defaults where they differ (1,500 training steps, 50 evaluation episodes, each task's
    own evaluation steps). The fields the grid decides (:data:`REFUSED`: ``seed``,
    ``train_seed``, ``train.learner``, ``bounds``) are refused by :meth:`check` when set.

    Examples:
        >>> SweepConfig().train.steps, SweepConfig().held_out
        (1500, 20)
        >>> SweepConfig(bounds="learned").check()  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: bounds='learned' means nothing in a sweep: the variants name the bounds ...
    """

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
    """A running Ray cluster to use (ray.init's address, e.g. 127.0.0.1:6379): one on
    loopback (127.0.0.0/8, ::1, localhost; ``auto`` where RAY_ADDRESS or the last `ray start`
    is one) unless --allow-remote; None: a local Ray instance of `workers` CPUs, bound to
    127.0.0.1, started and stopped here."""
    allow_remote: bool = False
    """Join a Ray off this machine (an --address that is not loopback, or
    RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=1): refused without it; with it, a warning says what
    that exposes."""
    workers: int = 0
    """CPUs of the local Ray instance, one cell each (0: the CPU cores this process may use)."""
    retries: int = 3
    """Times a cell whose worker died (killed, node lost) is run again; a cell that raises is
    not retried (it would raise again): it is reported as a failure."""
    train: TrainConfig = dataclasses.field(default_factory=lambda: sweep_training())
    """Every cell's training (TrainConfig's fields: ``--train.steps``, ``--train.batch-size``,
    ``--train.lr``, ``--train.num-cells``, ``--train.relabel-ratio``, ``--train.fast``, ...),
    the same for every task and learner; its ``learner`` is the grid's (``--learners``).
    Relabelling is that of the learners with a critic (crr, iql, td3bc, cql); bc and bc_mse
    imitate the data's own goals (0). ``--train.no-fast``: CRR's critics under ``vmap`` and
    multi-tensor Adam instead of the default loop and fused kernel (slower on a CPU, rounded
    differently: networks equal to float32 rounding, not bit for bit)."""
    eval_episodes: int = 50
    """Evaluation episodes per split."""
    eval_steps: int | None = None
    """Steps per evaluation episode (None: each task recipe's, e.g. 300 for Point Mass,
    100 for Reacher, the env's episode length for a maze)."""
    augment_p: float = 1.0
    """The share of each batch that EDAS cells translate (EquivariantAugment's p; the rest
    passes as stored, as training on original + augmented data does)."""

    QUICK: ClassVar[dict[str, Any]] = {
        # The examples' quick budgets, with each task's evaluation steps and fewer episodes.
        **{k: v for k, v in CertifiedConfig.QUICK.items() if k != "eval_steps"},
        "eval_episodes": 2,
    }

    # The fields a cell's numbers depend on, by stage: what its folder's config records (a
    # nested field named with a dot). Every training setting but the learner, which the cell
    # names.
    SHARED: ClassVar[tuple[str, ...]] = (
        "num_trajectories",
        "dynamics_steps",
        "bound_steps",
        "lambda_e",
        "held_out",
        "ensemble",
    )
    TRAINING: ClassVar[tuple[str, ...]] = (
        *(f"train.{f.name}" for f in dataclasses.fields(TrainConfig) if f.name != "learner"),
        "eval_episodes",
        "eval_steps",
        "augment_p",
    )

    def check(self) -> None:
        """Raises a ValueError, in one line naming the field and what it allows, for the first
        unknown, empty or repeated task, variant, learner or seed, a negative seed, a budget
        below 1 (``train.steps``, ``eval_episodes``, ...), an ``augment_p`` outside [0, 1], an
        unknown engine, an ``address`` off this machine without ``allow_remote``
        (:func:`~torchrl_edas.experiments.sweep.cluster.check_address`), a grid with no cell,
        an ``output_dir`` that cannot be a folder, or the first field of :data:`REFUSED` set
        away from its default: before any work is done.

        Examples:
            >>> SweepConfig(learners=("crr", "ppo")).check()  # doctest: +ELLIPSIS
            Traceback (most recent call last):
            ...
            ValueError: unknown learners ['ppo']; choose from ('crr', 'bc', ...)
            >>> SweepConfig(train=sweep_training(learner="iql")).check()  # doctest: +ELLIPSIS
            Traceback (most recent call last):
            ...
            ValueError: train.learner='iql' means nothing in a sweep: the grid names ...
            >>> SweepConfig(seeds=(0, 0)).check()
            Traceback (most recent call last):
            ...
            ValueError: seeds (0, 0) name 0 more than once; name each once
            >>> SweepConfig(address="ray://10.1.2.3:10001").check()  # doctest: +ELLIPSIS
            Traceback (most recent call last):
            ...
            ValueError: address='ray://10.1.2.3:10001' is off this machine (10.1.2.3 is not ...
        """
        for name, given, known in (
            ("tasks", self.tasks, tuple(RECIPES)),
            ("variants", self.variants, VARIANTS),
            ("learners", self.learners, LEARNERS),
            ("seeds", self.seeds, None),
        ):
            allowed = "integers >= 0" if known is None else f"from {known}"
            if not given:
                raise ValueError(f"{name} is empty; name one or more, {allowed}")
            if twice := sorted({g for g in given if given.count(g) > 1}, key=given.index):
                raise ValueError(
                    f"{name} {tuple(given)} name {', '.join(map(str, twice))} more than once; "
                    "name each once"
                )
            if known is None:
                if negative := [g for g in given if g < 0]:
                    raise ValueError(f"seeds {negative} are negative; choose {allowed}")
            elif unknown := [g for g in given if g not in known]:
                raise ValueError(f"unknown {name} {unknown}; choose {allowed}")
        _check_budgets(self)
        if self.engine not in ("ray", "serial"):
            raise ValueError(f"engine must be 'ray' or 'serial', got {self.engine!r}")
        if self.engine == "serial" and self.address is not None:
            raise ValueError(f"address={self.address!r} needs engine='ray'")
        if self.engine == "ray":
            check_address(self.address, allow_remote=self.allow_remote)
        default = type(self)()
        for name, why in REFUSED.items():
            if (value := _value(self, name)) != (was := _value(default, name)):
                raise ValueError(
                    f"{name}={value!r} means nothing in a sweep: {why}; leave it at its "
                    f"default {was!r}"
                )
        if not _cells(self):
            raise ValueError(
                f"the grid has no cell: variants {list(self.variants)} apply to none of tasks "
                f"{list(self.tasks)} (oracle: a task with a known symmetry; edas_learned: one "
                "that certifies; edas_valid: a maze); add a variant or a task"
            )
        _check_output_dir(self.output_dir)


class Busy(RuntimeError):
    """A cell (or its shared stages) that another run holds (its folder's lock): skipped by
    this run and reported as busy, not as a failure; a later run finds it done."""


# The fields check bounds below, with their least value (None allowed where the field's
# type allows it).
_AT_LEAST = {
    "num_trajectories": 1, "dynamics_steps": 1, "bound_steps": 1, "held_out": 1,
    "ensemble": 1, "train.steps": 1, "train.batch_size": 1, "eval_episodes": 1,
    "eval_steps": 1, "num_threads": 1, "workers": 0, "retries": 0,
}  # fmt: skip


def _check_budgets(cfg: SweepConfig) -> None:
    for name, least in _AT_LEAST.items():
        value = _value(cfg, name)
        if value is not None and value < least:
            raise ValueError(f"{name} must be an integer >= {least}, got {value}")
    if not cfg.train.num_cells or min(cfg.train.num_cells) < 1:
        raise ValueError(
            f"train.num_cells must be one or more integers >= 1, got {cfg.train.num_cells}"
        )
    if not 0.0 <= cfg.augment_p <= 1.0:
        raise ValueError(f"augment_p must be in [0, 1], got {cfg.augment_p}")


def _check_output_dir(output_dir: str) -> None:
    """Raises if ``output_dir``, or the nearest of its parents that exists, is not a folder."""
    path = Path(output_dir)
    at = next((p for p in (path, *path.parents) if p.exists()), None)
    if at is not None and not at.is_dir():
        what = "is a file" if at == path else f"is below the file {at}"
        raise ValueError(
            f"output_dir={output_dir!r} {what}, not a folder; choose another --output-dir"
        )


REFUSED: dict[str, str] = {
    "seed": "the grid's seeds (--seeds) seed each cell",
    "train_seed": "the grid's seeds (--seeds) seed each cell's training too",
    "train.learner": "the grid names the learners (--learners)",
    "bounds": "the variants name the bounds (--variants edas: the task's, certified where it "
    "certifies; edas_learned: as learned)",
}
"""The fields of the examples' config that a sweep's grid decides, and what decides each:
:meth:`SweepConfig.check` refuses them set away from their defaults."""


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
    return _cells(cfg)


def _cells(cfg: SweepConfig) -> list[Cell]:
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


def _value(cfg: Any, name: str) -> Any:
    """``cfg``'s field ``name``, a nested one named with dots (``"train.steps"``)."""
    return functools.reduce(getattr, name.split("."), cfg)


def _settings(cfg: SweepConfig, fields: tuple[str, ...]) -> dict:
    return {f: _value(cfg, f) for f in fields}


def _defaults(cfg: SweepConfig) -> dict:
    """The default of every recorded field (:attr:`SweepConfig.SHARED`, ``TRAINING``), as a
    file gives it back: what a folder made before that field was recorded computed with."""
    fields = cfg.SHARED + cfg.TRAINING
    return json.loads(json.dumps(_settings(type(cfg)(), fields)))


def _cell_config(cfg: SweepConfig, cell: Cell) -> dict:
    """What a cell's numbers depend on, as its folder and its ``result.json`` record it."""
    config = {**dataclasses.asdict(cell), **_settings(cfg, cfg.SHARED + cfg.TRAINING)}
    return json.loads(json.dumps(config))  # tuples as the lists a file gives back


def _read_result(cell: Cell, root: str | Path) -> tuple[dict | None, str | None]:
    """``(result, None)`` for a cell whose ``result.json`` is whole, ``(None, what is wrong)``
    for a damaged one, ``(None, None)`` where it has none.

    Whole: its files match the cell's ``manifest.json`` (:func:`write_manifest`'s, made with
    the result by :func:`_write_result`) and it is a result of this cell. A result from
    before cells had a manifest is taken as whole when it parses and names this cell.
    """
    folder = cell.folder(root)
    if not (folder / RESULT).exists():
        return None, None
    if (folder / MANIFEST).exists() and (problem := check_manifest(folder)) is not None:
        return None, problem
    try:
        result = json.loads((folder / RESULT).read_text())
    except (OSError, ValueError) as err:
        return None, f"{RESULT} does not parse ({type(err).__name__}: {err})"
    if not isinstance(result, dict) or (missing := [k for k in _KEYS if k not in result]):
        return None, f"{RESULT} lacks {missing if isinstance(result, dict) else list(_KEYS)}"
    if result["cell"] != dataclasses.asdict(cell):
        return None, f"{RESULT} is the result of another cell ({result['cell']})"
    return result, None


# What the aggregates read of a result (the oldest results record no config).
_KEYS = ("cell", "returns")


def _check_done(cfg: SweepConfig, cells: list[Cell], *, quiet: bool = False) -> list[Cell]:
    """The cells of ``cells`` that have a whole ``result.json`` of this config; a damaged one
    is named (its path, what is wrong) unless ``quiet``, and is not done; raises naming the
    fields if one was made with other settings (a sweep never mixes two configs)."""
    done = []
    for cell in cells:
        path = cell.folder(cfg.output_dir) / RESULT
        result, problem = _read_result(cell, cfg.output_dir)
        if problem is not None and not quiet:
            print(
                f"cell {cell.name} at {path} is damaged: {problem}; computing it again",
                file=sys.stderr,
                flush=True,
            )
        if result is None:
            continue
        # Results written before the config was recorded in them carry none to compare.
        old = result.get("config")
        new = _cell_config(cfg, cell)
        if old is not None and (differ := config_differences(old, new, _defaults(cfg))):
            # A cell recorded when the training settings were flat fields (steps, not
            # train.steps): named, since its task's shared stages still match.
            flat = [f for f in differ if f in old and f"train.{f}" in new]
            hint = f" ({flat} are train.{{name}} now; the shared stages still match)"
            raise ValueError(
                f"{path} was computed with other settings (fields {differ} differ)"
                f"{hint if flat else ''}; choose another --output-dir or delete that folder"
            )
        done.append(cell)
    return done
