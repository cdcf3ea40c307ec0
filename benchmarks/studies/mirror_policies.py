"""Point Mass with its data in one half of the arena: do mirrors carry a CRR policy across?

The dataset's starts and its goal ``(0.15, 0)`` (and so every reached state) lie in
``x > 0.05`` (:class:`~torchrl_edas.experiments.tasks.half_arena.HalfArenaPointMass`); the
test episodes are the train ones mirrored, ``x -> -x``. For each seed, the steps of
``examples/crr_point_mass.py`` (dynamics model,
learned bounds certified on held-out trajectories, offline goal-conditioned CRR) train the
variants ``none``, ``edas`` (the certified translations), ``mirror`` (the hand-written
mirror ``x -> -x`` of position and velocity, the action's x negated: the oracle),
``learned`` (the mirrors :func:`~torchrl_edas.symmetry_search.discover_mirrors` finds and
certifies from the certifying ensemble and the held-out trajectories, about the centres it
finds) and each mirror then translated (``mirror_edas``, ``learned_edas``: one
``Compose``), then evaluates train and test goals. Writes
``<stem>.json`` and ``<stem>.png`` to ``--out`` and prints the table.

    python benchmarks/studies/mirror_policies.py [--seeds 0 1 2] [--train-steps 1500]
        [--eval-episodes 100] [--out benchmarks/results] [--stem mirror_policies]
        [--runs runs/mirror_policies]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from functools import partial
from pathlib import Path

import torch
from matplotlib.figure import Figure
from torchrl.envs.transforms import Compose

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import output_folder

from torchrl_edas import (
    BoundLearner,
    CRRLoss,
    DynamicsModel,
    EquivariantAugment,
    Mirror,
    MirrorAugment,
    certify_bounds,
)
from torchrl_edas.experiments.config import CertifiedConfig, example_training, parse_config
from torchrl_edas.experiments.example import Run
from torchrl_edas.experiments.pipeline import Variant
from torchrl_edas.experiments.plots import save_figure
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.tasks.half_arena import (
    HalfArenaPointMass,
    half_arena_dataset,
    mirrored_evaluators,
)
from torchrl_edas.symmetry_search import discover_mirrors

VARIANTS = ("none", "edas", "mirror", "mirror_edas", "learned", "learned_edas")
# The oracle: x -> -x about the arena's centre on the flat [position, velocity], the
# action's x with it.
ORACLE = Mirror.reflection(4, 2, state_dims=[0, 2], centre=0.0, action_dims=[0])
RECIPE = dataclasses.replace(
    RECIPES["point_mass"],
    task=HalfArenaPointMass,
    dataset=half_arena_dataset,
    split_evaluators=mirrored_evaluators,
)


@dataclasses.dataclass
class Config(CertifiedConfig):
    output_dir: str = "runs/mirror_policies/seed0"
    variants: tuple[str, ...] = VARIANTS


def compose(*factories):
    """A factory of ``Compose(...)`` of the factories' transforms, one generator for all."""
    return lambda generator=None: Compose(*(f(generator=generator) for f in factories))


def one_seed(seed: int, args) -> dict:
    cfg = Config(
        output_dir=f"{args.runs}/seed{seed}",
        seed=seed,
        train=example_training(steps=args.train_steps),
        eval_episodes=args.eval_episodes,
        progress=False,
    )
    if args.quick:  # the examples' --quick budgets, for a test of the steps
        argv = ["--quick", "--seed", str(seed), "--output-dir", cfg.output_dir, "--no-progress"]
        cfg = parse_config(Config, argv)
    run = Run(cfg, "mirror_policies", known=VARIANTS)
    recipe, task = RECIPE, RECIPE.task()
    keys = list(recipe.state_keys)
    data = run.dataset(lambda: recipe.dataset(cfg.num_trajectories, seed=seed))
    model = run.fit_dynamics(DynamicsModel(state_keys=keys), data, steps=cfg.dynamics_steps)
    learned = run.fit_bounds(
        BoundLearner(state_keys=keys, lambda_e=cfg.lambda_e), data, model, steps=cfg.bound_steps
    )
    held_out = recipe.held_out(cfg.held_out, run.seeds)
    models = run.fit_ensemble(model, data, size=recipe.ensemble, steps=cfg.dynamics_steps)
    check = recipe.validity_check(models, held_out, data)
    certificate = run.certify(lambda: certify_bounds(learned.bounds, held_out, check, seed=seed))
    bounds = certificate.bounds
    goals = dict(recipe.goal_keys)
    edas = partial(EquivariantAugment, bounds, goal_keys=goals)
    mirror = partial(MirrorAugment, ORACLE, state_keys=keys, goal_keys=goals, p=0.5)
    # The learned mirrors: what the certifying ensemble allows, found and certified on the
    # held-out trajectories (no mirror given).
    report = discover_mirrors(check, held_out, seed=seed)
    print(report)
    variants = {
        "none": Variant(CRRLoss),
        "edas": Variant(CRRLoss, augment=edas),
        "mirror": Variant(CRRLoss, augment=mirror),
        "mirror_edas": Variant(CRRLoss, augment=compose(mirror, edas)),
    }
    if report.mirrors:
        learned_mirror = partial(
            MirrorAugment, report.mirrors, state_keys=keys, goal_keys=goals, p=0.5
        )
        variants["learned"] = Variant(CRRLoss, augment=learned_mirror)
        variants["learned_edas"] = Variant(CRRLoss, augment=compose(learned_mirror, edas))
    evaluators = recipe.evaluators(task, episodes=cfg.eval_episodes, seed=seed)
    start = time.perf_counter()
    trained = run.train(data, variants, evaluators, recipe, reward_fn=task.reward)
    x = data["position"][:, 0]
    return {
        "seed": seed,
        "bounds": bounds.to_dict(),
        "discovery": report.to_dict(),
        "data_x_min": float(x.min()),
        "data_share_x_gt_0": float((x > 0).double().mean()),
        "train_seconds": time.perf_counter() - start,
        "success": {
            name: {split: t.evaluation[split]["success"] for split in ("train", "test")}
            for name, t in trained.items()
        },
    }


