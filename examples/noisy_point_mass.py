"""EDAS on Point Mass with noisy data where x > 0: the relative objective (Eq. 4) at work.

    python examples/noisy_point_mass.py          # the full run
    python examples/noisy_point_mass.py --help   # every setting

Every transition whose x > 0 has uniform noise on its next state (paper Fig. 6a), so the
dynamics model is worse there, and a translation along x moves states into (or out of) the
region where it is worse. The relative objective (Eq. 4) compares the translated error with
the model's own one-step error, and shrinks the x bounds while y stays free (Fig. 6b).

The noise has zero mean, so a model of the mean alone cannot see it: its prediction is as
good on the noisy side as on the clean one, and a translation into the noisy half changes
nothing it could measure (the relative objective then shrinks x and y alike;
docs/design-notes.md, "Zero-mean noise"). So step 1 fits a model that also predicts its
noise (``scale_key``) and step 2 compares the predicted distributions, which do change when
a state moves into the noisy half. The plain Eq. 2 fit with a model of the mean, on the same
data, is kept as the comparison (stages ``mean_*``). Then CRR without augmentation and with
the relative-objective bounds, as in ``crr_point_mass.py``, and the same ``results.json``
layout.

Two settings differ from ``crr_point_mass.py`` and the paper's text, each for a measured reason
(docs/design-notes.md): every dimension gets its own tolerance (``--tolerance per_dim``), and
each trajectory ends 30 steps after it reaches the goal (``--settle-steps``), which is on the
noise boundary. EDAS's policies keep the train goal and reach test goals as far as the
suppressed x bounds allow (docs/results.md).
"""

from __future__ import annotations

import dataclasses
from functools import partial

from torchrl_edas import BoundLearner, CRRLoss, DynamicsModel, EquivariantAugment, symmetry_report
from torchrl_edas.experiments.claims import noisy_claims
from torchrl_edas.experiments.config import EDASConfig, parse_config
from torchrl_edas.experiments.example import Run
from torchrl_edas.experiments.pipeline import Variant
from torchrl_edas.experiments.plots import plot_bounds_history, plot_returns
from torchrl_edas.experiments.recipes import RECIPES

RECIPE = RECIPES["noisy_point_mass"]  # keys, data, objective, evaluation of the task
VARIANTS = ("none", "edas")


@dataclasses.dataclass
class Config(EDASConfig):
    """EDAS (relative objective) + offline CRR on noisy Point Mass (docs/results.md)."""

    output_dir: str = "runs/noisy_point_mass"
    """Folder for results.json, figures, logs and the cached stages (a re-run resumes)."""
    num_trajectories: int = 100
    """Trajectories in the dataset (from random starts to rest at (0, 0), the noise boundary)."""
    trajectory_steps: int = 300
    """Steps per trajectory at most (see settle_steps)."""
    settle_steps: int | None = 30
    """End each trajectory this many steps after it first reaches the goal, (0, 0), the noise
    boundary: a controller at rest there would otherwise fill most of the data with one
    cluster at x = 0, and the bound fit hinges on it (docs/design-notes.md). None keeps
    every step."""
    noise_scale: float = 0.01
    """Half-width of the uniform noise on the next state of transitions with x > 0."""
    tolerance: str = RECIPE.tolerance
    """BoundLearner's tolerance: per_dim (each dimension judged alone, so the noisy x axis
    does not spend the budget of y) or shared (Eq. 4 as written)."""
    scale_key: str = RECIPE.scale_key
    """Where the dynamics model writes its predicted noise (the relative objective's model)."""
    test_starts: str = RECIPE.test_starts
    """Test episodes' starts: matched (train displacements moved to the test goals, as in
    crr_point_mass.py; the uniform starts are reported too, as test_uniform) or uniform."""
    variants: tuple[str, ...] = VARIANTS
    """Which of none, edas to train."""


def main(cfg: Config) -> dict:
    run = Run(cfg, "noisy_point_mass", known=VARIANTS)  # threads, seeds, cached stages, logger
    task, keys = RECIPE.task(), list(RECIPE.state_keys)

    data = run.dataset(
        lambda: RECIPE.dataset(
            cfg.num_trajectories, seed=cfg.seed, steps=cfg.trajectory_steps,
            settle_steps=cfg.settle_steps, noise_scale=cfg.noise_scale,
        )
    )  # fmt: skip

    # Step 1: a dynamics model that also predicts its noise (the standard deviation of s').
    model = run.fit_dynamics(
        DynamicsModel(state_keys=keys, scale_key=cfg.scale_key), data, steps=cfg.dynamics_steps
    )
    # Step 2 with the relative objective (Eq. 4): errors in units of that noise.
    learned = run.fit_bounds(
        BoundLearner(
            state_keys=keys, objective="relative", scale_key=cfg.scale_key,
            tolerance=cfg.tolerance, lambda_e=cfg.lambda_e,
        ),
        data, model, steps=cfg.bound_steps,
    )  # fmt: skip
    # For comparison, Eq. 2 with a model of the mean on the same data.
    mean_model = run.fit_dynamics(
        DynamicsModel(state_keys=keys), data, steps=cfg.dynamics_steps, name="mean_dynamics",
        log=False,
    )  # fmt: skip
    mean = run.fit_bounds(
        BoundLearner(state_keys=keys, lambda_e=cfg.lambda_e), data, mean_model,
        steps=cfg.bound_steps, name="mean_bounds", log=False,
    )  # fmt: skip
    bounds = learned.bounds
    print(bounds)

    # Step 3: offline goal-conditioned CRR with and without the learned translations.
    edas = partial(EquivariantAugment, bounds, goal_keys=RECIPE.goal_keys)
    variants = {"none": Variant(CRRLoss), "edas": Variant(CRRLoss, augment=edas)}
    evaluators = RECIPE.evaluators(
        task, episodes=cfg.eval_episodes, steps=cfg.eval_steps, seed=cfg.seed,
        test_starts=cfg.test_starts,
    )  # fmt: skip
    # How many test goals can the translations carry the data to (the data's range moved by
    # the bounds, per dimension)? symmetry_report warns when few.
    report = symmetry_report(
        bounds, data, goals=evaluators["test"].initial.select(RECIPE.goal_key),
        goal_keys=RECIPE.goal_keys,
    )  # fmt: skip
    print(report)
    trained = run.train(data, variants, evaluators, RECIPE, reward_fn=task.reward)
    returns = {name: t.evaluation for name, t in trained.items()}

    # Figures: Fig. 6b (bounds over iterations, both objectives) and the returns.
    plot_bounds_history(
        {
            "relative objective (Eq. 4)": learned.history,
            "equivariance objective (Eq. 2, model of the mean), same data": mean.history,
        },
        run.output_dir / "fig6b_bounds",
    )
    plot_returns(returns, run.output_dir / "returns")

    return run.finish(
        trained=trained,
        bounds=bounds,
        equivariance_objective_bounds=mean.bounds.to_dict(),
        symmetry_report=report.splitlines(),
        claims=noisy_claims(bounds, mean.bounds),
    )


if __name__ == "__main__":
    main(parse_config(Config))
