"""The shared helpers of the library: the one flat layout of several state keys
(``torchrl_edas.data``), and key names, generators, checks and dtypes (``torchrl_edas.utils``)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_edas.data import flatten, split_indices, transitions, unflatten
from torchrl_edas.utils import check_positive, floating_as, key_str, make_generator


@settings(max_examples=30, deadline=None)
@given(
    shapes=st.lists(st.lists(st.integers(1, 3), max_size=3), min_size=1, max_size=4),
    batch=st.lists(st.integers(1, 3), max_size=2),
)
def test_unflatten_inverts_flatten(shapes, batch):
    """Any feature shapes (scalars included) behind any batch shape: flatten concatenates
    the features in the order given and unflatten gives back the same tensors."""
    g = torch.Generator().manual_seed(0)
    values = [torch.randn((*batch, *s), generator=g, dtype=torch.float64) for s in shapes]
    sizes = [math.prod(s) for s in shapes]
    flat = flatten(values, batch)
    assert flat.shape == (*batch, sum(sizes))
    first = flat[..., : sizes[0]]
    assert torch.equal(first, values[0].reshape(*batch, sizes[0]))
    back = unflatten(flat, shapes)
    assert len(back) == len(values)
    for v, b in zip(values, back, strict=True):
        assert b.shape == v.shape and torch.equal(b, v)


def test_flatten_keeps_the_order_and_unflatten_checks_the_sizes():
    x, y = torch.zeros(4, 2), torch.ones(4, 3, 1)
    flat = flatten([x, y], (4,))
    assert torch.equal(flat, torch.cat([torch.zeros(4, 2), torch.ones(4, 3)], -1))
    with pytest.raises(ValueError, match=r"cannot split 5 features into shapes \[\(2,\), \(2,\)\]"):
        unflatten(flat, [(2,), (2,)])


def test_split_indices_is_a_seeded_partition():
    train, val = split_indices(100, 0.25, torch.Generator().manual_seed(0))
    again = split_indices(100, 0.25, torch.Generator().manual_seed(0))
    assert len(train) == 75 and len(val) == 25
    assert torch.equal(torch.cat([train, val]).sort().values, torch.arange(100))
    assert torch.equal(train, again[0]) and torch.equal(val, again[1])
    train, val = split_indices(5, 0.0, torch.Generator().manual_seed(0))
    assert len(train) == 5 and len(val) == 0
    for n, fraction in ((1, 0.5), (10, 0.01), (2, 0.9)):
        with pytest.raises(ValueError, match="each side needs at least one"):
            split_indices(n, fraction, torch.Generator())


def _data(n: int = 6) -> TensorDict:
    return TensorDict(
        {
            "x": torch.arange(n, dtype=torch.float64).unsqueeze(-1),
            "action": torch.zeros(n, 1),
            "count": torch.zeros(n, 1, dtype=torch.long),
            "next": {"x": torch.ones(n, 1)},
        },
        [n],
    )


def test_transitions_selects_and_reads_a_replay_buffer_untransformed():
    data = _data()
    out = transitions(data, ["x", ("next", "x")])
    assert set(out.keys(True, True)) == {"x", ("next", "x")}
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    rb.extend(data)
    rb.append_transform(lambda td: td.set("x", td["x"] + 100))  # never applied to the storage
    assert torch.equal(transitions(rb, ["x"])["x"], data["x"])


def test_transitions_errors_name_the_problem():
    data = _data()
    with pytest.raises(KeyError, match=r"no entry \['next.y'\]"):
        transitions(data, [("next", "y")])
    with pytest.raises(TypeError, match=r"data\['count'\] must be floating point"):
        transitions(data, ["count"])
    bad = data.clone()
    bad["next", "x"][3, 0] = float("inf")
    with pytest.raises(ValueError, match=r"'next.x'\] holds 1 non-finite .* transition 3"):
        transitions(bad, ["x", ("next", "x")])
    with pytest.raises(ValueError, match="one batch dimension"):
        transitions(data.reshape(2, 3), ["x"])
    with pytest.raises(TypeError, match="TensorDict or a TorchRL ReplayBuffer"):
        transitions({"x": torch.zeros(3, 1)}, ["x"])
    with pytest.raises(ValueError, match="empty"):
        transitions(TensorDictReplayBuffer(storage=LazyTensorStorage(3)), ["x"])


def test_key_str():
    assert key_str("goal") == "goal"
    assert key_str(("next", "position")) == "next.position"
    assert key_str(("next", ("agent", "position"))) == "next.agent.position"
    assert key_str(("goal",)) == "goal"


def test_make_generator():
    a = make_generator(seed=3)
    assert torch.equal(torch.rand(3, generator=a), torch.rand(3, generator=make_generator(seed=3)))
    assert make_generator(a) is a
    fresh = make_generator(), make_generator()
    assert not torch.equal(torch.rand(3, generator=fresh[0]), torch.rand(3, generator=fresh[1]))
    with pytest.raises(ValueError, match="not both"):
        make_generator(a, seed=0)
    with pytest.raises(TypeError, match=r"torch\.Generator"):
        make_generator(0)


def test_check_positive_names_the_first_bad_value():
    check_positive(steps=1, lr=1e-9)
    with pytest.raises(ValueError, match="lr must be > 0, got -1"):
        check_positive(steps=1, lr=-1, batch_size=0)
    with pytest.raises(ValueError, match="steps must be > 0, got nan"):
        check_positive(steps=float("nan"))


def test_floating_as_casts_floats_only_and_leaves_the_input():
    data = _data()
    out = floating_as(data, torch.float32)
    assert out["x"].dtype == out["next", "x"].dtype == torch.float32
    assert out["count"].dtype == torch.long
    assert data["x"].dtype == torch.float64
    torch.testing.assert_close(out["x"], data["x"].float())
