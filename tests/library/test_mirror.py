"""Mirrors as data (signed permutations about a centre) and their transform."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.transforms import Compose

from torchrl_edas import (
    DynamicsModel,
    EquivariantAugment,
    Mirror,
    MirrorAugment,
    TranslationBounds,
    ValidityCheck,
)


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


# --- MirrorAugment -------------------------------------------------------------------------

FLIP_X = Mirror.reflection(4, 2, state_dims=[0, 2], centre=0.0, action_dims=[0])
SWAP = Mirror((1, 0, 3, 2), (1.0,) * 4, (0.0,) * 4, (1, 0), (1.0, 1.0))
KEYS = ["position", "velocity"]
GOALS = {"goal": "position"}


def transitions(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    pos, vel = torch.rand(n, 2, generator=g), torch.randn(n, 2, generator=g)
    act = torch.rand(n, 2, generator=g) * 2 - 1
    return TensorDict(
        {
            "position": pos, "velocity": vel, "action": act, "goal": torch.rand(n, 2, generator=g),
            "next": {"position": pos + 0.02 * vel, "velocity": vel + 0.1 * act},
        },
        [n],
    )  # fmt: skip


def sampled(transform, data, batch=32):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=batch)
    rb.extend(data)
    rb.append_transform(transform)
    return rb


@st.composite
def point_mass_mirrors(draw):
    """Signed permutations that keep the position's coordinates (where the goal lives)
    among themselves, and the velocity's."""
    pos, vel = draw(st.permutations([0, 1])), draw(st.permutations([2, 3]))
    m = draw(mirrors(n=4, m=2))
    return Mirror(tuple(pos) + tuple(vel), m.state_sign, m.centre, m.action_perm, m.action_sign)


@settings(max_examples=25, deadline=None)
@given(point_mass_mirrors(), st.floats(0.0, 1.0), st.integers(0, 1000))
def test_links_kept_and_storage_untouched(m, p, seed):
    data = transitions()
    raw = data.clone()
    t = MirrorAugment(m, state_keys=KEYS, goal_keys=GOALS, p=p,
                      generator=torch.Generator().manual_seed(seed))  # fmt: skip
    rb = sampled(t, data)
    batch = rb.sample()
    assert (rb.storage[:].select(*raw.keys(True, True)) == raw).all()
    idx = batch["edas", "mirror"]
    assert idx.shape == (32,) and set(idx.tolist()) <= {0, 1}
    # Recover each row's source by inverting its element: links map as the element says.
    el = t.elements
    for row in range(32):
        e = el[int(idx[row])]
        s = torch.cat([batch["position"][row], batch["velocity"][row]])
        s2 = torch.cat([batch["next", "position"][row], batch["next", "velocity"][row]])
        back = e.inverse().apply_state(s)
        back_next = e.inverse().apply_state(s2)
        match = ((raw["position"] - back[:2]).abs().sum(-1) < 1e-5) & (
            (raw["velocity"] - back[2:]).abs().sum(-1) < 1e-5
        )
        src = int(match.nonzero()[0])
        raw_next = torch.cat([raw["next", "position"][src], raw["next", "velocity"][src]])
        assert torch.allclose(back_next, raw_next, atol=1e-5)
        back_action = e.inverse().apply_action(batch["action"][row])
        assert torch.allclose(back_action, raw["action"][src], atol=1e-6)
        goal_delta = batch["goal"][row] - batch["position"][row]
        raw_delta = torch.cat([raw["goal"][src] - raw["position"][src], torch.zeros(2)])
        assert torch.allclose(goal_delta, e.apply_state_delta(raw_delta)[:2], atol=1e-5)


def test_replay_and_involution():
    data = transitions()
    t = MirrorAugment([FLIP_X, SWAP], state_keys=KEYS, goal_keys=GOALS,
                      generator=torch.Generator().manual_seed(0))  # fmt: skip
    out = t(data.clone())
    assert set(out["edas", "mirror"].tolist()) == {1, 2}
    again = t(data.clone(), elements=out["edas", "mirror"])
    assert (again.exclude("edas") == out.exclude("edas")).all()
    # Both elements are involutions: mirroring the mirrored batch by the same indices
    # gives the data back.
    replay = MirrorAugment([FLIP_X, SWAP], state_keys=KEYS, goal_keys=GOALS, mirror_key=None)
    back = replay(out.exclude("edas"), elements=out["edas", "mirror"])
    for key in (
        "position",
        "velocity",
        "action",
        "goal",
        ("next", "position"),
        ("next", "velocity"),
    ):
        assert torch.allclose(back[key], data[key]), key


