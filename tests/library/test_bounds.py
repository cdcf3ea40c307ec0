import math

import pytest
import torch
from _synthetic import position_bounds
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from torchrl_edas import TranslationBounds, uniform_offsets


def pm_bounds(dtype=torch.float32):
    return position_bounds([-0.3, -0.2], [0.3, 0.4], dtype=dtype)


def test_from_tensordicts_equals_from_mapping():
    low = TensorDict({"position": torch.tensor([-0.3, -0.2]), "velocity": torch.zeros(2)}, [])
    high = TensorDict({"position": torch.tensor([0.3, 0.4]), "velocity": torch.zeros(2)}, [])
    assert TranslationBounds(low=low, high=high) == pm_bounds()


def test_width_keys_and_getitem():
    b = pm_bounds()
    assert b.keys == ["position", "velocity"]
    torch.testing.assert_close(b.width["position"], torch.tensor([0.6, 0.6]))
    lo, hi = b["velocity"]
    assert torch.equal(lo, hi)
    assert b.numel == 4
    with pytest.raises(KeyError, match="'goal' has no bounds"):
        b["goal"]


def test_nested_keys():
    b = TranslationBounds({("agent", "pos"): ([-1.0], [1.0])})
    assert b.keys == [("agent", "pos")]
    assert b.sample(3)["agent", "pos"].shape == (3, 1)
    assert "agent.pos" in repr(b)


def test_entropy_sums_log_widths_and_floors_zero_widths():
    b = TranslationBounds({"x": ([0.0, 0.0, 0.0], [2.0, 0.5, 0.0])})
    expected = math.log(2.0) + math.log(0.5) + math.log(1e-8)
    assert b.entropy().item() == pytest.approx(expected, rel=1e-6)
    assert b.entropy(floor=1e-3).item() == pytest.approx(
        math.log(2.0) + math.log(0.5) + math.log(1e-3), rel=1e-6
    )
    with pytest.raises(ValueError, match="floor must be > 0"):
        b.entropy(floor=0.0)


@settings(max_examples=30, deadline=None)
@given(
    lows=st.lists(st.floats(-10, 10), min_size=1, max_size=6),
    widths=st.lists(st.floats(0, 5), min_size=6, max_size=6),
    seed=st.integers(0, 2**31 - 1),
)
def test_samples_lie_within_bounds(lows, widths, seed):
    low = torch.tensor(lows, dtype=torch.float64)
    high = low + torch.tensor(widths[: len(lows)], dtype=torch.float64)
    b = TranslationBounds({"s": (low, high)})
    u = b.sample((64,), generator=torch.Generator().manual_seed(seed))["s"]
    assert u.shape == (64, len(lows))
    assert u.dtype == torch.float64
    assert bool(((u >= low) & (u <= high)).all())
    zero = high == low
    assert bool((u[:, zero] == low[zero]).all())


def test_sample_is_uniform_and_seeded():
    b = TranslationBounds({"x": ([-1.0], [3.0])})
    u1 = b.sample((20000,), generator=torch.Generator().manual_seed(3))["x"]
    u2 = b.sample((20000,), generator=torch.Generator().manual_seed(3))["x"]
    assert torch.equal(u1, u2)
    assert u1.mean().item() == pytest.approx(1.0, abs=0.05)
    # Var of U[a, b] is (b - a)^2 / 12.
    assert u1.var().item() == pytest.approx(16 / 12, rel=0.05)
    hist = torch.histc(u1, bins=4, min=-1, max=3)
    assert bool((hist > 4500).all() and (hist < 5500).all())


def test_save_load_round_trip_is_exact(tmp_path):
    b = TranslationBounds(
        {
            "position": (
                torch.tensor([-0.123456789], dtype=torch.float64),
                torch.tensor([0.3], dtype=torch.float64),
            ),
            ("n", "v"): (
                torch.zeros(2, 3),
                torch.rand(2, 3, generator=torch.Generator().manual_seed(0)),
            ),
        }
    )
    b.save(tmp_path / "b.pt")
    loaded = TranslationBounds.load(tmp_path / "b.pt")
    assert loaded == b
    assert loaded.low["position"].dtype == torch.float64
    assert loaded.low["n", "v"].shape == (2, 3)


