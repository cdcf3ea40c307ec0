"""How clear is a variant's gain over another? Paired per-episode differences on test goals.

An example's split has 100 episodes, the same goals and starts for every variant, so the
gain of one variant over another can be measured per episode. For each output folder of
``examples/crr_reacher.py`` (or ``crr_point_mass.py``), this re-evaluates the cached policies
of two variants on that run's test split (the same evaluator the run built: its config's
seed, episodes, steps and test starts), checks that the mean reproduces the run's
``results.json``, and prints the mean paired gain, its standard error, a normal 95% interval
and the share of episodes where the first variant does better. Writes ``paired_gain_<example>.json``
to ``--out``.

    python benchmarks/studies/paired_gain.py runs/crr_reacher-s0 runs/crr_reacher-s1 ...
        [--example crr_reacher] [--pairs edas:none bc_edas:bc_none] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import output_folder

from torchrl_edas.experiments.evaluation import split_evaluators
from torchrl_edas.experiments.stages import load_stage
from torchrl_edas.experiments.tasks import PointMassTask, ReacherTask
from torchrl_edas.experiments.training import load_policy

TASKS = {"crr_reacher": ReacherTask, "crr_point_mass": PointMassTask}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="output folders of one example")
    parser.add_argument("--example", choices=sorted(TASKS), default="crr_reacher")
    parser.add_argument("--pairs", nargs="+", default=["edas:none", "bc_edas:bc_none"])
    parser.add_argument("--split", default="test")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pairs = [tuple(p.split(":")) for p in args.pairs]
    if any(len(p) != 2 for p in pairs):
        parser.error(f"--pairs takes better:baseline, got {args.pairs}")
    rows = []
    for run in map(Path, args.runs):
        config = json.loads((run / "config.json").read_text())
        results = json.loads((run / "results.json").read_text())
        # As the example built it: an example without a test_starts field takes the default.
        starts = {"test_starts": config["test_starts"]} if "test_starts" in config else {}
        evaluator = split_evaluators(
            TASKS[args.example](),
            episodes=config["eval_episodes"],
            steps=config["eval_steps"],
            seed=config["seed"],
            **starts,
        )[args.split]
        returns = {}
        for name in {n for pair in pairs for n in pair}:
            policy = load_policy(load_stage(run, f"train_{name}", kind="checkpoint"))
            returns[name] = evaluator(policy)["episodes"]["normalized_return"]
            recorded = results["variants"][name][args.split]["normalized_return"]
            if not math.isclose(returns[name].mean().item(), recorded, abs_tol=1e-9):
                raise RuntimeError(
                    f"{run}: {name} re-evaluated to {returns[name].mean().item()}, "
                    f"results.json has {recorded}"
                )
        for better, base in pairs:
            diff = returns[better] - returns[base]
            mean, se = diff.mean().item(), diff.std().item() / math.sqrt(len(diff))
            row = {
                "run": str(run),
                "seed": config["seed"],
                "pair": f"{better} - {base}",
                "episodes": len(diff),
                "gain": mean,
                "se": se,
                "ci95": [mean - 1.96 * se, mean + 1.96 * se],
                "better_share": (diff > 0).double().mean().item(),
                "worse_share": (diff < 0).double().mean().item(),
            }
            rows.append(row)
            print(
                f"seed {row['seed']} {row['pair']:>18}: gain {mean:+.3f} +- {se:.3f} (SE), "
                f"95% [{row['ci95'][0]:+.3f}, {row['ci95'][1]:+.3f}], better on "
                f"{row['better_share']:.0%}, worse on {row['worse_share']:.0%} of {len(diff)}"
            )
    (output_folder(args.out) / f"paired_gain_{args.example}.json").write_text(
        json.dumps(rows, indent=2)
    )


if __name__ == "__main__":
    main()
