"""DynamicsModel (step 1): accuracy on a known system, dtypes, seeding, data sources, errors."""

import pytest
import torch
from _synthetic import double_integrator
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.record.loggers import CSVLogger

from torchrl_edas import DynamicsModel

KEYS = ["position", "velocity"]
FAST = {"steps": 400, "batch_size": 128, "progress": False}


def small_model(**kwargs) -> DynamicsModel:
    return DynamicsModel(state_keys=KEYS, num_cells=(32, 32), **kwargs)


@pytest.fixture(scope="module")
def data() -> TensorDict:
    return double_integrator(1000, seed=0)


def test_learns_the_double_integrator(data):
    model = small_model()
    metrics = model.fit(data, steps=1500, seed=0, progress=False)
    # Errors are in units of the spread of s' - s: 1.0 is predicting the mean change.
    assert metrics["val_mse"] < 1e-3
    test = double_integrator(500, seed=1)
    pred = model(test.exclude("next"))
    for key in KEYS:
        change = test["next", key] - test[key]
        err = pred["next", key] - test["next", key]
        assert err.pow(2).mean() < 1e-2 * change.pow(2).mean()


def test_is_a_tensordict_module_with_env_step_keys():
    model = small_model()
    assert isinstance(model, TensorDictModule)
    assert model.in_keys == ["position", "velocity", "action"]
    assert model.out_keys == [("next", "position"), ("next", "velocity")]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_output_keeps_the_input_dtype(data, dtype):
    model = small_model()
    model.fit(data.to(dtype), seed=0, **FAST)
    out = model(data[:5].exclude("next").to(dtype))
    assert out["next", "position"].dtype == dtype
    assert next(model.parameters()).dtype == torch.float32


def test_predicts_the_delta(data):
    """A residual model moves its prediction with a translated position (up to the network's
    small dependence on position), unlike a model of s' itself."""
    model = small_model()
    model.fit(data, seed=0, **FAST)
    batch = data[:200].exclude("next")
    moved = batch.clone()
    moved["position"] = moved["position"] + 0.5
    shift = model(moved)["next", "position"] - model(batch)["next", "position"]
    assert (shift - 0.5).abs().max() < 0.05


def test_noise_head_finds_the_noisy_half_and_leaves_the_mean_alone():
    noisy = double_integrator(1000, seed=0, noise=1.0)
    plain = small_model()
    with_noise = small_model(scale_key="next_scale")
    assert with_noise.out_keys[2:] == [("next_scale", "position"), ("next_scale", "velocity")]
    plain.fit(noisy, seed=0, **FAST)
    with_noise.fit(noisy, seed=0, **FAST)
    out = with_noise(noisy.exclude("next"))
    assert torch.equal(out["next", "position"], plain(noisy.exclude("next"))["next", "position"])
    right = noisy["position"][:, 0] > 0
    for key in KEYS:
        # The noise has the size of a typical one-step change where x > 0, none elsewhere.
        std, step = out["next_scale", key], (noisy["next", key] - noisy[key]).std(0)
        assert (std[right].median(0).values > 0.5 * step).all()
        assert (std[~right].median(0).values < 0.25 * step).all()


def test_seeded_fits_are_bit_for_bit_equal(data):
    fits = []
    for _ in range(2):
        model = small_model()
        metrics = model.fit(data, seed=7, **FAST)
        fits.append((metrics, model.state_dict()))
    (m1, s1), (m2, s2) = fits
    assert m1 == m2
    assert s1.keys() == s2.keys()
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    other = small_model()
    assert other.fit(data, seed=8, **FAST)["val_mse"] != m1["val_mse"]


def test_scales_with_the_units_of_the_state(data):
    """Normalization from the data: the same physics in other units gives the same fit."""
    base, scaled = small_model(), small_model()
    m_base = base.fit(data, seed=0, **FAST)
    m_scaled = scaled.fit(double_integrator(1000, seed=0, scale=100.0), seed=0, **FAST)
    assert m_scaled["val_mse"] == pytest.approx(m_base["val_mse"], rel=0.05)


def test_fits_from_a_replay_buffer_like_from_a_tensordict(data, tmp_path):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)))
    rb.extend(data)
    from_rb, from_td = small_model(), small_model()
    logger = CSVLogger(exp_name="dyn", log_dir=str(tmp_path))
    m_rb = from_rb.fit(rb, seed=0, logger=logger, log_interval=100, **FAST)
    m_td = from_td.fit(data, seed=0, **FAST)
    assert m_rb == m_td
    scalars = logger.experiment.scalars
    assert [step for step, _ in scalars["dynamics/val_mse"]] == [100, 200, 300, 400]
    assert scalars["dynamics/val_mse"][-1][1] == m_rb["val_mse"]
    assert len(scalars["dynamics/train_mse"]) == 4


def test_errors_name_the_problem(data):
    model = small_model()
    with pytest.raises(RuntimeError, match="not fitted"):
        model(data[:3].exclude("next"))
    with pytest.raises(KeyError, match="velocity"):
        model.fit(data.exclude("velocity"), **FAST)
    bad = data.clone()
    bad["next", "position"][17, 1] = float("nan")
    with pytest.raises(ValueError, match=r"next\.position.*transition 17"):
        model.fit(bad, **FAST)
    with pytest.raises(ValueError, match="steps"):
        model.fit(data, steps=0)
    with pytest.raises(ValueError, match="val_fraction"):
        model.fit(data, val_fraction=1.0)
    with pytest.raises(ValueError, match="state_keys"):
        DynamicsModel(state_keys="position")
    with pytest.raises(ValueError, match="action_key"):
        DynamicsModel(state_keys=KEYS, action_key="velocity")
    with pytest.raises(ValueError, match="scale_key"):
        DynamicsModel(state_keys=KEYS, scale_key="next")
