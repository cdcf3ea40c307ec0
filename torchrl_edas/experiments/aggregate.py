"""A sweep's results as the field reports them: rliable's aggregates (Agarwal et al., 2021).

Per task, learner and variant the interquartile mean (IQM) of the normalized returns over
seeds, with a 95% stratified-bootstrap confidence interval; per task and learner the
probability that EDAS improves on no augmentation (a run of one beating a run of the other);
the same over all tasks at once (tasks as the bootstrap's strata); and performance profiles
(the share of runs above each return). Tables and figures for docs/results.md are written
from these numbers (:func:`write_summary`), never typed by hand. Needs the ``sweep`` extra
(rliable).
"""

from __future__ import annotations

import contextlib
import json
import re
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_edas.experiments.files import write_json

__all__ = ["aggregate", "collect", "summary_markdown", "update_results_page", "write_summary"]

SPLITS = ("test", "train")
TAUS = np.linspace(0.0, 1.0, 21)


def collect(output_dir: str | Path, grid: dict | None = None) -> list[dict]:
    """Every finished cell's ``result.json`` in the sweep folder ``output_dir``, in path order
    (``<task>/seed-<s>/<learner>-<variant>/result.json``); with ``grid`` (``sweep.json``'s:
    ``{"tasks", "seeds", "learners", "variants"}``) only the cells of that grid, so cells a
    wider earlier sweep left in the folder do not enter its tables."""
    out = []
    for path in sorted(Path(output_dir).glob("*/seed-*/*/result.json")):
        result = json.loads(path.read_text())
        cell = result["cell"]
        if grid is None or all(
            cell[field] in grid[f"{field}s"] for field in ("task", "seed", "learner", "variant")
        ):
            out.append(result)
    return out


def _rliable():
    try:
        from rliable import library, metrics
    except ImportError as err:
        raise ImportError('aggregates need rliable: pip install "torchrl_edas[sweep]"') from err
    return library, metrics


@contextlib.contextmanager
def _numpy_seed(seed: int) -> Iterator[None]:
    # rliable's performance profiles and its paired bootstrap (probability of improvement)
    # draw from numpy's global generator whatever random_state says: seeded here, and given
    # back as it was, so the same results give the same intervals.
    state = np.random.get_state()  # noqa: NPY002
    np.random.seed(seed)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def _scores(results: Sequence[dict], split: str) -> dict[tuple[str, str, str], dict[int, float]]:
    """``{(task, learner, variant): {seed: normalized return on split}}``."""
    out: dict[tuple[str, str, str], dict[int, float]] = {}
    for r in results:
        c = r["cell"]
        value = r["returns"][split]["normalized_return"]
        out.setdefault((c["task"], c["learner"], c["variant"]), {})[c["seed"]] = value
    return out


def aggregate(
    results: Sequence[dict], *, reps: int = 2000, seed: int = 0, baseline: str = "none"
) -> dict[str, Any]:
    """rliable's aggregates of ``results`` (:func:`collect`'s), for each split.

    Returns:
        ``{split: {"cells": [{"task", "learner", "variant", "seeds", "iqm", "ci"}],
        "improvement": [{"task", "learner", "variant", "p", "ci"}], "overall": [...]
        (the same two over all tasks, ``task: "all"``), "profiles": {"taus", "<learner>/
        <variant>": {"profile", "ci"}}}}``. ``improvement`` is P(variant > ``baseline``)
        for every other variant; "overall" rows only use the seeds every task has.

    Examples:
        >>> cells = [{"cell": {"task": "t", "learner": "crr", "variant": v, "seed": s},
        ...           "returns": {split: {"normalized_return": r + s / 10} for split in SPLITS}}
        ...          for v, r in (("none", 0.1), ("edas", 0.5)) for s in range(3)]
        >>> agg = aggregate(cells, reps=200)
        >>> [(row["variant"], round(row["iqm"], 2)) for row in agg["test"]["cells"]]
        [('edas', 0.6), ('none', 0.2)]
        >>> agg["test"]["improvement"][0]["p"]
        1.0
    """
    with _numpy_seed(seed):
        return _aggregate(results, reps=reps, seed=seed, baseline=baseline)


