"""Steps 1 + 2 of EDAS on the paper's Point Mass dataset, with the defaults: time and bounds.

Fits a DynamicsModel and a BoundLearner (Eq. 2) with their default settings, times both,
prints the learned bounds and the symmetry report, and checks them against the paper's
Fig. 3b (position bounds cover the arena, about +-0.3; velocity widths under 5% of the
position widths). Then the ablation of Fig. 3a (entropy only: the bounds explode) with the
same budget. With ``--noisy`` also the noisy Point Mass of Fig. 6 (noise on s' where x > 0)
under the relative objective (Eq. 4) and, for comparison, Eq. 2, each with a model of the
mean and with a model that also predicts its noise (``scale_key``).

Writes ``bounds.json`` (every run's bounds per logged step, its loss terms, the timings)
and ``bounds.png`` (bounds over iterations, Fig. 3a/3b style) to ``--out``.

    python benchmarks/studies/bound_fitting.py [--num-trajectories 100] [--seed 0] [--threads 1]
        [--dynamics-steps 3000] [--bound-steps 1500] [--cache-dir DIR] [--out outputs/bound_fitting]
        [--noisy]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import output_folder

from torchrl_edas import BoundLearner, DynamicsModel, symmetry_report
from torchrl_edas.experiments.tasks import noisy_point_mass_dataset, point_mass_dataset
from torchrl_edas.utils import key_str

KEYS = ["position", "velocity"]


def fit_steps_1_and_2(
    data,
    *,
    seed: int,
    objectives: list[str],
    scale_key: str | None = None,
    dynamics_steps: int = 3000,
    bound_steps: int = 1500,
) -> dict:
    """Step 1 once, then step 2 for each objective; timings in seconds."""
    start = time.perf_counter()
    model = DynamicsModel(state_keys=KEYS, scale_key=scale_key)
    metrics = model.fit(data, steps=dynamics_steps, seed=seed)
    runs = {"dynamics": {**metrics, "seconds": time.perf_counter() - start}}
    for objective in objectives:
        start = time.perf_counter()
        learner = BoundLearner(state_keys=KEYS, objective=objective, scale_key=scale_key)
        bounds = learner.fit(data, model, steps=bound_steps, seed=seed)
        runs[objective] = {
            "seconds": time.perf_counter() - start,
            "bounds": bounds,
            "history": learner.history,
        }
    return runs


def history_json(history: list[dict]) -> dict:
    """Column form: ``step``, each term, and ``low``/``high`` per ``key[i]``, for plotting."""
    out = {"step": [h["step"] for h in history], "low": {}, "high": {}}
    for name in ("loss", "loss_eq", "loss_dyn", "entropy", "validity"):
        out[name] = [h.get(name) for h in history]
    for which in ("low", "high"):
        for h in history:
            td = getattr(h["bounds"], which)
            for key in h["bounds"].keys:
                for i, v in enumerate(td.get(key).flatten().tolist()):
                    out[which].setdefault(f"{key_str(key)}[{i}]", []).append(v)
    return out


def check(bounds) -> dict:
    position, velocity = bounds.width["position"], bounds.width["velocity"]
    low, high = bounds["position"]
    return {
        "position_low": low.tolist(),
        "position_high": high.tolist(),
        "velocity_width_over_position_width": (velocity / position).tolist(),
        "positions_cover_arena": bool((low <= -0.28).all() and (high >= 0.28).all()),
        "velocities_collapse": bool((velocity < 0.05 * position).all()),
    }


def plot(panels: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, (title, hist) in zip(axes[0], panels.items(), strict=True):
        for n, name in enumerate(hist["low"]):
            color = f"C{n}"
            ax.plot(hist["step"], hist["high"][name], color=color, label=name)
            ax.plot(hist["step"], hist["low"][name], color=color)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("iteration")
        ax.axhline(0.0, color="k", lw=0.5)
    axes[0][0].set_ylabel("bounds (state units)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num-trajectories", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--dynamics-steps", type=int, default=3000, help="step 1's updates")
    parser.add_argument("--bound-steps", type=int, default=1500, help="step 2's updates")
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--out", default="outputs/bound_fitting")
    parser.add_argument("--noisy", action="store_true", help="also the noisy Point Mass")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out = output_folder(args.out)
    budget = {"dynamics_steps": args.dynamics_steps, "bound_steps": args.bound_steps}

    start = time.perf_counter()
    data = point_mass_dataset(args.num_trajectories, seed=args.seed, cache_dir=args.cache_dir)
    collect_s = time.perf_counter() - start
    runs = fit_steps_1_and_2(data, seed=args.seed, objectives=["equivariance", "entropy"], **budget)
    fit_s = runs["dynamics"]["seconds"] + runs["equivariance"]["seconds"]
    result = {
        "command": vars(args),
        "transitions": len(data),
        "collect_seconds": collect_s,
        "dynamics": runs["dynamics"],
        "steps_1_and_2_seconds": fit_s,
    }
    print(f"Point Mass, {len(data)} transitions (collected/loaded in {collect_s:.1f} s)")
    print(
        f"step 1: {runs['dynamics']['seconds']:.1f} s, val MSE "
        f"{runs['dynamics']['val_mse']:.2e} (units of the spread of s' - s)"
    )
    print(f"step 2: {runs['equivariance']['seconds']:.1f} s; steps 1 + 2: {fit_s:.1f} s")
    panels = {}
    for name, title in (("equivariance", "Eq. 2 (Fig. 3b)"), ("entropy", "entropy only (Fig. 3a)")):
        bounds = runs[name]["bounds"]
        print(f"\n{title}:\n{bounds}\n{symmetry_report(bounds, data)}")
        result[name] = {
            "seconds": runs[name]["seconds"],
            "bounds": bounds.to_dict(),
            "check": check(bounds),
            "history": history_json(runs[name]["history"]),
        }
        panels[title] = result[name]["history"]
    print("\nFig. 3b checks:", json.dumps(result["equivariance"]["check"], indent=1))

    if args.noisy:
        noisy = noisy_point_mass_dataset(
            args.num_trajectories, seed=args.seed, cache_dir=args.cache_dir
        )
        result["noisy"] = {}
        # A model of the mean only, then one that also predicts its noise (scale_key).
        for scale_key in (None, "next_scale"):
            runs = fit_steps_1_and_2(
                noisy,
                seed=args.seed,
                objectives=["relative", "equivariance"],
                scale_key=scale_key,
                **budget,
            )
            model = "noise-aware model" if scale_key else "mean model"
            result["noisy"][model] = {"dynamics": runs["dynamics"]}
            for name in ("relative", "equivariance"):
                bounds = runs[name]["bounds"]
                x, y = bounds.width["position"].tolist()
                title = f"noisy Point Mass, {name}, {model}"
                print(f"\n{title}: x width {x:.3f}, y width {y:.3f}\n{bounds}")
                result["noisy"][model][name] = {
                    "seconds": runs[name]["seconds"],
                    "bounds": bounds.to_dict(),
                    "x_over_y_width": x / y,
                    "history": history_json(runs[name]["history"]),
                }
                if name == "relative":
                    panels[title] = result["noisy"][model][name]["history"]

    (out / "bounds.json").write_text(json.dumps(result, indent=1))
    plot(panels, out / "bounds.png")
    print(f"\nwrote {out / 'bounds.json'} and {out / 'bounds.png'}")


if __name__ == "__main__":
    main()
