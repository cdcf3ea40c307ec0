"""Deployment: a policy exported with ``torch.export``, runnable without torchrl_edas or TorchRL.

:func:`export_policy` traces a TorchRL policy (a TensorDictModule reading observation keys
and writing an action) with its deterministic action (``ExplorationType.DETERMINISTIC``: the
mean of a TanhNormal squashed, the output of a deterministic actor) into a
``torch.export`` program over plain tensors, one per input key, with a dynamic batch size
(or over one observation, ``batched=False``). Input standardization travels inside
(:class:`~torchrl_edas.Standardized` buffers). The file loads with
``torch.export.load(path).module()`` and nothing but torch.

**The program's inputs** are written into the archive itself, as the JSON extra file
:data:`EXPORT_METADATA` (``"torchrl_edas.json"``), which torch alone reads back::

    extra = {"torchrl_edas.json": ""}
    program = torch.export.load(path, extra_files=extra).module()
    signature = json.loads(extra["torchrl_edas.json"])

``signature["inputs"]`` lists the positional arguments in order, each
``{"key", "shape", "dtype"}`` (``"shape"`` starts with ``"batch"`` for a batched program),
``signature["output"]`` the action the same way, ``signature["call"]`` says it in a
sentence; :func:`exported_signature` and :func:`exported_inputs` read it from Python.
``torch.export`` fixes each input's rank: a batched program needs ``[B, *shape]`` tensors
(one observation: ``x.unsqueeze(0)``), and torch's own input check, which runs before the
program and which the archive cannot change, answers a tensor without the batch dimension
with ``IndexError: tuple index out of range``; export with ``batched=False`` for a program
that takes one observation.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_edas.utils import key_str

__all__ = ["EXPORT_METADATA", "export_policy", "exported_inputs", "exported_signature"]

EXPORT_METADATA = "torchrl_edas.json"
"""The name of the extra file, inside every archive :func:`export_policy` writes, that
describes the program's inputs and output (JSON; see the module's docstring)."""
_FORMAT = "torchrl_edas.export/1"


class _Deterministic(nn.Module):
    """``policy`` on tensors in ``in_keys`` order, returning its deterministic action."""

    def __init__(self, policy: TensorDictModuleBase, in_keys, action_key) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys = list(in_keys)
        self.action_key = action_key

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        td = TensorDict(dict(zip(self.in_keys, inputs)), batch_size=inputs[0].shape[:-1])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.policy(td).get(self.action_key)


def _described(key: NestedKey, value: torch.Tensor, batched: bool) -> dict:
    shape = list(value.shape[1:] if batched else value.shape)
    dtype = str(value.dtype).removeprefix("torch.")
    return {"key": key_str(key), "shape": ["batch", *shape] if batched else shape, "dtype": dtype}


def _call(inputs: list[dict], output: dict) -> str:
    def spec(entry: dict) -> str:
        return f"{entry['key']}: {entry['dtype']}{entry['shape']}".replace("'", "")

    args = ", ".join(spec(e) for e in inputs)
    text = f"program({args}) -> {spec(output)}, positional arguments in this order"
    if inputs and inputs[0]["shape"][:1] == ["batch"]:
        text += "; one observation needs a batch dimension of 1 (x.unsqueeze(0))"
    return text


def export_policy(
    policy: TensorDictModuleBase,
    example: TensorDictBase,
    path: str | Path,
    *,
    in_keys: Sequence[NestedKey] | None = None,
    action_key: NestedKey = "action",
    batched: bool = True,
) -> Path:
    """Exports ``policy``'s deterministic action to ``path`` (a ``torch.export`` archive).

    Args:
        policy: a TorchRL policy, e.g. from :func:`~torchrl_edas.goal_conditioned_actor`.
        example: a batch ``[B]`` with the policy's inputs (their shapes and dtypes).
        path: where to write the program (``.pt2`` by convention).

    Keyword Args:
        in_keys: the inputs, in the order the exported program takes them (default: the
            policy's ``in_keys``).
        action_key: the entry the policy writes.
        batched: ``True``: the program takes ``[B, *shape]`` tensors, any ``B >= 1``, and
            returns ``[B, *action_shape]``; ``False``: one observation, ``[*shape]`` tensors
            to ``[*action_shape]`` (traced on ``example[0]``).

    Returns:
        ``path``. ``torch.export.load(path).module()(*tensors)`` gives the actions; the
        tensors' keys, order, shapes and dtypes are in the archive's :data:`EXPORT_METADATA`
        (:func:`exported_signature`).

    Examples:
        >>> import json, tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_edas import goal_conditioned_actor
        >>> td = TensorDict({"x": torch.randn(4, 2), "goal": torch.zeros(4, 2),
        ...                  "action": torch.zeros(4, 1)}, [4])
        >>> actor = goal_conditioned_actor(td, in_keys=["x", "goal"], num_cells=(8,),
        ...                                goal_keys={"goal": "x"})
        >>> path = export_policy(actor, td, tempfile.mkdtemp() + "/policy.pt2")
        >>> exported_inputs(path)
        ['x', 'goal']
        >>> extra = {EXPORT_METADATA: ""}  # what a deployment with torch alone reads
        >>> program = torch.export.load(path, extra_files=extra).module()
        >>> json.loads(extra[EXPORT_METADATA])["call"]
        'program(x: float32[batch, 2], goal: float32[batch, 2]) -> action: float32[batch, 1], \
positional arguments in this order; one observation needs a batch dimension of 1 (x.unsqueeze(0))'
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     live = actor(td.clone())["action"]
        >>> torch.equal(program(td["x"], td["goal"]), live)
        True
        >>> one = export_policy(actor, td, tempfile.mkdtemp() + "/one.pt2", batched=False)
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     live = actor(td[0].clone())["action"]  # one observation, unbatched
        >>> torch.equal(torch.export.load(one).module()(td["x"][0], td["goal"][0]), live)
        True
    """
    keys = [unravel_key(k) for k in (in_keys if in_keys is not None else policy.in_keys)]
    if example.batch_dims != 1:
        raise ValueError(
            f"example must have one batch dimension [B], got batch_size {list(example.batch_size)}"
            " (one observation: example.unsqueeze(0)); batched=False exports a program on one"
            " observation"
        )
    missing = [key_str(k) for k in keys if example.get(k, None) is None]
    if missing:
        raise KeyError(f"example has no entry {missing} of the policy's inputs")
    inputs = tuple(example.get(k) for k in keys)
    module = _Deterministic(policy, keys, unravel_key(action_key)).eval()
    if batched:
        batch = torch.export.Dim("batch", min=1)
        dynamic = (tuple({0: batch} for _ in inputs),)  # one entry: the *inputs
    else:
        inputs, dynamic = tuple(x[0] for x in inputs), None
    program = torch.export.export(module, inputs, dynamic_shapes=dynamic)
    with torch.no_grad():
        action = program.module()(*inputs)
    described = [_described(k, x, batched) for k, x in zip(keys, inputs)]
    output = _described(action_key, action, batched)
    meta = {
        "format": _FORMAT,
        "in_keys": [key_str(k) for k in keys],
        "action_key": key_str(action_key),
        "batched": batched,
        "inputs": described,
        "output": output,
        "call": _call(described, output),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.export.save(program, path, extra_files={EXPORT_METADATA: json.dumps(meta)})
    return path


def exported_signature(path: str | Path) -> dict:
    """The inputs and output of a program written by :func:`export_policy`: the archive's
    :data:`EXPORT_METADATA` (what ``torch.export.load(path, extra_files=...)`` reads with
    torch alone).

    Returns:
        ``{"format", "in_keys", "action_key", "batched", "inputs", "output", "call"}``:
        ``inputs`` the positional arguments in order, each ``{"key", "shape", "dtype"}``
        (nested keys joined with ``"."``; a batched program's shapes start with
        ``"batch"``), ``output`` the action alike, ``call`` the same in one sentence.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_edas import goal_conditioned_actor
        >>> td = TensorDict({"x": torch.randn(4, 3), "action": torch.zeros(4, 2)}, [4])
        >>> actor = goal_conditioned_actor(td, in_keys=["x"], num_cells=(8,))
        >>> path = export_policy(actor, td, tempfile.mkdtemp() + "/p.pt2")
        >>> signature = exported_signature(path)
        >>> signature["inputs"], signature["output"]
        ([{'key': 'x', 'shape': ['batch', 3], 'dtype': 'float32'}], \
{'key': 'action', 'shape': ['batch', 2], 'dtype': 'float32'})
    """
    extra = {EXPORT_METADATA: ""}
    torch.export.load(Path(path), extra_files=extra)
    if not extra[EXPORT_METADATA]:
        raise ValueError(f"{path} holds no {EXPORT_METADATA}: it was not written by export_policy")
    meta = json.loads(extra[EXPORT_METADATA])
    if "inputs" not in meta:
        raise ValueError(
            f"{path} records its input keys ({meta.get('in_keys')}) but not their shapes and "
            "dtypes: export the policy again for the full signature"
        )
    return meta


def exported_inputs(path: str | Path) -> list[str]:
    """The input keys of a program written by :func:`export_policy`, in its argument order
    (nested keys joined with ``"."``; the archive's :data:`EXPORT_METADATA` has their shapes
    and dtypes too, :func:`exported_signature`)."""
    extra = {EXPORT_METADATA: ""}
    torch.export.load(Path(path), extra_files=extra)
    return json.loads(extra[EXPORT_METADATA])["in_keys"]
