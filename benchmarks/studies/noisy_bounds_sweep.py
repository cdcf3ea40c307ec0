"""The relative objective (Eq. 4) on noisy Point Mass, seed by seed: which variant suppresses x.

For each seed, one noise-aware dynamics model (``scale_key``), then BoundLearner's relative
objective with one shared tolerance (Eq. 4) or one per dimension, each with and without
``contain_identity`` (0 kept inside every interval), and each ``--lambda-e``. Prints the x and y
intervals and the x/y width ratio (the paper's claim, Fig. 6b: x suppressed; the examples'
criterion: x width at most half the y width) and writes ``noisy_bounds_sweep.json`` and
``noisy_bounds_sweep.png`` to ``--out``.

    python benchmarks/studies/noisy_bounds_sweep.py [--seeds 0 1 2] [--lambda-e 3e-3]
        [--trajectory-steps 300] [--num-trajectories 100] [--dynamics-steps 3000]
        [--bound-steps 1500] [--threads 1] [--out benchmarks/results]

The defaults are the example's data. At 300 steps most transitions are at rest at (0, 0), on
the noise boundary (the shares measured: docs/results.md, Noisy Point Mass);
``--trajectory-steps 100`` shows what shorter trajectories do to the bounds,
``--settle-steps K`` what ending each trajectory K steps after it reaches the goal does. Each
seed's data are summarized first: when the trajectories first come within 0.02 of the goal,
and the share of transitions within 0.05 of x = 0. ``--data-only`` stops after that summary.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import torch
from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import output_folder

from torchrl_edas import BoundLearner, DynamicsModel
from torchrl_edas.experiments.plots import save_figure
from torchrl_edas.experiments.tasks import noisy_point_mass_dataset

KEYS = ["position", "velocity"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--lambda-e", type=float, nargs="+", default=[3e-3])
    parser.add_argument("--trajectory-steps", type=int, default=300)
    parser.add_argument("--num-trajectories", type=int, default=100)
    parser.add_argument("--settle-steps", type=int, default=None)
    parser.add_argument("--data-only", action="store_true", help="only summarize the data")
    parser.add_argument("--dynamics-steps", type=int, default=3000, help="step 1's updates")
    parser.add_argument("--bound-steps", type=int, default=1500, help="step 2's updates")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out = output_folder(args.out)
    rows = []
    print(f"{'seed':>4} {'tolerance':>9} {'contain 0':>9} {'lambda_e':>8}  x interval        "
          f"y interval        x/y")  # fmt: skip
    for seed in args.seeds:
        data = noisy_point_mass_dataset(
            args.num_trajectories,
            seed=seed,
            steps=args.trajectory_steps,
            settle_steps=args.settle_steps,
        )
        summarize(data, seed)
        if args.data_only:
            continue
        model = DynamicsModel(state_keys=KEYS, scale_key="next_scale")
        model.fit(data, steps=args.dynamics_steps, seed=seed, progress=False)
        for tolerance, contain, lambda_e in itertools.product(
            ("shared", "per_dim"), (True, False), args.lambda_e
        ):
            start = time.perf_counter()
            learner = BoundLearner(
                state_keys=KEYS,
                objective="relative",
                scale_key="next_scale",
                tolerance=tolerance,
                contain_identity=contain,
                lambda_e=lambda_e,
            )
            bounds = learner.fit(data, model, steps=args.bound_steps, seed=seed, progress=False)
            (x_lo, y_lo), (x_hi, y_hi) = (b.tolist() for b in bounds["position"])
            x, y = x_hi - x_lo, y_hi - y_lo
            rows.append(
                {
                    "seed": seed,
                    "tolerance": tolerance,
                    "contain_identity": contain,
                    "lambda_e": lambda_e,
                    "x": [x_lo, x_hi],
                    "y": [y_lo, y_hi],
                    "x_over_y": x / y if y > 0 else None,
                    "velocity_widths": bounds.width["velocity"].tolist(),
                    "seconds": time.perf_counter() - start,
                }
            )
            print(
                f"{seed:>4} {tolerance:>9} {contain!s:>9} {lambda_e:>8.0e}  "
                f"[{x_lo:6.3f}, {x_hi:6.3f}]  [{y_lo:6.3f}, {y_hi:6.3f}]  {x / y:6.3f}",
                flush=True,
            )
    if not args.data_only:
        png, js = save_figure(
            plot(rows), out / "noisy_bounds_sweep", {"command": vars(args), "rows": rows}
        )
        print(f"wrote {js} and {png}")


def summarize(data, seed: int) -> None:
    ids = data["collector", "traj_ids"]
    near = data["position"].norm(dim=-1) < 0.02
    reached = torch.zeros(int(ids.max()) + 1, dtype=torch.bool).index_put_(
        (ids,), near, accumulate=True
    )
    first = torch.tensor(
        [
            int(data["step_count"][(ids == i) & near].min())
            for i in range(len(reached))
            if reached[i]
        ],
        dtype=torch.float,
    )
    quantiles = torch.quantile(first, torch.tensor([0.1, 0.5, 0.9])).tolist() if len(first) else []
    boundary = (data["position"][:, 0].abs() < 0.05).float().mean().item()
    print(
        f"seed {seed}: {len(data)} transitions; {reached.float().mean().item():.0%} of the "
        f"trajectories come within 0.02 of the goal, first at steps "
        f"{[round(q) for q in quantiles]} (10/50/90%); {boundary:.0%} of the transitions have "
        "|x| < 0.05",
        flush=True,
    )


def plot(rows: list[dict]) -> Figure:
    variants = sorted({(r["tolerance"], r["contain_identity"], r["lambda_e"]) for r in rows})
    seeds = sorted({r["seed"] for r in rows})
    fig = Figure(figsize=(6.4, 3.4))
    ax = fig.subplots()
    width = 0.8 / len(variants)
    for n, variant in enumerate(variants):
        ratios = [
            next(r["x_over_y"] for r in rows if r["seed"] == s and variant == (
                r["tolerance"], r["contain_identity"], r["lambda_e"]))
            for s in seeds
        ]  # fmt: skip
        label = f"{variant[0]}, contain 0: {variant[1]}, lambda_e {variant[2]:g}"
        ax.bar([s + n * width for s in range(len(seeds))], ratios, width, label=label)
    ax.axhline(0.5, color="k", lw=0.8, ls="--", label="criterion: x <= y / 2")
    ax.set_xticks([s + 0.4 - width / 2 for s in range(len(seeds))], [f"seed {s}" for s in seeds])
    ax.set_ylabel("learned x width / y width")
    ax.set_title("noisy Point Mass, relative objective (Eq. 4)", fontsize=9)
    ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
