"""Saving and reloading a trained policy with the library alone (torch, torchrl, tensordict).

A policy file is a dict that ``torch.load(..., weights_only=True)`` reads: the actor's spec
(what :func:`~torchrl_edas.goal_conditioned_actor` needs to build it again: input keys and
shapes, action key and shape, hidden layers, standardization, TanhNormal or deterministic,
dtype) and its ``state_dict`` (weights and input statistics). :func:`save_policy` writes
one, :func:`policy_checkpoint` gives the dict itself (the lab's training checkpoints carry it
under ``"policy"``), :func:`load_policy` rebuilds the actor from either, without the data
and without the lab's simulators.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.modules import ProbabilisticActor

from torchrl_edas.networks import Standardized, goal_conditioned_actor
from torchrl_edas.utils import key_str

__all__ = ["POLICY_FORMAT", "load_policy", "policy_checkpoint", "save_policy"]

POLICY_FORMAT = "torchrl_edas.policy/1"
"""The ``"format"`` entry of a policy file (:func:`policy_checkpoint`)."""

_LAYOUT = (
    "save_policy saves actors built by goal_conditioned_actor (a TanhNormal ProbabilisticActor "
    "or a deterministic TensorDictSequential around torchrl's MLP)"
)


def _key(name: str) -> NestedKey:
    parts = tuple(name.split("."))
    return parts[0] if len(parts) == 1 else parts


def _spec_of(policy: TensorDictModuleBase) -> dict:
    """What :func:`goal_conditioned_actor` was called with, read off the module's layout."""
    if isinstance(policy, ProbabilisticActor):
        distribution, first, last = "TanhNormal", policy.module[0].module[0], policy.module[1]
    elif isinstance(policy, TensorDictSequential) and len(policy.module) == 2:
        distribution, first, last = "deterministic", policy.module[0], policy.module[1]
    else:
        raise TypeError(f"{_LAYOUT}, got {type(policy).__name__}")
    net = getattr(first, "module", None)
    normalize = isinstance(net, Standardized)
    mlp = net.net if normalize else net
    if not hasattr(mlp, "num_cells") or not hasattr(first, "in_keys"):
        raise TypeError(f"{_LAYOUT}, got one whose network is {type(net).__name__}")
    params = next(policy.parameters())
    return {
        "in_keys": [key_str(k) for k in first.in_keys],
        "action_key": key_str(last.out_keys[0]),
        "num_cells": [int(c) for c in mlp.num_cells],
        "normalize": normalize,
        "distribution": distribution,
        "dtype": str(params.dtype).removeprefix("torch."),
    }


def _build(spec: Mapping) -> TensorDictModuleBase:
    """The actor of ``spec``, with fresh weights (drawn without touching torch's global
    generator, so reloading a policy leaves a seeded run's draws as they were)."""
    keys = [_key(k) for k in [*spec["in_keys"], spec["action_key"]]]
    shapes = [spec["shapes"][k] for k in [*spec["in_keys"], spec["action_key"]]]
    example = TensorDict({k: torch.zeros(2, *s) for k, s in zip(keys, shapes)}, [2])
    with torch.random.fork_rng(devices=[]):
        actor = goal_conditioned_actor(
            example,
            in_keys=keys[:-1],
            action_key=keys[-1],
            num_cells=tuple(spec["num_cells"]),
            normalize=spec["normalize"],
            deterministic=spec["distribution"] == "deterministic",
        )
    return actor.to(getattr(torch, spec["dtype"]))


def _layout(module: torch.nn.Module) -> list:
    return [type(m).__name__ for m in module.modules()] + [
        (name, tuple(t.shape)) for name, t in module.state_dict().items()
    ]


def policy_checkpoint(policy: TensorDictModuleBase, example: TensorDictBase) -> dict:
    """The policy file's content: ``{"format", "spec", "state_dict"}``, tensors, lists,
    strings and numbers only (``torch.load(..., weights_only=True)`` reads it).

    Args:
        policy: an actor built by :func:`~torchrl_edas.goal_conditioned_actor` (TanhNormal
            or deterministic), trained or not.
        example: a batch with the policy's inputs and its action (their shapes past the
            batch dimensions are saved; the values are not).

    Returns:
        ``spec`` has ``in_keys``, ``action_key`` (nested keys joined with ``"."``),
        ``shapes`` (``{key: shape}`` of one sample), ``num_cells``, ``normalize``,
        ``distribution`` (``"TanhNormal"`` or ``"deterministic"``) and ``dtype``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_edas import goal_conditioned_actor
        >>> td = TensorDict({"x": torch.randn(4, 3), "goal": torch.zeros(4, 3),
        ...                  "action": torch.zeros(4, 2)}, [4])
        >>> actor = goal_conditioned_actor(td, in_keys=["x", "goal"], num_cells=(8,))
        >>> state = policy_checkpoint(actor, td)
        >>> state["format"], state["spec"]["shapes"], state["spec"]["distribution"]
        ('torchrl_edas.policy/1', {'x': [3], 'goal': [3], 'action': [2]}, 'TanhNormal')
    """
    spec = _spec_of(policy)
    names = [*spec["in_keys"], spec["action_key"]]
    missing = [n for n in names if example.get(_key(n), None) is None]
    if missing:
        raise KeyError(f"example has no entry {missing} of the policy's inputs and action")
    spec["shapes"] = {n: list(example.get(_key(n)).shape[example.batch_dims :]) for n in names}
    rebuilt = _build(spec)
    if _layout(rebuilt) != _layout(policy):
        raise TypeError(
            f"{_LAYOUT} with the shapes of example ({spec['shapes']}); this one's modules or "
            "parameter shapes differ from the actor those settings build: save its "
            "state_dict() and rebuild it yourself"
        )
    state_dict = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
    return {"format": POLICY_FORMAT, "spec": spec, "state_dict": state_dict}


