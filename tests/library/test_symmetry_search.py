"""Mirror discovery: the known mirrors of a synthetic mass are found with their action maps,
mirrors its physics breaks are rejected (each rejection path on its own), bad inputs named."""

import json

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_edas import DynamicsModel, ValidityCheck
from torchrl_edas.symmetry_candidates import _nearest_signed_permutation
from torchrl_edas.symmetry_search import MirrorReport, coupled_groups, discover_mirrors

DT, DAMPING = 0.1, 0.5
KEYS = ["position", "velocity"]
X_MIRROR = ((0, 1, 2, 3), (-1.0, 1.0, -1.0, 1.0), (0, 1), (-1.0, 1.0))
Y_MIRROR = ((0, 1, 2, 3), (1.0, -1.0, 1.0, -1.0), (0, 1), (1.0, -1.0))


def physics(gravity=0.0, gain_negative=None, wobble=None):
    """A damped 2-D mass, ``p' = p + dt v'``, ``v' = v + dt (force(a) - c v - g y)``: the
    x motor pushing ``-x`` with ``gain_negative``; ``wobble(p) [N, 2]`` is added to the
    velocity step (a second model's disagreement)."""

    def step(p, v, a):
        gain = torch.ones_like(a)
        if gain_negative is not None:
            gain[a[:, 0] < 0, 0] = gain_negative
        force = gain * a - DAMPING * v
        force[:, 1] -= gravity
        if wobble is not None:
            force = force + wobble(p)
        v2 = v + DT * force
        return p + DT * v2, v2

    return step


def mass_data(n=3000, seed=0, x_range=(-1.0, 1.0), noise=1e-3, **kwargs):
    """Transitions of :func:`physics` from states and actions uniform in a box (positions in
    ``x_range`` along x, [-1, 1] along y), with a little noise on the next state."""
    g = torch.Generator().manual_seed(seed)
    p, v, a = (torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1 for _ in range(3))
    low, high = x_range
    p[:, 0] = low + (p[:, 0] + 1) / 2 * (high - low)
    p2, v2 = physics(**kwargs)(p, v, a)
    kick = noise * DT * torch.randn(n, 4, generator=g, dtype=torch.float64)
    return TensorDict(
        {
            "position": p,
            "velocity": v,
            "action": a,
            "next": {"position": p2 + kick[:, :2], "velocity": v2 + kick[:, 2:]},
        },
        [n],
    )


def exact(**kwargs):
    """The physics itself as a dynamics model (a TensorDictModule)."""
    return TensorDictModule(
        physics(**kwargs), in_keys=[*KEYS, "action"], out_keys=[("next", k) for k in KEYS]
    )


def maps(report):
    return {
        (c.mirror.state_perm, c.mirror.state_sign, c.mirror.action_perm, c.mirror.action_sign)
        for c in report.accepted
    }


def test_the_squares_mirrors_are_found_with_their_action_maps():
    report = discover_mirrors([exact(), exact()], mass_data(), state_keys=KEYS, seed=0)
    # Each position with its velocity, found from the models' Jacobian.
    assert report.groups == [["position[0]", "velocity[0]"], ["position[1]", "velocity[1]"]]
    assert len(report.candidates) == 7
    # The square's 7 symmetries: mirrors in x and y, the half turn, two diagonal
    # reflections and two quarter turns, the action mapped as the position.
    assert all(c.accepted for c in report.candidates), str(report)
    assert X_MIRROR in maps(report) and Y_MIRROR in maps(report)
    assert ((1, 0, 3, 2), (1.0, 1.0, 1.0, 1.0), (1, 0), (1.0, 1.0)) in maps(report)
    for c in report.candidates:
        assert c.action_fit < 1e-3 and c.search_error < 1e-6
        # Where the mirror sends the origin: velocities mirror about 0 (the position's
        # integration pins their centre), positions about the middle of the data's range
        # (the physics does not pin it); a centre on a swap's fixed line plays no part.
        offset = c.mirror.apply_state(torch.zeros(4, dtype=torch.float64))
        assert offset[2:].abs().max() < 1e-9 and offset[:2].abs().max() < 0.1


