"""The examples' stages: bound fits as configured, and evaluation splits of matched difficulty."""

from __future__ import annotations

import functools
import inspect

import pytest
import torch

from torchrl_edas import CRRLoss, EquivariantAugment, certify_bounds
from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.dynamics import DynamicsModel
from torchrl_edas.experiments.config import EDASConfig
from torchrl_edas.experiments.evaluation import split_evaluators
from torchrl_edas.experiments.pipeline import (
    FittedBounds,
    Trained,
    Variant,
    calibrated_check,
    certify,
    fit_bounds,
    fit_dynamics,
    fit_ensemble,
    train_variants,
)
from torchrl_edas.experiments.stages import Stages
from torchrl_edas.experiments.tasks import PointMassTask, point_mass_dataset
from torchrl_edas.experiments.training import TrainConfig, load_policy
from torchrl_edas.learner import BoundLearner

KEYS = ["position", "velocity"]


@pytest.fixture(scope="module")
def data():
    return point_mass_dataset(2, steps=30, seed=0)


def fit(stages, data, *, learner=None, model=None, name="bounds"):
    model = model or DynamicsModel(state_keys=KEYS)
    model = fit_dynamics(stages, model, data, steps=5, seed=0, progress=False, name=f"{name}_f")
    learner = learner or BoundLearner(state_keys=KEYS)
    return model, fit_bounds(stages, learner, data, model, steps=5, seed=0, progress=False,
                             name=name)  # fmt: skip


def test_the_examples_lambda_e_is_the_learners_default():
    default = inspect.signature(BoundLearner).parameters["lambda_e"].default
    assert EDASConfig().lambda_e == default


def test_a_fitted_stage_resumes_to_the_same_typed_result(tmp_path, data):
    """A second call loads the stage: the same bounds and history, and the learner passed in
    is not fitted again (its weight would change what it learns)."""
    stages = Stages(tmp_path, {})
    _, first = fit(stages, data)
    learner = BoundLearner(state_keys=KEYS, lambda_e=10.0)
    _, again = fit(Stages(tmp_path, {}), data, learner=learner)
    assert isinstance(again, FittedBounds) and again.bounds == first.bounds
    assert again.history == first.history and learner.history == []
    _, other = fit(Stages(tmp_path / "other", {}), data, learner=learner)
    assert other.bounds != first.bounds


def test_the_model_and_learner_passed_are_the_ones_fitted(tmp_path, data):
    stages = Stages(tmp_path, {})
    scaled = DynamicsModel(state_keys=KEYS, scale_key="next_scale")
    model, out = fit(stages, data, model=scaled, name="relative",
                     learner=BoundLearner(state_keys=KEYS, objective="relative",
                                          scale_key="next_scale"))  # fmt: skip
    assert ("next_scale", "position") in model.out_keys
    plain, mean = fit(stages, data, name="mean")
    assert ("next_scale", "position") not in plain.out_keys
    assert out.bounds != mean.bounds
    assert sorted(stages.timings) == ["mean", "mean_f", "relative", "relative_f"]


def test_certify_returns_the_certificate_of_its_stage(tmp_path, data):
    stages = Stages(tmp_path, {})
    held_out = point_mass_dataset(1, steps=30, seed=1)
    model, learned = fit(stages, data)
    models = fit_ensemble(stages, model, data, size=2, steps=5, seed=0, progress=False)
    check = calibrated_check(models, held_out, data, state_keys=KEYS)
    certificate = certify(stages, lambda: certify_bounds(learned.bounds, held_out, check, seed=0))
    assert certificate.learned == learned.bounds
    again = certify(Stages(tmp_path, {}), lambda: 1 / 0)  # loaded, not computed
    assert again.to_dict() == certificate.to_dict() and len(models) == 2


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
    edas = functools.partial(EquivariantAugment, bounds, goal_keys={"goal": "position"})
    settings = {
        "edas": Variant(CRRLoss, augment=edas),
        "bc": Variant("bc", augment=edas, relabel_ratio=0.0),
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
    assert {n: t.evaluation for n, t in par.items()} == {n: t.evaluation for n, t in seq.items()}
    assert all(isinstance(t, Trained) for t in (*par.values(), *seq.values()))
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
    broken = functools.partial(EquivariantAugment, bounds, goal_keys={"no_such_goal": "position"})
    variants = {"fine": Variant(), "broken": Variant(augment=broken)}
    with pytest.raises(RuntimeError, match=r"(?s)variant 'broken' failed.*no_such_goal"):
        train_variants(
            Stages(tmp_path, {}), data, variants, {}, workers=2,
            training=TrainConfig(steps=2, batch_size=8, num_cells=(8,)),
            in_keys=["position", "velocity", "goal"], goal_keys={"goal": "position"},
            progress=False,
        )  # fmt: skip


def test_each_variant_trains_on_its_own_augmentation_and_returns_its_policy(tmp_path, data):
    """The factory gets the buffer's generator (two runs are bit-identical); a ready
    transform is used as it is; the returned policy is the checkpoint's."""
    task = PointMassTask()
    bounds = TranslationBounds(
        {"position": ([-0.5, -0.5], [0.5, 0.5]), "velocity": ([0.0] * 2,) * 2}
    )
    seen = []

    def factory(generator):
        seen.append(generator)
        return EquivariantAugment(bounds, goal_keys={"goal": "position"}, generator=generator)

    ready = EquivariantAugment(bounds, goal_keys={"goal": "position"})
    training = TrainConfig(steps=3, batch_size=8, num_cells=(8,))
    evaluators = split_evaluators(task, episodes=2, steps=200, seed=0)
    out = {}
    for folder in ("a", "b"):
        out[folder] = train_variants(
            Stages(tmp_path / folder, {}), data,
            {"none": Variant(), "edas": Variant(augment=factory), "ready": Variant(augment=ready)},
            evaluators, training=training, in_keys=["position", "velocity", "goal"],
            goal_keys={"goal": "position"}, reward_fn=task.reward, progress=False,
        )  # fmt: skip
    assert len(seen) == 2 and all(isinstance(g, torch.Generator) for g in seen)
    loss = {n: t.checkpoint["loss"] for n, t in out["a"].items()}
    assert all(
        torch.equal(v, out["b"]["edas"].checkpoint["loss"][k]) for k, v in loss["edas"].items()
    )
    for translated in ("edas", "ready"):
        assert not all(torch.equal(v, loss["none"][k]) for k, v in loss[translated].items())
    trained = out["a"]["edas"]
    probe = data[:4].float()
    assert torch.equal(
        trained.policy(probe.clone())["loc"], load_policy(trained.checkpoint)(probe.clone())["loc"]
    )
