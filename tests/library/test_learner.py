"""BoundLearner (step 2): the physics it finds on a known system, its terms, seeding, errors.

The system (``_synthetic.double_integrator``) is a damped 2-D double integrator: positions are
translation-equivariant, velocities are not. States span [-1, 1] in every dimension.
"""

import pytest
import torch
from _synthetic import DAMPING, DT, double_integrator
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.record.loggers import CSVLogger

from torchrl_edas import BoundLearner, DynamicsModel, TranslationBounds, symmetry_report

KEYS = ["position", "velocity"]
N = 2000
STEPS = 1000


def fit_model(data: TensorDict, **kwargs) -> DynamicsModel:
    model = DynamicsModel(state_keys=KEYS, num_cells=(64, 64), **kwargs)
    model.fit(data, steps=1500, seed=0, progress=False)
    return model


def fit_bounds(data, model, **kwargs) -> TranslationBounds:
    kwargs.setdefault("steps", STEPS)
    objective = kwargs.pop("objective", "equivariance")
    scale_key = kwargs.pop("scale_key", None)
    learner = BoundLearner(state_keys=KEYS, objective=objective, scale_key=scale_key)
    return learner.fit(data, model, seed=0, progress=False, **kwargs)


def data_range(data: TensorDict, key: str) -> torch.Tensor:
    return (data[key].amax(0) - data[key].amin(0)).float()


@pytest.fixture(scope="module")
def clean():
    data = double_integrator(N, seed=0)
    return data, fit_model(data)


@pytest.fixture(scope="module")
def clean_bounds(clean):
    return fit_bounds(*clean)


def assert_positions_free_velocities_fixed(bounds, data):
    position, velocity = bounds.width["position"], bounds.width["velocity"]
    assert (position >= data_range(data, "position")).all(), bounds
    assert (velocity < 0.05 * position.min()).all(), bounds


def test_equivariance_frees_positions_and_fixes_velocities(clean, clean_bounds):
    assert_positions_free_velocities_fixed(clean_bounds, clean[0])


def test_relative_objective_does_not_diverge_on_clean_data(clean):
    bounds = fit_bounds(*clean, objective="relative")
    assert_positions_free_velocities_fixed(bounds, clean[0])


def test_entropy_alone_explodes(clean):
    """Fig. 3a: without the equivariance error nothing stops the bounds."""
    data, model = clean
    learner = BoundLearner(state_keys=KEYS, objective="entropy")
    # Adam's steps shrink as the entropy's gradient 1/width does; a large rate shows it sooner.
    bounds = learner.fit(data, model, steps=STEPS, lr=0.3, seed=0, progress=False)
    for key in KEYS:
        assert (bounds.width[key] > 10 * data_range(data, key)).all(), bounds
    # Still growing at the end: there is no fixed point to converge to.
    before = learner.history[-2]["bounds"].width
    assert all((bounds.width[k] > before[k]).all() for k in KEYS)


def test_relative_objective_suppresses_the_disturbed_axis():
    """Where x > 0 an unknown force that varies with x disturbs s': translations along x
    change the dynamics, translations along y do not."""
    data = double_integrator(N, seed=0, disturbance=1.0)
    bounds = fit_bounds(data, fit_model(data), objective="relative")
    x, y = bounds.width["position"].tolist()
    assert x < 0.5 * y, bounds


def test_noise_aware_relative_objective_suppresses_the_noisy_axis():
    """Where x > 0, i.i.d. zero-mean noise (the size of a typical step) on s': the mean
    dynamics stay equivariant, only the noise level changes along x. A model that predicts
    its noise sees it."""
    data = double_integrator(N, seed=0, noise=1.0)
    model = fit_model(data, scale_key="next_scale")
    bounds = fit_bounds(data, model, objective="relative", scale_key="next_scale")
    x, y = bounds.width["position"].tolist()
    assert x < 0.5 * y, bounds


@pytest.mark.parametrize("tolerance, widens", [("shared", False), ("per_dim", True)])
def test_a_bad_axis_spends_a_shared_tolerance_only(clean, tolerance, widens):
    """Velocity bounds far too wide make the joint gap exceed lambda_e: with one shared
    tolerance that shrinks the (equivariant) positions too; per dimension it does not."""
    data, model = clean
    learner = BoundLearner(state_keys=KEYS, objective="relative", tolerance=tolerance)
    learner.reset(data)
    with torch.no_grad():
        learner.low[2:], learner.high[2:] = -1.0, 1.0
    terms = learner.loss(data[:256], model, generator=torch.Generator().manual_seed(0))
    terms["loss"].backward()
    # Gradient descent widens the position bounds where d loss / d high < 0 < d loss / d low.
    grows = (learner.high.grad[:2] < 0).all() and (learner.low.grad[:2] > 0).all()
    assert bool(grows) == widens, (learner.low.grad, learner.high.grad)