def test_flat_layout_follows_keys_and_round_trips():
    """flat() concatenates every key's features in the order of ``keys`` (sorted), shapes
    holds each key's feature shape, and from_flat() inverts it, nested keys included."""
    b = TranslationBounds(
        {
            "velocity": ([0.0, 0.0], [0.0, 0.0]),
            ("agent", "arm"): (-torch.ones(2, 3), torch.arange(6.0).reshape(2, 3)),
            "position": ([-0.3, -0.2], [0.3, 0.4]),
        }
    )
    assert b.keys == [("agent", "arm"), "position", "velocity"]
    assert b.shapes == [torch.Size([2, 3]), torch.Size([2]), torch.Size([2])]
    low, high = b.flat()
    assert low.shape == high.shape == (b.numel,) == (10,)
    assert torch.equal(high, torch.tensor([0, 1, 2, 3, 4, 5, 0.3, 0.4, 0, 0]))
    assert torch.equal(low[:6], -torch.ones(6))
    back = TranslationBounds.from_flat(low, high, keys=b.keys, shapes=b.shapes)
    assert back == b and back.keys == b.keys
    with pytest.raises(ValueError, match="cannot split 10 features"):
        TranslationBounds.from_flat(low, high, keys=b.keys, shapes=[(2, 3), (2,)])


def test_scalar_keys_round_trip_through_the_flat_layout():
    """A key with a 0-d feature shape (``{"x": (-1.0, 1.0)}``, as in sample()'s example)."""
    b = TranslationBounds({"x": (-1.0, 1.0), "y": ([0.0], [2.0])})
    assert b.shapes == [torch.Size([]), torch.Size([1])]
    assert TranslationBounds.from_flat(*b.flat(), keys=b.keys, shapes=b.shapes) == b
    assert b.sample(()).batch_size == ()


@settings(max_examples=50, deadline=None)
@given(
    low=st.floats(-1e6, 1e6),
    width=st.one_of(st.just(0.0), st.floats(1e-6, 1e6)),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    seed=st.integers(0, 2**31 - 1),
)
def test_uniform_offsets_stay_within_the_bounds(low, width, dtype, seed):
    """Never below low nor past high, in low's dtype, even at the float's rounding limit."""
    lo = torch.tensor([low, 0.0], dtype=dtype)
    hi = lo + torch.tensor([width, 0.0], dtype=dtype)
    u = uniform_offsets(lo, hi, 2000, torch.Generator().manual_seed(seed))
    assert u.shape == (2000, 2) and u.dtype == dtype
    assert bool((u >= lo).all() and (u <= hi).all())
    assert bool((u[:, 1] == 0).all())


def test_uniform_offsets_are_seeded_and_reparameterized():
    """The draw is reproducible, and its gradient reaches the bounds (the bound learner
    trains through it): du/dlow = 1 - eps, du/dhigh = eps."""
    low = torch.tensor([-1.0, 0.5], requires_grad=True)
    high = torch.tensor([1.0, 2.0], requires_grad=True)
    u = uniform_offsets(low, high, 100, torch.Generator().manual_seed(0))
    again = uniform_offsets(low, high, 100, torch.Generator().manual_seed(0))
    assert torch.equal(u, again)
    u.sum().backward()
    torch.testing.assert_close(low.grad + high.grad, torch.full((2,), 100.0))
    eps = (u.detach() - low.detach()) / (high - low).detach()
    torch.testing.assert_close(high.grad, eps.sum(0))


def test_load_rejects_foreign_files(tmp_path):
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a TranslationBounds file"):
        TranslationBounds.load(tmp_path / "other.pt")


def test_to_dtype_and_to_dict():
    b = pm_bounds().to(torch.float64)
    assert b.dtype == torch.float64
    assert b.low["position"].dtype == torch.float64
    d = pm_bounds().to_dict()
    assert d["low"]["position"] == pytest.approx([-0.3, -0.2])
    assert d["high"]["velocity"] == [0.0, 0.0]


def test_repr_is_a_table():
    text = repr(pm_bounds())
    lines = text.splitlines()
    assert lines[1].split() == ["key", "dim", "low", "high", "width"]
    assert lines[2].split() == ["position", "0", "-0.300", "0.300", "0.600"]
    assert lines[5].split() == ["velocity", "1", "0.000", "0.000", "0.000"]


def test_bounds_are_copied_not_aliased():
    low = torch.tensor([-1.0])
    b = TranslationBounds({"x": (low, torch.tensor([1.0]))})
    low.fill_(5.0)
    assert b.low["x"].item() == -1.0


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"bounds": {"x": ([1.0, 0.0], [2.0, -0.5])}}, ValueError, r"low > high at x\[1\]"),
        ({"bounds": {"x": ([0.0, float("nan")], [1.0, 1.0])}}, ValueError, r"low of x\[1\] is nan"),
        ({"bounds": {"x": ([0.0], [float("inf")])}}, ValueError, r"high of x\[0\] is inf"),
        ({"bounds": {"x": ([0.0, 0.0], [1.0])}}, ValueError, r"low\['x'\] has shape \(2,\)"),
        ({"bounds": {"x": (torch.tensor([0]), torch.tensor([1]))}}, TypeError, "floating dtype"),
        ({"bounds": {"x": (0.0, 1.0, 2.0)}}, ValueError, r"bounds\['x'\] must be a pair"),
        ({"bounds": {}}, ValueError, "non-empty mapping"),
        ({}, ValueError, "needs `bounds` or both"),
        (
            {"low": {"x": torch.zeros(1)}, "high": {"y": torch.zeros(1)}},
            ValueError,
            r"only in low \['x'\], only in high \['y'\]",
        ),
        (
            {"low": {"x": torch.zeros(1)}, "high": {"x": torch.zeros(1, dtype=torch.float64)}},
            ValueError,
            "float32 but",
        ),
        (
            {"bounds": {"x": (0.0, 1.0)}, "low": {"x": torch.zeros(1)}},
            ValueError,
            "not both",
        ),
    ],
)
def test_validation_names_the_key_and_dimension(kwargs, error, match):
    with pytest.raises(error, match=match):
        TranslationBounds(**kwargs)


