"""EDAS in a maze, where the translation symmetry holds in free space but not at the walls.

    python examples/point_maze.py --env-id PointMaze_UMaze-v3   # any PointMaze_* id, or
    python examples/point_maze.py --env-id pointmaze-medium-navigate-v0   # OGBench's
    python examples/point_maze.py --help                        # every setting

Dataset (a BFS planner and a noisy PD expert; every trajectory ends at rest on a goal in the
*train goal cells*, the third of the maze nearest one corner, starting anywhere) -> dynamics
model -> learned bounds (Eq. 2) -> an ensemble of dynamics models calibrated on held-out
trajectories, which certifies the bounds per dimension and judges each translated transition
(:class:`~torchrl_edas.ValidityCheck`) -> the simulator's ground truth of how many translated
transitions are physically valid, without and with that check -> offline goal-conditioned
CRR and IQL, each without augmentation (``none``), with EDAS on the certified box (``edas``)
and with EDAS + validity (``edas_valid``: Eq. 2's position bounds, the certified velocity
bounds, every translated transition judged by the check) -> success on train goals and on
test goals (the farthest third of the maze, where no trajectory ended).
Every stage is cached in ``--output-dir``. Results: docs/results.md ("Point Maze").
"""

from __future__ import annotations

import dataclasses
import json
import sys
from functools import partial
from typing import Any, ClassVar

import torch
from torchrl.objectives import IQLLoss

from torchrl_edas import (
    BoundLearner,
    CRRLoss,
    DynamicsModel,
    EquivariantAugment,
    ValidityCheck,
    certify_bounds,
    symmetry_report,
)
from torchrl_edas.experiments.claims import maze_claims
from torchrl_edas.experiments.config import CertifiedConfig, example_training, parse_config
from torchrl_edas.experiments.example import Run
from torchrl_edas.experiments.pipeline import Variant, support_box
from torchrl_edas.experiments.plots import plot_maze, plot_returns
from torchrl_edas.experiments.recipes import TaskRecipe, maze_recipe
from torchrl_edas.experiments.tasks import (
    MazeTask,
    ogbench_task_evaluator,
    replay_translations,
    translation_validity,
)
from torchrl_edas.experiments.training import TrainConfig, offline_buffer
from torchrl_edas.utils import make_generator

VARIANTS = ("none", "edas", "edas_valid", "iql_none", "iql_edas", "iql_edas_valid")
# The recipe's goals: both live in the observation's first two coordinates ([x, y, vx, vy]).
GOAL_KEYS = maze_recipe("PointMaze_UMaze-v3").goal_keys


@dataclasses.dataclass
class Config(CertifiedConfig):
    """EDAS + offline CRR and IQL on a goal-conditioned Point Maze (docs/results.md)."""

    env_id: str = "PointMaze_UMaze-v3"
    """The maze: any Gymnasium-Robotics PointMaze_* id or OGBench pointmaze-* id."""
    output_dir: str = "runs/point_maze"
    """Folder for results.json, figures, logs and the cached stages (a re-run resumes)."""
    num_trajectories: int = 200
    """Trajectories in the dataset (one goal each, in the train goal cells)."""
    redraws: int = TaskRecipe.redraws
    """Fresh offsets a translation the check rejects gets before it stays untranslated."""
    support_cell: float | None = 0.25
    """Cell size of the check's grid of visited positions, in the maze's cells (a fraction
    1 / k puts every wall's face on a grid line; benchmarks/studies/maze_grid_curve.py
    measures the trade-off); None: ``support_width`` standard deviations of the data's
    positions instead, which widen against the corridors as the maze grows."""
    support_width: float = TaskRecipe.support_width
    """With ``support_cell`` None: the grid's cell size in standard deviations of the data's
    positions."""
    goal_support: bool = False
    """The check also keeps each translated goal in the grid of visited positions (a state
    translated into a corridor can carry its goal into a wall; docs/results.md, "Point
    Maze")."""
    validity_batches: int = 100
    """Batches of 256 whose translated transitions the simulator checks (ground truth; the
    standard error this gives is in docs/results.md, "Point Maze")."""
    train: TrainConfig = dataclasses.field(default_factory=lambda: example_training(steps=1500))
    """Step 3's training (``--train.steps``, ...): 1,500 gradient steps of each offline policy,
    CRR and IQL (docs/results.md, "Point Maze")."""
    eval_episodes: int = 50
    """Episodes per split (train goals, test goals), one goal each."""
    eval_steps: int | None = None
    """Steps per evaluation episode; None: the env's own episode length."""
    variants: tuple[str, ...] = VARIANTS
    """Which of none, edas, edas_valid (CRR) and iql_none, iql_edas, iql_edas_valid."""

    QUICK: ClassVar[dict[str, Any]] = {
        **CertifiedConfig.QUICK,
        "num_trajectories": 6,
        "validity_batches": 2,
        "eval_episodes": 3,
        # The maze's own episode length: the expert needs 300 steps on Medium's longest
        # paths and OGBench's giant maze nearly 1,000, so no one constant fits every maze.
        "eval_steps": None,
    }


