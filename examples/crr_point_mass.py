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

from torchrl_edas import TranslationBounds, symmetry_report
from torchrl_edas.experiments.config import CertifiedConfig, parse_config
from torchrl_edas.experiments.evaluation import split_evaluators
from torchrl_edas.experiments.example import ExampleRun
from torchrl_edas.experiments.pipeline import Variant
from torchrl_edas.experiments.plots import (
    plot_bounds_history,
    plot_point_mass_augmentation,
    plot_returns,
)
from torchrl_edas.experiments.results import claim
from torchrl_edas.experiments.tasks import PointMassTask, point_mass_dataset
from torchrl_edas.utils import make_generator

STATE_KEYS = ["position", "velocity"]
GOAL_KEYS = {"goal": "position"}
OBS_KEYS = ["position", "velocity", "goal"]  # state and goal, not goal - position
VARIANTS = ("none", "edas", "oracle", "bc_edas", "bc_none")


@dataclasses.dataclass
class Config(CertifiedConfig):
    """EDAS + offline CRR on goal-conditioned Point Mass (docs/results.md)."""

    output_dir: str = "runs/crr_point_mass"
    """Folder for results.json, figures, logs and the cached stages (a re-run resumes)."""
    num_trajectories: int = 100
    """Trajectories in the dataset (300 steps each, all ending at rest at (0, 0))."""
    crr_steps: int = 1500
    """Gradient steps of each offline policy (docs/design-notes.md, "Point Mass trains 1,500
    CRR steps")."""
    bc_relabel_ratio: float = 0.0
    """Hindsight relabelling share of the behaviour-cloning control. 0: plain BC of the data's
    actions toward the data's (translated) goals; relabelled goals would ask BC to imitate
    full-speed actions at the goal itself, which a critic filters out and BC cannot."""
    test_starts: str = "matched"
    """Test episodes' starts: matched (each train episode's start-to-goal displacement moved to
    a test goal, reflected along an axis where it would leave the arena, so both splits ask
    for journeys of the same lengths; the uniform starts, farther from off-centre goals, are
    reported too, as test_uniform) or uniform."""
    variants: tuple[str, ...] = VARIANTS[:4]
    """Which of none, edas, oracle, bc_edas (and bc_none, plain BC, not run by default)."""


def main(cfg: Config) -> dict:
    run = ExampleRun(cfg, "crr_point_mass", known=VARIANTS)  # threads, seeds, cache, logger
    task = PointMassTask()

    # The offline dataset: every trajectory ends at rest at (0, 0), the only train goal.
    data = run.dataset(
        lambda: point_mass_dataset(cfg.num_trajectories, seed=cfg.seed, progress=cfg.progress)
    )

    # Steps 1 and 2: a dynamics model f(s, a) -> s', then the largest translations under
    # which it stays equivariant (Eq. 2), and the entropy-only ablation (Fig. 3a).
    edas = run.learn_bounds(data, state_keys=STATE_KEYS)
    print(edas["bounds"])
    # Each dimension cut to the width held-out trajectories support (--bounds learned: not).
    checked = run.certify(
        data, edas, lambda: point_mass_dataset(cfg.held_out, seed=1000 + cfg.seed)
    )
    bounds = checked["use"]
    print(f"{cfg.bounds} bounds used:", bounds)
    report = symmetry_report(bounds, data)
    print(report)
    # The oracle knows the arena: positions shift anywhere within it, velocities never.
    oracle = TranslationBounds(
        {"position": ([-task.arena] * 2, [task.arena] * 2), "velocity": ([0.0] * 2, [0.0] * 2)}
    )

    # Step 3: offline goal-conditioned CRR on the same data and seed, four ways, and
    # behaviour cloning (TorchRL's BCLoss, no critic) on the EDAS batches.
    variants = {
        "none": Variant(),
        "edas": Variant(bounds=bounds),
        "oracle": Variant(bounds=oracle),
        "bc_edas": Variant(bounds=bounds, learner="bc", relabel_ratio=cfg.bc_relabel_ratio),
        "bc_none": Variant(learner="bc", relabel_ratio=cfg.bc_relabel_ratio),
    }
    evaluators = split_evaluators(
        task, episodes=cfg.eval_episodes, steps=cfg.eval_steps, seed=cfg.seed,
        test_starts=cfg.test_starts,
    )  # fmt: skip
    returns = run.train(
        data, variants, evaluators, in_keys=OBS_KEYS, goal_keys=GOAL_KEYS,
        reward_fn=task.reward, distance_bins=(0.2, 0.35),
    )  # fmt: skip

    # Figures: Fig. 2 (augmentation), Fig. 3 (bounds over iterations), Fig. 5c (returns).
    out = run.output_dir
    plot_point_mass_augmentation(data, bounds, out / "fig2_augmentation",
                                 generator=make_generator(seed=cfg.seed))  # fmt: skip
    plot_bounds_history(
        {
            "equivariance objective (Eq. 2)": edas["history"],
            "entropy only (ablation, Fig. 3a)": edas["ablation_history"],
        },
        out / "fig3_bounds",
    )
    plot_returns(returns, out / "fig5c_returns")

    return run.finish(
        variants=returns,
        bounds=bounds,
        learned_bounds=edas["bounds"].to_dict(),
        certificate=checked["certificate"],
        entropy_only_bounds=edas["ablation_bounds"].to_dict(),
        symmetry_report=report.splitlines(),
        claims=point_mass_claims(returns, bounds, data, task),
    )


def point_mass_claims(variants, bounds, data, task) -> dict:
    """The paper's claims for Point Mass, checked on this run's numbers (docs/results.md)."""
    low, high = (b.tolist() for b in bounds["position"])
    vel_width = (bounds.width["velocity"]).tolist()
    vel_span = (data["velocity"].amax(0) - data["velocity"].amin(0)).tolist()
    g = task.goal_range
    claims = {
        # The data's only goal is (0, 0): offsets must reach every test goal coordinate.
        "position_bounds_cover_test_goals": claim(
            f"position bounds reach +-{g} (the test goals' range) on both axes",
            {"low": low, "high": high},
            all(lo <= -g and hi >= g for lo, hi in zip(low, high)),
        ),
        "velocity_bounds_collapse": claim(
            "velocity widths below 5% of the data's velocity range",
            {"width": vel_width, "data_span": vel_span},
            all(w < 0.05 * s for w, s in zip(vel_width, vel_span)),
        ),
    }
    ret = {n: {s: v[s]["normalized_return"] for s in v} for n, v in variants.items()}
    if "none" in ret:
        claims["none_fails_on_test"] = claim(
            "test normalized return without augmentation <= 0.1",
            ret["none"]["test"],
            ret["none"]["test"] <= 0.1,
        )
    if "edas" in ret:
        claims["edas_generalizes"] = claim(
            "EDAS test return >= 0.9 x its train return",
            ret["edas"],
            ret["edas"]["test"] >= 0.9 * ret["edas"]["train"],
        )
    if "edas" in ret and "oracle" in ret:
        gap = ret["edas"]["test"] - ret["oracle"]["test"]
        # One-sided: the claim is that learned bounds lose nothing against knowing the
        # arena; EDAS above the oracle is reported in "gap", not counted as a failure.
        claims["edas_matches_oracle"] = claim(
            "EDAS test return at most 0.05 below the oracle's",
            {"edas": ret["edas"]["test"], "oracle": ret["oracle"]["test"], "gap": gap},
            gap >= -0.05,
        )
    return claims


if __name__ == "__main__":
    main(parse_config(Config))
