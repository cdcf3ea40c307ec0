"""Evaluation: the scripted controller succeeds on train and test goals, a random policy fails;
every task's evaluator is a GoalEvaluator (the protocol), with two named success definitions."""

import pytest
import torch
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torchrl.collectors import RandomPolicy
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_edas.experiments.evaluation import (
    SUCCESS_DEFINITIONS,
    GoalEnvEvaluator,
    GoalEvaluator,
    evaluate_splits,
    split_evaluators,
)
from torchrl_edas.experiments.tasks import (
    MazeEvaluator,
    MazeTask,
    PointMassTask,
    ReacherTask,
    maze_split_evaluators,
    ogbench_task_evaluator,
    scripted_policy,
)

TASKS = [PointMassTask(), ReacherTask()]


def _goals(task, split, n=20):
    return task.sample_goals(n, split=split, generator=torch.Generator().manual_seed(3))


@pytest.mark.parametrize("split", ["train", "test"])
@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.domain)
def test_scripted_succeeds_random_fails(task, split):
    evaluator = GoalEnvEvaluator(task, _goals(task, split), steps=300, seed=1)
    scripted = evaluator(scripted_policy(task))
    assert scripted["success_rate"] >= 0.95 and scripted["normalized_return"] >= 0.95
    random = evaluator(RandomPolicy(evaluator.env.action_spec))
    assert random["success_rate"] <= 0.3 and random["normalized_return"] <= 0.3
    for result in (scripted, random):
        normalized = result["episodes"]["normalized_return"]
        assert ((normalized >= 0) & (normalized <= 1)).all()


def test_point_mass_test_goals_far_from_centre():
    goals = _goals(PointMassTask(), "test", n=500)
    assert goals.norm(dim=-1).min() >= 0.1 and goals.abs().max() <= 0.25


class _Stalled(nn.Module):
    """Zero action for the first `delay` steps, then the scripted controller."""

    def __init__(self, task, delay):
        super().__init__()
        self.task, self.delay, self.t = task, delay, 0

    def forward(self, position, velocity, goal):
        self.t += 1
        action = self.task.scripted_action(position, velocity, goal)
        return action * 0 if self.t <= self.delay else action


def test_normalized_return_is_return_over_scripted_return():
    task = PointMassTask()
    evaluator = GoalEnvEvaluator(task, _goals(task, "test", n=8), steps=300)
    stalled = TensorDictModule(
        _Stalled(task, delay=50), in_keys=["position", "velocity", "goal"], out_keys=["action"]
    )
    episodes = evaluator(stalled)["episodes"]
    expected = episodes["return"] / episodes["reference_return"]
    torch.testing.assert_close(episodes["normalized_return"], expected)
    assert (expected < 1).all() and (expected > 0).all()
    # a second call starts from the same states: the evaluator is reusable
    again = evaluator(scripted_policy(task))["episodes"]
    torch.testing.assert_close(again["return"], episodes["reference_return"])


def test_deterministic_actions_are_used():
    """A stochastic actor gives the same episodes twice: its deterministic action is used."""
    task = PointMassTask()
    evaluator = GoalEnvEvaluator(task, _goals(task, "test", n=4), steps=300)
    net = TensorDictModule(
        lambda p, v, g: (task.scripted_action(p, v, g), torch.ones_like(p)),
        in_keys=["position", "velocity", "goal"],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        net,
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        default_interaction_type=InteractionType.RANDOM,
    )
    first, second = (evaluator(actor)["episodes"] for _ in range(2))
    torch.testing.assert_close(first["final_distance"], second["final_distance"])
    sampled = evaluator.env.rollout(20, actor)["action"]
    assert not torch.equal(sampled, evaluator.env.rollout(20, actor)["action"])


def test_unreachable_goal_is_an_error():
    task = PointMassTask()
    with pytest.raises(ValueError, match="never reaches goals"):
        GoalEnvEvaluator(task, torch.full((2, 2), 0.25, dtype=torch.float64), steps=3)


def test_bad_goal_shape_is_an_error():
    with pytest.raises(ValueError, match="goals must be"):
        GoalEnvEvaluator(PointMassTask(), torch.zeros(3, 4))


