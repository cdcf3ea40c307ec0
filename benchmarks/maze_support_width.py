"""How wide the support grid of the validity check may be: physically valid share against the
share translated, per ``support_width``, on finished runs of ``examples/point_maze.py``.

For each run (``--runs``) and width (``--widths``, in standard deviations of the positions),
the run's ensemble is recalibrated with that grid and 20 batches of 256 are translated by the
box its ``edas_valid`` filters (3 redraws, as the example), each translated transition replayed
in the simulator (``translation_validity``). Writes ``benchmarks/results/maze_support_width.json``.

    python benchmarks/maze_support_width.py --runs runs/maze/umaze-0 runs/maze/medium-0
        [--widths 0.25 0.1 0.05] [--batches 20] [--redraws 3]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from _common import maze_run

from torchrl_edas import EquivariantAugment, ValidityCheck
from torchrl_edas.experiments.tasks import translation_validity
from torchrl_edas.experiments.training import offline_buffer
from torchrl_edas.utils import make_generator

GOALS = {"desired_goal": ("observation", [0, 1]), "achieved_goal": ("observation", [0, 1])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--widths", type=float, nargs="+", default=[0.25, 0.1, 0.05])
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--redraws", type=int, default=3)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for path in args.runs:
        run = maze_run(path)
        task, data = run["task"], run["data"]
        for width in args.widths:
            check = ValidityCheck(
                run["models"], state_keys=["observation"], support_width=width,
                support_dims=list(range(task.position_dim)),
            ).calibrate(run["held_out"], support=data)  # fmt: skip
            augment = EquivariantAugment(
                run["wide"], goal_keys=GOALS, validity=check, redraws=args.redraws,
                generator=make_generator(seed=0),
            )  # fmt: skip
            rb = offline_buffer(data, batch_size=256, generator=make_generator(seed=0))
            valid, moved = [], []
            for _ in range(args.batches):
                raw = rb.sample()
                offset = augment(raw.clone())["edas", "offset", "observation"]
                translated = (offset != 0).any(-1)
                valid.append(translation_validity(task, raw[translated], offset[translated]))
                moved.append(translated)
            row = {
                "run": path,
                "support_width": width,
                "valid": torch.cat(valid).double().mean().item(),
                "translated": torch.cat(moved).double().mean().item(),
            }
            rows.append(row)
            print(f"{path:<24} width {width:<5} {row['valid']:.1%} physically valid, "
                  f"{row['translated']:.1%} of the batch translated")  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "maze_support_width.json").write_text(
        json.dumps({"settings": vars(args), "rows": rows}, indent=2)
    )


if __name__ == "__main__":
    main()
