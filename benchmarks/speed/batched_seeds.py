"""K seeds in one stacked model (``train_policies``) against K single runs, side by side.

The sweep's Point Mass cell: the task recipe's dataset (``--trajectories`` of them, seed 0),
the sweep's training (``sweep_training``: CRR, half the goals relabelled, 128 x 128, batches
of 256) at ``--steps`` steps, variant ``edas`` (``EquivariantAugment`` with the paper's
bounds) or ``none``. For each K, in one process and one torch thread, interleaved over
``--repeats``: K calls of ``train_policy`` (seeds 0..K-1, one after another) and one call of
``train_policies`` with the same seeds, each timed whole (networks, buffers and all the
steps). Printed per K: the medians, the stacked run's cost in single runs
(``batched / (singles / K)``), and how far the members' parameters are from their single
runs' (max abs difference over every tensor of the loss state) and whether every
generator ended in the same state.

    python benchmarks/speed/batched_seeds.py [--steps 100] [--repeats 3] [--ks 1 3 8]
        [--variant edas] [--trajectories 100] [--fast default|on|off]
        [--out benchmarks/results/batched_seeds.txt]
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

import torchrl_edas

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import ROOT, point_mass_bounds

from torchrl_edas import EquivariantAugment
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.sweep import sweep_training
from torchrl_edas.experiments.training import train_policies, train_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 3, 8])
    parser.add_argument("--variant", choices=("edas", "none"), default="edas")
    parser.add_argument("--learner", default="crr")
    parser.add_argument("--trajectories", type=int, default=100)
    parser.add_argument(
        "--fast", choices=("default", "on", "off"), default="default",
        help="TrainConfig.fast: its default, or set",
    )  # fmt: skip
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "batched_seeds.txt"))
    parser.add_argument("--note", default="", help="a line for the header (what code ran)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    recipe = RECIPES["point_mass"]
    data = recipe.dataset(args.trajectories, seed=0)
    changes = {"steps": args.steps, "learner": args.learner}
    if args.fast != "default":
        changes["fast"] = args.fast == "on"
    if args.learner in ("bc", "bc_mse"):
        changes["relabel_ratio"] = 0.0  # the sweep's imitation cells relabel none
    config = sweep_training(**changes)
    augment = None
    if args.variant == "edas":
        augment = functools.partial(
            EquivariantAugment, point_mass_bounds(), goal_keys=dict(recipe.goal_keys)
        )
    kwargs = {
        "in_keys": list(recipe.obs_keys),
        "goal_keys": dict(recipe.goal_keys),
        "augment": augment,
        "reward_fn": recipe.task().reward,
        "achieved_key": recipe.achieved_key,
        "goal_key": recipe.goal_key,
        "progress": False,
    }

    def singles(k: int) -> tuple[float, list]:
        begin, runs = time.perf_counter(), []
        for seed in range(k):
            torch.manual_seed(seed)
            runs.append(train_policy(data, config, **kwargs))
        return time.perf_counter() - begin, runs

    def batched(k: int) -> tuple[float, list]:
        begin = time.perf_counter()
        runs = train_policies(data, config, seeds=list(range(k)), **kwargs)
        return time.perf_counter() - begin, runs

    times = {(k, kind): [] for k in args.ks for kind in ("single", "batched")}
    agreement = {}
    for repeat in range(args.repeats):
        for k in args.ks:
            for kind, fn in (("single", singles), ("batched", batched)):
                seconds, runs = fn(k)
                times[k, kind].append(seconds)
                if kind == "single":
                    alone = runs
            agreement[k] = _agreement(alone, runs)
            print(f"repeat {repeat} K={k}: singles {times[k, 'single'][-1]:.2f} s, "
                  f"batched {times[k, 'batched'][-1]:.2f} s", flush=True)  # fmt: skip
    lines = [
        f"# {' '.join(sys.argv)}",
        f"# torchrl_edas {_source()}{'; ' + args.note if args.note else ''}",
        f"# torch {torch.__version__}, {torch.get_num_threads()} thread, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared)",
        f"# Point Mass, {args.trajectories} trajectories, variant {args.variant}, learner "
        f"{config.learner}, steps {config.steps}, batch {config.batch_size}, num_cells "
        f"{config.num_cells}, relabel_ratio {config.relabel_ratio}, fast {config.fast}",
        f"# medians of {args.repeats} interleaved repeats; 'cost' = batched time in single runs",
        "K  singles_s  batched_s  cost(single runs)  speedup  max|param diff|  generators equal",
    ]
    for k in args.ks:
        single = statistics.median(times[k, "single"])
        stacked = statistics.median(times[k, "batched"])
        cost = stacked / (single / k)
        diff, same = agreement[k]
        lines.append(
            f"{k:<2} {single:9.2f}  {stacked:9.2f}  {cost:17.2f}  {single / stacked:6.2f}x  "
            f"{diff:15.3g}  {same}"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)


def _agreement(alone: list, runs: list) -> tuple[float, bool]:
    """The largest parameter difference of any member from its single run, and whether
    every generator (torch's, sampling's, the transforms') ended in the same state."""
    diff, same = 0.0, True
    for a, b in zip(alone, runs):
        la, lb = a.checkpoint["loss"], b.checkpoint["loss"]
        for key, value in la.items():
            if value.is_floating_point():
                diff = max(diff, (value - lb[key]).abs().max().item())
        ra, rb = a.checkpoint["rng"], b.checkpoint["rng"]
        same = same and all(torch.equal(ra[n], rb[n]) for n in ra)
    return diff, same


def _source() -> str:
    """Where the imported torchrl_edas comes from: its git commit (and whether its files
    differ from it), or its folder when it is not in a git work tree."""
    folder = Path(torchrl_edas.__file__).resolve().parent
    git = functools.partial(subprocess.run, capture_output=True, text=True, cwd=folder)
    commit = git(["git", "rev-parse", "--short", "HEAD"]).stdout.strip()
    if not commit:
        return f"from {folder} (not a git work tree)"
    dirty = git(["git", "status", "--porcelain", "--", "."]).stdout.strip()
    return f"at commit {commit}" + (" with uncommitted changes" if dirty else "")


if __name__ == "__main__":
    main()
