"""An exported policy runs without torchrl_edas, TorchRL or tensordict, with the live actions."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_edas import (
    EXPORT_METADATA,
    export_policy,
    exported_inputs,
    exported_signature,
    goal_conditioned_actor,
)

KEYS = ["position", "velocity", "goal"]

# What a deployment with torch alone does: read the program's signature from the archive
# (the extra file's name is documented), check the observation against it, call the program.
RUN_BARE = """
import json, sys
for name in ("torchrl_edas", "torchrl", "tensordict"):
    sys.modules[name] = None  # not importable: the program must need torch alone
import torch
extra = {"torchrl_edas.json": ""}
program = torch.export.load(sys.argv[1], extra_files=extra).module()
signature = json.loads(extra["torchrl_edas.json"])
observation = torch.load(sys.argv[2], weights_only=True)
args = []
for spec in signature["inputs"]:
    x = observation[spec["key"]]
    assert list(x.shape[1:]) == spec["shape"][1:] and spec["shape"][0] == "batch", spec
    assert str(x.dtype) == "torch." + spec["dtype"], spec
    args.append(x)
print(json.dumps({"action": program(*args).tolist(), "signature": signature}))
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
    torch.save(other.to_dict(), tmp_path / "inputs.pt")
    proc = subprocess.run(
        [sys.executable, "-c", RUN_BARE, str(path), str(tmp_path / "inputs.pt")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.splitlines()[-1])
    assert torch.equal(torch.tensor(out["action"]), live)
    signature = out["signature"]
    assert signature == exported_signature(path)
    assert [i["key"] for i in signature["inputs"]] == KEYS
    assert signature["output"] == {"key": "action", "shape": ["batch", 2], "dtype": "float32"}
    assert signature["call"].startswith("program(position: float32[batch, 2], velocity:")


def test_export_names_a_missing_input(tmp_path):
    actor = goal_conditioned_actor(batch(8), in_keys=KEYS, num_cells=(8,))
    with pytest.raises(KeyError, match=r"no entry \['goal'\]"):
        export_policy(actor, batch(8).exclude("goal"), tmp_path / "p.pt2")


def test_a_program_on_one_observation_takes_unbatched_inputs(tmp_path):
    """``batched=False``: ``[*shape]`` tensors in, ``[*action_shape]`` out, the live action
    of that one observation."""
    torch.manual_seed(0)
    actor = goal_conditioned_actor(batch(64), in_keys=KEYS, num_cells=(16,))
    path = export_policy(actor, batch(8), tmp_path / "one.pt2", batched=False)
    signature = exported_signature(path)
    assert signature["batched"] is False
    assert [i["shape"] for i in signature["inputs"]] == [[2], [2], [2]]
    assert "batch dimension" not in signature["call"]
    program = torch.export.load(path).module()
    for row in batch(5):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            live = actor(row.clone())["action"]
        assert live.shape == (2,)
        assert torch.equal(program(*(row[k] for k in KEYS)), live)


def test_an_unbatched_example_is_refused_with_what_to_pass(tmp_path):
    actor = goal_conditioned_actor(batch(8), in_keys=KEYS, num_cells=(8,))
    with pytest.raises(ValueError, match=r"one observation: example\.unsqueeze\(0\)"):
        export_policy(actor, batch(8)[0], tmp_path / "p.pt2")


def test_an_archive_without_the_signature_is_named(tmp_path):
    """An archive that records only its input keys (or nothing) gets a message, not a
    KeyError; :func:`exported_inputs` still reads the keys."""
    actor = goal_conditioned_actor(batch(8), in_keys=KEYS, num_cells=(8,))
    path = export_policy(actor, batch(8), tmp_path / "p.pt2")
    program = torch.export.load(path)
    torch.export.save(
        program, tmp_path / "keys.pt2", extra_files={EXPORT_METADATA: json.dumps({"in_keys": KEYS})}
    )
    assert exported_inputs(tmp_path / "keys.pt2") == KEYS
    with pytest.raises(ValueError, match="not their shapes and dtypes: export the policy again"):
        exported_signature(tmp_path / "keys.pt2")
    torch.export.save(program, tmp_path / "bare.pt2")
    with pytest.raises(ValueError, match=r"holds no torchrl_edas\.json"):
        exported_signature(tmp_path / "bare.pt2")
