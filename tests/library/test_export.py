"""An exported policy runs without torchrl_edas, TorchRL or tensordict, with the live actions."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_edas import export_policy, exported_inputs, goal_conditioned_actor

KEYS = ["position", "velocity", "goal"]

RUN_BARE = """
import json, sys
for name in ("torchrl_edas", "torchrl", "tensordict"):
    sys.modules[name] = None  # not importable: the program must need torch alone
import torch
program = torch.export.load(sys.argv[1]).module()
inputs = torch.load(sys.argv[2], weights_only=True)
print(json.dumps(program(*inputs).tolist()))
"""


def batch(n: int) -> TensorDict:
    g = torch.Generator().manual_seed(n)
    return TensorDict(
        {
            "position": torch.rand(n, 2, generator=g) * 0.6 - 0.3,
            "velocity": torch.randn(n, 2, generator=g) * 0.05,
            "goal": torch.rand(n, 2, generator=g) * 0.5 - 0.25,
            "action": torch.rand(n, 2, generator=g) * 2 - 1,
        },
        [n],
    )


@pytest.mark.parametrize("deterministic", [False, True], ids=["tanh-normal", "deterministic"])
def test_exported_policy_gives_the_live_actions_without_the_libraries(tmp_path, deterministic):
    torch.manual_seed(0)
    actor = goal_conditioned_actor(
        batch(64), in_keys=KEYS, num_cells=(16, 16), goal_keys={"goal": "position"},
        deterministic=deterministic,
    )  # fmt: skip
    path = export_policy(actor, batch(8), tmp_path / "policy.pt2")
    assert exported_inputs(path) == KEYS
    other = batch(33)  # another batch size than the example's
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        live = actor(other.clone())["action"]
    torch.save([other[k] for k in KEYS], tmp_path / "inputs.pt")
    proc = subprocess.run(
        [sys.executable, "-c", RUN_BARE, str(path), str(tmp_path / "inputs.pt")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    exported = torch.tensor(json.loads(proc.stdout.splitlines()[-1]))
    assert torch.equal(exported, live)


def test_export_names_a_missing_input(tmp_path):
    actor = goal_conditioned_actor(batch(8), in_keys=KEYS, num_cells=(8,))
    with pytest.raises(KeyError, match=r"no entry \['goal'\]"):
        export_policy(actor, batch(8).exclude("goal"), tmp_path / "p.pt2")