def test_a_fitted_ensemble_finds_the_mirror_and_its_action_map():
    train, held = mass_data(4000, seed=1), mass_data(3000, seed=2)
    models = []
    for seed in range(2):
        models.append(DynamicsModel(state_keys=KEYS, num_cells=(32,)))
        models[-1].fit(train, steps=300, seed=seed, progress=False)
    report = discover_mirrors(models, held, groups=[[0, 2], [1, 3]], seed=0)
    x = next(c for c in report.candidates if c.name == "negate position[0], velocity[0]")
    assert x.accepted, str(report)
    assert x.mirror.action_sign == (-1.0, 1.0) and x.mirror.action_perm == (0, 1)


def test_gravity_breaks_the_mirrors_that_move_y():
    report = discover_mirrors(
        [exact(gravity=2.0)] * 2, mass_data(gravity=2.0), state_keys=KEYS, seed=0
    )
    assert maps(report) == {X_MIRROR}, str(report)
    y = next(c for c in report.candidates if c.name == "negate position[1], velocity[1]")
    assert y.reason.startswith("refuted") and y.worse > 0.9


def test_unequal_gains_break_the_mirrors_that_move_x():
    report = discover_mirrors(
        [exact(gain_negative=0.4)] * 2, mass_data(gain_negative=0.4), state_keys=KEYS, seed=0
    )
    assert maps(report) == {Y_MIRROR}, str(report)
    assert all(c.reason.startswith("refuted") for c in report.candidates if not c.accepted)


def test_a_mirror_into_states_the_models_disagree_on_is_unsupported():
    # Data only at x in [0, 1]; two models agree there and disagree outside (their mean is
    # still right): swapping x with y, which spans [-1, 1], leaves the data.
    def wobble(sign):
        return lambda p: (
            sign * 5.0 * torch.stack([(-p[:, 0]).relu() + (p[:, 0] - 1).relu()] * 2, -1)
        )

    models = [exact(wobble=wobble(1.0)), exact(wobble=wobble(-1.0))]
    report = discover_mirrors(
        models, mass_data(x_range=(0.0, 1.0)), state_keys=KEYS, groups=[[0, 2], [1, 3]], seed=0
    )
    x = next(c for c in report.candidates if c.name == "negate position[0], velocity[0]")
    assert x.accepted and abs(x.mirror.centre[0] - 0.5) < 0.03, str(report)
    swaps = [c for c in report.candidates if c.name.startswith("swap")]
    assert swaps and all(c.reason.startswith("unsupported") for c in swaps), str(report)
    assert all(c.unknown > 0.2 and c.upper <= 0.55 for c in swaps)


def test_a_mirror_that_moves_nothing_is_not_accepted():
    # A third coordinate, always 0 and kept: negating it about 0 moves no state.
    data = mass_data()
    data["z"] = torch.zeros(len(data), 1, dtype=torch.float64)
    data["next", "z"] = data["z"].clone()
    step = physics()
    model = TensorDictModule(
        lambda p, v, z, a: (*step(p, v, a), z),
        in_keys=[*KEYS, "z", "action"],
        out_keys=[("next", "position"), ("next", "velocity"), ("next", "z")],
    )
    report = discover_mirrors(
        [model, model], data, state_keys=[*KEYS, "z"], groups=[[0, 2], [1, 3], [4]], seed=0
    )
    z = next(c for c in report.candidates if c.name == "negate z[0]")
    assert not z.accepted and z.reason.startswith("moves no held-out state") and z.moved == 0


def test_the_report_prints_a_table_and_round_trips():
    report = discover_mirrors([exact(gravity=2.0)] * 2, mass_data(gravity=2.0), state_keys=KEYS)
    text = str(report)
    assert "negate position[0], velocity[0]" in text and "action[0] -> -action[0]" in text
    assert "rejected: refuted" in text and "1 of 7 accepted" in text
    again = MirrorReport.from_dict(json.loads(json.dumps(report.to_dict())))
    assert again == report
    with pytest.raises(ValueError, match=r"needs the entries \['candidates'"):
        MirrorReport.from_dict({k: v for k, v in report.to_dict().items() if k != "candidates"})


