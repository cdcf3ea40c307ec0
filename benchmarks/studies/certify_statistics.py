"""Which statistic can certify bounds? Three candidates, per dimension and width, on Reacher and
Point Mass (the evidence of docs/design-notes.md, "Certified bounds: a sign test, the
ensemble's disagreement excused").

Reads the stages ``benchmarks/studies/certified_bounds.py`` cached (run it first, same ``--cache``):
step 1's model, the learned bounds and the ensemble. For each dimension alone, translated by
offsets from its learned interval scaled by 1, 1/2, ..., 1/256, on ``--held-out`` fresh
trajectories, prints:

- ``mean``: the mean growth of the error, in units of the mean untranslated error (one model);
- ``1 model``: the share of transitions whose error grows (one model);
- ``ensemble``: the share whose error grows by more than the ensemble's disagreement does
  (what :func:`torchrl_edas.certify_bounds` tests).

    python benchmarks/studies/certify_statistics.py [--tasks reacher point_mass] [--seed 0]
        [--held-out 100] [--widths 9] [--cache runs/certified_bounds]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import CERTIFIED_TASKS

from torchrl_edas import TranslationBounds, ValidityCheck, uniform_offsets
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.experiments.stages import load_stage

STATE_KEYS = ["position", "velocity"]  # the certified tasks' (Point Mass, Reacher)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", choices=CERTIFIED_TASKS, default=CERTIFIED_TASKS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--held-out", type=int, default=100)
    parser.add_argument("--widths", type=int, default=9, help="scales 1, 1/2, ... of each")
    parser.add_argument("--cache", default="runs/certified_bounds")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for task in args.tasks:
        recipe = RECIPES[task]
        folder = Path(args.cache) / f"{task}-{args.seed}"
        if not (folder / "stages" / "ensemble").exists():
            raise SystemExit(
                f"{folder} has no ensemble stage: run benchmarks/studies/certified_bounds.py"
            )
        ensemble = load_stage(folder, "ensemble", kind="torch")
        bounds = TranslationBounds(**load_stage(folder, "bounds")["bounds"])
        held = recipe.held_out(args.held_out, Seeds(args.seed))
        periods = recipe.periods
        checks = {
            "one": ValidityCheck(ensemble.models[:1], state_keys=STATE_KEYS, periods=periods),
            "all": ValidityCheck(ensemble.models, state_keys=STATE_KEYS, periods=periods),
        }
        for check in checks.values():
            check.calibrate(held)
        low, high = (b.to(torch.float64) for b in bounds.flat())
        n = len(held)
        zero = torch.zeros(n, len(low), dtype=torch.float64)
        base = {name: check.statistics(held, zero) for name, check in checks.items()}
        gen = torch.Generator().manual_seed(0)
        names = ["position[0]", "position[1]", "velocity[0]", "velocity[1]"]
        print(f"\n{task}, seed {args.seed}, {n} held-out transitions")
        print(f"{'dim':<12}{'width':>10}{'mean':>10}{'1 model':>10}{'ensemble':>10}")
        for d, name in enumerate(names):
            for k in range(args.widths):
                scale = torch.zeros_like(low)
                scale[d] = 2.0**-k
                offsets = uniform_offsets(low * scale, high * scale, n, gen)
                e1, _ = checks["one"].statistics(held, offsets)
                ea, va = checks["all"].statistics(held, offsets)
                growth = e1 - base["one"][0]
                mean = (growth.mean() / base["one"][0].mean()).item()
                one = (growth > 0).double().mean().item()
                change = (ea - va) - (base["all"][0] - base["all"][1])
                share = (change > 0).double().mean().item()
                width = (scale[d] * (high[d] - low[d])).item()
                print(f"{name:<12}{width:>10.3g}{mean:>10.3g}{one:>10.1%}{share:>10.1%}")


if __name__ == "__main__":
    main()
