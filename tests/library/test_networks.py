"""The library's goal-conditioned networks: inputs standardized, goals as their state."""

from __future__ import annotations

import pytest
import torch
from _synthetic import point_batch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from torchrl_edas.networks import (
    Standardized,
    goal_conditioned_actor,
    goal_conditioned_qvalue,
    goal_conditioned_value,
    input_statistics,
    standardize_inputs,
)


def batch(n: int = 64, seed: int = 0) -> TensorDict:
    return point_batch(n, seed)


def test_goal_takes_its_states_statistics():
    data = batch()
    loc, scale = input_statistics(
        data, ["position", "velocity", "goal"], goal_keys={"goal": "position"}
    )
    pos, vel = data["position"], data["velocity"]
    torch.testing.assert_close(loc, torch.cat([pos.mean(0), vel.mean(0), pos.mean(0)]).float())
    torch.testing.assert_close(scale, torch.cat([pos.std(0), vel.std(0), pos.std(0)]).float())


def test_goal_of_some_coordinates_of_a_flat_state():
    data = batch()
    data["observation"] = torch.cat([data["position"], data["velocity"]], -1)
    loc, scale = input_statistics(
        data, ["observation", "goal"], goal_keys={"goal": ("observation", [0, 1])}
    )
    torch.testing.assert_close(loc[4:], data["position"].mean(0).float())
    torch.testing.assert_close(scale[4:], data["position"].std(0).float())
    # The same coordinates as a slice, as EquivariantAugment's goal_keys accept them.
    by_slice = input_statistics(
        data, ["observation", "goal"], goal_keys={"goal": ("observation", slice(0, 2))}
    )
    torch.testing.assert_close(by_slice, (loc, scale))


def test_constant_feature_keeps_scale_one():
    # The dataset's only goal, with no goal_keys to borrow a scale from.
    loc, scale = input_statistics(batch(), ["goal"])
    assert loc.tolist() == [0.0, 0.0]
    assert scale.tolist() == [1.0, 1.0]


def test_goal_feature_count_must_match_its_state():
    with pytest.raises(ValueError, match=r"'goal' \(2 features\) to 'velocity'.*1 features"):
        input_statistics(batch(), ["goal"], goal_keys={"goal": ("velocity", [0])})


def test_integer_input_is_refused():
    data = batch()
    data["count"] = torch.zeros(64, 1, dtype=torch.long)
    with pytest.raises(TypeError, match=r"'count' has dtype torch\.int64"):
        input_statistics(data, ["count"])


def test_standardized_validates_its_statistics():
    with pytest.raises(ValueError, match="1-D of one shape"):
        Standardized(torch.nn.Identity(), torch.zeros(2), torch.ones(3))
    with pytest.raises(ValueError, match="scale must be > 0"):
        Standardized(torch.nn.Identity(), torch.zeros(2), torch.tensor([1.0, 0.0]))
    net = Standardized(torch.nn.Identity(), torch.zeros(3), torch.ones(3))
    with pytest.raises(ValueError, match="2 input features, but the statistics have 3"):
        net(torch.zeros(1, 2))


def test_statistics_travel_with_the_network():
    net = Standardized(torch.nn.Identity(), torch.tensor([1.0]), torch.tensor([2.0]))
    assert set(net.state_dict()) == {"loc", "scale"}
    assert net.to(torch.float64).loc.dtype == torch.float64


@settings(max_examples=50, deadline=None)
@given(
    u=st.lists(st.floats(-0.3, 0.3), min_size=2, max_size=2),
    seed=st.integers(0, 2**16),
)
def test_translation_shifts_state_and_goal_features_alike(u, seed):
    """Standardized features of position and goal move together: goal - position is kept."""
    data = batch(seed=seed)
    data["goal"] = data["position"] + 0.01
    loc, scale = input_statistics(data, ["position", "goal"], goal_keys={"goal": "position"})
    net = Standardized(torch.nn.Identity(), loc.double(), scale.double())
    offset = torch.tensor(u, dtype=torch.float64)
    before = net(data["position"], data["goal"])
    after = net(data["position"] + offset, data["goal"] + offset)
    torch.testing.assert_close(after[:, 2:] - after[:, :2], before[:, 2:] - before[:, :2])


