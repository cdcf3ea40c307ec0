"""The checkpoint format of :func:`~torchrl_edas.experiments.training.train_policy`: a dict
of tensors, lists and strings that ``torch.load(..., weights_only=True)`` reads, saved
atomically; :func:`load_policy` rebuilds the policy from it.

Format 2 carries the policy in the library's format under ``"policy"``
(:func:`torchrl_edas.policy_checkpoint`), so :func:`torchrl_edas.load_policy` reloads it with
torch, torchrl, tensordict and torchrl_edas alone; the rest (config, loss, optimizer,
generators) is for resuming. Format 1 (no ``"policy"``) stays readable here: its policy is
rebuilt from the whole loss, which needs the lab.
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import NestedKey, TensorDict
from tensordict.nn import TensorDictModuleBase

from torchrl_edas.checkpoint import load_policy as load_policy_file
from torchrl_edas.experiments.files import atomic_write
from torchrl_edas.experiments.training.learners import TrainConfig, make_loss
from torchrl_edas.utils import key_str

__all__ = ["load_policy"]

_CHECKPOINT_FORMAT = 2
_READABLE_FORMATS = (1, 2)  # 1: before checkpoints carried the policy part


def _plain(value):
    """A goal_keys value as lists and strings (what weights_only loading accepts)."""
    if isinstance(value, tuple) and len(value) == 2 and not isinstance(value[1], str):
        dims = value[1]
        dims = [dims.start, dims.stop] if isinstance(dims, slice) else list(dims)
        return {"state": key_str(value[0]), "dims": dims}
    return key_str(value)


def _save(state: dict, path: str | Path) -> None:
    """Writes ``state`` to ``path`` with ``torch.save``, atomically: to a temporary file in
    the same folder (made if missing), then renamed over ``path``, so a reader never sees a
    half-written checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: torch.save(state, tmp))


def _read_checkpoint(path: str | Path | dict) -> dict:
    state = path if isinstance(path, dict) else _load_file(path)
    if not isinstance(state, dict) or state.get("format") not in _READABLE_FORMATS:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        name = "<dict>" if isinstance(path, dict) else path
        raise ValueError(
            f"{name} is not a train_policy checkpoint of format {_READABLE_FORMATS} "
            f"(its format: {found!r})"
        )
    return state


def _load_file(path: str | Path) -> dict:
    try:
        state = torch.load(Path(path), weights_only=True)
    except Exception as err:
        raise ValueError(
            f"{path} is not a readable checkpoint: {type(err).__name__}: {err}"
        ) from err
    return state


def load_policy(path: str | Path | dict) -> TensorDictModuleBase:
    """The policy of a :func:`train_policy` checkpoint (a file, or the dict itself: a
    :attr:`TrainResult.checkpoint`), rebuilt and loaded.

    Reads the file with ``torch.load(..., weights_only=True)``. A checkpoint of format 2
    goes to the library's :func:`torchrl_edas.load_policy` (its ``"policy"`` entry: the
    actor's spec and weights; the simulators are not needed, nor this function); one of
    format 1 has its whole loss rebuilt from the saved config and input shapes (no data is
    needed), which then takes the saved parameters and input statistics.

    Examples:
        >>> import tempfile, torch
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> from torchrl_edas.experiments.training import train_policy
        >>> _ = torch.manual_seed(0)
        >>> data, path = point_mass_dataset(2, steps=20), tempfile.mkdtemp() + "/run.pt"
        >>> run = train_policy(data, TrainConfig(steps=2, batch_size=4, num_cells=(8,)),
        ...                    in_keys=["position", "velocity", "goal"],
        ...                    goal_keys={"goal": "position"}, checkpoint=path, progress=False)
        >>> policy = load_policy(path)
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     same = torch.equal(policy(data[:5].float())["action"],
        ...                        run.policy(data[:5].float())["action"])
        >>> same
        True
    """
    state = _read_checkpoint(path)
    if "policy" in state:
        return load_policy_file(state["policy"])
    hp = dict(state["config"])
    hp["num_cells"] = tuple(hp["num_cells"])
    config = TrainConfig(**hp)
    keys = [_key(k) for k in state["shapes"]]
    example = TensorDict(
        {k: torch.zeros(2, *shape) for k, shape in zip(keys, state["shapes"].values())}, [2]
    )
    goal_keys = {
        _key(g): _key(s) if isinstance(s, str) else (_key(s["state"]), s["dims"])
        for g, s in state["goal_keys"].items()
    }
    loss, policy = make_loss(
        example, config, in_keys=[_key(k) for k in state["in_keys"]], goal_keys=goal_keys
    )
    loss.load_state_dict(state["loss"])
    return policy


def _key(name: str) -> NestedKey:
    parts = tuple(name.split("."))
    return parts[0] if len(parts) == 1 else parts
