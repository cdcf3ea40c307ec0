"""A sweep's results as the field reports them: rliable's aggregates (Agarwal et al., 2021).

Per task, learner and variant the interquartile mean (IQM) of the normalized returns over
seeds (of fewer than 4 runs the plain mean, which the tables mark), with a 95%
stratified-bootstrap confidence interval; per task and learner the
probability that EDAS improves on no augmentation (a run of one beating a run of the other);
the same over all tasks at once (tasks as the bootstrap's strata); and performance profiles
(the share of runs above each return). Tables and figures for docs/results.md are written
from these numbers (:func:`write_summary`), never typed by hand. Each interval is drawn from
its own seed, a hash of the row's name and ``seed``, so a row's interval does not move when
cells are added to the grid or taken from it. Needs the ``sweep`` extra (rliable).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_edas.experiments.files import write_json

__all__ = [
    "aggregate",
    "collect",
    "plot_iqm",
    "plot_profiles",
    "row_seed",
    "summary_markdown",
    "update_results_page",
    "write_summary",
]

SPLITS = ("test", "train")
TAUS = np.linspace(0.0, 1.0, 21)
# rliable's IQM (scipy's trim_mean, 0.25) drops int(0.25 * n) of the n scores at each end:
# none below 4, where the "IQM" is the mean.
IQM_MIN_RUNS = 4
MEAN_MARK = "\N{DAGGER}"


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
def _numpy_state() -> Iterator[None]:
    """Gives numpy's global generator back as it was: the intervals reseed it."""
    state = np.random.get_state()  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def row_seed(seed: int, *name: str) -> int:
    """The seed of the bootstrap of the row ``name`` (split, statistic, task, learner,
    variant): a stable hash of both (Python's ``hash`` of a string changes from one process
    to the next), so a row draws the same whatever other rows are computed.

    Examples:
        >>> row_seed(0, "test", "iqm", "a", "crr", "none") == row_seed(0, "test", "iqm", "a", "crr", "none")
        True
        >>> row_seed(0, "test", "iqm", "a", "crr", "none") == row_seed(1, "test", "iqm", "a", "crr", "none")
        False
    """  # noqa: E501
    digest = hashlib.blake2b(json.dumps([seed, *name]).encode(), digest_size=4).digest()
    return int.from_bytes(digest, "little")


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

    Every interval is rliable's bootstrap seeded with :func:`row_seed` of ``seed`` and the
    row's name, so a row's interval depends on its own scores only, not on which other cells
    the grid holds. rliable 1.2.0 draws its resamples from numpy's global generator whatever
    ``random_state`` it is given: that generator is reseeded for each row and given back as it
    was.

    Returns:
        ``{split: {"cells": [{"task", "learner", "variant", "seeds", "runs", "iqm", "ci"}],
        "improvement": [{"task", "learner", "variant", "p", "ci"}], "overall": [...]
        (the same two over all tasks, ``task: "all"``), "profiles": {"taus", "<learner>/
        <variant>": {"profile", "ci"}}}}``. ``runs`` counts the scores an IQM is over (seeds
        x tasks); below ``IQM_MIN_RUNS`` (4) the IQM is their mean. ``improvement`` is
        P(variant > ``baseline``) for every other variant; "overall" rows only use the seeds
        every task has.

    Examples:
        >>> cells = [{"cell": {"task": "t", "learner": "crr", "variant": v, "seed": s},
        ...           "returns": {split: {"normalized_return": r + s / 10} for split in SPLITS}}
        ...          for v, r in (("none", 0.1), ("edas", 0.5)) for s in range(3)]
        >>> agg = aggregate(cells, reps=200)
        >>> [(row["variant"], round(row["iqm"], 2), row["runs"]) for row in agg["test"]["cells"]]
        [('edas', 0.6, 3), ('none', 0.2, 3)]
        >>> agg["test"]["improvement"][0]["p"]
        1.0
        >>> alone = aggregate(cells[:3], reps=200)  # the grid without edas: none's row is kept
        >>> alone["test"]["cells"][0] == agg["test"]["cells"][1]
        True
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"aggregate's seed must be an int, got {seed!r}")
    with _numpy_state():
        return _aggregate(results, reps=reps, seed=seed, baseline=baseline)


def _aggregate(results: Sequence[dict], *, reps: int, seed: int, baseline: str) -> dict:
    library, metrics = _rliable()
    out: dict[str, Any] = {}

    def iqm(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x)])

    def interval(arrays: dict[str, Any], func, *name: str) -> tuple[dict, dict]:
        # rliable ignores random_state (its resamples call np.random.choice): the global
        # generator is seeded here, per row, and none is passed (arch deprecates it).
        np.random.seed(row_seed(seed, split, *name))  # noqa: NPY002
        return library.get_interval_estimates(arrays, func, reps=reps)

    for split in SPLITS:
        scores = _scores(results, split)
        tasks = sorted({t for t, _, _ in scores})
        pairs = sorted({(learner, v) for _, learner, v in scores})
        cells, improvement, overall = [], [], []
        for task, learner, variant in sorted(scores):
            by_seed = scores[(task, learner, variant)]
            arr = np.array([by_seed[s] for s in sorted(by_seed)])[:, None]
            point, ci = interval({"x": arr}, iqm, "iqm", task, learner, variant)
            cells.append(_row(task, learner, variant, point["x"][0], ci["x"][:, 0], arr, by_seed))
        for task in [*tasks, "all"]:
            for learner, variant in pairs:
                if variant == baseline:
                    continue
                arrays = _arrays(scores, tasks if task == "all" else [task], learner)
                if variant not in arrays or baseline not in arrays:
                    continue
                if task == "all":
                    for v in (variant, baseline):
                        p, c = interval({"x": arrays[v]}, iqm, "iqm", "all", learner, v)
                        overall.append(_row("all", learner, v, p["x"][0], c["x"][:, 0], arrays[v]))
                pair = {"p": (arrays[variant], arrays[baseline])}
                name = ("improvement", task, learner, variant, baseline)
                point, ci = interval(pair, metrics.probability_of_improvement, *name)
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
        profiles = {}
        for key, arr in everything.items():
            # One profile per call: in one call each draws after the ones before it.
            np.random.seed(row_seed(seed, split, "profile", key))  # noqa: NPY002
            profile, profile_ci = library.create_performance_profile({key: arr}, TAUS, reps=reps)
            profiles[key] = {"profile": profile[key].tolist(), "ci": profile_ci[key].tolist()}
        out[split] = {
            "cells": cells,
            "improvement": improvement,
            "overall": _unique(overall),
            "profiles": {"taus": TAUS.tolist(), **profiles},
        }
    return out


