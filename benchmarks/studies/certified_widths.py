"""Certified widths per dimension against the held-out size, on Point Mass, Reacher and a cart on
a rail with hard limits (issue: "certificates that separate the physics from the models").

For each system (seed ``--seed``): the training data (Point Mass and Reacher: the example's
dataset, ``--num-trajectories``; the cart: :func:`cart_rail_dataset`, 40 random-action episodes
of 150 steps), ``--ensemble`` dynamics models (the cart: 3), the learned bounds (Eq. 2, step
1's model) and the certificate of :func:`torchrl_edas.certify_bounds` on the first ``n`` of a
held-out set, ``n`` in ``--sizes``, with the share test alone (``effect=0``) and with the
effect-size rule (``effect=ROBUST_EFFECT``). Then, on ``--replay`` held-out transitions, the
physics'
own translated error (the simulator replays ``s + u, a``) against the models', per dimension
at the learned width and at the certified one: what the simulator says the share test should
see. Writes ``certified_widths.json`` and ``.png`` to ``--out``; training stages are cached in
``--cache`` (the layout of ``certified_bounds.py``: a re-run reuses them).

    python benchmarks/studies/certified_widths.py [--systems cart_rail point_mass reacher]
        [--seed 0] [--sizes 500 2000 10000 50000] [--replay 2000] [--ensemble 4]
        [--cache runs/certified_bounds] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import output_folder

from torchrl_edas import BoundLearner, DynamicsModel, TranslationBounds, ValidityCheck
from torchrl_edas.bounds import uniform_offsets
from torchrl_edas.certify import ROBUST_EFFECT, certify_bounds
from torchrl_edas.experiments.pipeline import fit_bounds, fit_dynamics, fit_ensemble
from torchrl_edas.experiments.plots import save_figure
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.experiments.stages import Stages
from torchrl_edas.experiments.tasks import BatchedPhysics
from torchrl_edas.experiments.tasks.cart_rail import CartRail, cart_rail_dataset

STATE_KEYS = ["position", "velocity"]
SYSTEMS = ("cart_rail", "point_mass", "reacher")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sizes", type=int, nargs="+", default=[500, 2000, 10000, 50000])
    parser.add_argument("--replay", type=int, default=2000, help="transitions replayed")
    parser.add_argument("--ensemble", type=int, default=4, help="Point Mass and Reacher's")
    parser.add_argument("--num-trajectories", type=int, default=100)
    parser.add_argument("--dynamics-steps", type=int, default=3000)
    parser.add_argument("--bound-steps", type=int, default=1500)
    parser.add_argument("--cache", default="runs/certified_bounds")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows, replays, reports = [], [], {}
    for system in args.systems:
        start = time.perf_counter()
        data, held, models, learned, names = _prepare(system, args)
        states = torch.cat([data[k] for k in STATE_KEYS], -1)
        span = (states.amax(0) - states.amin(0)).tolist()
        for n in args.sizes:
            if n > len(held):
                print(f"{system}: only {len(held)} held-out transitions, {n} skipped")
                continue
            for effect in (0.0, ROBUST_EFFECT):
                cert = certify_bounds(learned, held[:n], models, effect=effect, seed=args.seed)
                width = (cert.bounds.flat()[1] - cert.bounds.flat()[0]).tolist()
                for d, name in enumerate(names):
                    rows.append({
                        "system": system, "held_out": n, "effect": effect, "dim": name,
                        "span": span[d], "learned": cert.dims[d]["tests"][0]["width"],
                        "certified": width[d], "share": width[d] / span[d],
                        "decided": cert.dims[d]["decided"],
                    })  # fmt: skip
                reports[f"{system}-{n}-{effect:g}"] = cert.report()
            print(f"\n{system}, {n} held-out, effect {ROBUST_EFFECT:g}:\n{cert.report()}")
        replays += _replay(system, held[: args.replay], models, learned, names, rows, args)
        print(f"{system}: {time.perf_counter() - start:.0f} s")
    _print(rows, replays)
    out = output_folder(args.out)
    numbers = {"settings": vars(args), "effect": ROBUST_EFFECT, "rows": rows, "replay": replays,
               "reports": reports}  # fmt: skip
    (out / "certified_widths.json").write_text(json.dumps(numbers, indent=2))
    save_figure(_figure(rows), out / "certified_widths", numbers)


def _prepare(system: str, args):
    stages = Stages(Path(args.cache) / f"{system}-{args.seed}", {"seed": args.seed})
    fit = {"seed": args.seed, "progress": False}
    if system == "cart_rail":
        data = cart_rail_dataset(40, 150, seed=args.seed)
        held = cart_rail_dataset(math.ceil(max(args.sizes) / 150), 150, seed=10_000 + args.seed)
        size, names = 3, ["x", "cos", "sin", "x_dot", "theta_dot"]
    else:
        recipe = RECIPES[system]
        data = recipe.dataset(
            args.num_trajectories, seed=args.seed, cache_dir=Path(args.cache) / "data"
        )
        steps = 300 if system == "point_mass" else 100
        held = recipe.held_out(
            math.ceil(max(args.sizes) / steps),
            Seeds(args.seed),
            cache_dir=Path(args.cache) / "data",
        )
        size, names = args.ensemble, ["position[0]", "position[1]", "velocity[0]", "velocity[1]"]
    model = fit_dynamics(
        stages, DynamicsModel(state_keys=STATE_KEYS), data, steps=args.dynamics_steps, **fit
    )
    learner = BoundLearner(state_keys=STATE_KEYS)
    learned = fit_bounds(stages, learner, data, model, steps=args.bound_steps, **fit).bounds
    models = fit_ensemble(stages, model, data, size=size, steps=args.dynamics_steps, **fit)
    # A shuffled held-out set: its first n transitions are n from many trajectories.
    order = torch.randperm(len(held), generator=torch.Generator().manual_seed(args.seed))
    return data, held[order], models, learned, names


def _simulate(system: str, position, velocity, action):
    """The simulator's next state from any (translated) state: the physics' own step."""
    if system == "cart_rail":
        return CartRail().step(position, velocity, action.double())
    domain, task = RECIPES[system].task.domain, RECIPES[system].task.task
    physics = BatchedPhysics(domain, task, batch=len(position))
    physics.set_state(position.numpy(), velocity.numpy())
    qpos, qvel = physics.step(action.double().numpy())
    return torch.from_numpy(qpos), torch.from_numpy(qvel)


def _replay(system, held, models, learned: TranslationBounds, names, rows, args) -> list[dict]:
    """Per dimension, at the learned and the certified width: the share of transitions the
    translation makes worse for the models and for the simulator, and their mean errors."""
    periods = RECIPES[system].periods if system != "cart_rail" else None
    check = ValidityCheck(models, state_keys=STATE_KEYS, periods=periods).calibrate(held)
    n, low, high = len(held), *(b.double() for b in learned.flat())
    s = torch.cat([held[k] for k in STATE_KEYS], -1).double()
    s_next = torch.cat([held["next", k] for k in STATE_KEYS], -1).double()
    base_error, base_spread = check.statistics(held, torch.zeros(n, len(low), dtype=s.dtype))
    gen, out, split = torch.Generator().manual_seed(args.seed), [], held["position"].shape[-1]
    biggest = max(args.sizes)
    for d, name in enumerate(names):
        certified = next(r["certified"] for r in rows[::-1] if r["system"] == system
                         and r["dim"] == name and r["effect"] == ROBUST_EFFECT
                         and r["held_out"] == biggest)  # fmt: skip
        learned_width = (high[d] - low[d]).item()
        for label, factor in (("learned", 1.0), ("certified", certified / learned_width)):
            scale = torch.zeros_like(low)
            scale[d] = factor
            u = uniform_offsets(low * scale, high * scale, n, gen)
            error, spread = check.statistics(held, u)
            change = (error - spread) - (base_error - base_spread)
            moved = s + u
            if periods is not None:  # Reacher's shoulder: the state it is
                moved[:, 0] = torch.remainder(moved[:, 0] + math.pi, 2 * math.pi) - math.pi
            sim = torch.cat(_simulate(system, moved[:, :split], moved[:, split:],
                                      held["action"]), -1)  # fmt: skip
            step = sim - moved
            if periods is not None:
                step[:, 0] = torch.remainder(step[:, 0] + math.pi, 2 * math.pi) - math.pi
            scale_d = check.delta_scale.double()
            sim_error = (((step - (s_next - s)) / scale_d) ** 2).mean(-1)
            out.append({
                "system": system, "dim": name, "at": label, "width": factor * learned_width,
                "models_worse": (change > 0).double().mean().item(),
                "models_growth": (change.double().mean() / base_error.double().mean()).item(),
                "physics_changed": (sim_error > 1e-10).double().mean().item(),
                "physics_error": sim_error.mean().item() / base_error.double().mean().item(),
            })  # fmt: skip
    return out


def _print(rows: list[dict], replays: list[dict]) -> None:
    print(f"\n{'system':<11}{'dim':<12}{'held-out':>9}{'learned':>9}"
          f"{'share test':>12}{'+ effect':>10}")  # fmt: skip
    for r in rows:
        if r["effect"] != 0.0:
            continue
        new = next(x for x in rows if x["effect"] == ROBUST_EFFECT and x["system"] == r["system"]
                   and x["dim"] == r["dim"] and x["held_out"] == r["held_out"])  # fmt: skip
        print(f"{r['system']:<11}{r['dim']:<12}{r['held_out']:>9}{r['learned'] / r['span']:>9.1%}"
              f"{r['share']:>12.2%}{new['share']:>10.2%}")  # fmt: skip
    print(f"\n{'system':<11}{'dim':<12}{'at':<10}{'width':>8}{'models worse':>14}"
          f"{'growth':>9}{'physics moved':>15}{'error':>9}  (/ models' untranslated)")  # fmt: skip
    for r in replays:
        print(f"{r['system']:<11}{r['dim']:<12}{r['at']:<10}{r['width']:>8.3g}"
              f"{r['models_worse']:>14.1%}{r['models_growth']:>9.3g}"
              f"{r['physics_changed']:>15.1%}{r['physics_error']:>9.3g}")  # fmt: skip


def _figure(rows: list[dict]) -> Figure:
    systems = list(dict.fromkeys(r["system"] for r in rows))
    fig = Figure(figsize=(4.5 * len(systems), 3.6))
    axes = fig.subplots(1, len(systems), squeeze=False)[0]
    for ax, system in zip(axes, systems, strict=True):
        mine = [r for r in rows if r["system"] == system]
        for i, dim in enumerate(dict.fromkeys(r["dim"] for r in mine)):
            for effect, style in ((0.0, ":"), (ROBUST_EFFECT, "-")):
                these = [r for r in mine if r["dim"] == dim and r["effect"] == effect]
                ax.plot([r["held_out"] for r in these],
                        np.maximum([r["share"] for r in these], 1e-5), style, c=f"C{i}",
                        marker="o", label=dim if effect else None)  # fmt: skip
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("held-out transitions")
        ax.set_ylabel("certified width / data's range")
        ax.set_title(f"{system} (dotted: share test alone)")
        ax.legend(fontsize=7)
    return fig


if __name__ == "__main__":
    main()
