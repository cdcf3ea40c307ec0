"""The lab's training entry point: learners by name, TorchRL losses, the loop."""

from __future__ import annotations

import dataclasses
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_edas import TranslationBounds
from torchrl_edas.experiments.training import LEARNERS, TrainConfig, make_loss, train_policy

KEYS = ["position", "velocity", "goal"]


def batch(n: int = 64, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    position = 0.3 * torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.15
    velocity = 0.05 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    action = torch.rand(n, 2, generator=g) * 2 - 1
    goal = torch.zeros(n, 2, dtype=torch.float64)
    reward = -(position - goal).norm(dim=-1, keepdim=True)
    false = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {
            "position": position,
            "velocity": velocity,
            "goal": goal,
            "action": action,
            "next": {
                "position": position + 0.01 * action.double(),
                "velocity": velocity,
                "goal": goal,
                "reward": reward,
                "done": false,
                "terminated": false,
            },
        },
        [n],
    )


def test_behaviour_cloning_trains_the_actor_alone_on_float64_data():
    """``learner="bc"`` is TorchRL's BCLoss: no critic, no target update, no warning, and
    the policy learns the data's action law."""
    data = batch(512)
    data["action"] = (-5.0 * data["position"]).float()
    config = TrainConfig(learner="bc", num_cells=(32,), batch_size=64, lr=3e-3)

    def error(actor) -> float:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return (actor(data.float())["action"] - data["action"]).abs().mean().item()

    torch.manual_seed(0)
    untrained = error(
        train_policy(data, dataclasses.replace(config, steps=1), in_keys=KEYS, progress=False)
    )
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        trained = train_policy(
            data, dataclasses.replace(config, steps=400), in_keys=KEYS, progress=False
        )
    assert trained.__class__.__name__ == "ProbabilisticActor"
    assert error(trained) < 0.1 < untrained


@pytest.mark.parametrize("learner", LEARNERS)
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_every_learner_trains_on_translated_float64_batches(learner):
    data = batch(256)
    bounds = TranslationBounds({"position": ([-0.5, -0.5], [0.5, 0.5])})
    config = TrainConfig(learner=learner, steps=3, batch_size=16, num_cells=(8,))
    torch.manual_seed(0)
    before = make_loss(data, config, in_keys=KEYS, goal_keys={"goal": "position"})[1]
    torch.manual_seed(0)
    policy = train_policy(
        data,
        config,
        in_keys=KEYS,
        bounds=bounds,
        goal_keys={"goal": "position"},
        generator=torch.Generator().manual_seed(0),
        progress=False,
    )
    # The same initialization, then trained: the parameters moved, and stayed finite.
    moved = [not torch.equal(p, q) for p, q in zip(before.parameters(), policy.parameters())]
    assert any(moved)
    assert all(torch.isfinite(p).all() for p in policy.parameters())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = policy(data.float())["action"]
    assert action.shape == (256, 2) and bool(action.abs().le(1).all())


def test_learner_is_chosen_by_name_and_checked():
    with pytest.raises(ValueError, match=r"learner must be one of .*'crr'.*got 'sac'"):
        TrainConfig(learner="sac")
    with pytest.raises(ValueError, match="relabel_ratio must be in"):
        TrainConfig(relabel_ratio=1.5)


def test_relabelling_without_a_reward_function_is_refused():
    config = TrainConfig(steps=1, batch_size=8, num_cells=(8,), relabel_ratio=0.5)
    with pytest.raises(ValueError, match="relabel_ratio > 0 needs the task's reward_fn"):
        train_policy(batch(), config, in_keys=KEYS, progress=False)