def prepare(cfg: Config) -> tuple:
    """``(recipe, task, evaluators)``: every check of the settings that needs no data (the env
    id, the maze's split, the evaluation's horizon against the expert), run before the output
    folder exists, so that a refused run leaves none behind."""
    recipe = maze_recipe(cfg.env_id)  # keys, data, support, evaluation of the maze
    task = MazeTask(cfg.env_id)
    if cfg.support_cell is not None:
        task.support_grid(cfg.support_cell)  # refuses a width outside (0, 1] cells
    evaluators = recipe.evaluators(
        task, episodes=cfg.eval_episodes, steps=cfg.eval_steps, seed=cfg.seed
    )
    if task.backend == "ogbench":  # its own 5 evaluation tasks, success as OGBench counts it
        evaluators["ogbench_tasks"] = ogbench_task_evaluator(
            task, episodes_per_task=max(1, cfg.eval_episodes // 5), steps=cfg.eval_steps,
            seed=cfg.seed,
        )  # fmt: skip
    return recipe, task, evaluators


def main(cfg: Config, prepared: tuple | None = None) -> dict:
    recipe, task, evaluators = prepare(cfg) if prepared is None else prepared
    run = Run(cfg, "point_maze", known=VARIANTS)  # threads, seeds, cached stages, logger
    state_keys = list(recipe.state_keys)
    data = run.dataset(lambda: recipe.dataset(cfg.num_trajectories, seed=cfg.seed, task=task,
                                              progress=cfg.progress))  # fmt: skip

    # Step 1: a dynamics model; step 2: one box of offsets for the whole maze (Eq. 2).
    model = run.fit_dynamics(DynamicsModel(state_keys=state_keys), data, steps=cfg.dynamics_steps)
    learned = run.fit_bounds(
        BoundLearner(state_keys=state_keys, lambda_e=cfg.lambda_e), data, model,
        steps=cfg.bound_steps,
    )  # fmt: skip
    print(learned.bounds)
    # The ensemble that certifies the box per dimension and judges each translation.
    # Translated positions must stay where the data's positions have been: no model that
    # never saw the inside of a wall can say what happens there.
    held_out = recipe.held_out(cfg.held_out, run.seeds, task=task)
    models = run.fit_ensemble(
        model, data, size=cfg.ensemble or recipe.ensemble, steps=cfg.dynamics_steps
    )
    positions = list(recipe.support_dims)
    grid = {"support_width": cfg.support_width}
    if cfg.support_cell is not None:  # in the maze's units, on its cells' boundaries
        grid = task.support_grid(cfg.support_cell)
    check = ValidityCheck(
        models, state_keys=state_keys, support_dims=positions, **grid,
        support_goals={"desired_goal": positions} if cfg.goal_support else None,
    ).calibrate(held_out, support=data)  # fmt: skip
    certificate = run.certify(
        lambda: certify_bounds(learned.bounds, held_out, check, seed=cfg.seed)
    )
    bounds = certificate.bounds if cfg.bounds == "certified" else learned.bounds
    print(f"{cfg.bounds} bounds used:", bounds)

    # Ground truth: which translated transitions does the simulator itself make?
    # The box the validity check filters: Eq. 2's positions, the certified velocities (no
    # velocity offset is valid anywhere, so none is left to a per-sample check).
    wide = support_box(learned.bounds, certificate.bounds, positions)
    print("filtered box:", wide)
    boxes = {"learned": learned.bounds, "certified": certificate.bounds, "learned_positions": wide}
    validity = run.stages.run(
        "validity", lambda: ground_truth(task, data, boxes, check, cfg), kind="json"
    )
    for name, row in validity["rates"].items():
        print(f"{name}: {row['valid']:.1%} physically valid, {row['translated']:.1%} translated")

    # Step 3: CRR and IQL, without augmentation, with the certified box, and with the wide
    # box whose every translation the check judges (up to cfg.redraws fresh draws).
    edas = partial(EquivariantAugment, bounds, goal_keys=recipe.goal_keys)
    valid = partial(EquivariantAugment, wide, goal_keys=recipe.goal_keys, validity=check,
                    redraws=cfg.redraws)  # fmt: skip
    variants = {
        "none": Variant(CRRLoss),
        "edas": Variant(CRRLoss, augment=edas),
        "edas_valid": Variant(CRRLoss, augment=valid),
        "iql_none": Variant(IQLLoss),
        "iql_edas": Variant(IQLLoss, augment=edas),
        "iql_edas_valid": Variant(IQLLoss, augment=valid),
    }
    # How many test goals can the translations carry the data to (the data's range moved by
    # the bounds, per dimension)? symmetry_report warns when few.
    report = symmetry_report(
        bounds, data, goals=evaluators["test"].initial.select(recipe.goal_key),
        goal_keys=recipe.goal_keys,
    )  # fmt: skip
    print(report)
    trained = run.train(data, variants, evaluators, recipe, reward_fn=task.reward)
    returns = {name: t.evaluation for name, t in trained.items()}
    for evaluator in evaluators.values():
        evaluator.close()

    samples = validity["samples"]
    plot_maze(task, data, run.output_dir / "maze_validity",
              accepted=torch.tensor(samples["accepted"]).reshape(-1, 2),
              rejected=torch.tensor(samples["rejected"]).reshape(-1, 2))  # fmt: skip
    plot_returns(returns, run.output_dir / "returns")
    return run.finish(
        trained=trained,
        bounds=bounds,
        learned_bounds=learned.bounds.to_dict(),
        certified_bounds=certificate.bounds.to_dict(),
        certificate=certificate.to_dict(),
        symmetry_report=report.splitlines(),
        validity=validity["rates"],
        check_vs_truth=validity["samples"]["check_vs_truth"],
        claims=maze_claims(returns, validity["rates"], cfg.redraws),
    )


def ground_truth(task: MazeTask, data, boxes, check, cfg: Config) -> dict:
    """The simulator's verdict on ``validity_batches`` batches of 256 translated by each box
    of ``boxes`` (``{name: TranslationBounds}``), alone and with ``check`` after 0, 1, 3 and
    ``cfg.redraws`` redraws: the share of translated transitions that are physically valid and
    the share of the batch that was translated. Plus, for the figure, where one draw of
    offsets from the filtered box puts 3,000 transitions, and whether the check accepts each."""
    rates = {}
    for box, bounds in boxes.items():
        settings = [("", None, 0)]
        settings += [(f"_valid_redraws{r}", check, r) for r in sorted({0, 1, 3, cfg.redraws})]
        for suffix, validity, redraws in settings:
            rb = offline_buffer(data, batch_size=256, generator=make_generator(seed=cfg.seed))
            augment = EquivariantAugment(
                bounds,
                goal_keys=GOAL_KEYS,
                validity=validity,
                redraws=redraws,
                generator=make_generator(seed=cfg.seed),
            )
            replay = replay_translations(task, rb.sample, augment, cfg.validity_batches)
            rates[f"{box}{suffix}"] = replay.rates()
    raw = data[torch.randint(len(data), (3000,), generator=make_generator(seed=cfg.seed))]
    offsets = boxes["learned_positions"].sample(3000, generator=make_generator(seed=cfg.seed))
    offsets = offsets["observation"].to(raw["observation"].dtype)
    accepted = check(raw, offsets)
    truth = translation_validity(task, raw, offsets)
    target = (raw["observation"][:, :2] + offsets[:, :2]).tolist()
    samples = {
        "accepted": [p for p, a in zip(target, accepted.tolist(), strict=True) if a],
        "rejected": [p for p, a in zip(target, accepted.tolist(), strict=True) if not a],
        "check_vs_truth": {
            "accepted_valid": int((accepted & truth).sum()),
            "accepted_invalid": int((accepted & ~truth).sum()),
            "rejected_valid": int((~accepted & truth).sum()),
            "rejected_invalid": int((~accepted & ~truth).sum()),
        },
    }
    return {"rates": rates, "samples": samples}


def refused(cfg: Config) -> tuple:
    """:func:`prepare`, with a refusal (a setting the maze or its expert cannot run) as one
    line on stderr and exit status 2, no traceback, no folder."""
    try:
        return prepare(cfg)
    except (ValueError, ImportError) as error:
        print(f"point_maze.py: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    config = parse_config(Config)
    print(json.dumps(main(config, refused(config))["claims"], indent=2))
