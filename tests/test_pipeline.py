"""The examples' stages: bound fits as configured, and evaluation splits of matched difficulty."""

from __future__ import annotations

import inspect

import pytest
import torch

from torchrl_edas.experiment import Stages
from torchrl_edas.learner import BoundLearner
from torchrl_edas.pipeline import learn_bounds, split_evaluators
from torchrl_edas.tasks import PointMassTask, point_mass_dataset

KEYS = ["position", "velocity"]


@pytest.fixture(scope="module")
def data():
    return point_mass_dataset(2, steps=30, seed=0)


def fit(tmp_path, data, **kwargs):
    stages = Stages(tmp_path, {})
    return learn_bounds(
        stages, data, state_keys=KEYS, dynamics_steps=5, bound_steps=5, progress=False, **kwargs
    )


def test_unset_lambda_e_is_the_learners_default(tmp_path, data):
    default = inspect.signature(BoundLearner).parameters["lambda_e"].default
    unset = fit(tmp_path / "a", data, ablation=None)["bounds"]
    given = fit(tmp_path / "b", data, ablation=None, lambda_e=default)["bounds"]
    other = fit(tmp_path / "c", data, ablation=None, lambda_e=10 * default)["bounds"]
    assert unset == given
    assert unset != other


def test_scale_key_reaches_model_and_learner(tmp_path, data):
    out = fit(tmp_path, data, ablation=None, scale_key="next_scale", objective="relative")
    assert ("next_scale", "position") in out["model"].out_keys
    plain = fit(tmp_path / "plain", data, ablation=None, objective="relative")
    assert ("next_scale", "position") not in plain["model"].out_keys
    assert out["bounds"] != plain["bounds"]


def test_prefix_gives_a_second_fit_its_own_stages(tmp_path, data):
    stages = Stages(tmp_path, {})
    for prefix in ("", "mean_"):
        learn_bounds(
            stages, data, state_keys=KEYS, dynamics_steps=5, bound_steps=3, progress=False,
            prefix=prefix, ablation=None,
        )  # fmt: skip
    assert sorted(stages.timings) == ["bounds", "dynamics", "mean_bounds", "mean_dynamics"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matched_test_starts_repeat_the_train_distances_inside_the_arena(seed):
    task = PointMassTask()
    split = split_evaluators(task, episodes=100, steps=300, seed=seed, test_starts="matched")
    assert list(split) == ["train", "test", "test_uniform"]
    train, test, uniform = (split[s].initial.to(torch.float64) for s in split)
    gap = {name: (e["position"] - e["goal"]).norm(dim=-1) for name, e in
           {"train": train, "test": test, "uniform": uniform}.items()}  # fmt: skip
    torch.testing.assert_close(gap["test"], gap["train"], atol=1e-6, rtol=0)
    assert (test["position"].abs() <= task.start_range + 1e-6).all()
    assert not torch.equal(test["goal"], train["goal"])
    # The uniform starts are the longer journeys the matched split replaces.
    assert gap["uniform"].mean() > gap["train"].mean() + 0.05
    plain = split_evaluators(task, episodes=100, steps=300, seed=seed)
    assert torch.equal(plain["test"].initial["position"], uniform["position"])


def test_matched_starts_need_a_box_of_starts():
    class NoBox:
        pass

    with pytest.raises(ValueError, match="start_range"):
        split_evaluators(NoBox(), episodes=2, steps=10, test_starts="matched")
    with pytest.raises(ValueError, match="test_starts"):
        split_evaluators(PointMassTask(), episodes=2, steps=10, test_starts="mirrored")