def _row(task, learner, variant, iqm, ci, scores, by_seed=None) -> dict:
    row = {"task": task, "learner": learner, "variant": variant, "runs": int(np.size(scores))}
    row["iqm"], row["ci"] = float(iqm), [float(v) for v in ci]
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
    mark = MEAN_MARK if row["runs"] < IQM_MIN_RUNS else ""
    return f"{row['iqm']:.2f}{mark} [{row['ci'][0]:.2f}, {row['ci'][1]:.2f}]"


MEAN_NOTE = (
    f"{MEAN_MARK} the mean of fewer than {IQM_MIN_RUNS} runs: an IQM drops a quarter of the "
    f"runs at each end, none of fewer than {IQM_MIN_RUNS}."
)


def summary_markdown(agg: dict, *, sweep: dict | None = None, command: str = "") -> str:
    """The tables of ``agg`` (:func:`aggregate`'s) as markdown: per task, learner x variant
    IQM [95% CI] of the test and train returns and P(variant > none) on test; then the same
    over all tasks. An IQM of fewer than 4 runs, their mean, is marked ``\N{DAGGER}`` and
    the table says so below it.

    Examples:
        >>> cells = [{"cell": {"task": "t", "learner": "crr", "variant": "none", "seed": s},
        ...           "returns": {split: {"normalized_return": s / 10} for split in SPLITS}}
        ...          for s in range(3)]
        >>> print(summary_markdown(aggregate(cells, reps=100)))
        **`t`**: IQM of the normalized return over seeds [95% CI]
        <BLANKLINE>
        | learner | test none | train none |
        |---|---|---|
        | crr | 0.10\N{DAGGER} [0.00, 0.17] | 0.10\N{DAGGER} [0.03, 0.20] |
        <BLANKLINE>
        \N{DAGGER} the mean of fewer than 4 runs: an IQM drops a quarter of the runs at each end, none of fewer than 4.
        <BLANKLINE>
    """  # noqa: E501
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
        start = len(lines)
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
        if MEAN_MARK in "".join(lines[start:]):
            lines += [MEAN_NOTE, ""]
    return "\n".join(lines)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _sweep_line(sweep: dict) -> str:
    grid = sweep["grid"]
    # A run that found every cell done (one that only rebuilt the tables) adds nothing; one
    # that found its cells busy (another run held them) says so.
    runs = [r for r in sweep["runs"] if r["computed"] or r["failures"] or r.get("busy")]
    runs = runs or sweep["runs"][-1:]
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
            + (f", {len(run['busy'])} busy (held by another run)" if run.get("busy") else "")
            + (f", {run['status']}" if run.get("status", "finished") != "finished" else "")
        )
    sizes = " x ".join(
        _count(len(grid[f"{k}s"]), k) for k in ("task", "learner", "variant", "seed")
    )
    return (
        f"{sweep['cells']} cells ({sizes}), "
        f"{sweep['stage_seconds']:.0f} s of compute in all (one process, one after another); "
        f"{_count(len(runs), 'run')}: " + "; ".join(where) + "."
    )


