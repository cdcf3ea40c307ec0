"""EDAS on goal-conditioned Planar Reacher (hard): only the shoulder angle is translatable.

    python examples/crr_reacher.py               # the full run
    python examples/crr_reacher.py --help        # every setting

The arm has no gravity, so rotating the shoulder rotates the whole arm and its goal alike:
the dynamics are equivariant to shoulder offsets, and not to wrist offsets (the wrist angle
sets the arm's inertia and has joint limits) nor to velocity offsets. Data: 100 noisy
scripted trajectories, each to its own train goal (shoulder in the half circle
[-pi/2, pi/2)); test goals have the shoulder in the other half (paper Fig. 4, Fig. 5d).
Variants: CRR with no augmentation (``none``), the learned bounds certified on held-out
trajectories (``edas``; ``--bounds learned`` uses them as fitted) and the known symmetry
(``oracle``), and behaviour cloning without and with EDAS (``bc_none``,
``bc_edas``): on this data BC beats CRR (docs/results.md), so the BC pair shows what EDAS
does for a policy learner that works here. Same stages, caching and ``results.json`` layout
as ``crr_point_mass.py``.
"""

from __future__ import annotations

import dataclasses
from functools import partial

from torchrl.objectives import BCLoss

from torchrl_edas import (
    BoundLearner,
    CRRLoss,
    DynamicsModel,
    EquivariantAugment,
    TranslationBounds,
    certify_bounds,
    symmetry_report,
)
from torchrl_edas.experiments.claims import reacher_claims
from torchrl_edas.experiments.config import CertifiedConfig, example_training, parse_config
from torchrl_edas.experiments.example import Run
from torchrl_edas.experiments.pipeline import Variant
from torchrl_edas.experiments.plots import plot_bounds_history, plot_returns
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.training import TrainConfig

VARIANTS = ("none", "edas", "oracle", "bc_none", "bc_edas")
# On request only: EDAS with its learned shoulder bound alone, which tells the shoulder's share
# of EDAS's test return from that of the small wrist and velocity offsets Eq. 2 lets through.
DIAGNOSTICS = ("edas_shoulder",)
OBJECTIVES = {"equivariance": "Eq. 2", "relative": "Eq. 4"}


@dataclasses.dataclass
class Config(CertifiedConfig):
    """EDAS + offline CRR on goal-conditioned Planar Reacher (hard) (docs/results.md)."""

    output_dir: str = "runs/crr_reacher"
    """Folder for results.json, figures, logs and the cached stages (a re-run resumes)."""
    num_trajectories: int = 100
    """Trajectories in the dataset (100 steps each, one train goal each)."""
    train: TrainConfig = dataclasses.field(
        default_factory=lambda: example_training(num_cells=(256, 256))
    )
    """Step 3's training (``--train.steps``, ...): 3,000 steps of each policy, 256 x 256
    hidden layers."""
    eval_steps: int = 100
    """Steps per evaluation episode (enough for the scripted controller to reach and hold every
    goal: docs/design-notes.md, "How long the scripted controllers take")."""
    bc_relabel_ratio: float = 0.0
    """Hindsight relabelling share of the behaviour-cloning variants (0: the data's own goals;
    relabelled goals would ask BC to imitate moving actions at the goal itself)."""
    variants: tuple[str, ...] = VARIANTS
    """Which of none, edas, oracle, bc_none, bc_edas (and edas_shoulder: the learned shoulder
    bound alone) to train."""
    objective: str = "equivariance"
    """Bound objective: equivariance (Eq. 2, the default) or relative (Eq. 4, one shared
    tolerance); docs/results.md compares the wrist widths they give."""


