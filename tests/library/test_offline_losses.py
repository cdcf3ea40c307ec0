"""TorchRL's offline losses train unchanged on batches translated by EquivariantAugment."""

from __future__ import annotations

import pytest
import torch
from offline_nets import make_actor, make_qvalue, make_value
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP
from torchrl.objectives import CQLLoss, IQLLoss, SoftUpdate, TD3BCLoss

from torchrl_edas import CRRLoss, EquivariantAugment, TranslationBounds

OBS_KEYS = ["position", "velocity", "goal"]
DIM = 2
STEPS = 150
# Target updaters are attached; CQL warns about its (unused here) lagrange settings.
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _goal_reaching_data(n: int, generator: torch.Generator) -> TensorDict:
    """A 2-D point that moves by 0.1 * action; reward is minus the distance to the goal."""
    position = torch.rand(n, DIM, generator=generator) * 2 - 1
    goal = torch.rand(n, DIM, generator=generator) * 2 - 1
    action = torch.rand(n, DIM, generator=generator) * 2 - 1
    next_position = position + 0.1 * action
    reward = -(next_position - goal).norm(dim=-1, keepdim=True)
    false = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {
            "position": position,
            "velocity": action.clone(),
            "goal": goal,
            "action": action,
            "next": {
                "position": next_position,
                "velocity": action.clone(),
                "goal": goal,
                "reward": reward,
                "done": false,
                "terminated": false,
            },
        },
        [n],
    )


def _buffer(seed: int) -> TensorDictReplayBuffer:
    g = torch.Generator().manual_seed(seed)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(1024),
        batch_size=128,
        generator=torch.Generator().manual_seed(seed),
    )
    rb.extend(_goal_reaching_data(1024, g))
    bounds = TranslationBounds({"position": ([-2.0] * DIM, [2.0] * DIM)})
    augment = EquivariantAugment(bounds, goal_keys={"goal": "position"}, generator=g)
    rb.append_transform(augment)
    return rb


def _crr():
    return CRRLoss(_actor(), _qvalue())


def _iql():
    return IQLLoss(_actor(), _qvalue(), make_value(OBS_KEYS, 3 * DIM), expectile=0.7)


def _cql():
    spec = Bounded(-torch.ones(DIM), torch.ones(DIM), (DIM,))
    return CQLLoss(_actor(), _qvalue(), num_random=4, alpha_init=0.1, action_spec=spec)


def _td3bc():
    spec = Bounded(-torch.ones(DIM), torch.ones(DIM), (DIM,))
    mlp = MLP(in_features=3 * DIM, out_features=DIM, num_cells=[32, 32])
    actor = TensorDictSequential(
        TensorDictModule(mlp, in_keys=OBS_KEYS, out_keys=["param"]),
        TensorDictModule(torch.nn.Tanh(), in_keys=["param"], out_keys=["action"]),
    )
    return TD3BCLoss(actor, _qvalue(), action_spec=spec)


def _actor():
    return make_actor(OBS_KEYS, 3 * DIM, DIM)


def _qvalue():
    return make_qvalue(OBS_KEYS, 3 * DIM, DIM)


@pytest.mark.parametrize(
    "make_loss", [_crr, _iql, _cql, _td3bc], ids=["crr", "iql", "cql", "td3bc"]
)
def test_loss_trains_on_augmented_batches(make_loss):
    torch.manual_seed(0)
    loss = make_loss()
    loss.make_value_estimator(gamma=0.5)
    updater = SoftUpdate(loss, tau=0.05)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    rb = _buffer(0)
    history = []
    for _ in range(STEPS):
        batch = rb.sample()
        out = loss(batch)
        losses = out.select(*[k for k in out.keys() if k.startswith("loss_")])  # noqa: SIM118
        assert all(torch.isfinite(v).all() for v in losses.values()), losses
        optim.zero_grad()
        sum(losses.values()).backward()
        optim.step()
        updater.step()
        history.append(out["loss_qvalue"].detach())
    # The batches really were translated, goals with their positions: each sampled row,
    # against its stored (untranslated) one, moved by the offset the batch records.
    raw = rb.storage[batch["index"]]
    offset = batch["edas", "offset", "position"]
    assert (offset.norm(dim=-1) > 0.1).float().mean() > 0.9
    for key in ("position", ("next", "position"), "goal", ("next", "goal")):
        torch.testing.assert_close(batch[key], raw[key] + offset, msg=f"{key} not translated")
    first, last = torch.stack(history[:20]).mean(), torch.stack(history[-20:]).mean()
    assert last < 0.5 * first, (first, last)
