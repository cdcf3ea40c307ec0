"""Per-sample validity (ValidityCheck, EquivariantAugment(validity=)) and certified bounds."""

import json
import math

import pytest
import torch
from _synthetic import double_integrator, wall_models, wall_step, walled
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_edas import (
    EquivariantAugment,
    TranslationBounds,
    ValidityCheck,
    certify_bounds,
    equivariance_errors,
)


def test_untranslated_held_out_data_is_accepted_at_the_calibrated_rate(wall_check):
    data = walled(2000, 2)
    accepted = wall_check(data, torch.zeros(2000, 2, dtype=torch.float64))
    # Two thresholds at the 0.99 quantile of other held-out data: about 98% pass.
    assert accepted.double().mean() > 0.95


def test_the_check_agrees_with_the_physics_next_to_the_wall(wall_check):
    data = walled(4000, 3)
    # Every transition moved to x = 0.95: a step right of 0.085 or more meets the wall 0.035
    # early, where the steps of the data spread by about 0.06.
    offsets = torch.zeros(4000, 2, dtype=torch.float64)
    offsets[:, 0] = 0.95 - data["position"][:, 0]
    moved = data["position"] + offsets
    truth = torch.isclose(wall_step(moved, data["action"]), data["next", "position"] + offsets).all(
        -1
    )
    accepted = wall_check(data, offsets)
    hit, away = data["action"][:, 0] > 0.85, data["action"][:, 0] < 0
    assert not truth[hit].any() and truth[away].all()
    assert accepted[hit].double().mean() < 0.15
    assert accepted[away].double().mean() > 0.9


def test_translations_along_the_free_axis_are_accepted(wall_check):
    data = walled(2000, 4)
    offsets = torch.zeros(2000, 2, dtype=torch.float64)
    offsets[:, 1] = 0.3 * torch.sign(-data["position"][:, 1])  # toward the middle: in range
    assert wall_check(data, offsets).double().mean() > 0.9


def test_augment_with_validity_falls_back_to_the_untranslated_transition(wall_check):
    data = walled(3000, 5)
    bounds = TranslationBounds({"position": ([-0.8, -0.8], [0.8, 0.8])})
    kept = {}
    for redraws in (0, 3):
        augment = EquivariantAugment(
            bounds,
            goal_keys={},
            validity=wall_check,
            redraws=redraws,
            generator=torch.Generator().manual_seed(0),
        )
        batch = augment(data.clone())
        offset = batch["edas", "offset", "position"]
        valid = batch["edas", "valid"].squeeze(-1)
        assert batch["edas", "valid"].shape == (3000, 1)
        assert torch.equal(valid, (offset != 0).any(-1))
        # Rejected elements are the raw data, accepted ones keep the step.
        assert torch.equal(batch["position"][~valid], data["position"][~valid])
        step = batch["next", "position"] - batch["position"]
        torch.testing.assert_close(step, data["next", "position"] - data["position"])
        kept[redraws] = valid.double().mean().item()
    assert kept[3] > kept[0] + 0.05


def test_validity_in_a_replay_buffer_and_its_state_dict(wall_check, tmp_path):
    data = walled(1000, 6)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=64)
    rb.extend(data)
    bounds = TranslationBounds({"position": ([-0.5, -0.5], [0.5, 0.5])})
    rb.append_transform(EquivariantAugment(bounds, goal_keys={}, validity=wall_check))
    batch = rb.sample()
    assert batch["edas", "valid"].shape == (64, 1)
    state = rb.transform[0].state_dict()
    assert torch.equal(state["validity.max_error"], wall_check.max_error)
    assert any(k.startswith("validity.models.1.") for k in state)