def save_policy(policy: TensorDictModuleBase, example: TensorDictBase, path: str | Path) -> Path:
    """Writes ``policy`` to ``path`` (``torch.save`` of :func:`policy_checkpoint`),
    atomically: a reader never sees a half-written file.

    Args:
        policy: an actor built by :func:`~torchrl_edas.goal_conditioned_actor`.
        example: a batch with its inputs and action (their shapes).
        path: the file (``.pt`` by convention); its folder is made if missing.

    Returns:
        ``path``; :func:`load_policy` reads it back.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_edas import goal_conditioned_actor
        >>> td = TensorDict({"x": torch.randn(4, 2), "goal": torch.zeros(4, 2),
        ...                  "action": torch.zeros(4, 1)}, [4])
        >>> actor = goal_conditioned_actor(td, in_keys=["x", "goal"], num_cells=(8,),
        ...                                goal_keys={"goal": "x"})
        >>> path = save_policy(actor, td, tempfile.mkdtemp() + "/policy.pt")
        >>> policy = load_policy(path)
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     torch.equal(policy(td.clone())["action"], actor(td.clone())["action"])
        True
    """
    state = policy_checkpoint(policy, example)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load_policy(source: str | Path | Mapping) -> TensorDictModuleBase:
    """The actor of a policy file (:func:`save_policy`) or of a training checkpoint that
    carries one under ``"policy"`` (the lab's ``train_policy`` writes them), rebuilt from
    its spec and loaded.

    Reads files with ``torch.load(..., weights_only=True)`` onto the CPU; needs torch,
    torchrl, tensordict and this library only. At evaluation, set
    ``ExplorationType.DETERMINISTIC`` for a TanhNormal's mode.

    Args:
        source: a path, or the dict itself (:func:`policy_checkpoint`, or a checkpoint
            with a ``"policy"`` entry).

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_edas import goal_conditioned_actor
        >>> td = TensorDict({"obs": torch.randn(4, 3), "action": torch.zeros(4, 2)}, [4])
        >>> actor = goal_conditioned_actor(td, in_keys=["obs"], num_cells=(8,),
        ...                                deterministic=True)
        >>> checkpoint = {"step": 10, "policy": policy_checkpoint(actor, td)}
        >>> torch.equal(load_policy(checkpoint)(td.clone())["action"], actor(td)["action"])
        True
        >>> load_policy({"step": 10})
        Traceback (most recent call last):
        ...
        ValueError: <dict> holds no policy of format 'torchrl_edas.policy/1' (keys: ['step']): \
pass a file written by save_policy or a checkpoint with a 'policy' entry
    """
    name = "<dict>" if isinstance(source, Mapping) else str(source)
    state = source
    if not isinstance(source, Mapping):
        try:
            state = torch.load(Path(source), weights_only=True, map_location="cpu")
        except Exception as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            raise ValueError(
                f"{name} is not a readable policy file: {type(err).__name__}: {first}"
            ) from err
    if isinstance(state, Mapping) and state.get("format") != POLICY_FORMAT and "policy" in state:
        state = state["policy"]
    if not isinstance(state, Mapping) or state.get("format") != POLICY_FORMAT:
        if isinstance(state, Mapping) and state.get("format") == 1 and "loss" in state:
            raise ValueError(
                f"{name} is a train_policy checkpoint of format 1, which carries no policy "
                "part: torchrl_edas.experiments.training.load_policy reads it (with the lab "
                "installed)"
            )
        keys = sorted(state) if isinstance(state, Mapping) else type(state).__name__
        raise ValueError(
            f"{name} holds no policy of format {POLICY_FORMAT!r} (keys: {keys}): pass a file "
            "written by save_policy or a checkpoint with a 'policy' entry"
        )
    actor = _build(state["spec"])
    actor.load_state_dict(state["state_dict"])
    return actor
