"""The mistakes a TorchRL user makes with the library, each with a clear outcome.

One test per row of the table in docs/reliability.md that concerns the library: saved bounds
loaded into other keys, prefetching, sequence batches without ``traj_key``, half precision,
``goal_keys`` of the wrong type, prioritized buffers; then steps 1 and 2 and the networks:
certifying with one model or a handful of transitions, bounds from a model too poor for
them, a goal mapped to the wrong state key, NaN in the data.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from _synthetic import double_integrator, position_bounds
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import (
    LazyTensorStorage,
    SliceSampler,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
)

from torchrl_edas import (
    BoundLearner,
    DynamicsModel,
    EquivariantAugment,
    TranslationBounds,
    augment,
    certify_bounds,
    goal_conditioned_actor,
    goal_conditioned_qvalue,
    input_statistics,
    standardize_inputs,
    symmetry_report,
)
from torchrl_edas.goals import check_goal_keys

TRAJ = ("collector", "traj_ids")


def data(n: int = 200, traj_len: int = 20, dtype=torch.float32) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    position = torch.rand(n, 2, generator=g, dtype=dtype) * 0.2
    velocity = torch.randn(n, 2, generator=g, dtype=dtype) * 0.05
    traj = torch.arange(n) // traj_len
    return TensorDict(
        {
            "position": position,
            "velocity": velocity,
            "goal": torch.zeros(n, 2, dtype=dtype),
            "action": torch.zeros(n, 2),
            "collector": {"traj_ids": traj},
            "next": {
                "position": position + 0.01,
                "velocity": velocity,
                "done": (torch.arange(n) % traj_len == traj_len - 1)[:, None],
            },
        },
        [n],
    )


def pm_bounds() -> TranslationBounds:
    return position_bounds([-0.3, -0.3], [0.3, 0.3])


def buffer(transform, **kwargs) -> TensorDictReplayBuffer:
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200), batch_size=16, **kwargs)
    rb.extend(data())
    rb.append_transform(transform)
    return rb


@pytest.mark.parametrize(
    "other",
    [
        {"observation": ([-1.0] * 4, [1.0] * 4)},
        {"a_velocity": ([0.0] * 2, [0.0] * 2), "position": ([-1.0] * 2, [1.0] * 2)},
    ],
    ids=["one-observation-key", "other-names-same-size"],
)
def test_saved_bounds_refuse_a_transform_with_other_keys(tmp_path, other):
    buffer(EquivariantAugment(pm_bounds(), goal_keys={"goal": "position"})).dumps(tmp_path)
    goals = {"goal": "position"} if "position" in other else {}
    target = EquivariantAugment(TranslationBounds(other), goal_keys=goals)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200), batch_size=16)
    rb.append_transform(target)
    with pytest.raises(ValueError, match=r"saved \[position \(2,\), velocity \(2,\)\]") as err:
        rb.loads(tmp_path)
    mine = ", ".join(f"{k} (2,)" for k in sorted(other)) if len(other) > 1 else "observation (4,)"
    assert f"this transform [{mine}]" in str(err.value)


def test_saved_bounds_refuse_another_goal_mapping():
    saved = EquivariantAugment(pm_bounds(), goal_keys={"goal": "position"}).state_dict()
    other = EquivariantAugment(pm_bounds(), goal_keys={"target": "position"})
    with pytest.raises(ValueError, match=r"with goals \{'goal': 'position'\}.*'target'"):
        other.load_state_dict(saved)
    same = EquivariantAugment(
        TranslationBounds({"position": ([0.0] * 2, [0.0] * 2), "velocity": ([0.0] * 2,) * 2}),
        goal_keys={"goal": "position"},
    )
    same.load_state_dict(saved)
    assert same.bounds == pm_bounds()


def test_offsets_travel_with_their_batch_under_prefetching():
    rb = buffer(EquivariantAugment(pm_bounds(), goal_keys={"goal": "position"}), prefetch=2)
    raw = data()
    for _ in range(10):
        batch = rb.sample()
        before = raw[batch["index"]]
        for key in ("position", "velocity"):
            torch.testing.assert_close(
                batch[key] - before[key], batch["edas", "offset", key], rtol=0, atol=1e-6
            )
        torch.testing.assert_close(
            batch["goal"] - before["goal"], batch["edas", "offset", "position"]
        )
    assert not hasattr(EquivariantAugment, "last_offsets")


def test_offsets_can_stay_out_of_the_batch():
    rb = buffer(EquivariantAugment(pm_bounds(), goal_keys={}, offset_key=None))
    assert "edas" not in rb.sample()


def slice_buffer(transform) -> TensorDictReplayBuffer:
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(200),
        sampler=SliceSampler(slice_len=10, traj_key=TRAJ),
        batch_size=40,
    )
    rb.extend(data())
    rb.append_transform(transform)
    return rb


def test_slices_without_traj_key_are_warned_about_once_with_the_key_to_pass():
    rb = slice_buffer(EquivariantAugment(pm_bounds(), goal_keys={"goal": "position"}))
    with pytest.warns(UserWarning, match=r"pass traj_key='collector.traj_ids'"):
        rb.sample()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rb.sample()  # once only
    per_trajectory = slice_buffer(EquivariantAugment(pm_bounds(), goal_keys={}, traj_key=TRAJ))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        batch = per_trajectory.sample()
    u, ids = batch["edas", "offset", "position"], batch[TRAJ]
    for traj in ids.unique():
        rows = u[ids == traj]
        assert torch.equal(rows, rows[:1].expand_as(rows))


def test_uniform_samples_of_an_ordered_dataset_are_not_warned_about():
    rb = buffer(EquivariantAugment(pm_bounds(), goal_keys={"goal": "position"}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(5):
            rb.sample()


def test_a_time_dimension_without_traj_key_is_warned_about():
    t = EquivariantAugment(pm_bounds(), goal_keys={"goal": "position"})
    with pytest.warns(UserWarning, match=r"the batch has 2 dimensions \(10, 20\)"):
        t(data().reshape(10, 20))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_is_refused_with_the_key_and_the_cast(dtype):
    t = EquivariantAugment(pm_bounds())
    with pytest.raises(TypeError, match=rf"'position' is {dtype}.*td.float\(\)"):
        t(data(dtype=dtype))


@pytest.mark.parametrize("goal_keys", [["goal"], "goal", ("goal", "position")])
def test_goal_keys_of_the_wrong_type_show_the_expected_mapping(goal_keys):
    with pytest.raises(TypeError, match=r"goal_keys must be a mapping \{goal_key: state_key\}"):
        EquivariantAugment(pm_bounds(), goal_keys=goal_keys)


def test_prioritized_buffers_take_the_transform_where_torchrl_extension_loads():
    """TorchRL 0.14.1's C++ extension (its segment trees) is built against one torch
    release; with torch 2.13.0 it does not load and prioritized sampling fails in TorchRL,
    before our transform runs (docs/reliability.md)."""
    try:
        rb = TensorDictPrioritizedReplayBuffer(
            alpha=0.7, beta=0.5, storage=LazyTensorStorage(200), batch_size=16
        )
        rb.extend(data())
    except RuntimeError as err:
        if "SumSegmentTreeFp32 is not available" not in str(err):
            raise
        pytest.skip(
            "TorchRL's C++ extension does not load against this torch "
            f"({torch.__version__}): {err}; install the torch release this torchrl was built for"
        )
    rb.append_transform(EquivariantAugment(pm_bounds(), goal_keys={"goal": "position"}))
    batch = rb.sample()
    raw = data()[batch["index"]]
    torch.testing.assert_close(
        batch["position"] - raw["position"], batch["edas", "offset", "position"]
    )
    batch["td_error"] = torch.rand(16)
    rb.update_tensordict_priority(batch)


def test_goals_left_behind_take_an_explicit_choice():
    """augment() (or the transform) on goal-conditioned data without goal_keys: the states
    would move by up to the bounds and the goals not at all."""
    with pytest.raises(ValueError, match=r"goal-like entries \['goal'\] and goal_keys is not set"):
        augment(data(), pm_bounds(), copies=3)
    kept = augment(data(), pm_bounds(), copies=3, goal_keys={})
    assert torch.equal(kept["goal"], data()["goal"].repeat(3, 1))
    moved = augment(data(), pm_bounds(), copies=3, goal_keys={"goal": "position"})
    torch.testing.assert_close(
        moved["goal"] - moved["position"], (data()["goal"] - data()["position"]).repeat(3, 1)
    )


# Steps 1 and 2 and the networks.

KEYS = ["position", "velocity"]


def recorded(fn, *args, **kwargs) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    return [str(w.message) for w in caught if issubclass(w.category, UserWarning)]


@pytest.fixture(scope="module")
def integrator():
    """A damped double integrator and two small models of it (different seeds)."""
    data = double_integrator(2000, seed=0)
    models = []
    for seed in range(2):
        models.append(DynamicsModel(state_keys=KEYS, num_cells=(32,)))
        models[-1].fit(data, steps=300, seed=seed, progress=False)
    return data, models


def test_certifying_with_one_model_is_warned_about(integrator):
    _, models = integrator
    learned = position_bounds([-0.2, -0.2], [0.2, 0.2])
    held_out = double_integrator(200, seed=1)
    messages = recorded(certify_bounds, learned, held_out, models[:1], seed=0, steps=2)
    assert any("certify_bounds got 1 dynamics model" in m for m in messages), messages
    assert not recorded(certify_bounds, learned, held_out, models, seed=0, steps=2)


@pytest.mark.parametrize(("n", "warned"), [(5, True), (6, False)])
def test_too_few_held_out_transitions_to_refute_anything_are_warned_about(integrator, n, warned):
    """0.55 ** 5 = 5.03% > 5%: five transitions all worse do not refute a width at 95%."""
    _, models = integrator
    learned = position_bounds([-0.2, -0.2], [0.2, 0.2])
    messages = recorded(certify_bounds, learned, double_integrator(n, seed=1), models, seed=0)
    few = [m for m in messages if "too few to refute any width" in m]
    assert bool(few) == warned, messages
    if warned:
        assert "got 5 held-out transitions" in few[0] and "0.55^5 = 5.0%, above the 5%" in few[0]
        assert "give at least 6" in few[0]


def test_bounds_from_a_model_too_poor_for_them_are_warned_about(integrator):
    data, models = integrator
    poor = DynamicsModel(state_keys=KEYS, num_cells=(8,))
    poor.fit(data, steps=2, seed=0, progress=False)
    learner = BoundLearner(state_keys=KEYS)
    messages = recorded(learner.fit, data, poor, steps=2, seed=0, progress=False)
    assert len(messages) == 1 and messages[0].startswith(
        "BoundLearner: the dynamics model's one-step error on these transitions is "
    ), messages
    error, change = learner.model_error(data, poor)
    assert f"is {error:.3g}, against {change:.3g} for predicting s' = s" in messages[0]
    assert error > 0.5 * change
    assert not recorded(learner.fit, data, models[0], steps=2, seed=0, progress=False)


def reaching(n_traj: int = 40, steps: int = 50, seed: int = 0) -> TensorDict:
    """A point driven to a random goal per trajectory: its position tracks the goal, its
    velocity does not (it goes to zero wherever the goal is)."""
    g = torch.Generator().manual_seed(seed)
    goal = torch.rand(n_traj, 2, generator=g) * 2 - 1
    p = torch.rand(n_traj, 2, generator=g) * 2 - 1
    v = torch.zeros(n_traj, 2)
    rows = []
    for _ in range(steps):
        a = (2.0 * (goal - p) - 1.5 * v).clamp(-1, 1)
        p_next, v_next = p + 0.1 * v, v + 0.1 * a
        rows.append({"position": p, "velocity": v, "goal": goal, "action": a,
                     "next": {"position": p_next, "velocity": v_next}})  # fmt: skip
        p, v = p_next, v_next
    return torch.stack([TensorDict(r, [n_traj]) for r in rows], 1).reshape(-1)


def test_a_goal_mapped_to_the_wrong_state_key_is_warned_about():
    data = reaching()
    assert not recorded(check_goal_keys, data, {"goal": "position"})
    messages = recorded(check_goal_keys, data, {"goal": "velocity"})
    assert len(messages) == 1 and messages[0].startswith(
        "goal_keys maps 'goal' to 'velocity', but the goal tracks 'position' instead: "
    ), messages
    # Where the networks read data and goal_keys.
    wrong = {"goal": "velocity"}
    for build in (goal_conditioned_actor, goal_conditioned_qvalue):
        assert recorded(build, data, in_keys=["position", "goal"], goal_keys=wrong)
        assert not recorded(build, data, in_keys=["position", "goal"],
                            goal_keys={"goal": "position"})  # fmt: skip
    net = TensorDictModule(torch.nn.Identity(), in_keys=["position", "goal"], out_keys=["o"])
    assert recorded(standardize_inputs, net, data, goal_keys=wrong)


def test_one_goal_throughout_or_goals_never_reached_cannot_be_judged_and_pass():
    """Point Mass: every trajectory ends at rest at its one goal (0, 0); random goals that no
    coordinate tracks (a random policy's data) are not a wrong mapping either."""
    data = reaching()
    data["goal"] = torch.zeros_like(data["goal"])
    assert not recorded(check_goal_keys, data, {"goal": "velocity"})
    data["goal"] = torch.rand(data["goal"].shape, generator=torch.Generator().manual_seed(1))
    assert not recorded(check_goal_keys, data, {"goal": "velocity"})
    assert not recorded(check_goal_keys, data, {"goal": "position"})


def nan_at(row: int, key=("velocity",)) -> TensorDict:
    data = double_integrator(200, seed=0)
    data.get(key)[row, 1] = float("nan")
    return data


def test_nan_in_the_data_is_named_before_any_network_sees_it():
    """Was ``scale must be > 0, got [..., nan, ...]`` from the networks' statistics."""
    data = nan_at(7)
    data["goal"] = data["position"].clone()
    data["goal"][9, 0] = float("inf")
    at_velocity = (
        r"data\['velocity'\] holds .*non-finite values \(NaN or inf\), first in transition 7"
    )
    with pytest.raises(ValueError, match=at_velocity):
        input_statistics(data, ["position", "velocity"])
    with pytest.raises(ValueError, match=at_velocity):
        goal_conditioned_actor(data, in_keys=["position", "velocity"])
    net = TensorDictModule(torch.nn.Identity(), in_keys=["velocity"], out_keys=["o"])
    with pytest.raises(ValueError, match=at_velocity):
        standardize_inputs(net, data)
    with pytest.raises(ValueError, match=r"data\['goal'\] holds .*first in transition 9"):
        input_statistics(data, ["goal"])
    with pytest.raises(ValueError, match=at_velocity):
        DynamicsModel(state_keys=KEYS).fit(data, steps=1, progress=False)


def test_nan_in_the_data_is_named_by_the_bound_learner(integrator):
    _, models = integrator
    with pytest.raises(ValueError, match=r"data\['next.position'\] holds 1 non-finite"):
        BoundLearner(state_keys=KEYS).fit(nan_at(3, ("next", "position")), models[0], steps=1)


def test_test_goals_out_of_reach_of_the_bounds_are_warned_about():
    """A narrow dataset (states within 0.05 of the origin), goals 0.5 away, bounds of 0.1."""
    data = double_integrator(500, seed=0, scale=0.05)
    bounds = position_bounds([-0.1, -0.1], [0.1, 0.1])
    goals = {"goal": torch.tensor([[0.5, 0.5], [-0.5, 0.4], [0.1, 0.0], [0.0, 0.12]])}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        report = symmetry_report(bounds, data, goals=goals, goal_keys={"goal": "position"})
    assert report.splitlines()[-1].startswith("goal: 2 of 4 goals (50%) within reach of position")
    assert not caught  # 50% is not below the default min_reachable
    with pytest.warns(UserWarning, match=r"only 50% of the goals \(2 of 4\) of 'goal' are within"):
        symmetry_report(bounds, data, goals=goals, goal_keys={"goal": "position"},
                        min_reachable=0.6)  # fmt: skip
    box = {"goal": (torch.tensor([0.3, 0.3]), torch.tensor([0.5, 0.5]))}
    with pytest.warns(UserWarning, match=r"only 0% of the goal box of 'goal' is within reach"):
        symmetry_report(bounds, data, goals=box, goal_keys={"goal": "position"})


def test_the_transform_warns_once_of_a_goal_mapped_to_the_wrong_state_key():
    """At the first sampled batch: the transform sees batches, not the dataset."""
    data = reaching()
    box = TranslationBounds({"position": ([-0.1] * 2, [0.1] * 2), "velocity": ([-0.1] * 2,) * 2})
    for goal_keys, expected in (({"goal": "velocity"}, 1), ({"goal": "position"}, 0)):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=256)
        rb.extend(data)
        rb.append_transform(EquivariantAugment(box, goal_keys=goal_keys))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for _ in range(3):
                rb.sample()
        said = [str(w.message) for w in caught if "goal_keys maps" in str(w.message)]
        assert len(said) == expected, said


def test_nan_in_a_goal_whose_statistics_are_its_states_is_named():
    """With goal_keys the goal's statistics read the state, yet the network reads the goal."""
    data = nan_at(3)
    data["velocity"][3, 1] = 0.0  # the states are finite, the goal is not
    data["goal"] = data["position"].clone()
    data["goal"][5, 1] = float("nan")
    with pytest.raises(ValueError, match=r"data\['goal'\] holds .*first in transition 5"):
        input_statistics(data, ["position", "goal"], goal_keys={"goal": "position"})
