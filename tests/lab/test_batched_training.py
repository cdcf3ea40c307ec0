"""train_policies: K members in one stacked model, each equal to its single train_policy run."""

from __future__ import annotations

import functools

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_edas import EquivariantAugment, TranslationBounds
from torchrl_edas import load_policy as library_load_policy
from torchrl_edas.experiments.tasks import PointMassTask, point_mass_dataset
from torchrl_edas.experiments.training import (
    BATCHED_LEARNERS,
    TrainConfig,
    load_policy,
    train_policies,
    train_policy,
)

KEYS = ["position", "velocity", "goal"]
GOALS = {"goal": "position"}
# The stacked weight gradients are batched matrix products, which sum in another order than
# one member's: members agree with their single runs to float32 rounding (a few ulps here).
ATOL = 1e-6


@pytest.fixture(scope="module")
def data():
    return point_mass_dataset(3, steps=30)


def _kwargs(**changes):
    return {"in_keys": KEYS, "goal_keys": GOALS, "reward_fn": PointMassTask().reward,
            "progress": False, **changes}  # fmt: skip


def _edas():
    bounds = TranslationBounds({"position": ([-0.2, -0.2], [0.2, 0.2])})
    return functools.partial(EquivariantAugment, bounds, goal_keys=GOALS)


def _config(learner="crr", **changes):
    relabel = 0.5 if learner == "crr" else 0.0
    hp = {"learner": learner, "steps": 6, "batch_size": 16, "num_cells": (16,),
          "relabel_ratio": relabel, **changes}  # fmt: skip
    return TrainConfig(**hp)


def _single(data, config, seed, **kwargs):
    torch.manual_seed(seed)
    return train_policy(data, config, **kwargs)


def _assert_same_run(alone, member) -> None:
    """Parameters, optimizer state and metrics to float32 rounding; every generator's final
    state bit for bit (the members drew exactly what their runs drew)."""
    a, b = alone.checkpoint, member.checkpoint
    assert a["loss"].keys() == b["loss"].keys()
    for key, value in a["loss"].items():
        torch.testing.assert_close(b["loss"][key], value, atol=ATOL, rtol=0, msg=key)
    for index, state in a["optimizer"]["state"].items():
        for name, value in state.items():
            other = b["optimizer"]["state"][index][name]
            torch.testing.assert_close(other, value, atol=ATOL, rtol=1e-4)
    for name, state in a["rng"].items():
        assert torch.equal(state, b["rng"][name]), name
    losses = [k for k in alone.metrics if k.startswith("loss_")]
    assert losses and member.metrics.keys() == alone.metrics.keys()
    for key in losses:
        assert member.metrics[key] == pytest.approx(alone.metrics[key], rel=1e-5, abs=1e-6)
    assert {k: v for k, v in a.items() if k not in ("loss", "optimizer", "rng", "policy")} == {
        k: v for k, v in b.items() if k not in ("loss", "optimizer", "rng", "policy")
    }


@pytest.mark.parametrize("learner", BATCHED_LEARNERS)
@pytest.mark.parametrize("fast", [False, True])
def test_members_equal_their_single_runs(data, learner, fast):
    config = _config(learner, fast=fast)
    kwargs = _kwargs(augment=_edas())
    runs = train_policies(data, config, seeds=[0, 1, 2], **kwargs)
    assert len(runs) == 3
    for seed, member in enumerate(runs):
        _assert_same_run(_single(data, config, seed, **kwargs), member)
    # Different seeds: different members.
    first, second = (r.checkpoint["loss"] for r in runs[:2])
    assert any(not torch.equal(first[k], second[k]) for k in first)


def test_one_member_equals_the_single_run(data):
    config = _config()
    (member,) = train_policies(data, config, seeds=[3], **_kwargs())
    _assert_same_run(_single(data, config, 3, **_kwargs()), member)


def test_variants_differ_per_member(data):
    """Members may differ in their augmentation and relabelling: each equals its own run."""
    configs = [_config(relabel_ratio=0.0), _config(relabel_ratio=0.5)]
    augments = [None, _edas()]
    runs = train_policies(data, configs, seeds=[0, 0], **_kwargs(augment=augments))
    for config, augment, member in zip(configs, augments, runs):
        _assert_same_run(_single(data, config, 0, **_kwargs(augment=augment)), member)


