"""Test-goal success of finished Point Maze runs, re-measured on more episodes, paired.

``examples/point_maze.py`` evaluates each policy on 50 episodes per split, where a success
rate has a standard error of about 0.07: too coarse to tell whether ``edas_valid`` is below
``none`` by 0.02 to 0.10. This reloads the trained policies of each run (``--runs``, their
``train_<variant>`` stages), evaluates every variant on the same ``--episodes`` test goals and
starts (drawn with seed ``--seed-offset`` + the run's seed, so none of the example's own
episodes), and reports each variant's success with its standard error and the paired
difference to its baseline (``none`` for CRR, ``iql_none`` for IQL) with a 95% interval
(normal approximation over episodes); and, per variant, the success by the length of the
shortest path from the start's cell to the goal's, in cells (``MazeTask.shortest_path``).

Runs of the same maze and seed that differ only in ``--train-seed`` (the example's setting)
draw the same episodes, so their policies pair too: for each such group the summary gives
every variant's paired difference to its baseline per training seed, their mean, and a 95%
t-interval over the training seeds, the unit a training noise varies with (a difference
clear of zero over episodes can still be one training draw's), next to the spread of the
baseline itself over the training seeds.
Writes ``--out/<--name>.json`` (default ``maze_success_precision``).

    python benchmarks/studies/maze_success_precision.py --runs runs/maze/umaze-0 runs/maze/medium-0
        [--episodes 200] [--seed-offset 100] [--variants none edas_valid] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import write_rows

from torchrl_edas.experiments.stages import load_stage
from torchrl_edas.experiments.tasks import MazeTask, maze_split_evaluators
from torchrl_edas.experiments.training import load_policy


def baseline_of(variant: str) -> str | None:
    """The variant a variant is compared with: the same learner without augmentation."""
    base = "iql_none" if variant.startswith("iql_") else "none"
    return None if variant == base else base


def paired(success: torch.Tensor, base: torch.Tensor) -> dict:
    diff = success.double() - base.double()
    mean, se = diff.mean().item(), diff.std().item() / math.sqrt(len(diff))
    return {"diff": mean, "se": se, "ci": [mean - 1.96 * se, mean + 1.96 * se]}


def across_train_seeds(rows: list[dict]) -> list[dict]:
    """Per maze, seed and variant with a baseline, over the runs that differ in train seed
    (two or more): each run's paired difference, their mean and 95% t-interval, and the
    baseline's success per run."""
    from scipy.stats import t  # a lab dependency (torchrl_edas[sweep]), not the library's

    groups: dict[tuple, dict[str, list[dict]]] = {}
    for row in rows:
        groups.setdefault((row["env_id"], row["seed"]), {}).setdefault(row["variant"], []).append(
            row
        )
    summary = []
    for (env_id, seed), variants in groups.items():
        for variant, runs in variants.items():
            if len(runs) < 2 or "vs" not in runs[0]:
                continue
            base = {r["run"]: r["success"] for r in variants[runs[0]["vs"]["baseline"]]}
            diffs = torch.tensor([r["vs"]["diff"] for r in runs], dtype=torch.float64)
            mean, sd = diffs.mean().item(), diffs.std().item()
            half = t.ppf(0.975, len(diffs) - 1) * sd / math.sqrt(len(diffs))
            summary.append({
                "env_id": env_id, "seed": seed, "variant": variant,
                "baseline": runs[0]["vs"]["baseline"],
                "train_seeds": [r["train_seed"] for r in runs],
                "diffs": diffs.tolist(), "mean": mean, "sd": sd, "ci": [mean - half, mean + half],
                "success": [r["success"] for r in runs],
                "baseline_success": [base[r["run"]] for r in runs],
            })  # fmt: skip
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed-offset", type=int, default=100)
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--name", default="maze_success_precision")
    parser.add_argument("--variants", nargs="+", help="only these (default: every one trained)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for run_dir in args.runs:
        config = json.loads((Path(run_dir) / "config.json").read_text())
        task = MazeTask(config["env_id"])
        evaluator = maze_split_evaluators(
            task,
            episodes=args.episodes,
            steps=config["eval_steps"],
            seed=config["seed"] + args.seed_offset,
        )["test"]
        trained = Path(run_dir) / "stages"
        variants = [v for v in config["variants"] if (trained / f"train_{v}").is_dir()]
        if args.variants is not None:
            variants = [v for v in variants if v in args.variants]
        cells = zip(task.xy_to_cell(evaluator.starts[:, :2]), task.xy_to_cell(evaluator.goals))
        path = torch.tensor([len(task.shortest_path(tuple(a.tolist()), tuple(b.tolist()))) - 1
                             for a, b in cells])  # fmt: skip
        success = {}
        for variant in variants:
            policy = load_policy(load_stage(run_dir, f"train_{variant}", kind="checkpoint"))
            success[variant] = evaluator(policy)["episodes"]["success"]
        evaluator.close()
        for variant in variants:
            s = success[variant].double()
            row = {
                "run": run_dir,
                "env_id": config["env_id"],
                "seed": config["seed"],
                "train_seed": config.get("train_seed"),
                "variant": variant,
                "episodes": len(s),
                "success": s.mean().item(),
                "se": s.std().item() / math.sqrt(len(s)),
                "by_path_cells": {
                    int(n): [s[path == n].mean().item(), int((path == n).sum())]
                    for n in path.unique()
                },
            }
            base = baseline_of(variant)
            if base in success:
                row["vs"] = {"baseline": base, **paired(success[variant], success[base])}
            rows.append(row)
            vs = row.get("vs")
            against = "" if vs is None else (
                f"  {vs['diff']:+.3f} vs {base} (95% [{vs['ci'][0]:+.3f}, {vs['ci'][1]:+.3f}])"
            )  # fmt: skip
            print(f"{run_dir:<22} {variant:<15} {row['success']:.3f} +- {row['se']:.3f}{against}")
            by = ", ".join(f"{n}: {m:.2f} (n={c})" for n, (m, c) in row["by_path_cells"].items())
            print(f"{'':<22} by path length in cells: {by}")
    summary = across_train_seeds(rows)
    for row in summary:
        diffs = ", ".join(f"{d:+.3f}" for d in row["diffs"])
        print(f"{row['env_id']} seed {row['seed']} {row['variant']} - {row['baseline']} over "
              f"{len(row['diffs'])} train seeds: {diffs}; mean {row['mean']:+.3f} "
              f"(95% t [{row['ci'][0]:+.3f}, {row['ci'][1]:+.3f}]); {row['baseline']} "
              + ", ".join(f"{b:.3f}" for b in row["baseline_success"]))  # fmt: skip
    write_rows(args, rows, summary=summary)


if __name__ == "__main__":
    main()
