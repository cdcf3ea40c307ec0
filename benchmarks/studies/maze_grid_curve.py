"""The support grid's width against what it buys, on every maze: the share of translated
transitions the simulator finds physically valid against the share of the batch translated.

Per maze (``--env-ids``): the example's data (``maze_dataset``, ``--trajectories``), held-out
trajectories (``--held-out``, another seed), an ensemble of ``--ensemble`` dynamics models
(``ValidityCheck.fit``, ``--dynamics-steps`` each); the box a check filters: positions
anywhere within ``--box-span`` times the data's extent (half of it either way: the learned
Eq. 2 position bounds of examples/point_maze.py are 0.25 to 2 times it), velocities within
``--velocity`` (the certified box's order, Gymnasium's mazes only). Then for each grid of
``--cells`` maze cells (``MazeTask.support_grid``: on the maze's cell boundaries) and, for
comparison, of ``--std-widths`` standard deviations of the data's positions (the old
sizing), the check around the same ensemble, ``--batches`` batches of 256 translated with
``--redraws`` redraws, every translated transition replayed in the simulator
(``replay_translations``). Per row: the valid share, the share translated, the valid share
under the plain 1e-5 tolerance (without the speed clip's allowance), and the share of
translated positions in a free cell. The box alone (no check) gets a row too.

Writes ``--out/<--name>.json`` and ``.png`` (valid against translated, one line per maze,
and both against the width).

    python benchmarks/studies/maze_grid_curve.py [--env-ids PointMaze_UMaze-v3 ...]
        [--cells 0.0625 0.125 0.25 0.5] [--std-widths 0.15] [--trajectories 100]
        [--batches 20] [--redraws 6] [--out benchmarks/results] [--name maze_grid_curve]
        [--replot]   # only redraw the figure from the JSON
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import output_folder, write_rows

from torchrl_edas import EquivariantAugment, TranslationBounds, ValidityCheck
from torchrl_edas.experiments.tasks import MazeTask, maze_dataset, translation_error
from torchrl_edas.experiments.tasks.maze import replay_translations, translation_admissible
from torchrl_edas.experiments.training import offline_buffer
from torchrl_edas.utils import make_generator

MAZES = (
    "PointMaze_UMaze-v3",
    "PointMaze_Open-v3",
    "PointMaze_Medium-v3",
    "PointMaze_Large-v3",
    "pointmaze-medium-navigate-v0",
    "pointmaze-large-navigate-v0",
    "pointmaze-giant-navigate-v0",
)
GOALS = {"desired_goal": ("observation", [0, 1]), "achieved_goal": ("observation", [0, 1])}
OFFSET = ("edas", "offset", "observation")


def box(task: MazeTask, data, span: float, velocity: float) -> TranslationBounds:
    """Positions within ``span`` times the data's extent, velocities within ``velocity``."""
    position = data["observation"][:, :2].double()
    half = torch.zeros(task.observation_dim, dtype=torch.float64)
    half[:2] = span * (position.amax(0) - position.amin(0)) / 2
    half[2:] = velocity
    return TranslationBounds({"observation": ((-half).tolist(), half.tolist())})


def replay(task, data, bounds, check, args) -> dict:
    rb = offline_buffer(data, batch_size=256, generator=make_generator(seed=args.seed))
    augment = EquivariantAugment(
        bounds, goal_keys=GOALS, validity=check, redraws=args.redraws if check else 0,
        generator=make_generator(seed=args.seed),
    )  # fmt: skip
    result = replay_translations(task, rb.sample, augment, args.batches)
    moved = result.augmented
    offset = moved.get(OFFSET).double()
    # The transitions as drawn (the augmentation moved states and next states by the offset).
    raw = TensorDict(
        {
            "observation": moved["observation"].double() - offset,
            "action": moved["action"],
            "next": {"observation": moved["next", "observation"].double() - offset},
        },
        batch_size=moved.batch_size,
    )
    plain = (translation_error(task, raw, offset) <= 1e-5) & translation_admissible(
        task, raw, offset
    )
    free = task.in_free_cell(moved["observation"][:, :2].double())
    return {
        **result.rates(),
        "valid_plain_atol": plain.double().mean().item(),
        "positions_free": free.double().mean().item(),
    }


