"""Ground truth on a Point Maze: which share of translated transitions the env itself can make.

Builds the dataset of ``--env-id`` (``maze_dataset``: noisy expert, every trajectory ending in
a train goal cell), then translates every transition by one offset drawn uniformly from each
of a few hand-set boxes: zero; positions only, widths 0.1, 0.5 and 1 cell and the size of the
whole maze; velocities only, +-0.1 (Gymnasium's mazes: OGBench's point has no velocity). With
``--bounds`` (a file written by ``TranslationBounds.save`` holding the key
``"observation"``), the learned box too. Per box it prints, and writes to
``--out/maze_validity_<env-id>.json``: the share of physically valid translated transitions
(``translation_validity``), the share the simulator reproduces (error <= atol) and the share
whose two translated states have the ball's centre in a free cell, the median error, and how
fast the check ran.

    python benchmarks/studies/maze_validity.py --env-id PointMaze_Medium-v3 [--trajectories 100]
        [--steps N] [--seed 0] [--bounds bounds.pt] [--atol 1e-5] [--threads 1]
        [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torchrl_edas import TranslationBounds, uniform_offsets
from torchrl_edas.experiments.tasks import (
    MazeTask,
    maze_dataset,
    translation_admissible,
    translation_error,
    translation_validity,
)
from torchrl_edas.utils import key_str, make_generator


def boxes(task: MazeTask) -> dict[str, torch.Tensor]:
    """``{name: half-widths [obs_dim]}`` of the hand-set boxes, centred on zero."""
    cell, dim = task.cell_size, task.observation_dim
    rows, cols = task.walls.shape
    out = {"zero": torch.zeros(dim)}
    for width in (0.1, 0.5, 1.0):
        half = torch.zeros(dim)
        half[:2] = width * cell / 2
        out[f"positions, {width:g} cell"] = half
    half = torch.zeros(dim)
    half[:2] = torch.tensor([cols * cell / 2, rows * cell / 2])
    out["positions, the whole maze"] = half
    if dim == 4:
        out["velocities, 0.1"] = torch.tensor([0.0, 0.0, 0.1, 0.1])
    return {name: half.double() for name, half in out.items()}


def learned_box(path: str, task: MazeTask) -> tuple[torch.Tensor, torch.Tensor]:
    bounds = TranslationBounds.load(path)
    keys = [key_str(k) for k in bounds.keys]
    if "observation" not in keys:
        raise SystemExit(f"{path}: the bounds hold {keys}, not 'observation'")
    low, high = (b.get("observation").double().flatten() for b in (bounds.low, bounds.high))
    if low.shape != (task.observation_dim,):
        raise SystemExit(
            f"{path}: 'observation' bounds have {low.numel()} dimensions, {task.env_id!r} "
            f"observations {task.observation_dim}"
        )
    others = [k for k in keys if k != "observation"]
    if others:
        print(f"note: {path} also bounds {others}; only 'observation' is used")
    return low, high


def measure(task, data, low, high, *, atol: float, seed: int) -> dict:
    n = len(data)
    offsets = uniform_offsets(low, high, n, make_generator(seed=seed))
    start = time.perf_counter()
    error = translation_error(task, data, offsets)
    seconds = time.perf_counter() - start
    valid = translation_validity(task, data, offsets, atol=atol)
    admissible = translation_admissible(task, data, offsets)
    return {
        "low": low.tolist(),
        "high": high.tolist(),
        "valid": valid.double().mean().item(),
        "reproduced": (error <= atol).double().mean().item(),
        "admissible": admissible.double().mean().item(),
        "median_error": error.median().item(),
        "transitions": n,
        "check_seconds": seconds,
        "transitions_per_second": n / seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", required=True, help="any PointMaze_* or pointmaze-* id")
    parser.add_argument("--trajectories", type=int, default=100)
    parser.add_argument("--steps", type=int, default=None, help="default: the env's episode")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bounds", default=None, help="a TranslationBounds.save file")
    parser.add_argument("--atol", type=float, default=1e-5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    try:
        task = MazeTask(args.env_id)
    except ValueError as error:
        raise SystemExit(str(error)) from None
    learned = None if args.bounds is None else learned_box(args.bounds, task)
    start = time.perf_counter()
    data = maze_dataset(args.env_id, args.trajectories, seed=args.seed, steps=args.steps,
                        task=task)  # fmt: skip
    build = time.perf_counter() - start
    print(f"{args.env_id}: {len(data)} transitions in {build:.2f} s ({len(data) / build:.0f} "
          f"steps/s), cell {task.cell_size:g}, atol {args.atol:g}")  # fmt: skip
    results = {}
    for i, (name, half) in enumerate(boxes(task).items()):
        results[name] = measure(task, data, -half, half, atol=args.atol, seed=args.seed + i)
    if learned is not None:
        results[f"learned ({args.bounds})"] = measure(
            task, data, *learned, atol=args.atol, seed=args.seed + 100
        )
    print(f"{'box':34s} {'valid':>7s} {'reproduced':>11s} {'admissible':>11s} "
          f"{'median error':>13s} {'checks/s':>9s}")  # fmt: skip
    for name, row in results.items():
        print(
            f"{name[:34]:34s} {row['valid']:7.1%} {row['reproduced']:11.1%} "
            f"{row['admissible']:11.1%} {row['median_error']:13.2e} "
            f"{row['transitions_per_second']:9.0f}"
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"maze_validity_{args.env_id}.json"
    numbers = {
        "env_id": args.env_id,
        "task": repr(task),
        "trajectories": args.trajectories,
        "transitions": len(data),
        "seed": args.seed,
        "atol": args.atol,
        "dataset_seconds": build,
        "dataset_steps_per_second": len(data) / build,
        "boxes": results,
    }
    path.write_text(json.dumps(numbers, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
