"""What per-sample validity costs inside ``rb.sample()``, as a share of a full training step.

Reads a run of ``examples/point_maze.py`` (``--run``, its cached stages: the dataset, the
ensemble of the validity check, the learned and certified bounds) and times, interleaved, the
same buffer sampled with an identity Transform, with ``EquivariantAugment`` (the box that
``edas_valid`` filters: Eq. 2's positions, the certified velocities) and with
``EquivariantAugment(validity=check)`` after 0, 1 and 3 redraws; then a full CRR step (sample
with validity + CRRLoss forward and backward + Adam + SoftUpdate, the example's
networks). Printed: each sampling time, the step's, and what the check adds as a share of the
step, with the share of the batch translated.

    python benchmarks/speed/validity_share.py --run runs/maze/umaze-0 [--repeats 9] [--calls 100]
        [--steps 30] [--batch 256] [--threads 1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import (
    Identity,
    buffer,
    crr_learner,
    crr_step_seconds,
    interleaved_medians,
    maze_run,
)

from torchrl_edas import EquivariantAugment, ValidityCheck

GOALS = {"desired_goal": ("observation", [0, 1]), "achieved_goal": ("observation", [0, 1])}
IN_KEYS = ["observation", "desired_goal"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="an examples/point_maze.py output dir")
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--calls", type=int, default=100, help="rb.sample() calls per repeat")
    parser.add_argument("--steps", type=int, default=30, help="full steps per repeat")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    run = maze_run(args.run)
    config, data, bounds = run["config"], run["data"], run["wide"]
    check = ValidityCheck(
        run["models"],
        state_keys=["observation"],
        support_dims=list(range(run["task"].position_dim)),
    ).calibrate(run["held_out"], support=data)
    transforms = {"identity": Identity(), "edas": EquivariantAugment(bounds, goal_keys=GOALS)}
    for redraws in (0, 1, 3):
        transforms[f"edas+validity, {redraws} redraws"] = EquivariantAugment(
            bounds, goal_keys=GOALS, validity=check, redraws=redraws
        )
    rbs = {name: buffer(data, args.batch, t) for name, t in transforms.items()}
    kept = {
        name: rb.sample()["edas", "valid"].float().mean().item()
        for name, rb in rbs.items()
        if "validity" in name
    }

    loss, optimizer, updater = crr_learner(
        data, in_keys=IN_KEYS, num_cells=config["train"]["num_cells"], goal_keys=GOALS
    )
    full = rbs["edas+validity, 1 redraws"]

    def steps(n: int) -> float:
        return crr_step_seconds(loss, optimizer, updater, full, n)

    med, step = interleaved_medians(
        rbs, steps, repeats=args.repeats, calls=args.calls, steps=args.steps
    )
    print(
        f"{args.run}: {len(check.models)} models, torch {torch.__version__}, "
        f"{args.threads} thread(s), batch {args.batch}, "
        f"networks {tuple(config['train']['num_cells'])}, "
        f"medians of {args.repeats} interleaved repeats"
    )
    for name, us in med.items():
        share = f", {kept[name]:.1%} of the batch translated" if name in kept else ""
        print(f"rb.sample() with {name:<28} {us:9.1f} us{share}")
    print(
        f"full step (sample with validity, 1 redraw + CRRLoss + Adam + SoftUpdate) {step:9.1f} us"
    )
    for name in med:
        if "validity" in name:
            extra = med[name] - med["edas"]
            print(f"{name} - edas: {extra:.1f} us = {100 * extra / step:.2f}% of a full step")
    extra = med["edas"] - med["identity"]
    print(f"edas - identity: {extra:.1f} us = {100 * extra / step:.2f}% of a full step")


if __name__ == "__main__":
    main()
