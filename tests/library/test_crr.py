"""CRRLoss: keys, the exact weighting, targets, TorchRL's traps, and one-step behaviour."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from offline_nets import make_actor, make_qvalue
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import HardUpdate, SoftUpdate

from torchrl_edas import CRRLoss

OBS, ACT = 3, 2
# The losses here are called without a target updater on purpose.
pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


def _batch(
    n=16,
    *,
    obs_key="observation",
    action_key="action",
    reward_key="reward",
    done_key="done",
    terminated_key="terminated",
    dtype=torch.float32,
    seed=0,
):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            obs_key: torch.randn(n, OBS, generator=g),
            action_key: torch.rand(n, ACT, generator=g) * 2 - 1,
            ("next", obs_key): torch.randn(n, OBS, generator=g),
            ("next", reward_key): torch.randn(n, 1, generator=g),
            ("next", done_key): torch.zeros(n, 1, dtype=torch.bool),
            ("next", terminated_key): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )


def _loss(**kwargs):
    torch.manual_seed(0)
    actor = make_actor(["observation"], OBS, ACT, cells=16)
    qvalue = make_qvalue(["observation"], OBS, ACT, cells=16)
    return CRRLoss(actor, qvalue, **kwargs)


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("beta", 0.0),
        ("max_weight", -1.0),
        ("n_action_samples", 0),
        ("num_qvalue_nets", 1.5),
        ("advantage_type", "median"),
        ("weight_type", "softmax"),
        ("loss_function", "huber"),
        ("reduction", "avg"),
        ("action_eps", 1.0),
    ],
)
def test_bad_hyperparameters_raise_naming_them(name, value):
    with pytest.raises(ValueError, match=name):
        _loss(**{name: value})


def test_actor_without_distribution_raises():
    actor = TensorDictModule(torch.nn.Linear(OBS, ACT), ["observation"], ["action"])
    qvalue = make_qvalue(["observation"], OBS, ACT)
    with pytest.raises(TypeError, match="get_dist"):
        CRRLoss(actor, qvalue)


def test_forward_outputs_and_gradients():
    loss = _loss()
    data = _batch()
    torch.manual_seed(1)
    out = loss(data)
    assert set(out.keys()) == set(loss.out_keys)
    assert all(v.shape == () and torch.isfinite(v) for v in out.values())
    assert all(not v.requires_grad for k, v in out.items() if not k.startswith("loss_"))
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    for params in (loss.actor_network_params, loss.qvalue_network_params):
        grads = [p.grad for p in params.values(True, True)]
        assert all(g is not None and torch.isfinite(g).all() for g in grads)
        assert any(g.abs().sum() > 0 for g in grads)
    # The priority is each element's worst critic's |Q - y| (the same target action draw).
    torch.manual_seed(1)
    _, critic = loss.qvalue_loss(data)
    errors = critic["td_error"]
    assert errors.shape == (2, 16) and (errors[0] != errors[1]).all()
    torch.testing.assert_close(data["td_error"], errors.amax(0), rtol=0, atol=0)


def test_the_callers_batch_gains_only_the_priority_key():
    loss, data = _loss(), _batch()
    before = data.clone()
    loss(data)
    loss.actor_loss(data)
    loss.qvalue_loss(data)
    assert set(data.keys(True, True)) == {*before.keys(True, True), "td_error"}
    torch.testing.assert_close(data.exclude("td_error"), before)


def test_actor_loss_and_qvalue_loss_return_loss_and_metadata():
    loss = _loss(num_qvalue_nets=3, reduction="none")
    data = _batch(8)
    loss_actor, meta_actor = loss.actor_loss(data)
    loss_q, meta_q = loss.qvalue_loss(data)
    assert loss_actor.shape == loss_q.shape == (8,)
    assert {k: v.shape for k, v in meta_actor.items()} == {k: (8,) for k in meta_actor}
    assert meta_q["td_error"].shape == meta_q["pred_value"].shape == (3, 8)
    assert meta_q["target_value"].shape == (8,)


def test_set_keys_remaps_every_key():
    keys = {
        "action": "act",
        "reward": "rew",
        "done": "fin",
        "terminated": "term",
        "state_action_value": "q",
        "priority": "prio",
    }
    torch.manual_seed(0)
    actor = make_actor(["obs"], OBS, ACT, action_key="act", cells=16)
    qvalue = make_qvalue(["obs"], OBS, ACT, action_key="act", out_key="q", cells=16)
    loss = CRRLoss(actor, qvalue)
    loss.set_keys(**{k: v for k, v in keys.items()})
    loss.make_value_estimator(gamma=0.5)
    data = _batch(
        obs_key="obs", action_key="act", reward_key="rew", done_key="fin", terminated_key="term"
    )
    assert set(loss.in_keys) == {
        "act",
        "obs",
        ("next", "obs"),
        ("next", "rew"),
        ("next", "fin"),
        ("next", "term"),
    }
    out = loss(data)
    assert torch.isfinite(out["loss_qvalue"]) and "prio" in data
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(observation="obs")
    # The remapped batch lacks the default keys: the default loss must not find them.
    with pytest.raises(KeyError):
        _loss()(data)


class _ConstantPolicy(torch.nn.Module):
    """TanhNormal parameters that ignore the observation."""

    def __init__(self, mean: float, scale: float):
        super().__init__()
        self.loc = torch.nn.Parameter(torch.full((ACT,), math.atanh(mean)))
        self.scale = torch.nn.Parameter(torch.full((ACT,), scale))

    def forward(self, obs):
        shape = (*obs.shape[:-1], ACT)
        return self.loc.expand(shape), self.scale.expand(shape)


def _constructed_loss(slope: float, *, mean=0.2, scale=1e-5, **kwargs):
    """Q(s, a) = slope * a_0 for both critics and a near-deterministic policy at ``mean``."""
    actor = ProbabilisticActor(
        TensorDictModule(_ConstantPolicy(mean, scale), ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
    )
    linear = MLP(in_features=OBS + ACT, out_features=1, depth=0)
    with torch.no_grad():
        linear[0].weight.zero_()
        linear[0].weight[0, OBS] = slope
        linear[0].bias.zero_()
    qvalue = ValueOperator(linear, in_keys=["observation", "action"])
    return CRRLoss(actor, [qvalue, copy.deepcopy(qvalue)], **kwargs)


@pytest.mark.parametrize("beta", [1.0, 0.5])
def test_exp_weight_is_clipped_exponential_of_known_advantage(beta):
    torch.manual_seed(0)
    loss = _constructed_loss(5.0, beta=beta, max_weight=20.0)
    data = _batch(7)
    data["action"][:, 0] = torch.linspace(-0.9, 0.9, 7)
    _, meta = loss.actor_loss(data)
    expected_adv = 5.0 * (data["action"][:, 0] - 0.2)
    torch.testing.assert_close(meta["advantage"], expected_adv, atol=1e-3, rtol=0)
    expected = torch.exp(meta["advantage"] / beta).clamp_max(20.0)
    torch.testing.assert_close(meta["weight"], expected, atol=0, rtol=1e-6)
    assert (meta["weight"] == 20.0).any() and (meta["weight"] < 1).any()
    out = loss(data)
    clipped = (expected_adv / beta >= math.log(20.0)).float().mean()
    torch.testing.assert_close(out["weight_clip_fraction"], clipped)


def test_normalized_advantage_weight_is_scale_free():
    data = _batch(7)
    data["action"][:, 0] = torch.linspace(-0.9, 0.9, 7)
    weights = []
    for slope in (5.0, 0.05):
        torch.manual_seed(0)
        _, meta = _constructed_loss(slope, normalize_advantage=True).actor_loss(data)
        a = meta["advantage"]
        torch.testing.assert_close(meta["weight"], torch.exp(a / a.std()).clamp_max(20.0))
        weights.append(meta["weight"])
    # A hundredfold smaller reward scale leaves the normalized weights unchanged.
    torch.testing.assert_close(weights[0], weights[1], rtol=1e-3, atol=0)


def test_binary_weight_is_indicator_and_actor_loss_uses_it():
    torch.manual_seed(0)
    loss = _constructed_loss(5.0, weight_type="binary", reduction="none", scale=0.3)
    data = _batch(64)
    torch.manual_seed(1)
    loss_actor, meta = loss.actor_loss(data)
    torch.testing.assert_close(meta["weight"], (meta["advantage"] > 0).float(), atol=0, rtol=0)
    assert 0 < meta["weight"].sum() < 64
    with loss.actor_network_params.to_module(loss.actor_network):
        log_prob = loss.actor_network.get_dist(data).log_prob(data["action"])
    torch.testing.assert_close(loss_actor, -meta["weight"] * log_prob)


def test_max_baseline_is_above_mean_baseline():
    data = _batch(64)
    advantages = {}
    for kind in ("mean", "max"):
        loss = _constructed_loss(5.0, advantage_type=kind, scale=0.5)
        torch.manual_seed(3)
        advantages[kind] = loss.advantage(data)
    assert (advantages["max"] <= advantages["mean"]).all()
    assert (advantages["max"] < advantages["mean"] - 1e-3).any()


def test_target_value_uses_gamma_termination_and_min_over_target_critics():
    torch.manual_seed(0)
    critics = []
    for bias in (1.0, 3.0):
        linear = MLP(in_features=OBS + ACT, out_features=1, depth=0)
        with torch.no_grad():
            linear[0].weight.zero_()
            linear[0].bias.fill_(bias)
        critics.append(ValueOperator(linear, in_keys=["observation", "action"]))
    loss = CRRLoss(make_actor(["observation"], OBS, ACT), critics)
    loss.make_value_estimator(gamma=0.7)
    data = _batch(10)
    data["next", "terminated"][:4] = True
    data["next", "done"][:4] = True
    _, meta = loss.qvalue_loss(data)
    alive = (~data["next", "terminated"]).float()
    expected = (data["next", "reward"] + 0.7 * alive * 1.0).squeeze(-1)
    torch.testing.assert_close(meta["target_value"], expected)


def _leaves(online, target):
    keys = list(online.keys(True, True))
    return [(online.get(k), target.get(k)) for k in keys]


def test_target_params_are_copies_that_move_under_soft_update():
    loss = _loss()
    online, target = loss.qvalue_network_params, loss.target_qvalue_network_params
    for p, t in _leaves(online, target):
        assert p.data_ptr() != t.data_ptr() and torch.equal(p, t)
    # The critic ensemble members are initialised independently.
    w = next(iter(online.values(True, True)))
    assert not torch.equal(w[0], w[1])
    updater = SoftUpdate(loss, tau=0.1)
    optim = torch.optim.SGD(loss.parameters(), lr=0.1)
    out = loss(_batch())
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    optim.step()
    old_target = target.clone()
    assert any(
        not torch.equal(p, t)
        for p, t in zip(online.values(True, True), target.values(True, True), strict=True)
    )
    updater.step()
    expected = old_target.apply(lambda t, p: 0.9 * t + 0.1 * p, online.detach())
    torch.testing.assert_close(target, expected, check_device=False)
    # The target policy is a copy too, moved by the same update.
    actor_pairs = _leaves(loss.actor_network_params, loss.target_actor_network_params)
    assert all(p.data_ptr() != t.data_ptr() for p, t in actor_pairs)
    assert not any(torch.equal(p, t) for p, t in actor_pairs)


def test_hard_update_copies_after_the_interval():
    loss = _loss()
    updater = HardUpdate(loss, value_network_update_interval=2)
    with torch.no_grad():
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(1.0)
    online, target = loss.qvalue_network_params, loss.target_qvalue_network_params
    for _ in range(2):  # TorchRL's HardUpdate copies on the step after `interval` steps
        updater.step()
        assert not any(torch.equal(p, t) for p, t in _leaves(online, target))
    updater.step()
    assert all(torch.equal(p, t) for p, t in _leaves(online, target))


def test_without_delay_actor_the_target_policy_is_the_policy():
    loss = _loss(delay_actor=False)
    for p, t in zip(
        loss.actor_network_params.values(True, True),
        loss.target_actor_network_params.values(True, True),
        strict=True,
    ):
        assert p.data_ptr() == t.data_ptr()


def test_same_loss_under_deterministic_exploration():
    # TorchRL losses are often called under DETERMINISTIC exploration; the baseline must
    # still average policy samples, not the mode.
    loss = _loss()
    data = _batch()
    values = []
    for mode in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        torch.manual_seed(5)
        with set_exploration_type(mode):
            values.append(loss(data.clone()).select("loss_actor", "loss_qvalue", "advantage"))
    torch.testing.assert_close(values[0], values[1])


def test_float64_inputs_are_cast_to_the_networks_dtype():
    loss = _loss()
    data32 = _batch()
    data64 = data32.apply(lambda x: x.double() if x.is_floating_point() else x)
    torch.manual_seed(2)
    out64 = loss(data64)
    torch.manual_seed(2)
    out32 = loss(data32)
    assert out64["loss_actor"].dtype == torch.float32
    torch.testing.assert_close(out64, out32)


def test_actions_at_the_tanh_boundary_give_finite_gradients():
    loss = _loss()
    data = _batch()
    data["action"][:4] = 1.0
    data["action"][4:8] = -1.0
    out = loss(data)
    out["loss_actor"].backward()
    assert torch.isfinite(out["loss_actor"])
    grads = [p.grad for p in loss.actor_network_params.values(True, True)]
    assert all(torch.isfinite(g).all() for g in grads)


def test_actions_outside_the_tanh_bounds_raise():
    data = _batch()
    data["action"][0, 1] = 1.5
    with pytest.raises(ValueError, match="outside the policy's TanhNormal bounds"):
        _loss().actor_loss(data)


def test_critic_with_dropout_runs_under_vmap():
    torch.manual_seed(0)
    mlp = MLP(in_features=OBS + ACT, out_features=1, num_cells=[16], dropout=0.5)
    qvalue = ValueOperator(mlp, in_keys=["observation", "action"])
    loss = CRRLoss(make_actor(["observation"], OBS, ACT), qvalue, deactivate_vmap=False)
    assert loss.vmap_randomness == "different"
    out = loss(_batch())
    assert torch.isfinite(out["loss_qvalue"])


def test_the_critics_run_in_a_loop_by_default_and_under_vmap_one_flag_away(monkeypatch):
    """The loop is the faster path on a CPU; ``deactivate_vmap=False`` is TorchRL's vmap."""
    assert _loss().deactivate_vmap and not _loss(deactivate_vmap=False).deactivate_vmap
    calls = []
    for flag in (None, False):
        loss = _loss() if flag is None else _loss(deactivate_vmap=flag)
        vmapped = loss._vmap_qvalue_networkN0
        monkeypatch.setattr(
            loss, "_vmap_qvalue_networkN0", lambda *a, f=vmapped, g=flag: calls.append(g) or f(*a)
        )
        loss(_batch())
    assert calls and set(calls) == {False}  # the default never went through vmap