def test_float32_network_policy_runs():
    """A float32 network sees float32 observations: the evaluator casts at the edge."""
    task = PointMassTask()
    evaluator = GoalEnvEvaluator(task, _goals(task, "test", n=4), steps=300)
    torch.manual_seed(0)
    net = TensorDictModule(
        lambda p, v, g: torch.tanh(linear(torch.cat([p, v, g], -1))),
        in_keys=["position", "velocity", "goal"],
        out_keys=["action"],
    )
    linear = nn.Linear(6, 2)
    result = evaluator(net)
    assert result["normalized_return"] == pytest.approx(
        result["episodes"]["normalized_return"].double().mean().item()
    )
    assert evaluator.env.reset()["position"].dtype == torch.float32


class _ReachThenLeave(nn.Module):
    """The scripted controller for the first `reach` steps, then full force toward the other
    side of the arena (test goals are off-centre)."""

    def __init__(self, task, reach):
        super().__init__()
        self.task, self.reach, self.t = task, reach, 0

    def forward(self, position, velocity, goal):
        self.t += 1
        action = self.task.scripted_action(position, velocity, goal)
        return action if self.t <= self.reach else -torch.sign(goal).to(action.dtype)


def test_success_is_the_last_step_and_any_step_has_its_own_name():
    task = PointMassTask()
    evaluator = GoalEnvEvaluator(task, _goals(task, "test", n=6), steps=450)
    leave = TensorDictModule(
        _ReachThenLeave(task, reach=300), in_keys=["position", "velocity", "goal"],
        out_keys=["action"],
    )  # fmt: skip
    result = evaluator(leave)
    episodes = result["episodes"]
    assert episodes["success_any"].all() and not episodes["success_final"].any()
    assert torch.equal(episodes["success"], episodes["success_final"])
    assert evaluator.success_definition == "final"
    assert (result["success_rate"], result["success_any_rate"]) == (0.0, 1.0)
    out = evaluate_splits(scripted_policy(task), {"test": evaluator})["test"]
    assert (out["success"], out["success_final"], out["success_any"]) == (1.0, 1.0, 1.0)


def _every_evaluator():
    """One evaluator of each kind each task has: {name: builder}."""
    maze = MazeTask("PointMaze_UMaze-v3")
    return {
        "point_mass": lambda: GoalEnvEvaluator(PointMassTask(), _goals(PointMassTask(), "test", 3)),
        "reacher": lambda: GoalEnvEvaluator(ReacherTask(), _goals(ReacherTask(), "test", 3)),
        "point_mass_splits": lambda: split_evaluators(
            PointMassTask(), episodes=2, steps=200, test_starts="matched"
        )["test"],
        "maze": lambda: MazeEvaluator(maze, maze.sample_goals(2, split="test"), steps=200),
        "maze_splits": lambda: maze_split_evaluators(maze, episodes=2, steps=200)["test"],
        "ogbench_tasks": lambda: ogbench_task_evaluator(
            MazeTask("pointmaze-medium-navigate-v0"), steps=400
        ),
    }


@pytest.mark.parametrize("name", list(_every_evaluator()))
def test_every_tasks_evaluator_satisfies_the_protocol(name):
    evaluator = _every_evaluator()[name]()
    assert isinstance(evaluator, GoalEvaluator)
    n = len(evaluator.reference_return)
    assert evaluator.initial.batch_size == (n,)
    assert evaluator.start_distance.shape == (n,)
    assert evaluator.start_distance.dtype == torch.float64
    assert (evaluator.start_distance > 0).all()
    assert evaluator.success_definition in SUCCESS_DEFINITIONS
    evaluator.close()


def test_an_evaluator_without_start_distance_is_not_one():
    class NoStarts:  # what MazeEvaluator was: no initial, no start_distance
        reference_return = torch.ones(2)
        success_definition = "any"

        def __call__(self, policy):
            return {}

        def close(self):
            pass

    assert not isinstance(NoStarts(), GoalEvaluator)


def test_no_name_of_the_evaluation_module_shadows_one_of_torchrls():
    """A user imports TorchRL's collectors (its Evaluator among them) beside the lab's."""
    import torchrl.collectors
    import torchrl.trainers

    from torchrl_edas.experiments import evaluation

    theirs = set(dir(torchrl.collectors)) | set(dir(torchrl.trainers))
    assert not set(evaluation.__all__) & theirs