class _BiasedDynamics(nn.Module):
    """Exact, plus an error ``0.1 * (x - 1)`` on the next x: translating x by +1 cancels it
    on average, so the error pulls the bounds of x towards +1 and off 0."""

    def forward(self, p, v, a):
        p_next, v_next = _ExactDynamics()(p, v, a)
        return p_next + 0.1 * (p[..., :1] - 1) * torch.tensor([1.0, 0.0]), v_next


@pytest.mark.parametrize("contain_identity", [True, False])
def test_bounds_contain_zero_unless_told_otherwise(contain_identity):
    model = TensorDictModule(
        _BiasedDynamics(), in_keys=[*KEYS, "action"], out_keys=[("next", k) for k in KEYS]
    )
    learner = BoundLearner(state_keys=KEYS, contain_identity=contain_identity)
    bounds = learner.fit(SMALL, model, steps=300, seed=0, progress=False)
    low, high = bounds["position"]
    if contain_identity:
        assert (low <= 0).all() and (high >= 0).all(), bounds
    else:  # the drift the clipping prevents
        assert low[0] > 0, bounds


def test_bounds_scale_with_the_units_of_the_state(clean, clean_bounds):
    scaled = double_integrator(N, seed=0, scale=100.0)
    bounds = fit_bounds(scaled, fit_model(scaled))
    for key in KEYS:
        ratio = bounds.width[key] / clean_bounds.width[key]
        assert ((ratio > 100 / 1.5) & (ratio < 100 * 1.5)).all(), (key, ratio)


def test_seeded_fits_are_bit_for_bit_equal(clean):
    data, model = clean
    runs = []
    for _ in range(2):
        learner = BoundLearner(state_keys=KEYS)
        bounds = learner.fit(data, model, steps=60, log_interval=20, seed=3, progress=False)
        runs.append((bounds, learner.history))
    (b1, h1), (b2, h2) = runs
    assert b1 == b2
    assert [h["bounds"] for h in h1] == [h["bounds"] for h in h2]
    assert [h.get("loss") for h in h1] == [h.get("loss") for h in h2]
    other = BoundLearner(state_keys=KEYS).fit(data, model, steps=60, seed=4, progress=False)
    assert other != b1


def test_history_logger_and_replay_buffer(clean, tmp_path):
    data, model = clean
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)))
    rb.extend(data)
    logger = CSVLogger(exp_name="bounds", log_dir=str(tmp_path))
    learner = BoundLearner(state_keys=KEYS)
    from_rb = learner.fit(
        rb, model, steps=50, log_interval=25, seed=1, logger=logger, progress=False
    )
    assert [h["step"] for h in learner.history] == [0, 25, 50]
    assert learner.history[-1]["bounds"] == from_rb
    assert {"loss", "loss_eq", "loss_dyn", "entropy", "validity"} <= learner.history[-1].keys()
    scalars = logger.experiment.scalars
    assert [s for s, _ in scalars["bounds/loss_eq"]] == [25, 50]
    assert scalars["bounds/high/position[1]"][-1][1] == pytest.approx(
        from_rb.high["position"][1].item()
    )
    from_td = BoundLearner(state_keys=KEYS).fit(data, model, steps=50, seed=1, progress=False)
    assert from_td == from_rb


class _ExactDynamics(nn.Module):
    def forward(self, p, v, a):
        return p + DT * v, v + DT * (a - DAMPING * v)


EXACT = TensorDictModule(
    _ExactDynamics(), in_keys=[*KEYS, "action"], out_keys=[("next", k) for k in KEYS]
)
SMALL = double_integrator(256, seed=2)


@settings(max_examples=25, deadline=None)
@given(
    shift=st.lists(st.floats(-50, 50), min_size=2, max_size=2),
    spread=st.lists(st.floats(0, 50), min_size=2, max_size=2),
    c=st.floats(-2, 2),
)
def test_loss_eq_measures_the_equivariance_error_exactly(shift, spread, c):
    """With the true dynamics, translating positions costs nothing, however far; a velocity
    offset c costs (dt c)^2 in each position delta and (dt damping c)^2 in each velocity
    delta, in units of those deltas' spread."""
    learner = BoundLearner(state_keys=KEYS)
    learner.reset(SMALL)
    lo = torch.tensor([shift[0], shift[1], c, c], dtype=torch.float64)
    hi = lo + torch.tensor([spread[0], spread[1], 0.0, 0.0], dtype=torch.float64)
    with torch.no_grad():
        learner.low.copy_(lo / learner.state_scale)
        learner.high.copy_(hi / learner.state_scale)
    terms = learner.loss(SMALL, EXACT, generator=torch.Generator().manual_seed(0))
    per_dim = torch.tensor([DT * c] * 2 + [DT * DAMPING * c] * 2) / learner.delta_scale
    expected = per_dim.pow(2).mean()
    assert terms["loss_eq"].item() == pytest.approx(expected.item(), rel=1e-3, abs=1e-8)
    assert terms["loss_dyn"].item() < 1e-10
    assert terms["validity"].item() == 0


