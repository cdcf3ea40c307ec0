"""Planar Reacher hard, steps 1 + 2 only: how wide the wrist bound comes out, and whether a more
accurate dynamics model or a smaller lambda_e narrows it.

The paper (Fig. 4) translates only the shoulder angle. For each seed, dynamics budget and
``lambda_e``, fits a DynamicsModel and BoundLearner (Eq. 2 by default; ``--objective
relative`` for Eq. 4, with ``--tolerance``) on the 100-trajectory dataset and prints each
angle's width against its range in the data and the wrist against the shoulder. Writes
``<stem>.json`` (each row with its bounds) and ``<stem>.png`` to ``--out``.

    python benchmarks/studies/reacher_bounds.py [--seeds 0] [--dynamics-steps 3000 10000]
        [--lambda-e 3e-3] [--objective equivariance] [--tolerance shared] [--threads 1]
        [--num-trajectories 100] [--bound-steps 1500] [--out benchmarks/results]
        [--stem reacher_bounds]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import output_folder

from torchrl_edas import BoundLearner, DynamicsModel
from torchrl_edas.experiments.plots import save_figure
from torchrl_edas.experiments.tasks import reacher_dataset

KEYS = ["position", "velocity"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--dynamics-steps", type=int, nargs="+", default=[3000, 10000])
    parser.add_argument("--lambda-e", type=float, nargs="+", default=[3e-3])
    parser.add_argument("--objective", choices=["equivariance", "relative"], default="equivariance")
    parser.add_argument("--tolerance", choices=["shared", "per_dim"], default="shared")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--num-trajectories", type=int, default=100)
    parser.add_argument("--bound-steps", type=int, default=1500, help="step 2's updates")
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--stem", default="reacher_bounds", help="output file name, no suffix")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out = output_folder(args.out)
    rows = []
    for seed in args.seeds:
        data = reacher_dataset(args.num_trajectories, seed=seed, progress=False)
        span = (data["position"].amax(0) - data["position"].amin(0)).tolist()
        for steps in args.dynamics_steps:
            start = time.perf_counter()
            model = DynamicsModel(state_keys=KEYS)
            fit = model.fit(data, steps=steps, seed=seed, progress=False)
            for lambda_e in args.lambda_e:
                # BoundLearner refuses per_dim without the relative objective.
                learner = BoundLearner(
                    state_keys=KEYS,
                    objective=args.objective,
                    lambda_e=lambda_e,
                    tolerance=args.tolerance,
                )
                bounds = learner.fit(data, model, steps=args.bound_steps, seed=seed, progress=False)
                shoulder, wrist = bounds.width["position"].tolist()
                row = {
                    "seed": seed,
                    "dynamics_steps": steps,
                    "val_mse": fit["val_mse"],
                    "lambda_e": lambda_e,
                    "shoulder_width": shoulder,
                    "wrist_width": wrist,
                    "angle_ranges": span,
                    "wrist_over_range": wrist / span[1],
                    "wrist_over_shoulder": wrist / shoulder,
                    "velocity_over_range": (
                        bounds.width["velocity"]
                        / (data["velocity"].amax(0) - data["velocity"].amin(0))
                    ).tolist(),
                    "bounds": bounds.to_dict(),
                    "seconds": time.perf_counter() - start,
                }
                rows.append(row)
                print(
                    f"seed {seed}, dynamics {steps} steps (val MSE {fit['val_mse']:.2e}), "
                    f"lambda_e {lambda_e:g}: shoulder {shoulder:.2f} rad, wrist {wrist:.3f} rad "
                    f"= {row['wrist_over_range']:.1%} of its range {span[1]:.2f}, "
                    f"{row['wrist_over_shoulder']:.1%} of the shoulder's width",
                    flush=True,
                )
    title = "Eq. 2" if args.objective == "equivariance" else f"Eq. 4, {args.tolerance} tolerance"
    png, js = save_figure(plot(rows, title), out / args.stem, {"command": vars(args), "rows": rows})
    print(f"wrote {js} and {png}")


def plot(rows: list[dict], objective: str) -> Figure:
    fig = Figure(figsize=(7.5, 3.4))
    ax = fig.subplots()
    # seed, dynamics steps (thousands), lambda_e: short, so a dozen bars stay readable.
    labels = [f"s{r['seed']}\n{r['dynamics_steps'] // 1000}k\n{r['lambda_e']:g}" for r in rows]
    ax.bar(range(len(rows)), [r["wrist_over_range"] for r in rows], label="wrist / its range")
    ax.plot(
        range(len(rows)), [r["wrist_over_shoulder"] for r in rows], "ko", label="wrist / shoulder"
    )
    ax.set_xticks(range(len(rows)), labels, fontsize=7)
    ax.set_xlabel("seed / dynamics steps / lambda_e")
    ax.set_ylabel("learned wrist width (fraction)")
    ax.set_title(f"Planar Reacher hard: the wrist bound ({objective})", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
