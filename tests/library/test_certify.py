"""certify_bounds against models that are not equivariant where the physics is."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_edas import TranslationBounds, certify_bounds
from torchrl_edas.certify import ROBUST_EFFECT, Certificate

LATTICE, SPURIOUS, NOISE = 0.2, 0.7, 0.01


def _data(n: int, seed: int = 0) -> TensorDict:
    """x' = x + 0.1 v, v' = 0.9 v + 0.1 a: x is a symmetry, v is not. The held-out states sit on
    a lattice of x where the models below are at their best (as fitted models are at the
    states they were fitted on)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randint(-5, 6, (n, 1), generator=g).double() * LATTICE
    v, a = (torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 - 1 for _ in range(2))
    nxt = {"x": x + 0.1 * v, "v": 0.9 * v + 0.1 * a}
    return TensorDict({"x": x, "v": v, "action": a, "next": nxt}, [n])


def _step(x, v, a):
    # The exact physics, plus an error that varies from transition to transition (the
    # action's fast sine) and a spurious dependence on x that is smallest on the lattice:
    # translated along x, the error grows a little on a small majority of the transitions.
    error = NOISE * (torch.sin(1000 * a) + SPURIOUS * torch.sin(math.pi * x / LATTICE) ** 2)
    return x + 0.1 * v, 0.9 * v + 0.1 * a + error


def _models(k: int = 2):
    keys = dict(in_keys=["x", "v", "action"], out_keys=[("next", "x"), ("next", "v")])
    return [TensorDictModule(_step, **keys) for _ in range(k)]


LEARNED = TranslationBounds({"x": ([-0.5], [0.5]), "v": ([-0.5], [0.5])})


def test_a_spurious_dependence_keeps_the_symmetric_width_and_cuts_the_other():
    cert = certify_bounds(LEARNED, _data(4000), _models(), seed=0, effect=ROBUST_EFFECT)
    width = cert.bounds.width
    assert width["x"].item() == pytest.approx(1.0)  # the learned width, kept
    assert width["v"].item() < 0.1  # still cut
    x, v = (next(d for d in cert.dims if d["name"] == f"{k}[0]") for k in "xv")
    assert x["tests"][0]["passed"] and x["tests"][0]["by"] == "effect"
    assert "the learned width passed" in x["decided"] and "by effect" in x["decided"]
    assert "refuted at width" in v["decided"]
    assert cert.effect == ROBUST_EFFECT and cert.floor > 0


def test_the_share_test_alone_reads_the_spurious_dependence_as_asymmetry():
    cert = certify_bounds(LEARNED, _data(4000), _models(), seed=0)  # the default: effect=0
    assert cert.bounds.width["x"].item() < 0.2
    assert all(t["by"] in ("share", "refuted") for d in cert.dims for t in d["tests"])


def test_the_guard_refutes_a_width_most_transitions_are_worse_at():
    # A small effect on nearly every transition: the share guard (0.5 + 2 * tolerance) holds.
    def worse_everywhere(x, v, a):
        nx, nv = _step(x, v, a)
        return nx, nv + NOISE * torch.sin(math.pi * x / LATTICE).abs()

    keys = dict(in_keys=["x", "v", "action"], out_keys=[("next", "x"), ("next", "v")])
    models = [TensorDictModule(worse_everywhere, **keys) for _ in range(2)]
    cert = certify_bounds(LEARNED, _data(4000), models, seed=0, effect=100.0)
    first = cert.dims[0]["tests"][0]
    assert first["upper"] > 0.6 and not first["passed"]


def test_a_joint_failure_scales_the_cut_dimensions_first():
    cert = certify_bounds(LEARNED, _data(4000), _models(), seed=0, effect=ROBUST_EFFECT)
    scanned = {t["scaled"] for t in cert.joint}
    assert scanned == {"cut"}  # x, whose learned width passed, was never scaled jointly
    assert cert.bounds.width["x"].item() == pytest.approx(1.0)


def test_the_certificate_round_trips_and_reads_an_older_one():
    cert = certify_bounds(LEARNED, _data(1000), _models(), seed=0)
    again = Certificate.from_dict(cert.to_dict())
    assert again.effect == cert.effect and again.floor == cert.floor
    assert "x[0]: certified width" in again.report()
    old = cert.to_dict()
    del old["effect"], old["floor"]
    for dim in old["dims"]:
        del dim["decided"]
    assert "certified width" in Certificate.from_dict(old).report()


@pytest.mark.parametrize("effect", [-0.1, math.inf, math.nan, "0.5"])
def test_a_bad_effect_is_refused(effect):
    with pytest.raises(ValueError, match="effect must be a finite number >= 0"):
        certify_bounds(LEARNED, _data(100), _models(), effect=effect)


@settings(max_examples=10, deadline=None)
@given(effect=st.floats(0.0, 5.0), seed=st.integers(0, 100))
def test_more_effect_never_narrows_a_dimension_alone(effect, seed):
    # The effect rule only adds passes: every dimension's own test keeps at least the width
    # the share test alone keeps (same offsets: same seed).
    data = _data(600, seed)
    plain = certify_bounds(LEARNED, data, _models(), seed=seed, effect=0.0)
    more = certify_bounds(LEARNED, data, _models(), seed=seed, effect=effect)
    for a, b in zip(plain.dims, more.dims, strict=True):
        assert b["scale"] >= a["scale"]


def test_the_floor_is_positive_when_the_models_disagree_more_than_they_err():
    # Two models off by +-0.05 on v: their mean is exact, their disagreement is not. A floor
    # of error less disagreement would be negative and flip the effect rule.
    def off(sign):
        def step(x, v, a):
            nx, nv = x + 0.1 * v, 0.9 * v + 0.1 * a
            return nx, nv + sign * 0.05 + 1e-3 * torch.sin(1000 * a)

        keys = dict(in_keys=["x", "v", "action"], out_keys=[("next", "x"), ("next", "v")])
        return TensorDictModule(step, **keys)

    cert = certify_bounds(LEARNED, _data(2000), [off(1), off(-1)], seed=0, effect=ROBUST_EFFECT)
    assert cert.floor > 0
    assert cert.bounds.width["v"].item() < 0.1  # v is still no symmetry