@settings(max_examples=30, deadline=None)
@given(st.permutations(range(6)), st.lists(st.floats(0.2, 1.0), min_size=6, max_size=6))
def test_coupled_groups_are_the_blocks_of_a_block_coupling(order, weights):
    # Three coupled pairs, the coordinates shuffled: each pair comes back as one group.
    jac = torch.zeros(6, 6, dtype=torch.float64)
    for k in range(3):
        i, j = order[2 * k], order[2 * k + 1]
        jac[i, j], jac[j, i] = weights[2 * k], weights[2 * k + 1]
    expected = sorted(sorted([order[2 * k], order[2 * k + 1]]) for k in range(3))
    assert coupled_groups(jac + 1e-3, 0.1) == expected


def test_the_nearest_signed_permutation():
    g = torch.Generator().manual_seed(0)
    for m in (3, 8):  # every permutation tried, then greedy
        perm = torch.randperm(m, generator=g).tolist()
        sign = [1.0 if s else -1.0 for s in torch.rand(m, generator=g).gt(0.5).tolist()]
        p = torch.zeros(m, m, dtype=torch.float64)
        p[range(m), perm] = torch.tensor(sign, dtype=torch.float64)
        noisy = p + 0.05 * torch.randn(m, m, generator=g, dtype=torch.float64)
        found, signs, dist = _nearest_signed_permutation(noisy)
        assert (found, signs) == (perm, sign) and dist < 0.3


def test_a_validity_check_gives_its_models_and_keys():
    check = ValidityCheck([exact(gravity=2.0), exact(gravity=2.0)], state_keys=KEYS)
    report = discover_mirrors(check, mass_data(gravity=2.0), seed=0)
    assert maps(report) == {X_MIRROR}
    assert not len(check.delta_scale)  # the check given is not calibrated by the search


def test_one_model_warns():
    with pytest.warns(UserWarning, match="got 1 dynamics model"):
        discover_mirrors(exact(), mass_data(n=600), state_keys=KEYS)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"models": ["not a model"]}, TypeError, "models must be TensorDictModules"),
        ({"state_keys": None}, ValueError, "state_keys is needed: model 0"),
        ({"confidence": 1.0}, ValueError, r"confidence must be in \(0, 1\), got 1.0"),
        ({"tolerance": 0.5}, ValueError, r"tolerance must be in \(0, 0.5\), got 0.5"),
        ({"coupling": 0.0}, ValueError, r"coupling must be in \(0, 1\), got 0.0"),
        ({"search_samples": 0}, ValueError, "search_samples must be an integer >= 1, got 0"),
        ({"centre_steps": -1}, ValueError, "centre_steps must be an integer >= 0, got -1"),
        ({"groups": [[0, 1], [1, 2, 3]]}, ValueError, "groups must split the 4 flat state"),
        ({"groups": [[0, 2], [1]]}, ValueError, "groups must split the 4 flat state"),
        ({"groups": [["a"]]}, TypeError, "groups must be lists of flat state indices"),
    ],
)
def test_bad_inputs_are_named(kwargs, error, match):
    args = {"models": [exact(), exact()], "state_keys": KEYS, **kwargs}
    with pytest.raises(error, match=match):
        discover_mirrors(args.pop("models"), mass_data(n=200), **args)


def test_bad_data_is_named():
    models = [exact(), exact()]
    with pytest.raises(ValueError, match="got 10 held-out transitions; after 5 for the search"):
        discover_mirrors(models, mass_data(n=10), state_keys=KEYS)
    data = mass_data(n=200)
    with pytest.raises(KeyError, match=r"data has no entry \['next.velocity'\]"):
        discover_mirrors(models, data.exclude(("next", "velocity")), state_keys=KEYS)
    data["action"] = data["action"][:, :, None]
    with pytest.raises(ValueError, match=r"data\['action'\] must have shape \[N, a\]"):
        discover_mirrors(models, data, state_keys=KEYS)
    with pytest.raises(ValueError, match=r"jacobian must be square \[D, D\], got \(2, 3\)"):
        coupled_groups(torch.ones(2, 3))
    with pytest.raises(ValueError, match=r"action_jacobian must be \[2, a\], got \(3, 1\)"):
        coupled_groups(torch.ones(2, 2), action_jacobian=torch.ones(3, 1))
