"""Learned against certified bounds on Reacher and Point Mass, seed by seed (issue: "bounds you can
trust").

For each task and seed: the example's dataset (``--num-trajectories``, 100), step 1's dynamics model
and step 2's bounds (Eq. 2), an ensemble of ``--ensemble`` dynamics models (step 1's and more fitted
like it) and the certificate of :func:`torchrl_edas.certify_bounds` on held-out data (``--held-out``
fresh trajectories, the seed tree's ``held_out`` child). Prints each dimension's learned and
certified width against the data's range, the claims (Reacher: wrist below 2% of its range, shoulder
wider than pi; Point Mass: positions reach the test goals at +-0.25, velocities collapse) and writes
``certified_bounds.json`` and ``.png`` to ``--out``. Stages are cached in ``--cache`` (a re-run
reuses them).

    python benchmarks/studies/certified_bounds.py [--tasks reacher point_mass] [--seeds 0 1 2]
        [--ensemble 4] [--held-out 20] [--num-trajectories 100] [--dynamics-steps 3000]
        [--bound-steps 1500] [--threads 1] [--cache runs/certified_bounds]
        [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from pathlib import Path

import torch
from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import CERTIFIED_TASKS, output_folder

from torchrl_edas import BoundLearner, DynamicsModel, certify_bounds
from torchrl_edas.experiments.pipeline import (
    certify,
    fit_bounds,
    fit_dynamics,
    fit_ensemble,
)
from torchrl_edas.experiments.plots import save_figure
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.experiments.stages import Stages
from torchrl_edas.experiments.tasks import PointMassTask

STATE_KEYS = ["position", "velocity"]  # the certified tasks' (Point Mass, Reacher)

TASKS = CERTIFIED_TASKS
# The shoulder is an angle: translated past pi it is the state it is (ReacherTask.periodic).


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--ensemble", type=int, default=4)
    parser.add_argument("--held-out", type=int, default=20, help="held-out trajectories")
    parser.add_argument("--num-trajectories", type=int, default=100, help="the dataset's")
    parser.add_argument("--dynamics-steps", type=int, default=3000)
    parser.add_argument("--bound-steps", type=int, default=1500)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cache", default="runs/certified_bounds")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows, claims = [], {}
    for task in args.tasks:
        for seed in args.seeds:
            start = time.perf_counter()
            recipe = RECIPES[task]
            data = recipe.dataset(
                args.num_trajectories, seed=seed, cache_dir=Path(args.cache) / "data"
            )
            held = recipe.held_out(args.held_out, Seeds(seed))
            stages = Stages(Path(args.cache) / f"{task}-{seed}", {"seed": seed})
            fit = {"seed": seed, "progress": False}
            model = fit_dynamics(
                stages, DynamicsModel(state_keys=STATE_KEYS), data, steps=args.dynamics_steps, **fit
            )
            learner = BoundLearner(state_keys=STATE_KEYS)
            learned = fit_bounds(stages, learner, data, model, steps=args.bound_steps, **fit).bounds
            models = fit_ensemble(
                stages, model, data, size=args.ensemble, steps=args.dynamics_steps, **fit
            )
            check = recipe.validity_check(models, held, data)
            certify_them = functools.partial(certify_bounds, learned, held, check, seed=seed)
            certificate = certify(stages, certify_them)
            certified = certificate.bounds
            states = torch.cat([data[k] for k in STATE_KEYS], -1)
            span = (states.amax(0) - states.amin(0)).tolist()
            widths = [(h - lo) for lo, h in zip(*learned.flat(), strict=True)]
            kept = [(h - lo) for lo, h in zip(*certified.flat(), strict=True)]
            for d, name in enumerate(["position[0]", "position[1]", "velocity[0]", "velocity[1]"]):
                rows.append(
                    {
                        "task": task,
                        "seed": seed,
                        "dim": name,
                        "data_span": span[d],
                        "learned": widths[d].item(),
                        "certified": kept[d].item(),
                        "learned_share": widths[d].item() / span[d],
                        "certified_share": kept[d].item() / span[d],
                    }
                )
            claims[f"{task}-{seed}"] = _claims(task, certified, span)
            print(f"\n{task} seed {seed} ({time.perf_counter() - start:.0f} s)")
            print(_report(certificate.to_dict()))
    print(f"\n{'task':<11}{'seed':>5}  {'dim':<12}{'span':>8}{'learned':>10}{'':>8}"
          f"{'certified':>11}{'':>8}")  # fmt: skip
    for r in rows:
        print(
            f"{r['task']:<11}{r['seed']:>5}  {r['dim']:<12}{r['data_span']:>8.3g}"
            f"{r['learned']:>10.3g}{r['learned_share']:>8.1%}{r['certified']:>11.3g}"
            f"{r['certified_share']:>8.1%}"
        )
    print()
    for run, checks in claims.items():
        for name, ok in checks.items():
            print(f"{run:<14} {name:<44} {'holds' if ok else 'FAILS'}")
    out = output_folder(args.out)
    numbers = {"settings": vars(args), "rows": rows, "claims": claims}
    (out / "certified_bounds.json").write_text(json.dumps(numbers, indent=2))
    save_figure(_figure(rows), out / "certified_bounds", numbers)


def _report(certificate: dict) -> str:
    lines = []
    for dim in certificate["dims"]:
        tests = ", ".join(
            f"{t['width']:.3g}: {t['worse']:.0%}{'' if t['passed'] else ' x'}" for t in dim["tests"]
        )
        lines.append(f"  {dim['name']}: share of transitions worse at width {tests}")
    joint = certificate["joint"][-1]
    lines.append(f"  jointly: factor {joint['scale']:.3g}, {joint['worse']:.0%} worse")
    return "\n".join(lines)


def _claims(task: str, certified, span) -> dict[str, bool]:
    width = (certified.flat()[1] - certified.flat()[0]).tolist()
    if task == "reacher":
        return {
            "wrist certified below 2% of its range": width[1] < 0.02 * span[1],
            "shoulder certified wider than pi": width[0] > math.pi,
        }
    low, high = certified["position"]
    g = PointMassTask().goal_range
    return {
        "positions reach the test goals (+-0.25)": bool((low <= -g).all() and (high >= g).all()),
        "velocities below 5% of their range": all(
            w < 0.05 * s for w, s in zip(width[2:], span[2:])
        ),
    }


def _figure(rows: list[dict]) -> Figure:
    tasks = sorted({r["task"] for r in rows})
    fig = Figure(figsize=(5 * len(tasks), 3.5))
    for ax, task in zip(fig.subplots(1, len(tasks), squeeze=False)[0], tasks, strict=True):
        mine = [r for r in rows if r["task"] == task]
        dims = list(dict.fromkeys(r["dim"] for r in mine))
        for i, dim in enumerate(dims):
            these = [r for r in mine if r["dim"] == dim]
            ax.scatter([i - 0.1] * len(these), [r["learned_share"] for r in these], c="C0",
                       label="learned (Eq. 2)" if i == 0 else None)  # fmt: skip
            ax.scatter([i + 0.1] * len(these), [r["certified_share"] for r in these], c="C1",
                       label="certified" if i == 0 else None)  # fmt: skip
        ax.set_xticks(range(len(dims)), dims)
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.set_ylabel("width / data's range")
        ax.set_title(task)
        ax.legend()
    return fig


if __name__ == "__main__":
    main()