@settings(max_examples=30, deadline=None)
@given(
    shapes=st.lists(st.lists(st.integers(1, 3), min_size=1, max_size=2), min_size=1, max_size=3),
    float64=st.booleans(),
    seed=st.integers(0, 999),
)
def test_save_load_and_flat_round_trips_are_exact_for_any_keys_and_shapes(shapes, float64, seed):
    """``load(save(b))`` and ``from_flat(*b.flat())`` give ``b`` back: the same keys, shapes
    and dtype, bit for bit; ``to_dict()`` through JSON, the same numbers."""
    import json
    import tempfile
    from pathlib import Path

    dtype = torch.float64 if float64 else torch.float32
    g = torch.Generator().manual_seed(seed)
    keys = ["a", ("n", "b"), ("n", "m", "c")][: len(shapes)]
    low = {k: -torch.rand(*s, generator=g, dtype=dtype) for k, s in zip(keys, shapes)}
    high = {k: torch.rand(*s, generator=g, dtype=dtype) for k, s in zip(keys, shapes)}
    b = TranslationBounds(low=low, high=high)
    with tempfile.TemporaryDirectory() as folder:
        b.save(Path(folder) / "b.pt")
        loaded = TranslationBounds.load(Path(folder) / "b.pt")
    assert loaded == b and loaded.dtype == dtype
    assert TranslationBounds.from_flat(*b.flat(), keys=b.keys, shapes=b.shapes) == b
    # JSON holds the numbers to float32 at least; from_dict splits the joined nested keys.
    document = TranslationBounds.from_dict(json.loads(json.dumps(b.to_dict())))
    assert document.keys == b.keys and document.shapes == b.shapes
    for ours, theirs in zip(document.flat(), b.flat(), strict=True):
        torch.testing.assert_close(ours.to(dtype), theirs, rtol=1e-7, atol=0)
    assert TranslationBounds.from_dict(TranslationBounds.from_dict(b.to_dict()).to_dict()) == (
        TranslationBounds.from_dict(b.to_dict())
    )


def test_from_dict_is_the_inverse_of_to_dict_with_nested_keys():
    b = TranslationBounds(
        {"position": ([-0.3, -0.2], [0.3, 0.4]), ("agent", "arm", "angle"): ([-1.0], [2.0])}
    )
    back = TranslationBounds.from_dict(b.to_dict())
    assert back == b and back.keys == [("agent", "arm", "angle"), "position"]
    # Hand-written JSON with integers still gives float bounds.
    ints = TranslationBounds.from_dict({"low": {"x": [0, -1]}, "high": {"x": [1, 1]}})
    assert ints.dtype == torch.get_default_dtype() and ints.width["x"].tolist() == [1.0, 2.0]


def test_a_to_dict_document_given_to_the_constructor_names_from_dict():
    """Was ``TypeError: new(): invalid data type 'str'`` (the two keys of each inner mapping
    unpacked as a pair of strings)."""
    two_keys = TranslationBounds({"x": ([0.0], [1.0]), "y": ([0.0], [2.0])}).to_dict()
    with pytest.raises(TypeError, match=r"the layout of to_dict\(\): rebuild it with "):
        TranslationBounds(two_keys)
    with pytest.raises(ValueError, match=r"bounds\['x'\] must be a pair \(low, high\), got \{"):
        TranslationBounds({"x": {"low": 0.0, "high": 1.0}})
    with pytest.raises(TypeError, match=r"low\['x'\] must be a number, .* got str 'ab'"):
        TranslationBounds(low={"x": "ab"}, high={"x": "cd"})
    with pytest.raises(ValueError, match=r"from_dict needs .* got \['bounds'\]"):
        TranslationBounds.from_dict({"bounds": two_keys})


def test_to_dict_refuses_a_key_whose_name_holds_a_dot():
    with pytest.raises(ValueError, match=r"the key 'a\.b' would come back as another one"):
        TranslationBounds({"a.b": (0.0, 1.0)}).to_dict()
