"""The mistakes a TorchRL user makes around EquivariantAugment, each with a clear outcome.

One test per row of the table in docs/reliability.md that concerns the library: saved bounds
loaded into other keys, prefetching, sequence batches without ``traj_key``, half precision,
``goal_keys`` of the wrong type, prioritized buffers.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from _synthetic import position_bounds
from tensordict import TensorDict
from torchrl.data import (
    LazyTensorStorage,
    SliceSampler,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
)

from torchrl_edas import EquivariantAugment, TranslationBounds, augment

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