def _aggregate(results: Sequence[dict], *, reps: int, seed: int, baseline: str) -> dict:
    library, metrics = _rliable()
    rng = np.random.RandomState(seed)
    out: dict[str, Any] = {}

    def iqm(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x)])

    def interval(arrays: dict[str, Any], func) -> tuple[dict, dict]:
        with warnings.catch_warnings():
            # arch deprecates the RandomState that rliable hands it; the numbers are the same.
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            return library.get_interval_estimates(arrays, func, reps=reps, random_state=rng)

    for split in SPLITS:
        scores = _scores(results, split)
        tasks = sorted({t for t, _, _ in scores})
        pairs = sorted({(learner, v) for _, learner, v in scores})
        cells, improvement, overall = [], [], []
        for task, learner, variant in sorted(scores):
            by_seed = scores[(task, learner, variant)]
            arr = np.array([by_seed[s] for s in sorted(by_seed)])[:, None]
            point, ci = interval({"x": arr}, iqm)
            cells.append(_row(task, learner, variant, point["x"][0], ci["x"][:, 0], by_seed))
        for task in [*tasks, "all"]:
            for learner, variant in pairs:
                if variant == baseline:
                    continue
                arrays = _arrays(scores, tasks if task == "all" else [task], learner)
                if variant not in arrays or baseline not in arrays:
                    continue
                if task == "all":
                    for v in (variant, baseline):
                        p, c = interval({"x": arrays[v]}, iqm)
                        overall.append(_row("all", learner, v, p["x"][0], c["x"][:, 0]))
                pair = {"p": (arrays[variant], arrays[baseline])}
                point, ci = interval(pair, metrics.probability_of_improvement)
                improvement.append(
                    {"task": task, "learner": learner, "variant": variant,
                     "p": float(np.ravel(point["p"])[0]),
                     "ci": [float(v) for v in np.ravel(ci["p"])]}
                )  # fmt: skip
        everything = {
            f"{learner}/{v}": arr
            for learner, v in pairs
            for arr in [_arrays(scores, tasks, learner).get(v)]
            if arr is not None
        }
        profile, profile_ci = library.create_performance_profile(everything, TAUS, reps=reps)
        profiles = {
            name: {"profile": profile[name].tolist(), "ci": profile_ci[name].tolist()}
            for name in everything
        }
        out[split] = {
            "cells": cells,
            "improvement": improvement,
            "overall": _unique(overall),
            "profiles": {"taus": TAUS.tolist(), **profiles},
        }
    return out


def _row(task, learner, variant, iqm, ci, by_seed=None) -> dict:
    row = {"task": task, "learner": learner, "variant": variant, "iqm": float(iqm)}
    row["ci"] = [float(v) for v in ci]
    if by_seed is not None:
        row["seeds"] = {str(s): by_seed[s] for s in sorted(by_seed)}
    return row


def _unique(rows: list[dict]) -> list[dict]:
    seen = {}
    for row in rows:
        seen.setdefault((row["learner"], row["variant"]), row)
    return [seen[k] for k in sorted(seen)]


def _arrays(scores: dict, tasks: list[str], learner: str) -> dict[str, np.ndarray]:
    """``{variant: [runs, tasks]}`` of ``learner`` over ``tasks``, on the seeds all of them
    have (a variant missing from a task is left out)."""
    out = {}
    for variant in sorted({v for _, lr, v in scores if lr == learner}):
        per_task = [scores.get((t, learner, variant)) for t in tasks]
        if any(p is None for p in per_task):
            continue
        seeds = sorted(set.intersection(*(set(p) for p in per_task)))
        if seeds:
            out[variant] = np.array([[p[s] for p in per_task] for s in seeds])
    return out


def _fmt(row: dict) -> str:
    return f"{row['iqm']:.2f} [{row['ci'][0]:.2f}, {row['ci'][1]:.2f}]"