def main(cfg: Config) -> dict:
    if cfg.objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {list(OBJECTIVES)}, got {cfg.objective!r}")
    run = Run(cfg, "crr_reacher", known=VARIANTS + DIAGNOSTICS)
    recipe = RECIPES["reacher"]  # position = (shoulder, wrist) angles
    task, state_keys = recipe.task(), list(recipe.state_keys)

    data = run.dataset(
        lambda: recipe.dataset(cfg.num_trajectories, seed=cfg.seed, progress=cfg.progress)
    )

    # Step 1: a dynamics model; step 2: its bounds, and the entropy-only ablation.
    model = run.fit_dynamics(DynamicsModel(state_keys=state_keys), data, steps=cfg.dynamics_steps)
    learned = run.fit_bounds(
        BoundLearner(state_keys=state_keys, objective=cfg.objective, lambda_e=cfg.lambda_e),
        data, model, steps=cfg.bound_steps,
    )  # fmt: skip
    entropy_only = run.fit_bounds(
        BoundLearner(state_keys=state_keys, objective="entropy", lambda_e=cfg.lambda_e),
        data, model, steps=cfg.bound_steps, name="bounds_entropy", log=False,
    )  # fmt: skip
    print(learned.bounds)
    # Each dimension cut to the width held-out trajectories support (--bounds learned: not);
    # the shoulder is an angle, which the check wraps (a turn past pi is the same state).
    held_out = recipe.held_out(cfg.held_out, run.seeds)
    models = run.fit_ensemble(
        model, data, size=cfg.ensemble or recipe.ensemble, steps=cfg.dynamics_steps
    )
    check = recipe.validity_check(models, held_out, data)  # wraps the angles (recipe.periods)
    certificate = run.certify(
        lambda: certify_bounds(learned.bounds, held_out, check, seed=cfg.seed)
    )
    bounds = certificate.bounds if cfg.bounds == "certified" else learned.bounds
    print(f"{cfg.bounds} bounds used:", bounds)

    # Step 3: offline goal-conditioned CRR and behaviour cloning (BCLoss, no critic), same
    # data and seed, per variant; the oracle translates by the known shoulder rotation.
    def augment(box: TranslationBounds) -> partial:
        return partial(EquivariantAugment, box, goal_keys=recipe.goal_keys)

    bc = {"relabel_ratio": cfg.bc_relabel_ratio}
    variants = {
        "none": Variant(CRRLoss),
        "edas": Variant(CRRLoss, augment=augment(bounds)),
        "oracle": Variant(CRRLoss, augment=augment(recipe.oracle)),
        "edas_shoulder": Variant(CRRLoss, augment=augment(shoulder_only(bounds))),
        "bc_none": Variant(BCLoss, **bc),
        "bc_edas": Variant(BCLoss, augment=augment(bounds), **bc),
    }
    evaluators = recipe.evaluators(
        task, episodes=cfg.eval_episodes, steps=cfg.eval_steps, seed=cfg.seed
    )
    # How many test goals can the translations carry the data to (the data's range moved by
    # the bounds, per dimension)? symmetry_report warns when few.
    report = symmetry_report(
        bounds, data, goals=evaluators["test"].initial.select(recipe.goal_key),
        goal_keys=recipe.goal_keys,
    )  # fmt: skip
    print(report)
    trained = run.train(data, variants, evaluators, recipe, reward_fn=task.reward)
    returns = {name: t.evaluation for name, t in trained.items()}

    # Figures: Fig. 4 (bounds over iterations), Fig. 5d (returns).
    plot_bounds_history(
        {
            f"{cfg.objective} objective ({OBJECTIVES[cfg.objective]})": learned.history,
            "entropy only (ablation)": entropy_only.history,
        },
        run.output_dir / "fig4_bounds",
    )
    plot_returns(returns, run.output_dir / "fig5d_returns")

    return run.finish(
        trained=trained,
        bounds=bounds,
        learned_bounds=learned.bounds.to_dict(),
        certificate=certificate.to_dict(),
        entropy_only_bounds=entropy_only.bounds.to_dict(),
        symmetry_report=report.splitlines(),
        claims=reacher_claims(returns, bounds, data),
    )


def shoulder_only(bounds: TranslationBounds) -> TranslationBounds:
    """``bounds`` with every dimension but the shoulder angle fixed at 0."""
    low, high = bounds.low.clone(), bounds.high.clone()
    for td in (low, high):
        td["position"][1:] = 0.0  # the wrist
        td["velocity"][:] = 0.0
    return TranslationBounds(low=low, high=high)


if __name__ == "__main__":
    main(parse_config(Config))
