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
import math

from torchrl_edas import TranslationBounds, symmetry_report
from torchrl_edas.experiments.config import CertifiedConfig, parse_config
from torchrl_edas.experiments.evaluation import split_evaluators
from torchrl_edas.experiments.example import ExampleRun
from torchrl_edas.experiments.pipeline import Variant
from torchrl_edas.experiments.plots import plot_bounds_history, plot_returns
from torchrl_edas.experiments.results import claim
from torchrl_edas.experiments.tasks import ReacherTask, reacher_dataset

STATE_KEYS = ["position", "velocity"]  # position = (shoulder, wrist) angles
GOAL_KEYS = {"goal": "position"}
OBS_KEYS = ["position", "velocity", "goal"]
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
    num_cells: tuple[int, ...] = (256, 256)
    """Hidden layers of the policy and of each critic."""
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
    run = ExampleRun(cfg, "crr_reacher", known=VARIANTS + DIAGNOSTICS)
    task = ReacherTask()

    data = run.dataset(
        lambda: reacher_dataset(cfg.num_trajectories, seed=cfg.seed, progress=cfg.progress)
    )

    # Steps 1 and 2: dynamics model, then bounds and the entropy-only ablation.
    edas = run.learn_bounds(data, state_keys=STATE_KEYS, objective=cfg.objective)
    print(edas["bounds"])
    # Each dimension cut to the width held-out trajectories support (--bounds learned: not);
    # the shoulder is an angle, which the check wraps (a turn past pi is the same state).
    checked = run.certify(
        data, edas, lambda: reacher_dataset(cfg.held_out, seed=1000 + cfg.seed),
        periods={"position": [2 * math.pi, None]},
    )  # fmt: skip
    bounds = checked["use"]
    print(f"{cfg.bounds} bounds used:", bounds)
    report = symmetry_report(bounds, data)
    print(report)
    # The oracle knows the symmetry: any shoulder rotation, nothing else.
    oracle = TranslationBounds(
        {"position": ([-math.pi, 0.0], [math.pi, 0.0]), "velocity": ([0.0] * 2, [0.0] * 2)}
    )

    # Step 3: offline goal-conditioned CRR and behaviour cloning (BCLoss, no critic), same
    # data and seed, per variant.
    bc = {"learner": "bc", "relabel_ratio": cfg.bc_relabel_ratio}
    variants = {
        "none": Variant(),
        "edas": Variant(bounds=bounds),
        "oracle": Variant(bounds=oracle),
        "edas_shoulder": Variant(bounds=shoulder_only(bounds)),
        "bc_none": Variant(**bc),
        "bc_edas": Variant(bounds=bounds, **bc),
    }
    evaluators = split_evaluators(
        task, episodes=cfg.eval_episodes, steps=cfg.eval_steps, seed=cfg.seed
    )
    returns = run.train(
        data, variants, evaluators, in_keys=OBS_KEYS, goal_keys=GOAL_KEYS,
        reward_fn=task.reward, distance_bins=(1.5, 3.0),
    )  # fmt: skip

    # Figures: Fig. 4 (bounds over iterations), Fig. 5d (returns).
    plot_bounds_history(
        {
            f"{cfg.objective} objective ({OBJECTIVES[cfg.objective]})": edas["history"],
            "entropy only (ablation)": edas["ablation_history"],
        },
        run.output_dir / "fig4_bounds",
    )
    plot_returns(returns, run.output_dir / "fig5d_returns")

    return run.finish(
        variants=returns,
        bounds=bounds,
        learned_bounds=edas["bounds"].to_dict(),
        certificate=checked["certificate"],
        entropy_only_bounds=edas["ablation_bounds"].to_dict(),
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


def reacher_claims(variants, bounds, data) -> dict:
    """The paper's claims for Planar Reacher, checked on this run's numbers."""
    width = {k: bounds.width[k].tolist() for k in STATE_KEYS}
    span = {k: (data[k].amax(0) - data[k].amin(0)).tolist() for k in STATE_KEYS}
    narrow = [(k, i) for k in STATE_KEYS for i in range(2) if (k, i) != ("position", 0)]
    claims = {
        # Train goals fill a half circle: offsets of half a circle move them anywhere.
        "shoulder_bound_wide": claim(
            "shoulder width >= pi (train goals, a half circle, then reach every angle)",
            width["position"][0],
            width["position"][0] >= math.pi,
        ),
        "others_narrow": claim(
            "wrist and velocity widths below 5% of the data's range",
            {"width": width, "data_span": span},
            all(width[k][i] < 0.05 * span[k][i] for k, i in narrow),
        ),
    }
    ret = {n: {s: v[s]["normalized_return"] for s in v} for n, v in variants.items()}
    for prefix, learner in (("", "CRR"), ("bc_", "behaviour cloning")):
        edas, none = f"{prefix}edas", f"{prefix}none"
        if none in ret and edas in ret:
            gain = ret[edas]["test"] - ret[none]["test"]
            claims[f"{edas}_above_{none}_on_test"] = claim(
                f"{learner}: EDAS test return clearly above no augmentation's (by >= 0.2)",
                {"edas": ret[edas]["test"], "none": ret[none]["test"], "gain": gain},
                gain >= 0.2,
            )
    return claims


if __name__ == "__main__":
    main(parse_config(Config))
