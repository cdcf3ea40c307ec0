"""Mirror discovery (issue 29): which mirrors does :func:`torchrl_edas.discover_mirrors` find,
on systems that have them and on systems built to break them?

For each system: a training set and held-out trajectories, an ensemble of ``--ensemble``
dynamics models fitted on the training set, and :func:`discover_mirrors` on the held-out data.
Each accepted mirror is compared with the system's physical ones (state map and action map,
the centre reported beside): a match is *found*, anything else a *false positive*, a physical
one not accepted *missed*.

- ``point_mass``: dm_control Point Mass (the example's data): the square's 7 symmetries (the
  mirrors in x and y, the half turn, the two diagonal reflections, the two quarter turns), the
  action mapped with the position.
- ``reacher``: Planar Reacher hard: both angles and velocities negated with both torques.
- ``reacher_pairs``: the same models, the candidates built from the layout's pairs (each
  angle with its velocity) instead of the Jacobian's groups: the shoulder or the wrist alone,
  and the swaps, are not symmetries of the arm.
- ``gravity``, ``unequal_gains``, ``wall_one_side``: the planar masses of
  :mod:`torchrl_edas.experiments.tasks.asymmetric`: only the mirror the asymmetry leaves
  (x for gravity along y; y for the others).
- ``symmetric``: their symmetric control (a box, no asymmetry): the square's 7.
- ``box_5d``: the same box in 5 dimensions (a 10-dimensional state, 5 actions), for the
  search's cost: every negation of one or two axes and every swap of two, 55 candidates.

Writes ``mirror_discovery.json`` and ``.md`` to ``--out`` and prints each system's table.

    python benchmarks/studies/mirror_discovery.py [--systems point_mass reacher reacher_pairs
        gravity unequal_gains wall_one_side symmetric box_5d] [--seed 0] [--ensemble 3]
        [--held-out 100] [--dynamics-steps 2000] [--threads 1] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import output_folder

from torchrl_edas import DynamicsModel
from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.experiments.tasks import point_mass_dataset, reacher_dataset
from torchrl_edas.experiments.tasks.asymmetric import (
    ASYMMETRIC_SYSTEMS,
    PlanarMass,
    planar_dataset,
)
from torchrl_edas.symmetry_search import describe_action, describe_state, discover_mirrors

STATE_KEYS = ["position", "velocity"]
SYSTEMS = (
    "point_mass",
    "reacher",
    "reacher_pairs",
    "gravity",
    "unequal_gains",
    "wall_one_side",
    "symmetric",
    "box_5d",
)


def axis_maps(dims: int, max_axes: int) -> list[tuple]:
    """Signed permutations of the axes moving at most ``max_axes`` of them (identity left
    out), as ``(state_perm, state_sign, action_perm, action_sign)`` of the layout
    ``position[dims], velocity[dims]``, action ``[dims]``: position, velocity and action
    mapped alike."""
    out = []
    for perm in itertools.permutations(range(dims)):
        for signs in itertools.product((1.0, -1.0), repeat=dims):
            moved = [i for i in range(dims) if perm[i] != i or signs[i] < 0]
            if not moved or len(moved) > max_axes:
                continue
            state_perm = (*perm, *(dims + p for p in perm))
            out.append((state_perm, (*signs, *signs), tuple(perm), tuple(signs)))
    return out


def only(dims: int, signs: tuple[float, ...]) -> list[tuple]:
    """The one map negating the axes whose sign is -1 (no swap)."""
    perm = tuple(range(dims))
    return [((*perm, *(dims + p for p in perm)), (*signs, *signs), perm, signs)]


def system_data(name: str, seed: int, held_out: int):
    """``(train, held_out, physical maps, periods)`` of one system."""
    seeds = Seeds(seed)
    name = "reacher" if name == "reacher_pairs" else name
    if name in ("point_mass", "reacher"):
        # The example's data and held-out trajectories, as the task recipes build them.
        dataset = point_mass_dataset if name == "point_mass" else reacher_dataset
        train = dataset(100, seed=seed)
        held = dataset(held_out, seed=seeds.child("held_out"))
        if name == "point_mass":
            return train, held, axis_maps(2, 2), None
        # Both joints negated with both torques; the shoulder's centre is free (no gravity).
        return train, held, only(2, (-1.0, -1.0)), {"position": [2 * math.pi, None]}
    if name == "box_5d":
        system, physical = PlanarMass(box=0.3, dims=5), axis_maps(5, 2)
        trajectories = 200
    else:
        system = ASYMMETRIC_SYSTEMS[name]
        trajectories = 100
        physical = {
            "gravity": only(2, (-1.0, 1.0)),
            "unequal_gains": only(2, (1.0, -1.0)),
            "wall_one_side": only(2, (1.0, -1.0)),
            "symmetric": axis_maps(2, 2),
        }[name]
    train = planar_dataset(system, trajectories, seed=seed)
    held = planar_dataset(system, held_out, seed=seeds.child("held_out"))
    return train, held, physical, None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ensemble", type=int, default=3)
    parser.add_argument("--held-out", type=int, default=100, help="held-out trajectories")
    parser.add_argument("--dynamics-steps", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out = output_folder(args.out)
    rows, tables, fitted = [], [], {}
    for name in args.systems:
        train, held, physical, periods = system_data(name, args.seed, args.held_out)
        data_name = "reacher" if name == "reacher_pairs" else name
        if data_name not in fitted:  # reacher_pairs reuses reacher's models
            start = time.perf_counter()
            models = []
            for k in range(args.ensemble):
                model = DynamicsModel(state_keys=STATE_KEYS)
                seed = 1000 * args.seed + k
                model.fit(train, steps=args.dynamics_steps, seed=seed, progress=False)
                models.append(model)
            fitted[data_name] = models, time.perf_counter() - start
        models, fit_seconds = fitted[data_name]
        groups = [[0, 2], [1, 3]] if name == "reacher_pairs" else None
        report = discover_mirrors(models, held, groups=groups, periods=periods, seed=args.seed)
        maps = {
            (
                c.mirror.state_perm,
                c.mirror.state_sign,
                c.mirror.action_perm,
                c.mirror.action_sign,
            ): c
            for c in report.accepted
        }
        found = [maps[m] for m in physical if m in maps]
        false = [c for m, c in maps.items() if m not in physical]
        missed = [m for m in physical if m not in maps]
        row = {
            "system": name,
            "candidates": len(report.candidates),
            "physical": len(physical),
            "found": [c.name for c in found],
            "false_positives": [c.name for c in false],
            "missed": len(missed),
            "groups": report.groups,
            "fit_seconds": fit_seconds,
            "search_seconds": report.seconds,
            "report": report.to_dict(),
        }
        rows.append(row)
        text = (
            f"## {name}\n\n{len(report.candidates)} candidates, groups {report.groups}; "
            f"found {len(found)} of {len(physical)} physical, {len(false)} false positives; "
            f"search {report.seconds:.1f} s (models fitted in {fit_seconds:.0f} s)\n\n"
            f"```\n{report}\n```\n"
        )
        for c in found:
            text += (
                f"\n- found: {describe_state(c.mirror, report.state_names)}; action "
                f"{describe_action(c.mirror, report.action_names)}"
            )
        tables.append(text)
        print(text, flush=True)
    summary = [
        "| system | candidates | physical | found | false positives | search (s) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        summary.append(
            f"| {r['system']} | {r['candidates']} | {r['physical']} | {len(r['found'])} | "
            f"{len(r['false_positives'])} | {r['search_seconds']:.1f} |"
        )
    command = "python benchmarks/studies/mirror_discovery.py " + " ".join(
        f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
        for k, v in vars(args).items()
    )
    md = (
        "# Mirror discovery\n\n"
        f"`{command}`\n\n" + "\n".join(summary) + "\n\n" + "\n\n".join(tables) + "\n"
    )
    (out / "mirror_discovery.md").write_text(md)
    (out / "mirror_discovery.json").write_text(
        json.dumps({"command": vars(args), "rows": rows}, indent=1)
    )
    print("\n".join(summary))
    print(f"wrote {out / 'mirror_discovery.md'} and .json")


if __name__ == "__main__":
    main()