ROWS = {  # table row -> variant trained
    "none": "none",
    "translations (certified)": "edas",
    "mirror (hand-written oracle)": "mirror",
    "mirror (oracle) + translations": "mirror_edas",
    "learned mirrors (discover_mirrors)": "learned",
    "learned mirrors + translations": "learned_edas",
}


def table(runs: list[dict]) -> list[dict]:
    """One row per variant; a variant some seed did not train (no mirror found) is left out,
    the seeds that found none named in the runs' ``discovery``."""
    rows = []
    for label, variant in ROWS.items():
        if any(variant not in r["success"] for r in runs):
            continue
        train = [r["success"][variant]["train"] for r in runs]
        test = [r["success"][variant]["test"] for r in runs]
        mean_train, mean_test = sum(train) / len(train), sum(test) / len(test)
        rows.append(
            {
                "row": label,
                "variant": variant,
                "train": train,
                "test": test,
                "mean_train": mean_train,
                "mean_test": mean_test,
                "test_over_train": mean_test / mean_train if mean_train else float("nan"),
            }
        )
    return rows


def targets(rows: list[dict]) -> dict:
    """The issue's targets on the means over seeds (None: not judged, a variant missing)."""
    by = {r["variant"]: r["mean_test"] for r in rows}
    train = {r["variant"]: r["mean_train"] for r in rows}
    learned = by.get("learned")
    both = by.get("learned_edas")
    return {
        "oracle mirror test >= 0.9 train": by["mirror"] >= 0.9 * train["mirror"],
        "learned mirrors test >= 0.9 train": None
        if learned is None
        else learned >= 0.9 * train["learned"],
        "none test < 0.1": by["none"] < 0.1,
        "learned + translations >= the better of the two": None
        if both is None
        else both >= max(learned, by["edas"]),
        "learned within 0.05 of the oracle": None
        if learned is None
        else abs(learned - by["mirror"]) <= 0.05,
        "learned + translations within 0.05 of oracle + translations": None
        if both is None
        else abs(both - by["mirror_edas"]) <= 0.05,
    }


def plot(rows: list[dict], path: Path, numbers: dict) -> None:
    fig = Figure(figsize=(7, 3.2))
    ax = fig.subplots()
    for i, r in enumerate(rows):
        for j, split in enumerate(("train", "test")):
            vals = r[split]
            x = i + (j - 0.5) * 0.35
            ax.bar(x, sum(vals) / len(vals), 0.35, color=("tab:grey", "tab:blue")[j],
                   label=split if i == 0 else None)  # fmt: skip
            ax.scatter([x] * len(vals), vals, s=8, color="black", zorder=3)
    ax.set_xticks(range(len(rows)), [r["row"].split(" (")[0] for r in rows], fontsize=7)
    ax.set_ylabel("success (mean of seeds, dots: seeds)")
    ax.set_ylim(0, 1.05)
    ax.set_title("Point Mass, data in x > 0: test goals in x < 0", fontsize=9)
    ax.legend(fontsize=7)
    save_figure(fig, path, numbers)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--train-steps", type=int, default=1500)
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--runs", default="runs/mirror_policies")
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--stem", default="mirror_policies")
    parser.add_argument("--quick", action="store_true", help="tiny budgets: checks the steps")
    args = parser.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    runs = [one_seed(s, args) for s in args.seeds]
    rows = table(runs)
    print(f"{'row':50s} {'train':>6s} {'test':>6s} {'test/train':>10s}  per seed (test)")
    for r in rows:
        seeds = " ".join(f"{v:.2f}" for v in r["test"])
        print(
            f"{r['row']:50s} {r['mean_train']:6.2f} {r['mean_test']:6.2f} "
            f"{r['test_over_train']:10.2f}  {seeds}"
        )
    checks = targets(rows)
    for name, ok in checks.items():
        print(f"{'not judged' if ok is None else 'holds' if ok else 'FAILS'}: {name}")
    out = output_folder(args.out)
    doc = {
        "command": "python benchmarks/studies/mirror_policies.py " + " ".join(sys.argv[1:]),
        "seeds": args.seeds,
        "train_steps": args.train_steps,
        "eval_episodes": args.eval_episodes,
        "oracle_mirror": ORACLE.to_dict(),
        "rows": rows,
        "targets": checks,
        "runs": runs,
        "seconds": time.perf_counter() - start,
    }
    plot(rows, out / args.stem, doc)  # the figure, and its numbers beside it
    print(f"wrote {out / args.stem}.json and .png in {doc['seconds']:.0f} s")


if __name__ == "__main__":
    main()
