"""A policy saved by the library reloads with the library alone: the same actions, the same
state dict, files that ``torch.load(..., weights_only=True)`` reads, clear refusals."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_edas import goal_conditioned_actor, load_policy, policy_checkpoint, save_policy
from torchrl_edas.checkpoint import POLICY_FORMAT

# What reloading a policy may never import: the lab and its simulators.
BLOCKED = [
    "torchrl_edas.experiments",
    "dm_control",
    "mujoco",
    "gymnasium",
    "gymnasium_robotics",
    "ogbench",
    "matplotlib",
    "tyro",
    "ray",
]

RELOAD = """
import json, sys
for name in json.loads(sys.argv[1]):
    sys.modules[name] = None  # not importable: reloading must not need it
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl_edas import load_policy
inputs = torch.load(sys.argv[2], weights_only=True)
obs = TensorDict(inputs, batch_size=inputs["goal"].shape[:1])
out = []
for path in sys.argv[3:]:
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out.append(load_policy(path)(obs.clone())["action"].tolist())
print(json.dumps(out))
"""


def batch(n: int, seed: int = 0, *, width: int = 2, action: int = 2) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    position = torch.rand(n, width, generator=g) - 0.5
    return TensorDict(
        {
            "position": position,
            "obs": {"velocity": torch.randn(n, 3, generator=g)},
            "goal": position + 0.01 * torch.randn(n, width, generator=g),  # tracks position
            "action": torch.rand(n, action, generator=g) * 2 - 1,
        },
        [n],
    )


KEYS = ["position", ("obs", "velocity"), "goal"]


def actions(policy, td: TensorDict) -> torch.Tensor:
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(td.clone())["action"]


def test_saved_policies_reload_in_a_process_without_the_lab(tmp_path):
    """The files are read with weights_only=True in a fresh interpreter where the lab and
    every simulator are blocked; each reloaded policy (TanhNormal, deterministic) gives the
    saved one's actions."""
    torch.manual_seed(0)
    actors, paths = [], []
    for deterministic in (False, True):
        actors.append(
            goal_conditioned_actor(
                batch(64), in_keys=KEYS, num_cells=(16, 16), goal_keys={"goal": "position"},
                deterministic=deterministic,
            )
        )  # fmt: skip
        paths.append(save_policy(actors[-1], batch(8), tmp_path / f"deep/{deterministic}.pt"))
        assert torch.load(paths[-1], weights_only=True)["format"] == POLICY_FORMAT
    probe = batch(33, seed=1)
    torch.save(probe.to_dict(), tmp_path / "obs.pt")
    proc = subprocess.run(
        [sys.executable, "-c", RELOAD, json.dumps(BLOCKED), tmp_path / "obs.pt", *paths],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    reloaded = json.loads(proc.stdout.splitlines()[-1])
    for actor, got in zip(actors, reloaded):
        assert torch.equal(torch.tensor(got), actions(actor, probe))


@settings(max_examples=12, deadline=None)
@given(
    width=st.integers(1, 3),
    action=st.integers(1, 3),
    num_cells=st.lists(st.integers(1, 6), min_size=0, max_size=2),
    normalize=st.booleans(),
    deterministic=st.booleans(),
    double=st.booleans(),
)
def test_reloading_gives_back_the_state_dict_and_the_actions(
    width, action, num_cells, normalize, deterministic, double
):
    """Any actor goal_conditioned_actor builds (sizes, standardization, distribution, dtype)
    comes back with every tensor equal, the same dtype and the same actions."""
    data = batch(16, width=width, action=action)
    actor = goal_conditioned_actor(
        data, in_keys=KEYS, num_cells=tuple(num_cells), normalize=normalize,
        deterministic=deterministic,
    )  # fmt: skip
    if double:
        actor = actor.double()
        data = data.double()
    policy = load_policy(policy_checkpoint(actor, data))
    saved, got = actor.state_dict(), policy.state_dict()
    assert list(saved) == list(got)
    for name in saved:
        assert torch.equal(saved[name], got[name]), name
        assert saved[name].dtype == got[name].dtype, name
    assert torch.equal(actions(policy, data), actions(actor, data))


def test_reloading_does_not_draw_from_the_global_generator():
    """A seeded run that reloads a policy between two draws draws as one that does not."""
    state = policy_checkpoint(goal_conditioned_actor(batch(8), in_keys=KEYS), batch(8))
    torch.manual_seed(3)
    expected = torch.rand(3)
    torch.manual_seed(3)
    load_policy(state)
    assert torch.equal(torch.rand(3), expected)


def test_a_checkpoint_with_a_policy_entry_loads_and_others_are_refused(tmp_path):
    actor = goal_conditioned_actor(batch(8), in_keys=KEYS, num_cells=(4,))
    state = {"format": 2, "step": 3, "policy": policy_checkpoint(actor, batch(8))}
    torch.save(state, tmp_path / "run.pt")
    assert torch.equal(
        actions(load_policy(tmp_path / "run.pt"), batch(5)), actions(actor, batch(5))
    )

    old = {"format": 1, "loss": {}, "config": {}, "step": 3}
    with pytest.raises(ValueError, match="format 1, which carries no policy part: torchrl_edas"):
        load_policy(old)
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"holds no policy of format .* \(keys: \['weights'\]\)"):
        load_policy(tmp_path / "other.pt")
    (tmp_path / "text.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match=r"text\.pt is not a readable policy file"):
        load_policy(tmp_path / "text.pt")


def test_a_policy_of_another_layout_is_refused_with_what_to_do():
    data = batch(8)
    mine = TensorDictModule(torch.nn.Linear(7, 2), in_keys=["position"], out_keys=["action"])
    with pytest.raises(TypeError, match="saves actors built by goal_conditioned_actor"):
        policy_checkpoint(mine, data)
    actor = goal_conditioned_actor(data, in_keys=KEYS, num_cells=(4,))
    with pytest.raises(KeyError, match=r"example has no entry \['goal'\]"):
        policy_checkpoint(actor, data.exclude("goal"))
    wider = batch(8, width=3)  # shapes that build another network than this one
    with pytest.raises(TypeError, match="parameter shapes differ"):
        policy_checkpoint(actor, wider)
