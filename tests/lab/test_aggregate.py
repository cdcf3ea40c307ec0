"""Aggregates that reproduce: each row's bootstrap seeded from its own name, whatever else the
grid holds, and tables that say when an IQM is a plain mean."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from _cells import cell_result
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_edas.experiments.aggregate import MEAN_MARK, MEAN_NOTE, aggregate, summary_markdown

pytest.importorskip("rliable")

TASKS, LEARNERS, VARIANTS = ("a", "b"), ("bc", "crr"), ("edas", "none")
KEYS = [(t, lr, v) for t in TASKS for lr in LEARNERS for v in VARIANTS]


def grid_results(keys, seeds=6) -> list[dict]:
    """Distinct scores per cell, the same for a key whichever other keys are in the grid."""
    out = []
    for t, lr, v in keys:
        rng = np.random.default_rng(KEYS.index((t, lr, v)))
        test, train = rng.random(seeds), rng.random(seeds)
        out += [cell_result(t, lr, v, s, float(test[s]), float(train[s])) for s in range(seeds)]
    return out


def by_name(agg: dict) -> dict:
    """Every row of ``agg`` by (split, what, task, learner, variant)."""
    out = {}
    for split, parts in agg.items():
        for what in ("cells", "improvement", "overall"):
            for r in parts[what]:
                out[(split, what, r["task"], r["learner"], r["variant"])] = r
        for name, profile in parts["profiles"].items():
            if name != "taus":
                out[(split, "profile", name)] = profile
    return out


def test_a_rows_interval_is_the_same_with_or_without_the_grids_other_cells():
    crr = [k for k in KEYS if k[1] == "crr"]
    base = aggregate(grid_results(crr), reps=50)
    alone = by_name(base)
    # bc sorts before crr: a generator drawn in the grid's order would shift crr's draws.
    wider = by_name(aggregate(grid_results(KEYS), reps=50))
    assert alone and all(wider[name] == row for name, row in alone.items())
    # The overall rows and the profiles are over every task: a third task moves them, but
    # not the per-task rows, whose scores are unchanged.
    extra = [cell_result("c", lr, v, s, 0.5) for lr in LEARNERS for v in VARIANTS for s in range(6)]
    third = by_name(aggregate(grid_results(crr) + extra, reps=50))
    per_task = [n for n in alone if n[1] in ("cells", "improvement") and n[2] != "all"]
    assert per_task and all(third[n] == alone[n] for n in per_task)
    assert aggregate(grid_results(crr), reps=50, seed=1) != base


@functools.cache
def full_grid(reps: int) -> dict:
    return by_name(aggregate(grid_results(KEYS), reps=reps))


@settings(max_examples=10, deadline=None)
@given(kept=st.sets(st.sampled_from(KEYS), min_size=1))
def test_every_row_of_a_sub_grid_has_the_full_grids_interval(kept):
    full = full_grid(reps=20)
    sub = aggregate(grid_results(sorted(kept)), reps=20)
    for name, row in by_name(sub).items():
        _, what, *rest = name
        # Rows of one task's cells hold the same scores in both grids; over all tasks (and in
        # the profiles) the sub-grid's rows hold other scores.
        if what in ("cells", "improvement") and rest[0] != "all":
            assert row == full[name], name


def test_aggregate_leaves_numpys_global_generator_as_it_was():
    np.random.seed(123)  # noqa: NPY002
    state = np.random.get_state()  # noqa: NPY002
    aggregate(grid_results(KEYS[:2]), reps=50)
    after = np.random.get_state()  # noqa: NPY002
    assert np.array_equal(state[1], after[1]) and state[2:] == after[2:]


def test_a_table_marks_the_iqm_of_fewer_than_4_runs_as_a_mean():
    results = [cell_result("a", "crr", v, s, 0.1 * s + (v == "edas")) for v in VARIANTS
               for s in range(3)]  # fmt: skip
    results += [cell_result("b", "crr", v, s, 0.2 * s) for v in VARIANTS for s in range(4)]
    agg = aggregate(results, reps=100)
    cells = {(r["task"], r["variant"]): r for r in agg["test"]["cells"]}
    assert cells[("a", "none")]["runs"] == 3 and cells[("b", "none")]["runs"] == 4
    assert cells[("a", "none")]["iqm"] == pytest.approx(0.1)  # the mean of 0, 0.1, 0.2
    assert cells[("b", "none")]["iqm"] == pytest.approx(0.3)  # the middle two of 0 to 0.6
    # Over all tasks: seeds 0 to 2 of both tasks, 6 runs, an IQM.
    assert {r["runs"] for r in agg["test"]["overall"]} == {6}
    md = summary_markdown(agg)
    tables = md.split("**")[1:]
    a, b, everything = (tables[i + 1] for i in (0, 2, 4))
    assert f"| crr | 0.10{MEAN_MARK} [" in a and MEAN_NOTE in a
    assert MEAN_MARK not in b and MEAN_MARK not in everything
    assert md.count(MEAN_NOTE) == 1


def test_a_seed_that_is_not_an_int_is_refused_in_one_line():
    with pytest.raises(TypeError, match=r"aggregate's seed must be an int, got 0\.5"):
        aggregate(grid_results(KEYS[:1]), seed=0.5)


def test_a_run_whose_cells_were_all_busy_is_listed_in_the_sweeps_line():
    results = [cell_result("a", "crr", "none", s, 0.1 * s) for s in range(2)]
    grid = {"tasks": ["a"], "variants": ["none"], "learners": ["crr"], "seeds": [0, 1]}
    run = {"engine": "serial", "address": None, "workers": None, "grid": grid, "failures": {},
           "busy": {}, "wall_seconds": 20.0, "single_process_seconds": 18.0}  # fmt: skip
    sweep = {"grid": grid, "cells": 2, "stage_seconds": 18.0, "runs": [
        {**run, "computed": ["a/seed-0/crr-none", "a/seed-1/crr-none"]},
        {**run, "computed": [], "wall_seconds": 3.0, "single_process_seconds": 0.0,
         "busy": {"a/seed-1/crr-none": "in use by another run"}},
        {**run, "computed": [], "wall_seconds": 1.0, "single_process_seconds": 0.0},
    ]}  # fmt: skip
    line = summary_markdown(aggregate(results, reps=20), sweep=sweep).splitlines()[0]
    assert "2 runs: 2 computed in 20 s wall" in line
    assert "0 computed in 3 s wall on one process (0 s of" in line
    assert line.endswith("0 failed, 1 busy (held by another run).")