def plot_iqm(rows: list[dict], path: str | Path) -> dict:
    """A sweep's IQM test returns with their 95% CIs: one panel per task, learners along x,
    one bar per variant (``rows``: :func:`aggregate`'s ``"cells"``), saved as ``path``.png
    and .json. A bar whose IQM is the mean of fewer than 4 runs (``runs``) is marked
    ``\N{DAGGER}`` above it, as the tables mark it, with the tables' note below the panels;
    its numbers say ``"mean": true``.

    Examples:
        >>> import tempfile
        >>> rows = [{"task": "t", "learner": "crr", "variant": v, "iqm": m, "ci": [m - 0.1, m],
        ...          "runs": n} for v, m, n in (("none", 0.2, 3), ("edas", 0.6, 5))]
        >>> numbers = plot_iqm(rows, Path(tempfile.mkdtemp()) / "iqm")["t"]["crr"]
        >>> numbers["edas"]["iqm"], numbers["edas"]["mean"], numbers["none"]["mean"]
        (0.6, False, True)
    """
    from matplotlib.figure import Figure

    from torchrl_edas.experiments.plots import save_figure

    if not rows:
        raise ValueError("rows is empty")
    numbers: dict = {}
    for i, r in enumerate(rows):
        if "runs" not in r:
            raise ValueError(f"rows[{i}] has no 'runs' (aggregate's rows count them): {r}")
        numbers.setdefault(r["task"], {}).setdefault(r["learner"], {})[r["variant"]] = {
            "iqm": r["iqm"], "ci": r["ci"], "runs": r["runs"], "mean": r["runs"] < IQM_MIN_RUNS,
        }  # fmt: skip
    variants = sorted({r["variant"] for r in rows}, key=lambda v: (v != "none", v))
    fig = Figure(figsize=(4.5 * len(numbers), 3.5), layout="constrained")
    axes = fig.subplots(1, len(numbers), squeeze=False)[0]
    width = 0.8 / len(variants)
    for ax, (task, learners) in zip(axes, numbers.items()):
        names = list(learners)
        for i, variant in enumerate(variants):
            xs, ys, errs, marks = [], [], [[], []], []
            for j, learner in enumerate(names):
                if variant in learners[learner]:
                    cell = learners[learner][variant]
                    xs.append(j + (i - (len(variants) - 1) / 2) * width)
                    ys.append(cell["iqm"])
                    errs[0].append(cell["iqm"] - cell["ci"][0])
                    errs[1].append(cell["ci"][1] - cell["iqm"])
                    marks.append(cell["mean"])
            ax.bar(xs, ys, width=width, yerr=errs, capsize=2, label=variant)
            for x, mean, top in zip(xs, marks, (y + e for y, e in zip(ys, errs[1]))):
                if mean:
                    ax.text(x, min(top, 1.02) + 0.01, MEAN_MARK, ha="center", fontsize=8)
        ax.set_xticks(range(len(names)), names, rotation=30, fontsize=8)
        ax.set_ylim(0, 1.1)
        ax.set_title(f"{task}: test goals", fontsize=9)
        ax.set_ylabel("IQM normalized return (95% CI)")
        ax.legend(fontsize=7)
    if any(r["runs"] < IQM_MIN_RUNS for r in rows):
        fig.supxlabel(MEAN_NOTE, fontsize=7)
    save_figure(fig, path, numbers)
    return numbers