def test_loss_terms_and_gradients(clean):
    data, model = clean
    learner = BoundLearner(state_keys=KEYS)
    learner.reset(data)
    terms = learner.loss(data[:128], model, generator=torch.Generator().manual_seed(0))
    assert set(terms.keys()) == {"loss", "loss_eq", "loss_dyn", "entropy", "validity"}
    terms["loss"].backward()
    assert learner.low.grad is not None and learner.high.grad is not None
    # The entropy is dimensionless: init_width=0.1 standard deviations in each of 4 dims.
    assert terms["entropy"].item() == pytest.approx(4 * torch.log(torch.tensor(0.1)).item(), 1e-4)
    # Zero widths at zero: the translated error is the untranslated one.
    with torch.no_grad():
        learner.low.zero_(), learner.high.zero_()
    zero = learner.loss(data[:128], model)
    assert zero["loss_eq"].item() == pytest.approx(zero["loss_dyn"].item(), rel=1e-6)


def test_crossed_bounds_come_back_as_zero_width(clean):
    learner = BoundLearner(state_keys=KEYS)
    learner.reset(clean[0])
    with torch.no_grad():
        learner.low[2], learner.high[2] = 0.3, 0.1
    bounds = learner.bounds()
    assert bounds.width["velocity"][0] == 0
    mid = 0.2 * learner.state_scale[2]
    assert bounds.low["velocity"][0].item() == pytest.approx(mid.item())
    assert (learner.loss(clean[0][:64], clean[1])["validity"] > 0).item()


def test_symmetry_report_on_learned_bounds(clean, clean_bounds):
    lines = symmetry_report(clean_bounds, clean[0]).splitlines()
    assert len(lines) == 4
    assert all("translatable over" in line for line in lines[:2])
    assert all("not translatable" in line for line in lines[2:])
    assert lines[0].startswith("position[0]:") and lines[3].startswith("velocity[1]:")


def test_errors_name_the_problem(clean):
    data, model = clean
    learner = BoundLearner(state_keys=KEYS)
    with pytest.raises(RuntimeError, match="reset"):
        learner.loss(data[:4], model)
    with pytest.raises(KeyError, match="velocity"):
        learner.fit(data.exclude(("next", "velocity")), model, steps=1)
    bad = data.clone()
    bad["position"][5, 0] = float("nan")
    with pytest.raises(ValueError, match=r"position.*non-finite.*transition 5"):
        learner.fit(bad, model, steps=1)
    wrong = TensorDictModule(
        _ExactDynamics(),
        in_keys=[*KEYS, "action"],
        out_keys=[("next", "position"), ("next", "speed")],
    )
    with pytest.raises(ValueError, match=r"lack \['next\.velocity'\]"):
        learner.fit(data, wrong, steps=1)
    with pytest.raises(ValueError, match=r"lack \['next_scale\.position'"):
        BoundLearner(state_keys=KEYS, scale_key="next_scale").fit(data, model, steps=1)
    with pytest.raises(TypeError, match="TensorDictModule"):
        learner.fit(data, nn.Linear(2, 2), steps=1)
    with pytest.raises(ValueError, match="objective"):
        BoundLearner(state_keys=KEYS, objective="entropie")
    with pytest.raises(ValueError, match="lambda_e"):
        BoundLearner(state_keys=KEYS, lambda_e=0.0)
    with pytest.raises(ValueError, match="tolerance must be one of"):
        BoundLearner(state_keys=KEYS, tolerance="each")
    with pytest.raises(ValueError, match="objective='relative' only"):
        BoundLearner(state_keys=KEYS, tolerance="per_dim")
    with pytest.raises(ValueError, match="seed="):
        learner.fit(data, model, steps=1, seed=0, generator=torch.Generator())


@pytest.mark.slow
def test_point_mass_fig_3():
    """The paper's Point Mass data, defaults throughout: position bounds cover the arena
    (+-0.3, walls included), velocity widths collapse (Fig. 3b); entropy alone explodes
    (Fig. 3a). The paper's data come from the lab (dm_control), an extra of the library."""
    pytest.importorskip("dm_control")
    from torchrl_edas.experiments.tasks import point_mass_dataset

    data = point_mass_dataset(100, seed=0)
    model = DynamicsModel(state_keys=KEYS)
    model.fit(data, seed=0, progress=False)
    bounds = BoundLearner(state_keys=KEYS).fit(data, model, seed=0, progress=False)
    low, high = bounds["position"]
    assert (low < -0.25).all() and (high > 0.25).all(), bounds
    assert (bounds.width["position"] > data_range(data, "position")).all(), bounds
    assert (bounds.width["velocity"] < 0.05 * bounds.width["position"]).all(), bounds
    exploded = BoundLearner(state_keys=KEYS, objective="entropy").fit(
        data, model, seed=0, progress=False
    )
    for key in KEYS:
        assert (exploded.width[key] > 2 * data_range(data, key)).all(), exploded
