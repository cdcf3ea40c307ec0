"""Data larger than memory: whole-dataset passes read chunks, and a buffer on
``LazyMemmapStorage`` is fitted and trained on in place, with the numbers of in-memory data."""

from __future__ import annotations

import functools
import itertools

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict.memmap import MemoryMappedTensor
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

import torchrl_edas.data as data_module
from torchrl_edas import (
    BoundLearner,
    DynamicsModel,
    EquivariantAugment,
    HindsightRelabel,
    TranslationBounds,
)
from torchrl_edas.data import RunningMoments, transitions
from torchrl_edas.experiments.tasks import PointMassTask, point_mass_dataset
from torchrl_edas.experiments.training import TrainConfig, offline_buffer, train_policy
from torchrl_edas.networks import input_statistics

KEYS = ["position", "velocity"]


@pytest.fixture(scope="module")
def data():
    return point_mass_dataset(6, steps=60)


def memmap_buffer(data, folder) -> TensorDictReplayBuffer:
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(len(data), scratch_dir=folder))
    rb.extend(data)
    return rb


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(1, 40),
    cuts=st.lists(st.integers(0, 40), max_size=5),
    seed=st.integers(0, 2**16),
)
def test_running_moments_equal_those_of_the_rows_concatenated(rows, cuts, seed):
    x = torch.randn(rows, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    x = x * torch.tensor([1.0, 1e3, 1e-3], dtype=torch.float64) + 5.0
    moments = RunningMoments()
    edges = sorted({0, rows, *[c for c in cuts if c <= rows]})
    for lo, hi in itertools.pairwise(edges):
        moments.update(x[lo:hi])
    assert moments.count == rows
    torch.testing.assert_close(moments.mean, x.mean(0), rtol=1e-12, atol=0)
    expected_std = x.std(0) if rows > 1 else torch.zeros(3, dtype=torch.float64)
    torch.testing.assert_close(moments.std, expected_std, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(moments.abs_mean, x.abs().mean(0), rtol=1e-12, atol=0)


def test_running_moments_of_nothing_are_refused():
    with pytest.raises(ValueError, match="no rows"):
        RunningMoments().mean  # noqa: B018


def test_the_first_non_finite_value_is_named_across_chunks(data, monkeypatch):
    monkeypatch.setattr(data_module, "CHUNK_ROWS", 7)
    bad = data.clone()
    bad["next", "velocity"][23, 0] = float("nan")
    bad["next", "velocity"][40, 1] = float("inf")
    with pytest.raises(ValueError, match=r"'next.velocity'\] holds 2 non-finite .* transition 23"):
        transitions(bad, [*KEYS, ("next", "velocity")])


def test_statistics_do_not_depend_on_the_chunk_size(data, monkeypatch):
    whole = DynamicsModel(state_keys=KEYS)._stats(data)
    goals = {"goal": "position"}
    loc, scale = input_statistics(data, [*KEYS, "goal"], goal_keys=goals)
    monkeypatch.setattr(data_module, "CHUNK_ROWS", 7)
    for name, value in DynamicsModel(state_keys=KEYS)._stats(data).items():
        torch.testing.assert_close(value, whole[name], rtol=1e-10, atol=0, msg=name)
    loc7, scale7 = input_statistics(data, [*KEYS, "goal"], goal_keys=goals)
    torch.testing.assert_close(loc7, loc)
    torch.testing.assert_close(scale7, scale)


def test_steps_one_and_two_fit_a_memmap_buffer_like_the_data_in_memory(data, tmp_path):
    rb = memmap_buffer(data, tmp_path)
    assert isinstance(rb.storage[: len(rb)]["position"], MemoryMappedTensor)
    fits = []
    for source in (data, rb):
        model = DynamicsModel(state_keys=KEYS, num_cells=(16,))
        model.fit(source, steps=60, seed=0, progress=False)
        bounds = BoundLearner(state_keys=KEYS).fit(source, model, steps=30, seed=0, progress=False)
        fits.append((model.state_dict(), bounds))
    (params_td, bounds_td), (params_rb, bounds_rb) = fits
    for name, value in params_td.items():
        assert torch.equal(value, params_rb[name]), name
    for key in KEYS:
        assert torch.equal(bounds_td.low[key], bounds_rb.low[key])
        assert torch.equal(bounds_td.high[key], bounds_rb.high[key])


@pytest.mark.parametrize("learner", ["crr", "bc"])
def test_a_memmap_buffer_trains_in_place_with_the_numbers_of_memory(data, tmp_path, learner):
    """CRR casts its batches itself, BC gets them cast by the buffer (float64 data): both
    give the in-memory run's parameters to the bit, and the buffer reads the file."""
    rb = memmap_buffer(data, tmp_path)
    bounds = TranslationBounds({"position": ([-0.2, -0.2], [0.2, 0.2])})
    config = TrainConfig(
        learner=learner, steps=12, batch_size=32, num_cells=(16,), relabel_ratio=0.5
    )
    runs = []
    for source in (data, rb):
        torch.manual_seed(0)
        edas = functools.partial(EquivariantAugment, bounds, goal_keys={"goal": "position"})
        run = train_policy(source, config, in_keys=[*KEYS, "goal"], augment=edas,
                           goal_keys={"goal": "position"}, reward_fn=PointMassTask().reward,
                           generator=torch.Generator().manual_seed(1), progress=False)  # fmt: skip
        runs.append(run.loss.state_dict())
    for name, value in runs[0].items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, runs[1][name]), name
    sampled = offline_buffer(rb, batch_size=4, dtype=torch.float32)
    assert isinstance(sampled.storage._storage["position"], MemoryMappedTensor)
    assert sampled.sample()["position"].dtype == torch.float32


def test_the_relabel_index_of_ordered_data_is_the_data_itself(data, monkeypatch):
    reward = PointMassTask().reward
    ordered = HindsightRelabel(data, reward_fn=reward)
    achieved = data["next", "position"]
    assert ordered._achieved.data_ptr() == achieved.data_ptr()
    shuffled = HindsightRelabel(data[torch.randperm(len(data))], reward_fn=reward)
    assert torch.equal(shuffled._achieved, achieved)
    for name in ("_start", "_length"):
        assert torch.equal(getattr(shuffled, name), getattr(ordered, name))
    monkeypatch.setattr(data_module, "CHUNK_ROWS", 7)
    chunked = HindsightRelabel(data, reward_fn=reward)
    assert chunked._achieved.data_ptr() == achieved.data_ptr()
    assert torch.equal(chunked._length, ordered._length)


def test_a_source_out_of_order_is_still_checked(data):
    broken = data.clone()
    broken["step_count"][5] = 9
    with pytest.raises(ValueError, match=r"does not hold steps 0\.\.L-1 exactly once"):
        HindsightRelabel(broken, reward_fn=PointMassTask().reward)


def test_a_buffer_holding_a_tensordict_view_needs_no_copy(data):
    rb = offline_buffer(data, batch_size=4)
    assert rb.storage._storage["position"].data_ptr() == data["position"].data_ptr()