def test_loop_over_critics_matches_vmap_in_values_and_gradients():
    vmapped, looped = _loss(deactivate_vmap=False), _loss()
    looped.load_state_dict(vmapped.state_dict())
    outs, grads = [], []
    for loss in (vmapped, looped):
        torch.manual_seed(1)
        out = loss(_batch())
        (out["loss_actor"] + out["loss_qvalue"]).backward()
        outs.append(out)
        grads.append({k: p.grad for k, p in loss.named_parameters()})
    torch.testing.assert_close(outs[1], outs[0])
    assert grads[0].keys() == grads[1].keys()
    for name, grad in grads[0].items():
        torch.testing.assert_close(grads[1][name], grad, msg=name)


def test_priority_weights_of_a_prioritized_buffer_weight_both_losses():
    data = _batch()
    data["priority_weight"] = torch.rand(16, generator=torch.Generator().manual_seed(1))
    per_element, weighted = _loss(reduction="none"), _loss()
    for name in ("actor_loss", "qvalue_loss"):
        torch.manual_seed(4)
        loss_i, _ = getattr(per_element, name)(data.exclude("priority_weight"))
        torch.manual_seed(4)
        loss, _ = getattr(weighted, name)(data)
        w = data["priority_weight"]
        torch.testing.assert_close(loss, (w * loss_i).sum() / w.sum())


