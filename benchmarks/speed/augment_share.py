"""EquivariantAugment's cost as a share of a full training step, measured side by side.

A full step is what a user pays per gradient update: ``rb.sample()``, CRRLoss forward and
backward, Adam and the soft target update (goal-conditioned networks of TorchRL MLPs, Point
Mass sizes: 2-d position, velocity and goal). The same buffer is sampled with an identity
Transform (TorchRL's cost of having any transform), with EquivariantAugment, and, with
``--baseline REV``, with ``augment.py`` as it was at git revision REV; sampling alone is timed
interleaved over many calls (its differences are tens of microseconds, far below a step's
noise), the full step separately. Printed: each transform's sampling time, the step's time,
and the sampling differences as shares of the step.

    python benchmarks/speed/augment_share.py [--repeats 15] [--calls 300] [--steps 30]
        [--num-cells 128 128] [--batch 256] [--baseline REV]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import (
    POINT_MASS_GOALS,
    Identity,
    buffer,
    crr_learner,
    crr_step_seconds,
    interleaved_medians,
    module_at_revision,
    point_mass_bounds,
    point_mass_like,
)

from torchrl_edas import EquivariantAugment

KEYS = ["position", "velocity", "goal"]
GOALS = POINT_MASS_GOALS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--calls", type=int, default=300, help="rb.sample() calls per repeat")
    parser.add_argument("--steps", type=int, default=30, help="full steps per repeat")
    parser.add_argument("--num-cells", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--size", type=int, default=30_000, help="transitions in the buffer")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--baseline", metavar="REV", help="also time augment.py at revision REV")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    data = point_mass_like(args.size)
    bounds = point_mass_bounds()
    transforms = {
        "identity": Identity(),
        "edas": EquivariantAugment(bounds, goal_keys=GOALS),
    }
    if args.baseline:
        old = module_at_revision("torchrl_edas/augment.py", args.baseline).EquivariantAugment
        transforms[f"edas@{args.baseline}"] = old(bounds, goal_keys=GOALS)
    rbs = {name: buffer(data, args.batch, t) for name, t in transforms.items()}

    loss, optimizer, updater = crr_learner(
        data, in_keys=KEYS, num_cells=args.num_cells, goal_keys=GOALS
    )

    def steps(n: int) -> float:
        return crr_step_seconds(loss, optimizer, updater, rbs["edas"], n)

    med, step = interleaved_medians(
        rbs, steps, repeats=args.repeats, calls=args.calls, steps=args.steps, warmup=20
    )
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), batch {args.batch}, "
        f"networks {tuple(args.num_cells)}, medians of {args.repeats} interleaved repeats"
    )
    for name, us in med.items():
        print(f"rb.sample() with {name:<16} {us:9.1f} us")
    print(f"full step (sample + CRRLoss + Adam + SoftUpdate, EDAS) {step:9.1f} us")
    extra = med["edas"] - med["identity"]
    print(f"EDAS - identity: {extra:.1f} us = {100 * extra / step:.2f}% of a full step")
    for name in med:
        if name.startswith("edas@"):
            saved = med["edas"] - med[name]
            print(
                f"edas - {name}: {saved:.1f} us = {100 * saved / step:.2f}% of a full step "
                "(what the baseline's code saves, if positive)"
            )


if __name__ == "__main__":
    main()