def test_replayed_offsets_skip_the_check(wall_check):
    data = walled(50, 7)
    bounds = TranslationBounds({"position": ([-0.8, -0.8], [0.8, 0.8])})
    augment = EquivariantAugment(bounds, goal_keys={}, validity=wall_check)
    offsets = TensorDict({"position": torch.full((50, 2), 0.7, dtype=torch.float64)}, [50])
    out = augment(data.clone(), offsets=offsets)
    torch.testing.assert_close(out["position"], data["position"] + 0.7)
    assert ("edas", "valid") not in out.keys(True)


def test_validity_needs_a_calibration_and_matching_keys(wall_check):
    fresh = ValidityCheck(list(wall_check.models), state_keys=["position"])
    data = walled(10, 8)
    with pytest.raises(RuntimeError, match="not calibrated"):
        fresh(data, torch.zeros(10, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"offsets must be \[10, D\].*2 features, got \(10, 3\)"):
        wall_check(data, torch.zeros(10, 3, dtype=torch.float64))
    bounds = TranslationBounds({"velocity": ([-0.1, -0.1], [0.1, 0.1])})
    with pytest.raises(ValueError, match=r"judges the state keys \['position'\].*\['velocity'\]"):
        EquivariantAugment(bounds, goal_keys={}, validity=wall_check)
    position = TranslationBounds({"position": ([-0.1, -0.1], [0.1, 0.1])})
    with pytest.raises(ValueError, match="traj_key"):
        EquivariantAugment(position, goal_keys={}, validity=wall_check, traj_key="traj")
    with pytest.raises(ValueError, match="redraws must be a non-negative integer, got -1"):
        EquivariantAugment(position, goal_keys={}, redraws=-1)
    with pytest.raises(TypeError, match="validity must be a ValidityCheck"):
        EquivariantAugment(position, goal_keys={}, validity=lambda td, u: True)


def test_support_keeps_translated_states_where_the_data_have_been(wall_check):
    # Two corridors, y in [-1, -0.5] and [0.5, 1], with a block between them the data never
    # enter: free motion inside the corridors, the models would interpolate it in the block.
    data = walled(4000, 10)
    corridor = data[data["position"][:, 1].abs() > 0.5]
    check = ValidityCheck(list(wall_check.models), state_keys=["position"], support_dims=[1])
    check.calibrate(walled(2000, 1), support=corridor)
    moves = corridor[:200]
    into_block = torch.zeros(200, 2, dtype=torch.float64)
    into_block[:, 1] = -moves["position"][:, 1]  # every state moved to y = 0
    along = torch.zeros(200, 2, dtype=torch.float64)
    along[:, 0] = -0.3 * moves["position"][:, 0].sign()  # along x, toward the middle
    assert not check(moves, into_block).any()
    assert wall_check(moves, into_block).double().mean() > 0.5  # the models alone accept
    assert check(moves, along).double().mean() > 0.9
    state = check.state_dict()
    assert state["support_cells"].dtype == torch.long and len(state["support_cells"]) > 0
    with pytest.raises(ValueError, match="support_dims must be distinct"):
        ValidityCheck(list(wall_check.models), state_keys=["position"], support_dims=[1, 1])
    with pytest.raises(ValueError, match=r"support_dims \[5\] name features beyond"):
        ValidityCheck(list(wall_check.models), state_keys=["position"], support_dims=[5]).calibrate(
            corridor
        )


def test_support_next_also_keeps_the_translated_next_state_in_the_support(wall_check):
    """With support_next, a translation is kept only if s' + u lies in the support as well:
    exactly the plain check's verdict and the next state's grid test, nothing else."""
    data = walled(4000, 10)
    corridor = data[data["position"][:, 1].abs() > 0.5]
    models = list(wall_check.models)
    kw = {"state_keys": ["position"], "support_dims": [1], "support_width": 0.1}
    held_out = walled(2000, 1)
    plain = ValidityCheck(models, **kw).calibrate(held_out, support=corridor)
    both = ValidityCheck(models, support_next=True, **kw).calibrate(held_out, support=corridor)
    moves = corridor[:1000]
    # Each state moved to the corridor's inner edge (|y| = 0.52): steps towards the block end
    # outside the support while the state itself is in it.
    offsets = torch.zeros(1000, 2, dtype=torch.float64)
    offsets[:, 1] = moves["position"][:, 1].sign() * 0.52 - moves["position"][:, 1]
    next_in = plain._occupied(moves["next", "position"] + offsets)
    assert torch.equal(both(moves, offsets), plain(moves, offsets) & next_in)
    assert (plain(moves, offsets) & ~next_in).any()  # the case it exists for


def test_support_goals_keep_the_translated_goal_in_the_support_too(wall_check):
    """A state translated along a corridor can carry its goal into the block between them:
    with support_goals the check rejects exactly those, and reads the goal entry."""
    data = walled(4000, 10)
    corridor = data[data["position"][:, 1].abs() > 0.5]
    models = list(wall_check.models)
    kw = {"state_keys": ["position"], "support_dims": [1]}
    held_out = walled(2000, 1)
    plain = ValidityCheck(models, **kw).calibrate(held_out, support=corridor)
    goals = ValidityCheck(models, support_goals={"goal": [0, 1]}, **kw)
    goals.calibrate(held_out, support=corridor)
    assert "goal" in goals.in_keys and "goal" not in plain.in_keys
    moves = corridor[:400].clone()
    # Each goal in the middle of the block (|y| = 0.2), the state where it is.
    middle = moves["position"][:, 1].sign() * 0.2
    moves["goal"] = torch.stack([moves["position"][:, 0], middle], -1)
    offsets = torch.zeros(400, 2, dtype=torch.float64)
    assert not plain._occupied(moves["goal"].clone()).any()
    assert plain(moves, offsets).any()
    assert not goals(moves, offsets).any()
    moves["goal"] = moves["position"].clone()
    assert torch.equal(goals(moves, offsets), plain(moves, offsets))
    with pytest.raises(ValueError, match="support_goals needs support_dims"):
        ValidityCheck(models, state_keys=["position"], support_goals={"goal": [0, 1]})
    with pytest.raises(ValueError, match=r"support_goals\['goal'\] = \[0\] must cover"):
        ValidityCheck(models, support_goals={"goal": [0]}, **kw)
    moves["goal"] = torch.zeros(400, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"goal 'goal' has 3 features, support_goals gives it 2"):
        goals(moves, offsets)


def test_check_construction_errors_name_what_is_wrong():
    blind = TensorDictModule(lambda p: p, in_keys=["position"], out_keys=[("next", "other")])
    with pytest.raises(ValueError, match=r"model 0 does not predict \['next.position'\]"):
        ValidityCheck([blind], state_keys=["position"])
    with pytest.raises(TypeError, match="non-empty list of TensorDictModules"):
        ValidityCheck([], state_keys=["position"])
    with pytest.raises(ValueError, match="quantile must be in"):
        ValidityCheck([blind], state_keys=["other"], next_key="next", quantile=1.0)
    ok = TensorDictModule(lambda p: p, in_keys=["position"], out_keys=[("next", "position")])
    with pytest.raises(ValueError, match=r"periods names \['velocity'\]"):
        ValidityCheck([ok], state_keys=["position"], periods={"velocity": [None]})
    check = ValidityCheck([ok], state_keys=["position"], periods={"position": [None]})
    with pytest.raises(ValueError, match=r"periods\['position'\] has 1 entries, the key 2"):
        check.calibrate(walled(10, 0))


def test_a_full_turn_of_a_periodic_coordinate_changes_nothing():
    angle = torch.linspace(-3, 3, 50, dtype=torch.float64)[:, None]
    data = TensorDict({"angle": angle, "next": {"angle": angle + 0.01 * torch.sin(angle)}}, [50])
    model = TensorDictModule(
        lambda x: x + 0.01 * torch.sin(x), in_keys=["angle"], out_keys=[("next", "angle")]
    )
    turn = torch.full((50, 1), 2 * math.pi, dtype=torch.float64)
    kwargs = {"state_keys": ["angle"], "delta_scale": torch.ones(1)}
    wrapped, _ = equivariance_errors(
        [model], data, turn, periods=torch.tensor([2 * math.pi]), **kwargs
    )
    assert wrapped.max() < 1e-10
    # An arbitrary shift without wrapping breaks sin's dependence; a full turn does not.
    shifted, _ = equivariance_errors([model], data, turn / 4, **kwargs)
    assert shifted.max() > 1e-5


@pytest.fixture(scope="module")
def integrator():
    models = wall_models(double_integrator(4000, seed=0), ["position", "velocity"], (0, 1), 1500)
    return models, double_integrator(3000, seed=1)


def test_certified_bounds_keep_the_symmetry_and_drop_the_rest(integrator):
    models, held_out = integrator
    learned = TranslationBounds(
        {"position": ([-0.5, -0.5], [0.5, 0.5]), "velocity": ([-0.3, -0.3], [0.3, 0.3])}
    )
    cert = certify_bounds(learned, held_out, models, seed=0)
    assert (cert.bounds.width["position"] >= 0.5 * learned.width["position"]).all()
    assert (cert.bounds.width["velocity"] < 0.05 * learned.width["velocity"]).all()
    report = cert.report().splitlines()
    assert [line.split(":")[0] for line in report[:4]] == [
        "position[0]", "position[1]", "velocity[0]", "velocity[1]"
    ]  # fmt: skip
    assert report[-1].startswith("jointly: factor")
    document = json.loads(json.dumps(cert.to_dict()))
    assert document["samples"] == 3000 and document["confidence"] == 0.95
    # Every failed test of a dimension precedes its passing one, widest first.
    for dim in cert.dims:
        passed = [t["passed"] for t in dim["tests"]]
        assert not any(passed[:-1])
        widths = [t["width"] for t in dim["tests"]]
        assert widths == sorted(widths, reverse=True)


@settings(max_examples=10, deadline=None)
@given(
    low=st.lists(st.floats(-0.6, 0.0), min_size=4, max_size=4),
    high=st.lists(st.floats(0.0, 0.6), min_size=4, max_size=4),
)
def test_certified_bounds_lie_within_the_learned_and_contain_zero(integrator, low, high):
    models, held_out = integrator
    learned = TranslationBounds({"position": (low[:2], high[:2]), "velocity": (low[2:], high[2:])})
    cert = certify_bounds(learned, held_out[:500], models, seed=0, steps=6)
    for key in ("position", "velocity"):
        lo, hi = cert.bounds[key]
        lo_learned, hi_learned = learned[key]
        assert (lo >= lo_learned - 1e-12).all() and (hi <= hi_learned + 1e-12).all()
        assert (lo <= 0).all() and (hi >= 0).all()


def test_certify_rejects_bad_arguments(integrator):
    models, held_out = integrator
    learned = TranslationBounds({"position": ([-0.5, -0.5], [0.5, 0.5])})
    with pytest.raises(ValueError, match="confidence must be in"):
        certify_bounds(learned, held_out, models, confidence=1.5)
    with pytest.raises(TypeError, match="bounds must be a TranslationBounds"):
        certify_bounds({"position": 1}, held_out, models)
    with pytest.raises(KeyError, match="data has no entry"):
        certify_bounds(learned, held_out.exclude("action"), models)


def _corridors(count: int, n: int = 4000, seed: int = 0) -> TensorDict:
    """States in ``count`` corridors along x, ``2j <= y < 2j + 1``, with walls 1 wide between
    them, over ``0 <= x < 2 * count``: the more corridors, the wider the data's spread, while
    the corridors and the walls stay as they are."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, generator=g, dtype=torch.float64) * 2 * count
    y = torch.rand(n, generator=g, dtype=torch.float64)
    y = y + 2 * torch.randint(count, (n,), generator=g).double()
    p = torch.stack([x, y], -1)
    return TensorDict({"position": p, "next": {"position": p}}, batch_size=[n])


_STILL = TensorDictModule(lambda p: p, in_keys=["position"], out_keys=[("next", "position")])


def test_support_cell_sizes_the_grid_in_the_data_units_as_the_maze_grows():
    """A grid in standard deviations widens with the maze, until its cells reach across
    the walls between the corridors (1 wide); one of ``support_cell`` stays a quarter of a
    wall and keeps every wall out however many corridors there are."""
    g = torch.Generator().manual_seed(1)
    kw = {"state_keys": ["position"], "support_dims": [0, 1]}
    for count in (2, 16):
        data = _corridors(count)
        # Points inside the walls, y in (2j + 1, 2j + 2), away from the maze's ends.
        wall = torch.rand(500, 2, generator=g, dtype=torch.float64)
        wall[:, 0] = 1 + wall[:, 0] * (2 * count - 2)
        wall[:, 1] = 1.01 + 0.98 * wall[:, 1] + 2 * torch.randint(count - 1, (500,), generator=g)
        spread = ValidityCheck([_STILL], support_width=0.25, **kw).calibrate(data)
        cell = ValidityCheck([_STILL], support_cell=0.25, support_anchor=[0.0, 0.0], **kw)
        cell.calibrate(data)
        assert cell.support_cell.tolist() == [0.25, 0.25]
        assert cell._occupied(data["position"]).all()
        assert not cell._occupied(wall).any()
        # The walls' faces are grid lines: just inside a corridor is in, just past it out.
        edge = torch.tensor([[count, 0.999], [count, 1.001]], dtype=torch.float64)
        assert cell._occupied(edge).tolist() == [True, False]
        inside = spread._occupied(wall).double().mean()
        assert inside < 0.6 if count == 2 else inside > 0.9, (count, inside)


@settings(max_examples=40, deadline=None)
@given(
    cell=st.floats(0.01, 2.0),
    anchor=st.floats(-5.0, 5.0),
    shift=st.floats(-50.0, 50.0),
    seed=st.integers(0, 2**16),
)
def test_support_cell_grid_holds_every_support_state_on_the_anchors_lines(
    cell, anchor, shift, seed
):
    data = _corridors(2, n=200, seed=seed)
    data["position"] = data["position"] + shift
    check = ValidityCheck(
        [_STILL], state_keys=["position"], support_dims=[0, 1], support_cell=[cell, 2 * cell],
        support_anchor=[anchor, anchor],
    ).calibrate(data)  # fmt: skip
    assert check._occupied(data["position"]).all()
    assert torch.equal(check.support_cell, torch.tensor([cell, 2 * cell], dtype=torch.float64))
    lines = (check.support_origin - anchor) / check.support_cell
    assert torch.allclose(lines, lines.round(), atol=1e-6)
    assert (check.support_origin <= data["position"].amin(0) - check.support_cell).all()


def test_support_cell_errors_name_the_value_at_fault():
    kw = {"state_keys": ["position"], "support_dims": [0, 1]}
    with pytest.raises(ValueError, match=r"support_cell must be one number > 0 or one per "):
        ValidityCheck([_STILL], support_cell=[0.1, 0.2, 0.3], **kw)
    with pytest.raises(ValueError, match=r"support_cell must be .*got -1.0"):
        ValidityCheck([_STILL], support_cell=-1.0, **kw)
    with pytest.raises(ValueError, match="support_cell needs support_dims"):
        ValidityCheck([_STILL], state_keys=["position"], support_cell=0.1)
    with pytest.raises(ValueError, match="support_anchor needs support_cell"):
        ValidityCheck([_STILL], support_anchor=[0.0, 0.0], **kw)
    with pytest.raises(ValueError, match=r"support_anchor must be a finite point .*\(2: \[0, 1\]"):
        ValidityCheck([_STILL], support_cell=0.1, support_anchor=[0.0], **kw)
