"""The examples' stages: bound fits as configured, and evaluation splits of matched difficulty."""

from __future__ import annotations

import inspect

import pytest
import torch

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.experiments.evaluation import split_evaluators
from torchrl_edas.experiments.pipeline import Variant, learn_bounds, train_variants
from torchrl_edas.experiments.stages import Stages
from torchrl_edas.experiments.tasks import PointMassTask, point_mass_dataset
from torchrl_edas.experiments.training import TrainConfig
from torchrl_edas.learner import BoundLearner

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


class _Recorder:
    def __init__(self):
        self.calls = []

    def log_scalar(self, name, value, step=None):
        self.calls.append((name, value, step))


def test_variants_in_worker_processes_match_one_after_another(tmp_path, data):
    """Same policies and metrics (each stage seeds itself, each worker has its own copies of
    the evaluation envs), and the parent learns every stage's timing and metric."""
    task = PointMassTask()
    bounds = TranslationBounds(
        {"position": ([-0.1, -0.1], [0.1, 0.1]), "velocity": ([0.0] * 2,) * 2}
    )
    settings = {
        "edas": Variant(bounds=bounds),
        "bc": Variant(bounds=bounds, learner="bc", relabel_ratio=0.0),
    }
    training = TrainConfig(steps=4, batch_size=8, num_cells=(8,), relabel_ratio=0.5)
    evaluators = split_evaluators(task, episodes=2, steps=200, seed=0)
    runs = {}
    for workers in (1, 2):
        stages, logger = Stages(tmp_path / str(workers), {}), _Recorder()
        variants = train_variants(
            stages, data, settings, evaluators, training=training, logger=logger,
            workers=workers, in_keys=["position", "velocity", "goal"],
            goal_keys={"goal": "position"}, reward_fn=task.reward, progress=False,
        )  # fmt: skip
        policies = {n: torch.load(tmp_path / str(workers) / "stages" / f"train_{n}" / "result.pt",
                                  weights_only=True)["loss"] for n in settings}  # fmt: skip
        runs[workers] = variants, policies, stages, sorted(c[0] for c in logger.calls)
    (seq, seq_policies, seq_stages, seq_logged), (par, par_policies, par_stages, par_logged) = (
        runs[1],
        runs[2],
    )
    assert par == seq
    for name, state in seq_policies.items():
        assert all(torch.equal(state[k], par_policies[name][k]) for k in state)
    assert list(par_stages.timings) == list(seq_stages.timings)
    stage_names = sorted(f"{stage}_{name}" for name in settings for stage in ("train", "eval"))
    assert sorted(par_stages.timings) == stage_names
    assert par_stages.resumed == seq_stages.resumed == []
    assert par_logged == seq_logged and "edas/loss_actor" in par_logged


def test_a_train_seed_reseeds_the_policies_and_nothing_else(tmp_path, data):
    """Same train_seed, same policy; another (or None), another policy; the evaluation
    episodes (seeded apart) are the same, so policies of different train seeds pair."""
    task = PointMassTask()
    training = TrainConfig(steps=3, batch_size=8, num_cells=(8,), relabel_ratio=0.5)
    evaluators = split_evaluators(task, episodes=2, steps=200, seed=0)
    policies = {}
    for folder, train_seed in (("a", None), ("b", 7), ("c", 7), ("d", 8)):
        train_variants(
            Stages(tmp_path / folder, {}), data, {"none": Variant()}, evaluators,
            training=training, train_seed=train_seed, in_keys=["position", "velocity", "goal"],
            goal_keys={"goal": "position"}, reward_fn=task.reward, progress=False,
        )  # fmt: skip
        result = tmp_path / folder / "stages" / "train_none" / "result.pt"
        policies[folder] = torch.load(result, weights_only=True)["loss"]

    def same(a, b):
        return all(torch.equal(policies[a][k], policies[b][k]) for k in policies[a])

    assert same("b", "c") and not same("a", "b") and not same("b", "d")
    with pytest.raises(ValueError, match="train_seed must be an int or None, got '7'"):
        train_variants(
            Stages(tmp_path / "e", {}), data, {}, {}, training=training, in_keys=[],
            train_seed="7",
        )  # fmt: skip


def test_workers_must_be_a_positive_int(tmp_path, data):
    with pytest.raises(ValueError, match="workers must be a positive int, got 0"):
        train_variants(
            Stages(tmp_path, {}), data, {}, {}, training=TrainConfig(), in_keys=[], workers=0
        )


def test_a_failing_variant_in_a_worker_names_itself(tmp_path, data):
    """An error inside a forked worker reaches the parent with the variant's name and the
    worker's traceback, and the other workers are stopped."""
    bounds = TranslationBounds({"position": ([-0.1, -0.1], [0.1, 0.1])})
    variants = {"fine": Variant(), "broken": Variant(bounds=bounds)}
    with pytest.raises(RuntimeError, match=r"(?s)variant 'broken' failed.*no_such_goal"):
        train_variants(
            Stages(tmp_path, {}), data, variants, {}, workers=2,
            training=TrainConfig(steps=2, batch_size=8, num_cells=(8,)),
            in_keys=["position", "velocity", "goal"], goal_keys={"no_such_goal": "position"},
            progress=False,
        )  # fmt: skip
