"""EDAS on goal-conditioned Point Mass, end to end: the paper's main result on a CPU.

    python examples/crr_point_mass.py            # the full run (wall times: docs/results.md)
    python examples/crr_point_mass.py --help     # every setting, from the config below

Dataset (100 noisy scripted trajectories, all ending at rest at (0, 0)) -> dynamics model ->
learned translation bounds, certified on held-out trajectories -> offline goal-conditioned
CRR trained four ways on the same data and seed -> evaluation on train goals (the centre)
and test goals (elsewhere in the arena) -> figures and ``results.json`` (layout:
``torchrl_edas.experiments.results.results_document``). Every stage is cached in
``--output-dir``: a re-run, or a run killed midway, resumes.

Variants: ``none`` (no augmentation), ``edas`` (translations from the certified bounds, or
the learned ones as fitted with ``--bounds learned``, on the fly, after hindsight
relabelling), ``oracle`` (translations over the known arena, positions only), ``bc_edas``
(behaviour cloning on the EDAS batches: does the critic matter?); ``--variants ... bc_none``
adds plain behaviour cloning without augmentation.
Networks read the state and goal, standardized with the data's statistics (the goal with
the position's), never ``goal - position``, which would make the task translation-invariant
by construction and hide what EDAS does. Results: docs/results.md.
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
    certify_bounds,
    symmetry_report,
)
from torchrl_edas.experiments.claims import point_mass_claims
from torchrl_edas.experiments.config import CertifiedConfig, example_training, parse_config
from torchrl_edas.experiments.example import Run
from torchrl_edas.experiments.pipeline import Variant
from torchrl_edas.experiments.plots import (
    plot_bounds_history,
    plot_point_mass_augmentation,
    plot_returns,
)
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.training import TrainConfig
from torchrl_edas.utils import make_generator

RECIPE = RECIPES["point_mass"]  # keys, datasets, oracle, evaluation of the task
VARIANTS = ("none", "edas", "oracle", "bc_edas", "bc_none")


@dataclasses.dataclass
class Config(CertifiedConfig):
    """EDAS + offline CRR on goal-conditioned Point Mass (docs/results.md)."""

    output_dir: str = "runs/crr_point_mass"
    """Folder for results.json, figures, logs and the cached stages (a re-run resumes)."""
    num_trajectories: int = 100
    """Trajectories in the dataset (300 steps each, all ending at rest at (0, 0))."""
    train: TrainConfig = dataclasses.field(default_factory=lambda: example_training(steps=1500))
    """Step 3's training (``--train.steps``, ...): 1,500 gradient steps of each offline policy
    (docs/design-notes-lab.md, "Point Mass trains 1,500 CRR steps")."""
    bc_relabel_ratio: float = 0.0
    """Hindsight relabelling share of the behaviour-cloning control. 0: plain BC of the data's
    actions toward the data's (translated) goals; relabelled goals would ask BC to imitate
    full-speed actions at the goal itself, which a critic filters out and BC cannot."""
    test_starts: str = RECIPE.test_starts
    """Test episodes' starts: matched (each train episode's start-to-goal displacement moved to
    a test goal, reflected along an axis where it would leave the arena, so both splits ask
    for journeys of the same lengths; the uniform starts, farther from off-centre goals, are
    reported too, as test_uniform) or uniform."""
    variants: tuple[str, ...] = VARIANTS[:4]
    """Which of none, edas, oracle, bc_edas (and bc_none, plain BC, not run by default)."""


def main(cfg: Config) -> dict:
    run = Run(cfg, "crr_point_mass", known=VARIANTS)  # threads, seeds, cached stages, logger
    recipe = RECIPE
    task, state_keys = recipe.task(), list(recipe.state_keys)

    # The offline dataset: every trajectory ends at rest at (0, 0), the only train goal.
    data = run.dataset(
        lambda: recipe.dataset(cfg.num_trajectories, seed=cfg.seed, progress=cfg.progress)
    )

    # Step 1: a dynamics model f(s, a) -> s'.
    model = run.fit_dynamics(DynamicsModel(state_keys=state_keys), data, steps=cfg.dynamics_steps)
    # Step 2: the widest translations under which f stays equivariant (Eq. 2), and the
    # entropy-only ablation (Fig. 3a).
    learned = run.fit_bounds(
        BoundLearner(state_keys=state_keys, lambda_e=cfg.lambda_e), data, model,
        steps=cfg.bound_steps,
    )  # fmt: skip
    entropy_only = run.fit_bounds(
        BoundLearner(state_keys=state_keys, objective="entropy", lambda_e=cfg.lambda_e),
        data, model, steps=cfg.bound_steps, name="bounds_entropy", log=False,
    )  # fmt: skip
    print(learned.bounds)
    # Each dimension cut to the width that held-out trajectories support, judged by an
    # ensemble of dynamics models (--bounds learned: not cut).
    held_out = recipe.held_out(cfg.held_out, run.seeds)
    models = run.fit_ensemble(
        model, data, size=cfg.ensemble or recipe.ensemble, steps=cfg.dynamics_steps
    )
    check = recipe.validity_check(models, held_out, data)
    certificate = run.certify(
        lambda: certify_bounds(learned.bounds, held_out, check, seed=cfg.seed)
    )
    bounds = certificate.bounds if cfg.bounds == "certified" else learned.bounds
    print(f"{cfg.bounds} bounds used:", bounds)

    # Step 3: offline goal-conditioned CRR on the same data and seed, with and without the
    # translations (and the oracle's, over the known arena), and behaviour cloning (TorchRL's
    # BCLoss, no critic) on the same batches.
    edas = partial(EquivariantAugment, bounds, goal_keys=recipe.goal_keys)
    oracle = partial(EquivariantAugment, recipe.oracle, goal_keys=recipe.goal_keys)
    variants = {
        "none": Variant(CRRLoss),
        "edas": Variant(CRRLoss, augment=edas),
        "oracle": Variant(CRRLoss, augment=oracle),
        "bc_edas": Variant(BCLoss, augment=edas, relabel_ratio=cfg.bc_relabel_ratio),
        "bc_none": Variant(BCLoss, relabel_ratio=cfg.bc_relabel_ratio),
    }
    evaluators = recipe.evaluators(
        task, episodes=cfg.eval_episodes, steps=cfg.eval_steps, seed=cfg.seed,
        test_starts=cfg.test_starts,
    )  # fmt: skip
    # How many test goals can the translations carry the data to (the data's range moved by
    # the bounds, per dimension)? symmetry_report warns when few.
    report = symmetry_report(
        bounds, data, goals=evaluators["test"].initial.select(recipe.goal_key),
        goal_keys=recipe.goal_keys,
    )  # fmt: skip
    print(report)
    trained = run.train(data, variants, evaluators, recipe, reward_fn=task.reward)
    returns = {name: t.evaluation for name, t in trained.items()}

    # Figures: Fig. 2 (augmentation), Fig. 3 (bounds over iterations), Fig. 5c (returns).
    out = run.output_dir
    plot_point_mass_augmentation(data, bounds, out / "fig2_augmentation",
                                 generator=make_generator(seed=cfg.seed))  # fmt: skip
    plot_bounds_history(
        {
            "equivariance objective (Eq. 2)": learned.history,
            "entropy only (ablation, Fig. 3a)": entropy_only.history,
        },
        out / "fig3_bounds",
    )
    plot_returns(returns, out / "fig5c_returns")

    return run.finish(
        trained=trained,
        bounds=bounds,
        learned_bounds=learned.bounds.to_dict(),
        certificate=certificate.to_dict(),
        entropy_only_bounds=entropy_only.bounds.to_dict(),
        symmetry_report=report.splitlines(),
        claims=point_mass_claims(returns, bounds, data, task),
    )


if __name__ == "__main__":
    main(parse_config(Config))
