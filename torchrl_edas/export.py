"""Deployment: a policy exported with ``torch.export``, runnable without torchrl_edas or TorchRL.

:func:`export_policy` traces a TorchRL policy (a TensorDictModule reading observation keys
and writing an action) with its deterministic action (``ExplorationType.DETERMINISTIC``: the
mean of a TanhNormal squashed, the output of a deterministic actor) into a
``torch.export`` program over plain tensors, one per input key, with a dynamic batch size.
Input standardization travels inside (:class:`~torchrl_edas.Standardized` buffers). The file
loads with ``torch.export.load(path).module()`` and nothing but torch; its input order is
saved beside the program (:func:`exported_inputs`).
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

__all__ = ["export_policy", "exported_inputs"]

_META = "torchrl_edas.json"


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


def export_policy(
    policy: TensorDictModuleBase,
    example: TensorDictBase,
    path: str | Path,
    *,
    in_keys: Sequence[NestedKey] | None = None,
    action_key: NestedKey = "action",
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

    Returns:
        ``path``. ``torch.export.load(path).module()(*tensors)`` gives the actions.

    Examples:
        >>> import tempfile, torch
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
        >>> program = torch.export.load(path).module()
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     live = actor(td.clone())["action"]
        >>> torch.equal(program(td["x"], td["goal"]), live)
        True
    """
    keys = [unravel_key(k) for k in (in_keys if in_keys is not None else policy.in_keys)]
    if example.batch_dims != 1:
        raise ValueError(f"example must have one batch dimension [B], got {example.batch_size}")
    missing = [key_str(k) for k in keys if example.get(k, None) is None]
    if missing:
        raise KeyError(f"example has no entry {missing} of the policy's inputs")
    inputs = tuple(example.get(k) for k in keys)
    batch = torch.export.Dim("batch", min=1)
    program = torch.export.export(
        _Deterministic(policy, keys, unravel_key(action_key)).eval(),
        inputs,
        dynamic_shapes=(tuple({0: batch} for _ in inputs),),  # one entry: the *inputs
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"in_keys": [key_str(k) for k in keys], "action_key": key_str(action_key)}
    torch.export.save(program, path, extra_files={_META: json.dumps(meta)})
    return path


def exported_inputs(path: str | Path) -> list[str]:
    """The input keys of a program written by :func:`export_policy`, in its argument order
    (nested keys joined with ``"."``)."""
    extra = {_META: ""}
    torch.export.load(Path(path), extra_files=extra)
    return json.loads(extra[_META])["in_keys"]