def summary_markdown(agg: dict, *, sweep: dict | None = None, command: str = "") -> str:
    """The tables of ``agg`` (:func:`aggregate`'s) as markdown: per task, learner x variant
    IQM [95% CI] of the test and train returns and P(variant > none) on test; then the same
    over all tasks."""
    lines = []
    if command:
        lines += [f"Generated by `{command}` from the sweep's `result.json` files.", ""]
    if sweep is not None:
        lines += [_sweep_line(sweep), ""]
    test, train = agg["test"], agg["train"]
    index = {(r["task"], r["learner"], r["variant"]): r for r in test["cells"] + test["overall"]}
    index_train = {
        (r["task"], r["learner"], r["variant"]): r for r in train["cells"] + train["overall"]
    }
    variants = sorted({v for _, _, v in index}, key=lambda v: (v != "none", v))
    others = [v for v in variants if v != "none"]
    tasks = sorted({t for t, _, _ in index if t != "all"})
    # Over one task the strata table would repeat that task's.
    tasks += ["all"] if len(tasks) > 1 else []
    for task in tasks:
        title = "All tasks (tasks as strata)" if task == "all" else f"`{task}`"
        head = [f"test {v}" for v in variants] + [f"P({v} > none), test" for v in others]
        head += [f"train {v}" for v in variants]
        lines += [f"**{title}**: IQM of the normalized return over seeds [95% CI]", ""]
        lines += ["| learner | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
        learners = sorted({lr for t, lr, _ in index if t == task})
        for learner in learners:
            row = [learner]
            row += [_fmt(index[(task, learner, v)]) if (task, learner, v) in index else ""
                    for v in variants]  # fmt: skip
            for v in others:
                match = [
                    r
                    for r in test["improvement"]
                    if (r["task"], r["learner"], r["variant"]) == (task, learner, v)
                ]
                row.append(
                    f"{match[0]['p']:.2f} [{match[0]['ci'][0]:.2f}, {match[0]['ci'][1]:.2f}]"
                    if match else ""
                )  # fmt: skip
            row += [
                _fmt(index_train[(task, learner, v)]) if (task, learner, v) in index_train else ""
                for v in variants
            ]
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _sweep_line(sweep: dict) -> str:
    grid = sweep["grid"]
    # A run that found every cell done (one that only rebuilt the tables) adds nothing.
    runs = [r for r in sweep["runs"] if r["computed"] or r["failures"]] or sweep["runs"][-1:]
    where = []
    for run in runs:
        engine = f"Ray at {run['address']}" if run["address"] else (
            f"local Ray, {run['workers']} workers" if run["engine"] == "ray" else "one process"
        )  # fmt: skip
        own = run.get("grid") or grid
        differ = [f"{k} {', '.join(map(str, own[k]))}" for k in grid if own.get(k) != grid[k]]
        which = f" (of a grid with {'; '.join(differ)})" if differ else ""
        where.append(
            f"{len(run['computed'])} computed{which} in {run['wall_seconds']:.0f} s wall on "
            f"{engine} "
            f"({run['single_process_seconds']:.0f} s of cell and shared-stage time: what one "
            f"process would take), {len(run['failures'])} failed"
        )
    sizes = " x ".join(
        _count(len(grid[f"{k}s"]), k) for k in ("task", "learner", "variant", "seed")
    )
    return (
        f"{sweep['cells']} cells ({sizes}), "
        f"{sweep['stage_seconds']:.0f} s of compute in all (one process, one after another); "
        f"{_count(len(runs), 'run')}: " + "; ".join(where) + "."
    )


def write_summary(output_dir: str | Path, *, reps: int = 2000, command: str = "") -> dict:
    """Aggregates the sweep in ``output_dir`` (the cells of the grid its ``sweep.json`` names,
    where there is one) and writes ``summary.json``, ``summary.md`` and the figures
    (``iqm.png``, ``profiles.png``, each next to a JSON of its numbers) there.

    Returns:
        :func:`aggregate`'s dict, with ``"markdown"``.
    """
    from torchrl_edas.experiments.plots import plot_iqm, plot_profiles

    output_dir = Path(output_dir)
    sweep_file = output_dir / "sweep.json"
    sweep = json.loads(sweep_file.read_text()) if sweep_file.exists() else None
    results = collect(output_dir, None if sweep is None else sweep["grid"])
    if not results:
        raise FileNotFoundError(f"no finished cell (result.json) below {output_dir}")
    agg = aggregate(results, reps=reps)
    markdown = summary_markdown(agg, sweep=sweep, command=command)
    write_json(output_dir / "summary.json", agg, indent=1)
    (output_dir / "summary.md").write_text(markdown)
    plot_iqm(agg["test"]["cells"], output_dir / "iqm")
    plot_profiles(agg["test"]["profiles"], output_dir / "profiles")
    return {**agg, "markdown": markdown}


BEGIN, END = "<!-- sweep:begin -->", "<!-- sweep:end -->"


def update_results_page(path: str | Path, markdown: str, *, block: str = "sweep") -> None:
    """Replaces what lies between ``<!-- <block>:begin -->`` and ``<!-- <block>:end -->``
    in ``path`` (docs/results.md) with ``markdown``: one page can hold several sweeps' tables.

    Examples:
        >>> import tempfile
        >>> page = Path(tempfile.mkdtemp()) / "results.md"
        >>> _ = page.write_text(f"# Results\\n{BEGIN}\\nold\\n{END}\\nrest\\n")
        >>> update_results_page(page, "new")
        >>> page.read_text()
        '# Results\\n<!-- sweep:begin -->\\nnew\\n<!-- sweep:end -->\\nrest\\n'
    """
    path = Path(path)
    text = path.read_text()
    begin, end = f"<!-- {block}:begin -->", f"<!-- {block}:end -->"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        raise ValueError(f"{path} has no {begin} ... {end} block to replace")
    path.write_text(pattern.sub(lambda _: f"{begin}\n{markdown}\n{end}", text, count=1))
