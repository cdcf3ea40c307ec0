"""How a sweep's cells run: one after another here, or as Ray tasks (:func:`run_sweep`),
and the ``sweep.json`` record of each run."""

from __future__ import annotations

import contextlib
import json
import sys
import time
import traceback
from pathlib import Path

from tqdm.auto import tqdm

from torchrl_edas.experiments.config import resolve_workers
from torchrl_edas.experiments.files import write_json
from torchrl_edas.experiments.stages import stage_seconds
from torchrl_edas.experiments.sweep.cells import run_cell, run_shared
from torchrl_edas.experiments.sweep.cluster import ray_init
from torchrl_edas.experiments.sweep.config import Busy, Cell, SweepConfig, _check_done, grid

__all__ = ["run_sweep"]


def run_sweep(cfg: SweepConfig) -> dict:
    """Runs every cell of ``cfg``'s grid that has no ``result.json`` yet; writes and returns
    ``sweep.json``. A ``result.json`` made with other settings (``--train.steps``, say) is
    refused, naming the fields, before anything runs; so is a field the grid decides
    (:data:`~torchrl_edas.experiments.sweep.config.REFUSED`, :meth:`SweepConfig.check`).

    ``sweep.json`` holds the grid, ``stage_seconds`` (the compute time of every stage its
    cells and shared stages hold, whichever run computed them: what one process would take
    for the grid) and one record per call of a grid in that folder (a resumed sweep adds
    one): its wall time, each cell's seconds (the sum over the cells and
    shared stages it computed is what one process would have taken for them, measured while
    the others ran beside them), the cells it computed and the ones it found done, its
    failures (``{cell name: the error}``) and the cells it skipped as ``busy`` (another run
    held them: ``{cell name: why}``). A failure stops no other cell. A damaged
    ``result.json`` is named and its cell computed again.

    ``not_done`` (``{cell name: why, in one line}``) holds every cell of the grid that has no
    whole result when the run ends (a busy cell that the other run finished meanwhile is
    done); each is printed. Empty: every cell is done (the example exits 0 only then).
    """
    cells = grid(cfg)
    root = Path(cfg.output_dir)
    root.mkdir(parents=True, exist_ok=True)
    done = _check_done(cfg, cells)
    todo = [c for c in cells if c not in done]
    start = time.perf_counter()
    run = _serial if cfg.engine == "serial" or not todo else _on_ray  # nothing to do: no Ray
    results, shared_seconds, failures, busy = run(cfg, todo)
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
        "busy": busy,
    }
    summary = {
        "grid": {f: list(getattr(cfg, f)) for f in ("tasks", "variants", "learners", "seeds")},
        "cells": len(cells),
        "stage_seconds": _stage_seconds(root, cells),
    }
    record["grid"] = summary["grid"]
    finished = set(_check_done(cfg, cells, quiet=True))
    why = {**{n: f"failed: {_last_line(e)}" for n, e in failures.items()},
           **{n: f"busy: {_last_line(e)}" for n, e in busy.items()}}  # fmt: skip
    summary["not_done"] = {
        c.name: why.get(c.name, f"no whole {c.name}/result.json")
        for c in cells
        if c not in finished
    }
    path = root / "sweep.json"
    earlier = json.loads(path.read_text()) if path.exists() else {}
    # Every run is kept, each with the grid it ran: a wider grid's run adds to the record of
    # the narrower one's (its wall time and compute stay quoted), it does not replace it.
    runs = [{"grid": earlier.get("grid"), **r} for r in earlier.get("runs", [])]
    summary["runs"] = [*runs, record]
    write_json(path, summary)
    if summary["not_done"]:
        print(f"{len(summary['not_done'])} of {len(cells)} cells not done:", file=sys.stderr)
        for name, reason in summary["not_done"].items():
            print(f"  {name}: {reason}", file=sys.stderr)
    return summary


def _last_line(error: str) -> str:
    """A traceback's last line: the exception and its message."""
    return error.strip().splitlines()[-1]


def _stage_seconds(root: Path, cells: list[Cell]) -> float:
    """The compute time of every stage the grid's cells and shared folders hold, as each
    stage recorded it when computed (in whichever run): what one process would take for the
    whole grid."""
    folders = {c.folder(root) for c in cells} | {c.shared(root) for c in cells}
    return sum(seconds for folder in folders for seconds in stage_seconds(folder).values())


def _serial(cfg: SweepConfig, todo: list[Cell]) -> tuple[dict, dict, dict, dict]:
    results, shared, failures, busy = {}, {}, {}, {}
    for cell in tqdm(todo, desc="cells", disable=not cfg.progress):
        pair = (cell.task, cell.seed)
        try:
            if pair not in shared:
                shared[pair] = run_shared(cfg, *pair)
            results[cell.name] = run_cell(cfg, cell)
        except Busy as err:
            busy[cell.name] = str(err)
        except Exception:
            failures[cell.name] = traceback.format_exc()
    return results, {f"{t}/seed-{s}": v for (t, s), v in shared.items()}, failures, busy


def _on_ray(cfg: SweepConfig, todo: list[Cell]) -> tuple[dict, dict, dict, dict]:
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
        results, failures, busy = {}, {}, {}
        bar = tqdm(total=len(todo), desc="cells", disable=not cfg.progress)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            cell = pending.pop(ready[0])
            try:
                results[cell.name] = ray.get(ready[0])
            except Busy as err:  # Ray's task error is also an instance of its cause
                busy[cell.name] = str(getattr(err, "cause", err))
            except ray.exceptions.RayError as err:
                failures[cell.name] = str(err)
            bar.set_postfix_str(f"{len(failures)} failed" if failures else cell.name)
            bar.update()
        bar.close()
        shared_seconds = {}
        for (task, seed), ref in shared.items():
            with contextlib.suppress(ray.exceptions.RayError):  # its cells' failures say why
                shared_seconds[f"{task}/seed-{seed}"] = ray.get(ref)
        return results, shared_seconds, failures, busy
    finally:
        if local:
            ray.shutdown()


def _cell_after_shared(cfg: SweepConfig, cell: Cell, shared_seconds: float) -> dict:
    """:func:`run_cell`, as a Ray task whose argument is its shared stages' task."""
    return run_cell(cfg, cell)
