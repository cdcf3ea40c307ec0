"""What the examples write: the ``results.json`` layout, checked claims, the final table."""

from __future__ import annotations

import importlib.metadata
import platform
import subprocess
from pathlib import Path
from typing import Any

import torch

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.experiments.files import write_json

__all__ = [
    "claim",
    "format_table",
    "history_from_json",
    "history_to_json",
    "results_document",
    "versions",
    "write_results",
]


def history_to_json(history: list[dict]) -> list[dict]:
    """A :attr:`BoundLearner.history` with its bounds as ``to_dict()``, for JSON."""
    return [{**h, "bounds": h["bounds"].to_dict()} for h in history]


def history_from_json(history: list[dict]) -> list[dict]:
    """The inverse of :func:`history_to_json`.

    Examples:
        >>> from torchrl_edas import TranslationBounds
        >>> h = [{"step": 0, "bounds": TranslationBounds({"x": ([-1.0], [1.0])})}]
        >>> history_from_json(history_to_json(h))[0]["bounds"] == h[0]["bounds"]
        True
    """
    return [
        {**h, "bounds": TranslationBounds(low=h["bounds"]["low"], high=h["bounds"]["high"])}
        for h in history
    ]


def versions() -> dict[str, str | bool]:
    """Versions of Python, the platform and the libraries a result depends on, and the git
    commit of the package (with ``git_dirty``: whether tracked files had uncommitted changes)."""
    import tensordict
    import torchrl

    import torchrl_edas

    out = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "torchrl_edas": torchrl_edas.__version__,
    }
    try:
        # The commit of the code that ran, when it runs from a git checkout.
        root = Path(torchrl_edas.__file__).resolve().parents[1]
        proc = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True
        )
        out["git_commit"] = proc.stdout.strip() or "unavailable"
        if proc.stdout.strip():
            # Uncommitted changes to tracked files mean the commit alone does not say what ran.
            status = subprocess.run(
                ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
            )
            out["git_dirty"] = bool(status.stdout.strip())
    except OSError:
        out["git_commit"] = "unavailable"
    for name in ("dm_control", "mujoco"):
        try:
            out[name] = importlib.metadata.version(name.replace("_", "-"))
        except importlib.metadata.PackageNotFoundError:
            out[name] = "unavailable"
    return out


def results_document(
    *,
    variants: dict[str, dict[str, dict[str, float]]],
    bounds: dict,
    timings: dict[str, float],
    config: dict,
    seed: int,
    **extra: Any,
) -> dict:
    """The ``results.json`` layout every example writes (a stable format scripts can read).

    ``{"variants": {name: {"train": {"success", "normalized_return"}, "test": {...}}},
    "bounds": {"low": {key: [...]}, "high": {key: [...]}}, "timings": {stage: seconds,
    "total": seconds}, "config": {...}, "seed": int, "versions": {...}, "format": 1}``, plus
    the script's own ``extra`` entries (e.g. ``"claims"``). ``timings`` are the seconds each
    stage took when it ran (``"resumed"`` lists the stages loaded from an earlier run);
    variants trained in parallel overlap, so ``"total"``, the run's wall time, is then less
    than the sum of the stages.

    Examples:
        >>> doc = results_document(
        ...     variants={"none": {"train": {"success": 1.0, "normalized_return": 0.9},
        ...                        "test": {"success": 0.0, "normalized_return": 0.0}}},
        ...     bounds={"low": {}, "high": {}}, timings={"dataset": 1.0}, config={}, seed=0)
        >>> sorted(doc)
        ['bounds', 'config', 'format', 'seed', 'timings', 'variants', 'versions']
    """
    for name, splits in variants.items():
        for split in ("train", "test"):
            missing = {"success", "normalized_return"} - set(splits.get(split, {}))
            if missing:
                raise ValueError(f"variant {name!r} lacks {split} metrics {sorted(missing)}")
    if set(bounds) != {"low", "high"}:
        raise ValueError(f"bounds must have exactly 'low' and 'high', got {sorted(bounds)}")
    timings = {**timings, "total": timings.get("total", sum(timings.values()))}
    return {
        "format": 1,
        "variants": variants,
        "bounds": bounds,
        "timings": timings,
        "config": config,
        "seed": seed,
        "versions": versions(),
        **extra,
    }


def format_table(variants: dict[str, dict[str, dict[str, float]]]) -> str:
    """The variants' train and test metrics (then any other split's) as a fixed-width table.

    Examples:
        >>> print(format_table({"none": {"train": {"success": 1.0, "normalized_return": 0.93},
        ...                              "test": {"success": 0.0, "normalized_return": 0.01}}}))
        variant  train success  train return  test success  test return
        none              1.00          0.93          0.00         0.01
    """
    extra = [s for s in next(iter(variants.values()), {}) if s not in ("train", "test")]
    columns = [
        (split, metric, f"{split} {title}")
        for split in ("train", "test", *extra)
        for metric, title in (("success", "success"), ("normalized_return", "return"))
    ]
    width = max([len("variant"), *map(len, variants)])
    lines = [f"{'variant':<{width}}  " + "  ".join(title for _, _, title in columns)]
    for name, splits in variants.items():
        cells = [f"{splits[s][m]:>{len(title)}.2f}" for s, m, title in columns]
        lines.append(f"{name:<{width}}  " + "  ".join(cells))
    return "\n".join(lines)


def claim(statement: str, value: Any, holds: bool) -> dict:
    """One checked claim of ``results.json``: what is claimed, the measured value, the verdict.

    Examples:
        >>> claim("test return <= 0.1", 0.02, 0.02 <= 0.1)
        {'claim': 'test return <= 0.1', 'value': 0.02, 'holds': True}
    """
    return {"claim": statement, "value": value, "holds": bool(holds)}


def write_results(output_dir: str | Path, document: dict) -> Path:
    """Writes ``document`` to ``output_dir/results.json``; prints the table and the claims.

    Examples:
        >>> import tempfile
        >>> doc = {"variants": {"none": {"train": {"success": 1.0, "normalized_return": 0.9},
        ...                              "test": {"success": 0.0, "normalized_return": 0.0}}},
        ...        "claims": {"c": claim("test return <= 0.1", 0.0, True)}}
        >>> path = write_results(tempfile.mkdtemp(), doc)  # doctest: +ELLIPSIS
        variant  train success  train return  test success  test return
        none              1.00          0.90          0.00         0.00
        [holds] test return <= 0.1: 0.0
        results: .../results.json
    """
    path = Path(output_dir) / "results.json"
    write_json(path, document)
    print(format_table(document["variants"]))
    for item in document.get("claims", {}).values():
        print(f"[{'holds' if item['holds'] else 'FAILS'}] {item['claim']}: {item['value']}")
    print(f"results: {path}")
    return path