def test_each_member_its_own_data(data):
    """Members may train on datasets of their own (a sweep's seeds have one each)."""
    other = point_mass_dataset(2, steps=40)
    config = _config()
    runs = train_policies([data, other], config, seeds=[0, 1], **_kwargs(augment=_edas()))
    for seed, dataset, member in zip((0, 1), (data, other), runs):
        _assert_same_run(_single(dataset, config, seed, **_kwargs(augment=_edas())), member)


def test_members_of_other_shapes_are_refused(data):
    wider = data.clone()
    wider["velocity"] = torch.cat([wider["velocity"], wider["velocity"]], -1)
    wider["next", "velocity"] = torch.cat([wider["next", "velocity"]] * 2, -1)
    with pytest.raises(ValueError, match="member 1's networks differ from member 0's at"):
        train_policies([data, wider], _config(), seeds=[0, 1], **_kwargs())


def test_given_generators_are_each_members_own(data):
    config = _config()
    gens = [torch.Generator().manual_seed(s) for s in (10, 11)]
    runs = train_policies(data, config, seeds=[0, 1], generators=gens, **_kwargs())
    for seed, member in zip((0, 1), runs):
        alone = _single(data, config, seed, generator=torch.Generator().manual_seed(10 + seed),
                        **_kwargs())  # fmt: skip
        _assert_same_run(alone, member)


def test_global_generator_left_as_it_was(data):
    torch.manual_seed(123)
    before = torch.get_rng_state()
    train_policies(data, _config(), seeds=[0, 1], **_kwargs())
    assert torch.equal(torch.get_rng_state(), before)


def test_checkpoints_load_and_resume(data, tmp_path):
    config = _config()
    paths = [tmp_path / "a.pt", tmp_path / "b.pt"]
    runs = train_policies(data, config, seeds=[0, 1], checkpoints=paths, **_kwargs())
    batch = data[:7].float()
    for path, run in zip(paths, runs):
        saved = torch.load(path, weights_only=True)
        for policy in (load_policy(path), library_load_policy(saved["policy"])):
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                action = policy(batch.clone())["action"]
                assert torch.equal(action, run.policy(batch.clone())["action"])
    # train_policy continues a member's checkpoint as it continues its own.
    longer = _config(steps=9)
    resumed = train_policy(data, longer, resume=paths[1], **_kwargs())
    alone = _single(data, longer, 1, **_kwargs())
    for key, value in alone.checkpoint["loss"].items():
        torch.testing.assert_close(resumed.checkpoint["loss"][key], value, atol=ATOL, rtol=0)


@settings(
    max_examples=3, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.permutations([0, 1, 2]))
def test_a_member_does_not_depend_on_its_neighbours(data, order):
    """Stacked in any order, a seed's member is the same, bit for bit."""
    config = _config(steps=3)
    runs = dict(zip(order, train_policies(data, config, seeds=list(order), **_kwargs())))
    reference = train_policies(data, config, seeds=[0, 1, 2], **_kwargs())
    for seed in (0, 1, 2):
        a, b = reference[seed].checkpoint["loss"], runs[seed].checkpoint["loss"]
        assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize(
    ("config", "kwargs", "error", "match"),
    [
        (_config("iql"), {}, ValueError, "got learner='iql': train it with train_policy"),
        (_config(compile=True), {}, ValueError, "eager: got compile=True"),
        ([_config(), _config(lr=1e-3)], {}, ValueError, r"config\[1\]\.lr=0.001 differs"),
        ([_config()], {}, ValueError, r"one per seed \(2\), got 1"),
        (_config(), {"seeds": []}, ValueError, "seeds: at least one"),
        (_config(), {"augment": "ready"}, TypeError, r"augment\[0\] is a ready Equivariant"),
        (_config(), {"generators": [None]}, ValueError, r"generators: one, or one per seed"),
        (_config(), {"checkpoints": "run.pt"}, ValueError, r"checkpoints: one path per seed"),
    ],
)
def test_bad_input_is_refused(data, config, kwargs, error, match):
    if kwargs.get("augment") == "ready":
        kwargs = {**kwargs, "augment": _edas()(generator=torch.Generator())}
    kwargs = {"seeds": [0, 1], **kwargs}
    with pytest.raises(error, match=match):
        train_policies(data, config, **_kwargs(**kwargs))