def plot_profiles(profiles: dict, path: str | Path) -> dict:
    """Performance profiles of a sweep's runs (the share of runs whose test return exceeds
    each threshold, with 95% CIs), one panel per learner, one curve per variant
    (``profiles``: :func:`~torchrl_edas.experiments.aggregate.aggregate`'s ``"profiles"``).

    Examples:
        >>> import tempfile
        >>> prof = {"taus": [0.0, 1.0], "crr/none": {"profile": [1.0, 0.0],
        ...         "ci": [[1.0, 0.0], [1.0, 0.0]]}}
        >>> list(plot_profiles(prof, Path(tempfile.mkdtemp()) / "profiles"))
        ['taus', 'crr/none']
    """
    from matplotlib.figure import Figure

    from torchrl_edas.experiments.plots import save_figure

    taus = profiles["taus"]
    curves = {k: v for k, v in profiles.items() if k != "taus"}
    if not curves:
        raise ValueError("profiles holds no curve")
    learners = sorted({k.split("/")[0] for k in curves})
    fig = Figure(figsize=(3.2 * len(learners), 3.0))
    axes = fig.subplots(1, len(learners), squeeze=False)[0]
    for ax, learner in zip(axes, learners):
        for name, curve in curves.items():
            if name.split("/")[0] != learner:
                continue
            line = ax.plot(taus, curve["profile"], label=name.split("/")[1])[0]
            low, high = curve["ci"]
            ax.fill_between(taus, low, high, color=line.get_color(), alpha=0.2)
        ax.set_title(learner, fontsize=9)
        ax.set_xlabel("normalized return threshold")
        ax.set_ylim(0, 1.05)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("share of runs above (test)")
    save_figure(fig, path, profiles)
    return profiles


def write_summary(
    output_dir: str | Path, *, reps: int = 2000, seed: int = 0, command: str = ""
) -> dict:
    """Aggregates the sweep in ``output_dir`` (the cells of the grid its ``sweep.json`` names,
    where there is one; ``seed``: :func:`aggregate`'s) and writes ``summary.json``,
    ``summary.md`` and the figures (``iqm.png``, ``profiles.png``, each next to a JSON of
    its numbers) there.

    Returns:
        :func:`aggregate`'s dict, with ``"markdown"``.
    """
    output_dir = Path(output_dir)
    sweep_file = output_dir / "sweep.json"
    sweep = json.loads(sweep_file.read_text()) if sweep_file.exists() else None
    results = collect(output_dir, None if sweep is None else sweep["grid"])
    if not results:
        raise FileNotFoundError(f"no finished cell (result.json) below {output_dir}")
    agg = aggregate(results, reps=reps, seed=seed)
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