@pytest.mark.parametrize("normalize", [True, False])
def test_networks_standardize_unless_asked_not_to(normalize):
    data = batch()
    keys = ["position", "velocity", "goal"]
    kwargs = {"in_keys": keys, "num_cells": (8,), "normalize": normalize}
    actor = goal_conditioned_actor(data, goal_keys={"goal": "position"}, **kwargs)
    qvalue = goal_conditioned_qvalue(data, goal_keys={"goal": "position"}, **kwargs)
    actor_net = actor.module[0].module[0].module
    assert isinstance(actor_net, Standardized) == normalize
    assert isinstance(qvalue.module, Standardized) == normalize
    if normalize:
        loc, scale = input_statistics(data, keys, goal_keys={"goal": "position"})
        torch.testing.assert_close(actor_net.loc, loc)
        # The critic's action input enters as it is.
        torch.testing.assert_close(qvalue.module.loc, torch.cat([loc, torch.zeros(2)]))
        torch.testing.assert_close(qvalue.module.scale, torch.cat([scale, torch.ones(2)]))
    td = data.float()
    assert actor(td)["action"].shape == (64, 2)
    assert qvalue(td)["state_action_value"].shape == (64, 1)


def test_statistics_survive_the_losss_critic_ensemble_and_targets():
    """CRRLoss re-initialises its critic members and copies targets: the statistics stay."""
    from torchrl_edas import CRRLoss

    data = batch()
    keys = ["position", "velocity", "goal"]
    kwargs = {"in_keys": keys, "num_cells": (8,), "goal_keys": {"goal": "position"}}
    loss = CRRLoss(goal_conditioned_actor(data, **kwargs), goal_conditioned_qvalue(data, **kwargs))
    loc, scale = input_statistics(data, keys, goal_keys={"goal": "position"})
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        assert params["module", "scale"].shape == (2, 8)
        torch.testing.assert_close(params["module", "loc"][1], torch.cat([loc, torch.zeros(2)]))
        torch.testing.assert_close(params["module", "scale"][1], torch.cat([scale, torch.ones(2)]))
    weights = loss.qvalue_network_params["module", "net", "0", "weight"]
    assert not torch.equal(weights[0], weights[1])


def test_deterministic_actor_and_value_network_standardize_their_inputs():
    data = batch()
    keys = ["position", "velocity", "goal"]
    kwargs = {"in_keys": keys, "num_cells": (8,), "goal_keys": {"goal": "position"}}
    loc, scale = input_statistics(data, keys, goal_keys={"goal": "position"})
    policy = goal_conditioned_actor(data, deterministic=True, **kwargs)
    value = goal_conditioned_value(data, **kwargs)
    for net in (policy[0].module, value.module):
        assert isinstance(net, Standardized)
        torch.testing.assert_close(net.loc, loc)
        torch.testing.assert_close(net.scale, scale)
    td = data.float()
    action = policy(td)["action"]
    assert action.shape == (64, 2) and bool(action.abs().lt(1).all())
    assert value(td)["state_value"].shape == (64, 1)


def test_standardize_inputs_wraps_a_torchrl_network_and_keeps_the_action_raw():
    """A TorchRL ValueOperator on (position, velocity, goal, action): the same MLP, fed
    ``(x - loc) / scale`` with the goal scaled like the position, the action as it is."""
    from torchrl.modules import MLP, ValueOperator

    data = batch(256).float()
    keys = ["position", "velocity", "goal", "action"]
    critic = ValueOperator(MLP(in_features=8, out_features=1, num_cells=[16]), in_keys=keys)
    wrapped = standardize_inputs(critic, data, goal_keys={"goal": "position"})
    assert wrapped.in_keys == critic.in_keys and wrapped.out_keys == critic.out_keys
    pos = data["position"]
    by_hand = critic.module(
        (pos - pos.mean(0)) / pos.std(0),
        (data["velocity"] - data["velocity"].mean(0)) / data["velocity"].std(0),
        (data["goal"] - pos.mean(0)) / pos.std(0),
        data["action"],
    )
    torch.testing.assert_close(wrapped(data.clone())["state_action_value"], by_hand)
    state = wrapped.state_dict()  # the statistics are saved with the network
    assert {"module.loc", "module.scale"} <= set(state)
    with pytest.raises(TypeError, match="TensorDictModule around an nn"):
        standardize_inputs(critic.module, data)
