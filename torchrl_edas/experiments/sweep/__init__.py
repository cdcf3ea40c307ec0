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
    <output_dir>/runs/<run id>.json                       each run's record, from its start
    <output_dir>/sweep.json                               the grid, the runs, stage seconds

:func:`run_sweep` runs the cells as Ray tasks (``engine="ray"``: a local Ray instance, or
the cluster at ``address``; a task whose worker dies is retried) or one after another in
this process (``engine="serial"``, no Ray needed). Ray is an optional extra
(``pip install "torchrl_edas[sweep]"``); the aggregates are
:mod:`torchrl_edas.experiments.aggregate`'s.

Each task is built from its :class:`~torchrl_edas.experiments.recipes.TaskRecipe`
(:data:`~torchrl_edas.experiments.recipes.RECIPES`), as the examples build it. The parts:
:mod:`.config` (:class:`SweepConfig`, :func:`sweep_training`, :class:`Cell`, :func:`grid`,
:data:`VARIANTS`, :data:`REFUSED`),
:mod:`.cells` (:func:`run_shared`, :func:`run_cell`) and :mod:`.engines`
(:func:`run_sweep`), :mod:`.cluster` (:func:`ray_init`, :func:`~.cluster.check_address`).
"""

from torchrl_edas.experiments.sweep.cells import run_cell, run_shared
from torchrl_edas.experiments.sweep.cluster import ray_init
from torchrl_edas.experiments.sweep.config import (
    REFUSED,
    VARIANTS,
    Cell,
    SweepConfig,
    grid,
    sweep_training,
)
from torchrl_edas.experiments.sweep.engines import run_sweep

__all__ = [
    "REFUSED",
    "VARIANTS",
    "Cell",
    "SweepConfig",
    "grid",
    "ray_init",
    "run_cell",
    "run_shared",
    "run_sweep",
    "sweep_training",
]
