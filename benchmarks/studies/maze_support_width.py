"""How wide the support grid of the validity check may be: physically valid share against the
share translated, per ``support_width``, on finished runs of ``examples/point_maze.py``.

For each run (``--runs``), width (``--widths``, in standard deviations of the positions) and
setting of ``support_next`` and ``support_goals`` (``--support-next``, ``--support-goals``:
whether the translated next state, and the translated goal, must lie in the grid too), the
run's ensemble is recalibrated with that grid and 20 batches of 256 are translated by the box
its ``edas_valid`` filters (``--redraws``), each translated transition replayed in the
simulator (``replay_translations``); also the share of translated goals that lie in a free
cell. Writes ``benchmarks/results/maze_support_width.json`` (``--name`` changes the file's
name).

    python benchmarks/studies/maze_support_width.py --runs runs/maze/umaze-0 runs/maze/medium-0
        [--widths 0.25 0.1 0.05] [--support-next on off] [--support-goals on off]
        [--batches 20] [--redraws 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import maze_run, write_rows

from torchrl_edas import EquivariantAugment, ValidityCheck
from torchrl_edas.experiments.tasks import replay_translations
from torchrl_edas.experiments.training import offline_buffer
from torchrl_edas.utils import make_generator

GOALS = {"desired_goal": ("observation", [0, 1]), "achieved_goal": ("observation", [0, 1])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--widths", type=float, nargs="+", default=[0.25, 0.1, 0.05])
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--redraws", type=int, default=3)
    parser.add_argument("--support-next", nargs="+", choices=["on", "off"], default=["off"])
    parser.add_argument("--support-goals", nargs="+", choices=["on", "off"], default=["off"])
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--name", default="maze_support_width")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for path in args.runs:
        run = maze_run(path)
        task, data = run["task"], run["data"]
        positions = list(range(task.position_dim))
        settings = [(w, n, g) for w in args.widths for n in args.support_next
                    for g in args.support_goals]  # fmt: skip
        for width, support_next, support_goals in settings:
            check = ValidityCheck(
                run["models"], state_keys=["observation"], support_width=width,
                support_dims=positions, support_next=support_next == "on",
                support_goals={"desired_goal": positions} if support_goals == "on" else None,
            ).calibrate(run["held_out"], support=data)  # fmt: skip
            augment = EquivariantAugment(
                run["wide"], goal_keys=GOALS, validity=check, redraws=args.redraws,
                generator=make_generator(seed=0),
            )  # fmt: skip
            rb = offline_buffer(data, batch_size=256, generator=make_generator(seed=0))
            replay = replay_translations(task, rb.sample, augment, args.batches)
            rates = replay.rates()
            goals = task.in_free_cell(replay.augmented["desired_goal"].double())
            row = {
                "run": path,
                "support_width": width,
                "support_next": support_next,
                "support_goals": support_goals,
                "valid": rates["valid"],
                "translated": rates["translated"],
                "goals_free": goals.double().mean().item(),
            }
            rows.append(row)
            print(f"{path:<24} width {width:<5} next {support_next:<3} goals {support_goals:<3} "
                  f"{row['valid']:.1%} valid, {row['translated']:.1%} of the batch translated, "
                  f"{row['goals_free']:.1%} of their goals in a free cell")  # fmt: skip
    write_rows(args, rows)


if __name__ == "__main__":
    main()