def measure(env_id: str, args) -> list[dict]:
    task = MazeTask(env_id)
    start = time.perf_counter()
    kw = {"steps": args.steps, "task": task}
    data = maze_dataset(env_id, args.trajectories, seed=args.seed, **kw)
    held = maze_dataset(env_id, args.held_out, seed=args.seed + 1000, **kw)
    fitted = ValidityCheck.fit(
        data, state_keys=["observation"], size=args.ensemble, seed=args.seed,
        steps=args.dynamics_steps,
    )  # fmt: skip
    fit_seconds = time.perf_counter() - start
    velocity = args.velocity if task.observation_dim == 4 else 0.0
    bounds = box(task, data, args.box_span, velocity)
    speed = data["observation"][:, 2:].abs().amax(-1) if task.observation_dim == 4 else None
    common = {
        "env_id": env_id,
        "cell_size": task.cell_size,
        "transitions": len(data),
        "box_high": bounds.high.get("observation").tolist(),
        "fast_share": None if speed is None else (speed > 5.0).double().mean().item(),
        "fit_seconds": fit_seconds,
    }
    rows = [{**common, "grid": "none", **replay(task, data, bounds, None, args)}]
    grids = [("cells", c, task.support_grid(c)) for c in args.cells]
    grids += [("std", w, {"support_width": w}) for w in args.std_widths]
    std = data["observation"][:, :2].double().std(0)
    for unit, width, grid in grids:
        check = ValidityCheck(
            list(fitted.models), state_keys=["observation"], support_dims=[0, 1], **grid
        ).calibrate(held, support=data)
        cells = check.support_cell / task.cell_size
        row = {**common, "grid": unit, "width": width, "cell_in_maze_cells": cells.tolist(),
               **replay(task, data, bounds, check, args)}  # fmt: skip
        if unit == "std":
            row["std_in_maze_cells"] = (std / task.cell_size).tolist()
        rows.append(row)
        print(f"{env_id:<30} {unit:>5} {width:<7.4g} cell {cells.max():.3f} maze cells: "
              f"{row['valid']:.2%} valid ({row['valid_plain_atol']:.2%} at the plain 1e-5), "
              f"{row['translated']:.1%} translated, {row['checked']} checked")  # fmt: skip
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, (curve, width) = plt.subplots(1, 2, figsize=(12, 4.8))
    for i, env_id in enumerate(dict.fromkeys(r["env_id"] for r in rows)):
        mine = [r for r in rows if r["env_id"] == env_id and r["grid"] == "cells"]
        color = f"C{i}"
        x = [r["translated"] for r in mine]
        y = [100 * r["valid"] for r in mine]
        curve.plot(x, y, "o-", color=color, label=env_id)
        for r in mine:
            if r["width"] >= 0.25:  # the finer grids crowd the 100% line
                curve.annotate(f"1/{1 / r['width']:.0f}", (r["translated"], 100 * r["valid"]),
                               fontsize=7, xytext=(3, 3), textcoords="offset points")  # fmt: skip
        for r in rows:
            if r["env_id"] == env_id and r["grid"] == "std":
                curve.plot(r["translated"], 100 * r["valid"], "x", color=color, ms=9)
        width.plot([r["width"] for r in mine], y, "o-", color=color, label=env_id)
        width.plot([r["width"] for r in mine], [100 * r["translated"] for r in mine], "s--",
                   color=color, alpha=0.5)  # fmt: skip
    curve.axhline(99, color="grey", lw=0.8)
    curve.axvline(0.5, color="grey", lw=0.8)
    curve.set_xlabel("share of the batch translated")
    curve.set_ylabel("physically valid, % of the translated")
    curve.set_title("grid cells in maze cells (o; 1/4 and wider labelled), x: 0.15 std")
    curve.legend(fontsize=7)
    width.set_xscale("log", base=2)
    width.set_xlabel("grid cell, in maze cells")
    width.set_ylabel("% (o: valid, s: of the batch translated)")
    width.axhline(99, color="grey", lw=0.8)
    width.axhline(50, color="grey", lw=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-ids", nargs="+", default=list(MAZES))
    parser.add_argument("--cells", type=float, nargs="+",
                        default=[1 / 16, 1 / 12, 1 / 8, 1 / 6, 1 / 4, 1 / 3, 1 / 2])  # fmt: skip
    parser.add_argument("--std-widths", type=float, nargs="*", default=[0.15])
    parser.add_argument("--trajectories", type=int, default=100)
    parser.add_argument("--steps", type=int, default=None, help="default: the env's episode")
    parser.add_argument("--held-out", type=int, default=20)
    parser.add_argument("--ensemble", type=int, default=3)
    parser.add_argument("--dynamics-steps", type=int, default=3000)
    parser.add_argument("--box-span", type=float, default=1.0)
    parser.add_argument("--velocity", type=float, default=5e-4)
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--redraws", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--name", default="maze_grid_curve")
    parser.add_argument("--replot", action="store_true", help="redraw --out/--name.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.replot:
        rows = json.loads((Path(args.out) / f"{args.name}.json").read_text())["rows"]
        plot(rows, Path(args.out) / f"{args.name}.png")
        return
    try:
        for env_id in args.env_ids:
            MazeTask(env_id).support_grid(max(args.cells))  # refuse before any fit
    except (ValueError, ImportError) as error:
        raise SystemExit(f"maze_grid_curve.py: error: {error}") from None
    rows = []
    for env_id in args.env_ids:
        rows += measure(env_id, args)
        write_rows(args, rows)  # each maze as it finishes
    plot(rows, output_folder(args.out) / f"{args.name}.png")
    print(f"wrote {Path(args.out) / args.name}.json and .png")


if __name__ == "__main__":
    main()
