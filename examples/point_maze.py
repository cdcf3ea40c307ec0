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
from typing import Any, ClassVar

import torch

from torchrl_edas import EquivariantAugment, symmetry_report
from torchrl_edas.experiments.config import CertifiedConfig, parse_config
from torchrl_edas.experiments.example import ExampleRun
from torchrl_edas.experiments.pipeline import Variant, support_box
from torchrl_edas.experiments.plots import plot_maze, plot_returns
from torchrl_edas.experiments.results import claim
from torchrl_edas.experiments.tasks import (
    MazeTask,
    maze_dataset,
    maze_split_evaluators,
    ogbench_task_evaluator,
    replay_translations,
    translation_validity,
)
from torchrl_edas.experiments.training import offline_buffer
from torchrl_edas.utils import make_generator

STATE_KEYS = ["observation"]  # [x, y, vx, vy] (OGBench: [x, y])
# Both goals live in the observation's first two coordinates and move with them.
GOAL_KEYS = {"desired_goal": ("observation", [0, 1]), "achieved_goal": ("observation", [0, 1])}
OBS_KEYS = ["observation", "desired_goal"]
VARIANTS = ("none", "edas", "edas_valid", "iql_none", "iql_edas", "iql_edas_valid")


@dataclasses.dataclass
class Config(CertifiedConfig):
    """EDAS + offline CRR and IQL on a goal-conditioned Point Maze (docs/results.md)."""

    env_id: str = "PointMaze_UMaze-v3"
    """The maze: any Gymnasium-Robotics PointMaze_* id or OGBench pointmaze-* id."""
    output_dir: str = "runs/point_maze"
    """Folder for results.json, figures, logs and the cached stages (a re-run resumes)."""
    num_trajectories: int = 200
    """Trajectories in the dataset (one goal each, in the train goal cells)."""
    ensemble: int = 3
    """Dynamics models of the validity check: step 1's and this many minus one more."""
    redraws: int = 6
    """Fresh offsets a translation the check rejects gets before it stays untranslated."""
    support_width: float = 0.15
    """Cell size of the check's grid of visited positions, in standard deviations of the data's
    positions (docs/results.md, "Point Maze": 0.25 let 1% to 3% of invalid translations through
    on Medium)."""
    goal_support: bool = False
    """The check also keeps each translated goal in the grid of visited positions (a state
    translated into a corridor can carry its goal into a wall; docs/results.md, "Point
    Maze")."""
    validity_batches: int = 100
    """Batches of 256 whose translated transitions the simulator checks (ground truth): 100
    give 16,000 to 24,000 translated transitions, a standard error of 0.02 to 0.07 points at
    99% valid (20 gave 0.15, and one run's 98.99%: docs/results.md, "Point Maze")."""
    crr_steps: int = 1500
    """Gradient steps of each offline policy (CRR and IQL; docs/results.md, "Point Maze")."""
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
    }


