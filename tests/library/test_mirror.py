"""Mirrors as data (signed permutations about a centre) and their transform."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_edas import Mirror


@st.composite
def mirrors(draw, n=None, m=None, centre=True):
    n = draw(st.integers(1, 5)) if n is None else n
    m = draw(st.integers(0, 3)) if m is None else m
    perm = draw(st.permutations(range(n)))
    aperm = draw(st.permutations(range(m)))
    sign = st.sampled_from([1.0, -1.0])
    c = st.floats(-2, 2, allow_nan=False) if centre else st.just(0.0)
    return Mirror(
        state_perm=tuple(perm),
        state_sign=tuple(draw(sign) for _ in range(n)),
        centre=tuple(draw(c) for _ in range(n)),
        action_perm=tuple(aperm),
        action_sign=tuple(draw(sign) for _ in range(m)),
    )


def test_reflection_about_a_centre():
    m = Mirror.reflection(2, 2, state_dims=[0], centre=[0.5, 0.0], action_dims=[0])
    x = torch.tensor([[0.2, 0.3], [0.9, -1.0]])
    assert torch.allclose(m.apply_state(x), torch.tensor([[0.8, 0.3], [0.1, -1.0]]))
    assert torch.equal(m.apply_action(torch.tensor([1.0, 2.0])), torch.tensor([-1.0, 2.0]))


def test_swap_is_a_diagonal_mirror():
    swap = Mirror((1, 0), (1.0, 1.0), (0.0, 0.0), (1, 0), (1.0, 1.0))
    assert torch.equal(swap.apply_state(torch.tensor([1.0, 2.0])), torch.tensor([2.0, 1.0]))
    assert swap.is_involution()


def test_quarter_turn_is_no_involution():
    turn = Mirror((1, 0), (-1.0, 1.0), (0.0, 0.0), (1, 0), (-1.0, 1.0))
    assert not turn.is_involution()
    assert turn.then(turn).then(turn).then(turn).is_identity()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(state_perm=(0, 0)), "state_perm must be a permutation of 0..1"),
        (dict(state_sign=(1.0, 0.5)), r"state_sign\[1\] is 0.5"),
        (dict(state_sign=(1.0,)), "state_sign has 1 entries, its permutation 2"),
        (dict(centre=(0.0,)), "centre has 1 entries, state_perm 2"),
        (dict(centre=(0.0, float("nan"))), r"centre\[1\] is nan"),
        (dict(action_perm=(1, 2)), "action_perm must be a permutation of 0..1"),
        (dict(action_sign=(1.0, -1.0, 1.0)), "action_sign has 3 entries"),
        (dict(state_perm=(0.5, 1)), "state_perm must hold integers"),
    ],
)
def test_bad_fields_one_line_errors(kwargs, match):
    fields = dict(
        state_perm=(0, 1), state_sign=(1.0, -1.0), centre=(0.0, 0.0),
        action_perm=(0, 1), action_sign=(1.0, -1.0),
    )  # fmt: skip
    fields.update(kwargs)
    with pytest.raises((ValueError, TypeError), match=match):
        Mirror(**fields)


def test_apply_checks_the_last_dimension():
    m = Mirror.identity(3, 1)
    with pytest.raises(ValueError, match=r"the state has shape \(4, 2\), expected \[..., 3\]"):
        m.apply_state(torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"the action has shape \(4, 2\), expected \[..., 1\]"):
        m.apply_action(torch.zeros(4, 2))


def test_from_dict_rejects_missing_fields():
    d = Mirror.identity(2, 1).to_dict()
    del d["centre"]
    with pytest.raises(ValueError, match=r"missing fields \['centre'\]"):
        Mirror.from_dict(d)


def test_then_refuses_a_translation():
    a = Mirror.reflection(1, 0, [0], 0.0)
    b = Mirror.reflection(1, 0, [0], 1.0)
    with pytest.raises(ValueError, match="translates coordinate 0 by 2"):
        a.then(b)


@settings(max_examples=60, deadline=None)
@given(mirrors())
def test_roundtrip_inverse_and_involution(m):
    assert Mirror.from_dict(m.to_dict()) == m
    x = torch.randn(6, m.state_dim, dtype=torch.float64)
    a = torch.randn(6, m.action_dim, dtype=torch.float64)
    inv = m.inverse()
    assert torch.allclose(inv.apply_state(m.apply_state(x)), x)
    assert torch.allclose(inv.apply_action(m.apply_action(a)), a)
    twice = m.apply_state(m.apply_state(x))
    if m.is_involution():
        assert torch.allclose(twice, x)
    # Distances are kept: a goal-distance reward does not move.
    y = torch.randn(6, m.state_dim, dtype=torch.float64)
    d0 = (x - y).norm(dim=-1)
    assert torch.allclose((m.apply_state(x) - m.apply_state(y)).norm(dim=-1), d0)
    assert torch.allclose(m.apply_state_delta(y - x), m.apply_state(y) - m.apply_state(x))


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_then_is_composition(data):
    a = data.draw(mirrors(centre=False))
    b = data.draw(mirrors(n=a.state_dim, m=a.action_dim, centre=False))
    x = torch.randn(5, a.state_dim, dtype=torch.float64)
    act = torch.randn(5, a.action_dim, dtype=torch.float64)
    ab = a.then(b)
    assert torch.allclose(ab.apply_state(x), b.apply_state(a.apply_state(x)))
    assert torch.allclose(ab.apply_action(act), b.apply_action(a.apply_action(act)))