def _bandit(n: int, generator: torch.Generator, peak: float) -> TensorDict:
    """One-step bandit: uniform actions in [-1, 1], reward peaked (at ``peak``) at a = 0.5."""
    action = torch.rand(n, 1, generator=generator) * 2 - 1
    reward = peak * torch.exp(-((action - 0.5) ** 2) / (2 * 0.15**2))
    obs = torch.zeros(n, 1)
    end = torch.ones(n, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": obs,
            "action": action,
            ("next", "observation"): obs,
            ("next", "reward"): reward,
            ("next", "done"): end,
            ("next", "terminated"): end,
        },
        [n],
    )


def _train_policy_mean(steps: int = 300, *, peak: float = 10.0, seed: int = 0, **kwargs) -> float:
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    data = _bandit(2048, g, peak)
    actor = make_actor(["observation"], 1, 1, cells=32)
    loss = CRRLoss(actor, make_qvalue(["observation"], 1, 1, cells=32), **kwargs)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(steps):
        out = loss(data[torch.randint(0, len(data), (256,), generator=g)])
        optim.zero_grad()
        (out["loss_actor"] + out["loss_qvalue"]).backward()
        optim.step()
    with loss.actor_network_params.to_module(loss.actor_network), torch.no_grad():
        return loss.actor_network.get_dist(data[:1]).sample((4000,)).mean().item()


@pytest.mark.parametrize("weight_type", ["exp", "binary"])
def test_crr_moves_the_policy_to_the_good_action(weight_type):
    assert abs(_train_policy_mean(weight_type=weight_type) - 0.5) < 0.1


def test_behaviour_cloning_stays_at_the_data_mean():
    # beta -> infinity makes every weight 1: CRR's actor loss becomes behaviour cloning.
    assert abs(_train_policy_mean(beta=1e6)) < 0.1


def test_normalized_advantage_makes_the_improvement_independent_of_reward_scale():
    # With rewards of order 1, A / beta is small and exp-CRR stays near behaviour cloning;
    # normalizing A by its spread moves the policy towards the good action at any scale.
    plain = _train_policy_mean(peak=1.0)
    normalized = [_train_policy_mean(peak=peak, normalize_advantage=True) for peak in (1.0, 10.0)]
    assert plain < 0.12 < min(normalized)
    assert abs(normalized[0] - normalized[1]) < 0.05
