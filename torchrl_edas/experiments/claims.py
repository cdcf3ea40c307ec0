"""The paper's claims for each example, checked on a run's numbers (docs/results.md).

Each function takes ``variants`` (``{name: {split: {"success", "normalized_return"}}}``,
the evaluations of a run's :class:`~torchrl_edas.experiments.pipeline.Trained` variants)
and what else the claim is about, and returns ``{name: claim(...)}`` for ``results.json``.
"""

from __future__ import annotations

import math

from torchrl_edas.experiments.results import claim

__all__ = ["maze_claims", "noisy_claims", "point_mass_claims", "reacher_claims"]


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


def reacher_claims(variants, bounds, data) -> dict:
    """The paper's claims for Planar Reacher, checked on this run's numbers."""
    keys = bounds.keys  # position (shoulder, wrist) and velocity
    width = {k: bounds.width[k].tolist() for k in keys}
    span = {k: (data[k].amax(0) - data[k].amin(0)).tolist() for k in keys}
    narrow = [(k, i) for k in keys for i in range(2) if (k, i) != ("position", 0)]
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


def noisy_claims(bounds, mean_bounds) -> dict:
    """The paper's noisy Point Mass claim, and what Eq. 2 learns on the same data."""
    x, y = bounds.width["position"].tolist()
    x2, y2 = mean_bounds.width["position"].tolist()
    return {
        "x_suppressed": claim(
            "relative objective: learned x width <= half the y width",
            {"x_width": x, "y_width": y, "ratio": x / y if y > 0 else None},
            x <= 0.5 * y,
        ),
        # Not a claim of the paper, a comparison: what Eq. 2 learns on the same data.
        "equivariance_objective_widths": claim(
            "for comparison, Eq. 2 (model of the mean), same data: x width <= half the y width",
            {"x_width": x2, "y_width": y2},
            x2 <= 0.5 * y2,
        ),
    }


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