def test_traj_key_shares_one_element():
    data = transitions()
    data["traj"] = torch.arange(64) // 8
    t = MirrorAugment(FLIP_X, state_keys=KEYS, goal_keys=GOALS, p=0.5, traj_key="traj",
                      generator=torch.Generator().manual_seed(1))  # fmt: skip
    idx = t(data.clone())["edas", "mirror"].reshape(8, 8)
    assert (idx == idx[:, :1]).all() and 0 < idx[:, 0].sum() < 8


def test_composes_with_translation_mirror_first():
    data = transitions()
    bounds = TranslationBounds({"position": ([-0.3, -0.3], [0.3, 0.3]),
                                "velocity": ([0.0, 0.0], [0.0, 0.0])})  # fmt: skip
    g = torch.Generator().manual_seed(0)
    t = Compose(
        MirrorAugment(FLIP_X, state_keys=KEYS, goal_keys=GOALS, generator=g),
        EquivariantAugment(bounds, goal_keys=GOALS, generator=g),
    )
    out = t(data.clone())
    u = out["edas", "offset", "position"]
    mirrored_x = -data["position"][:, 0]
    assert torch.allclose(out["position"][:, 0], mirrored_x + u[:, 0])
    flipped = (data["goal"] - data["position"]) * torch.tensor([-1.0, 1.0])
    assert torch.allclose(out["goal"] - out["position"], flipped)


def test_validity_rejected_rows_left_unmirrored():
    class OnlyRight(ValidityCheck):
        """Accepts transitions whose (mirrored) x is positive."""

        def accepts(self, data):
            return data["position"][:, 0] > 0

    check = OnlyRight([DynamicsModel(state_keys=KEYS)], state_keys=KEYS)
    data = transitions()
    data["position"][:32, 0] -= 2.0  # negative x: mirrored, positive
    t = MirrorAugment(FLIP_X, state_keys=KEYS, goal_keys=GOALS, validity=check)
    out = t(data.clone())
    assert out["edas", "mirror"].tolist() == [1] * 32 + [0] * 32
    assert torch.equal(out["position"][32:], data["position"][32:])


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(goal_keys=None), ValueError, r"goal-like entries \['goal'\] and goal_keys is not"),
        (dict(state_keys=["position"]), ValueError, "hold 2 features, the mirrors act on 4"),
        (dict(action_key="goal"), None, None),
    ],
)
def test_bad_batches(kwargs, error, match):
    args = dict(state_keys=KEYS, goal_keys=GOALS) | kwargs
    t = MirrorAugment(FLIP_X, **args)
    if error is None:
        t(transitions())
        return
    with pytest.raises(error, match=match):
        t(transitions())


def test_goal_that_cannot_follow():
    cross = Mirror((2, 1, 0, 3), (1.0,) * 4, (0.0,) * 4, (0, 1), (1.0, 1.0))
    t = MirrorAugment(cross, state_keys=KEYS, goal_keys=GOALS)
    with pytest.raises(ValueError, match="fills state coordinate 0, where goal 'goal' lives"):
        t(transitions())


def test_bad_elements_and_mirrored_twice():
    t = MirrorAugment(FLIP_X, state_keys=KEYS, goal_keys=GOALS)
    with pytest.raises(ValueError, match=r"elements holds 2, outside 0\.\.1"):
        t(transitions(), elements=torch.full((64,), 2))
    out = t(transitions())
    with pytest.raises(ValueError, match="already records mirrors"):
        t(out)
    with pytest.raises(ValueError, match=r"different \(state, action\) sizes"):
        MirrorAugment([FLIP_X, Mirror.identity(2, 2)], state_keys=KEYS)


def test_state_dict_roundtrip():
    t = MirrorAugment([FLIP_X, SWAP], state_keys=KEYS, goal_keys=GOALS)
    u = MirrorAugment(FLIP_X, state_keys=KEYS, goal_keys=GOALS)
    u.load_state_dict(t.state_dict())
    assert u.mirrors == [FLIP_X, SWAP]
    other = MirrorAugment(FLIP_X, state_keys=["position", "velocity"], action_key="a")
    with pytest.raises(ValueError, match="action 'action', this transform"):
        other.load_state_dict(t.state_dict())