def main(cfg: Config) -> dict:
    run = ExampleRun(cfg, "point_maze", known=VARIANTS)
    task = MazeTask(cfg.env_id)
    data = run.dataset(lambda: maze_dataset(cfg.env_id, cfg.num_trajectories, seed=cfg.seed,
                                            task=task, progress=cfg.progress))  # fmt: skip

    # Steps 1 and 2: one box of offsets for the whole maze (Eq. 2).
    edas = run.learn_bounds(data, state_keys=STATE_KEYS, ablation=None)
    print(edas["bounds"])
    # The ensemble that certifies the box per dimension and judges each translation.
    # Translated positions must stay where the data's positions have been: no model that
    # never saw the inside of a wall can say what happens there.
    positions = list(range(task.position_dim))
    checked = run.certify(
        data, edas, lambda: maze_dataset(cfg.env_id, cfg.held_out, seed=1000 + cfg.seed, task=task),
        support_dims=positions, support_width=cfg.support_width,
        support_goals={"desired_goal": positions} if cfg.goal_support else None,
    )  # fmt: skip
    bounds = checked["use"]
    print(f"{cfg.bounds} bounds used:", bounds)
    check = checked["check"]
    report = symmetry_report(bounds, data)
    print(report)

    # Ground truth: which translated transitions does the simulator itself make?
    # The box the validity check filters: Eq. 2's positions, the certified velocities (no
    # velocity offset is valid anywhere, so none is left to a per-sample check).
    wide = support_box(edas["bounds"], checked["bounds"], range(task.position_dim))
    print("filtered box:", wide)
    boxes = {"learned": edas["bounds"], "certified": checked["bounds"], "learned_positions": wide}
    validity = run.stages.run(
        "validity", lambda: ground_truth(task, data, boxes, check, cfg), kind="json"
    )
    for name, row in validity["rates"].items():
        print(f"{name}: {row['valid']:.1%} physically valid, {row['translated']:.1%} translated")

    crr, iql = {}, {"learner": "iql"}
    variants = {
        "none": Variant(**crr),
        "edas": Variant(bounds=bounds, **crr),
        "edas_valid": Variant(bounds=wide, validity=check, redraws=cfg.redraws, **crr),
        "iql_none": Variant(**iql),
        "iql_edas": Variant(bounds=bounds, **iql),
        "iql_edas_valid": Variant(bounds=wide, validity=check, redraws=cfg.redraws, **iql),
    }
    evaluators = maze_split_evaluators(
        task, episodes=cfg.eval_episodes, steps=cfg.eval_steps, seed=cfg.seed
    )
    if task.backend == "ogbench":  # its own 5 evaluation tasks, success as OGBench counts it
        evaluators["ogbench_tasks"] = ogbench_task_evaluator(
            task, episodes_per_task=max(1, cfg.eval_episodes // 5), steps=cfg.eval_steps,
            seed=cfg.seed,
        )  # fmt: skip
    returns = run.train(
        data, variants, evaluators, in_keys=OBS_KEYS, goal_keys=GOAL_KEYS, reward_fn=task.reward,
        achieved_key="achieved_goal", goal_key="desired_goal",
    )  # fmt: skip
    for evaluator in evaluators.values():
        evaluator.close()

    out = run.output_dir
    samples = validity["samples"]
    plot_maze(task, data, out / "maze_validity",
              accepted=torch.tensor(samples["accepted"]).reshape(-1, 2),
              rejected=torch.tensor(samples["rejected"]).reshape(-1, 2))  # fmt: skip
    plot_returns(returns, out / "returns")
    return run.finish(
        variants=returns,
        bounds=bounds,
        learned_bounds=edas["bounds"].to_dict(),
        certified_bounds=checked["bounds"].to_dict(),
        certificate=checked["certificate"],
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


def maze_claims(variants, rates, redraws: int) -> dict:
    """The issue's claims for the mazes, checked on this run's numbers (docs/results.md): the
    validity check on the box it filters (``edas_valid``'s), with ``redraws``."""
    rates = {
        "edas": rates["learned_positions"],
        "edas_valid": rates[f"learned_positions_valid_redraws{redraws}"],
    }
    claims = {
        "validity_99": claim(
            "with the validity check, >= 99% of the translated transitions are physically valid",
            rates["edas_valid"]["valid"],
            rates["edas_valid"]["valid"] >= 0.99,
        ),
        "kept_half": claim(
            "with the validity check, >= half of the translations are kept",
            {"with": rates["edas_valid"]["translated"], "without": rates["edas"]["translated"]},
            rates["edas_valid"]["translated"] >= 0.5 * rates["edas"]["translated"],
        ),
    }
    success = {n: {s: v[s]["success"] for s in v} for n, v in variants.items()}
    for prefix in ("", "iql_"):
        none, valid = f"{prefix}none", f"{prefix}edas_valid"
        if none in success and valid in success:
            claims[f"{valid}_at_least_{none}_on_test"] = claim(
                "test-goal success with validity at least that of no augmentation",
                {"edas_valid": success[valid]["test"], "none": success[none]["test"]},
                success[valid]["test"] >= success[none]["test"],
            )
    return claims


if __name__ == "__main__":
    print(json.dumps(main(parse_config(Config))["claims"], indent=2))
