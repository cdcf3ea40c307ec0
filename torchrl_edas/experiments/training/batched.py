"""K policies of the same shapes trained in one process as one stacked model.

:func:`train_policies` trains what K calls of :func:`~.policy.train_policy` would (K seeds,
or K variants that differ only in their batches), with the members' parameters stacked along
a leading dimension (tensordict's ``TensorDict.from_module`` / ``to_module``, as TorchRL's
ensembles stack theirs) and the library's loss run once per step under :func:`torch.vmap`:
on a CPU, where a small network's step is mostly per-operation overhead, K members cost
far less than K runs (``benchmarks/speed/batched_seeds.py``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch.overrides import TorchFunctionMode
from torchrl.data import ReplayBuffer
from torchrl.envs.transforms import Transform
from tqdm.auto import tqdm

from torchrl_edas.checkpoint import policy_checkpoint
from torchrl_edas.data import stored
from torchrl_edas.experiments.training.buffer import offline_buffer
from torchrl_edas.experiments.training.checkpoints import _CHECKPOINT_FORMAT, _plain, _save
from torchrl_edas.experiments.training.learners import TrainConfig, make_loss
from torchrl_edas.experiments.training.loop import adam, cache_pandas_lookup, soft_update
from torchrl_edas.experiments.training.policy import TrainResult
from torchrl_edas.objectives import crr as _crr
from torchrl_edas.utils import key_str, make_generator

__all__ = ["BATCHED_LEARNERS", "train_policies"]

BATCHED_LEARNERS = ("crr", "bc", "bc_mse")
"""The learners :func:`train_policies` stacks: their losses draw only normal samples (the
policy's), which it draws per member."""
# The only field members may differ in: it shapes the batches, not the model.
_PER_MEMBER = ("relabel_ratio",)


class _MemberDraws(TorchFunctionMode):
    """Takes the loss's normal draws under ``vmap`` from each member's own generator.

    A single run draws its policy samples from torch's global generator; here member ``k``
    draws the same shapes, in the same order, from ``generators[k]`` (which starts where
    that run's global generator would), so its numbers are that run's. ``member`` is the
    batched member index inside ``vmap``: indexing the stacked draws with it gives each
    member its own.
    """

    def __init__(self, generators: Sequence[torch.Generator], member: torch.Tensor) -> None:
        super().__init__()
        self.generators, self.member = generators, member

    def _standard(self, shape: torch.Size, dtype: torch.dtype) -> torch.Tensor:
        draws = [torch.empty(shape, dtype=dtype).normal_(generator=g) for g in self.generators]
        return torch.stack(draws)[self.member]

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        tensors = all(isinstance(a, torch.Tensor) for a in args)
        if func is torch.normal and len(args) == 2 and not kwargs and tensors:
            mean, std = args
            # torch.normal(mean, std) on a CPU: a standard draw, times std, plus mean.
            return self._standard(mean.shape, mean.dtype).mul(std).add(mean)
        if func is torch.Tensor.normal_ and len(args) == 1 and not kwargs:
            return self._standard(args[0].shape, args[0].dtype)  # the rsample path
        return func(*args, **kwargs)


def _check_actions(batch: TensorDictBase, actor, action_key: NestedKey) -> None:
    """CRRLoss's check of the dataset actions against the TanhNormal bounds, done on the
    stacked batch before ``vmap`` (whose members cannot branch on their data)."""
    kwargs = getattr(actor, "distribution_kwargs", {}) or {}
    if "low" not in kwargs or "high" not in kwargs:
        return
    action = batch.get(action_key)
    low, high = torch.as_tensor(kwargs["low"]), torch.as_tensor(kwargs["high"])
    low, high = low.to(action.dtype), high.to(action.dtype)
    if ((action < low) | (action > high)).any():
        raise ValueError(
            f"Dataset actions at key {action_key!r} lie outside the policy's TanhNormal "
            f"bounds [{low.min().item()}, {high.max().item()}]: min {action.min().item()}, "
            f"max {action.max().item()}."
        )


def _configs(config, members: int) -> list[TrainConfig]:
    configs = [config] * members if isinstance(config, TrainConfig) else list(config)
    if len(configs) != members:
        raise ValueError(f"config: one TrainConfig or one per seed ({members}), got {len(configs)}")
    first = configs[0]
    if first.learner not in BATCHED_LEARNERS:
        raise ValueError(
            f"train_policies stacks learners {BATCHED_LEARNERS}, got learner="
            f"{first.learner!r}: train it with train_policy"
        )
    if first.compile is True:
        raise ValueError("train_policies runs its stacked model eager: got compile=True")
    for k, other in enumerate(configs[1:], 1):
        for field in dataclasses.fields(TrainConfig):
            name = field.name
            if name not in _PER_MEMBER and getattr(other, name) != getattr(first, name):
                raise ValueError(
                    f"config[{k}].{name}={getattr(other, name)!r} differs from config[0]'s "
                    f"{getattr(first, name)!r}: members may differ only in {_PER_MEMBER}"
                )
    return configs


def _per_member(value, members: int, name: str) -> list:
    values = list(value) if isinstance(value, (list, tuple)) else [value] * members
    if len(values) != members:
        raise ValueError(f"{name}: one, or one per seed ({members}), got {len(values)}")
    return values


def train_policies(
    data: TensorDictBase | ReplayBuffer | Sequence[TensorDictBase | ReplayBuffer],
    config: TrainConfig | Sequence[TrainConfig],
    *,
    seeds: Sequence[int],
    in_keys: Sequence[NestedKey],
    augment: Callable[..., Transform] | Sequence[Callable[..., Transform] | None] | None = None,
    goal_keys: Mapping[NestedKey, Any] | None = None,
    reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    achieved_key: NestedKey = "position",
    goal_key: NestedKey = "goal",
    generators: Sequence[torch.Generator | None] | None = None,
    checkpoints: Sequence[str | Path] | None = None,
    log_interval: int = 100,
    progress: bool = True,
) -> list[TrainResult]:
    """Trains one policy per seed in ``seeds``, all at once, as one stacked model.

    Member ``k`` is ``torch.manual_seed(seeds[k])`` followed by :func:`train_policy` on
    ``data`` (or ``data[k]``) with ``config[k]`` (one config for all, or one each,
    differing only in ``relabel_ratio``), ``augment[k]`` and ``generator=generators[k]``
    (an eager run: ``compile`` False or ``"auto"``): its networks, batches, translations and
    policy samples are drawn as that run draws them, each member from its own generators,
    which end bit for bit where that run's end. Its numbers equal that run's to float32
    rounding, not bit for bit: the stacked weight gradients are batched matrix products,
    which sum in another order than one member's. Its result is a :class:`TrainResult`
    with the member's own loss, policy, an Adam holding its share of the state, the metrics
    of the last logged interval (``sample_ms`` and ``update_ms``: the stacked step's,
    divided by the members) and a checkpoint that :func:`load_policy` (or the library's
    :func:`torchrl_edas.load_policy`) reads and ``train_policy(resume=...)`` continues.
    torch's global generator is left as it was.

    Each step samples every member's batch from its own buffer, stacks them ``[K, B]``,
    and runs the loss once under :func:`torch.vmap` over the stacked parameters
    (``TensorDict.from_module`` of each member's loss, stacked); one Adam steps the
    stacked parameters, and the targets follow by one ``lerp_`` (the
    :class:`~.loop.ForeachSoftUpdate` of the single run). The stacked model runs eager.

    Args:
        data: the transitions, as :func:`train_policy` takes them, or one dataset per
            member (each seed's own, say), with the same entries and feature shapes.
        config: the training settings; ``learner`` one of :data:`BATCHED_LEARNERS`.

    Keyword Args:
        seeds: the members' seeds of torch's global generator (the networks' initial
            weights, and their policy samples), one member each.
        in_keys, goal_keys, reward_fn, achieved_key, goal_key: as :func:`train_policy`.
        augment: a factory of the augmentation (e.g. ``partial(EquivariantAugment, ...)``),
            or one per member, or None; a ready transform is refused (members would share
            its generator).
        generators: each member's generator of sampling, relabelling and translation (as
            :func:`train_policy`'s ``generator``; None: drawn from its seed, as there).
        checkpoints: where to save each member's final checkpoint (``torch.save``).
        log_interval: steps per metrics interval. progress: a tqdm bar.

    Examples:
        >>> import torch
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> from torchrl_edas.experiments.training import train_policy
        >>> data, keys = point_mass_dataset(2, steps=20), ["position", "velocity", "goal"]
        >>> cfg = TrainConfig(steps=3, batch_size=4, num_cells=(8,))
        >>> runs = train_policies(data, cfg, seeds=[0, 1], in_keys=keys, progress=False)
        >>> _ = torch.manual_seed(1)
        >>> alone = train_policy(data, cfg, in_keys=keys, progress=False)
        >>> all(torch.allclose(a, b, atol=1e-6) for a, b in zip(
        ...     runs[1].policy.parameters(), alone.policy.parameters()))
        True
        >>> train_policies(data, TrainConfig(learner="iql"), seeds=[0], in_keys=keys)
        ... # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: train_policies stacks learners ('crr', 'bc', 'bc_mse'), got learner='iql': ...
    """
    members = len(seeds)
    if members < 1:
        raise ValueError("seeds: at least one, got none")
    if log_interval < 1:
        raise ValueError(f"log_interval must be >= 1, got {log_interval}")
    configs = _configs(config, members)
    config = configs[0]
    if config.steps < 1:
        raise ValueError(f"config.steps must be >= 1, got {config.steps}")
    augments = _per_member(augment, members, "augment")
    for k, aug in enumerate(augments):
        if isinstance(aug, Transform):
            raise TypeError(
                f"augment[{k}] is a ready {type(aug).__name__}: pass a factory of it (e.g. "
                "functools.partial) so each member draws from its own generator"
            )
    gens = _per_member(generators, members, "generators") if generators is not None else None
    if checkpoints is not None and (
        isinstance(checkpoints, (str, Path)) or len(checkpoints) != members
    ):
        raise ValueError(f"checkpoints: one path per seed ({members}), got {checkpoints!r}")
    paths = None if checkpoints is None else list(checkpoints)
    datas = [stored(d) for d in _per_member(data, members, "data")]
    outer_rng = torch.get_rng_state()
    try:
        built = [
            _member(datas[k], configs[k], seeds[k], augments[k], None if gens is None else gens[k],
                    in_keys=in_keys, goal_keys=goal_keys, reward_fn=reward_fn,
                    achieved_key=achieved_key, goal_key=goal_key)
            for k in range(members)
        ]  # fmt: skip
        losses = [b["loss"] for b in built]
        template = losses[0]  # the loss whose code runs, on each member's parameters
        if config.learner == "crr":
            # CRR's critics under vmap, nested in the members': one call for the ensemble,
            # where the loop (a single run's faster path) pays a batched unbind and
            # to_module per critic. The same loss, rounded as the stacked products are.
            hp = {**config.loss_kwargs, "deactivate_vmap": False}
            critics = dataclasses.replace(config, loss_kwargs=hp)
            template = make_loss(datas[0], critics, in_keys=in_keys, goal_keys=goal_keys)[0]
    finally:
        torch.set_rng_state(outer_rng)
    # The stacked state of every member's loss: parameters (trained), targets and the
    # input statistics; its leaves are the optimizer's.
    states = [TensorDict.from_module(loss, as_module=False) for loss in losses]
    shapes = [{key: v.shape for key, v in state.items(True, True)} for state in states]
    for k, other in enumerate(shapes[1:], 1):
        if other != shapes[0]:
            key = next(key for key in shapes[0] if other.get(key) != shapes[0][key])
            raise ValueError(
                f"member {k}'s networks differ from member 0's at {key_str(key)}: shape "
                f"{tuple(other.get(key, ()))} against {tuple(shapes[0][key])} (its data's shapes?)"
            )
    stacked = torch.stack(states)
    stacked = stacked.detach().clone()
    trained = {
        key for key, p in TensorDict.from_module(template).items(True, True) if p.requires_grad
    }
    leaves = {key: stacked.get(key).requires_grad_(True) for key in trained}
    kernel = {"fused": True} if config.fast else {"foreach": True}
    optimizer = torch.optim.Adam(list(leaves.values()), lr=config.lr, **kernel)
    updater = soft_update(template, config.tau)
    pairs = []
    if updater is not None:
        weight = 1 - updater.eps  # ForeachSoftUpdate's: target.lerp_(source, 1 - eps)
        names = [n for n, _ in template.named_children() if n.startswith("target_")]
        pairs = [(n.removeprefix("target_"), n) for n in names if n.endswith("_params")]
    torch_gens = [b["torch"] for b in built]
    is_crr = config.learner == "crr"
    action_key = template.tensor_keys.action

    def member_loss(params: TensorDictBase, batch: TensorDictBase, index: torch.Tensor):
        with _MemberDraws(torch_gens, index), params.to_module(template):
            return template(batch)

    vmapped = torch.vmap(member_loss, (0, 0, 0), randomness="same")
    index = torch.arange(members)
    buffers = [b["buffer"] for b in built]
    sums, count, metrics = None, 0, [{} for _ in range(members)]
    sampling = updating = 0.0
    # CRRLoss checks its dataset actions with a data-dependent branch, which vmap cannot
    # take: the stacked batch is checked before the call (_check_actions), the branch
    # skipped inside it (its guard, is_compiling, answers True there alone).
    skip = _patched(_crr, "is_compiling", lambda: True) if is_crr else contextlib.nullcontext()
    cache_pandas_lookup()  # as train_offline: eager TensorDictModules look pandas up per output
    bar = tqdm(range(1, config.steps + 1), desc="train x" + str(members), disable=not progress)
    with skip:
        for step in bar:
            begin = time.perf_counter()
            batch = _stack([rb.sample() for rb in buffers])
            sampled = time.perf_counter()
            if is_crr:
                _check_actions(batch, template.actor_network, action_key)
            before = torch.get_rng_state()
            out = vmapped(stacked, batch, index)
            if not torch.equal(before, torch.get_rng_state()):
                raise RuntimeError(
                    f"the {type(template).__name__} drew from torch's global generator with "
                    "an operation other than torch.normal: train_policies cannot draw it per "
                    "member"
                )
            total = sum(v.sum() for k, v in out.items() if k.startswith("loss_"))
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            optimizer.step()
            with torch.no_grad():
                for source, target in pairs:
                    stacked.get(target).lerp_(stacked.get(source), weight)
            sampling, updating = (
                sampling + sampled - begin,
                updating + time.perf_counter() - sampled,
            )
            out = out.detach()
            sums, count = (out if sums is None else sums + out), count + 1
            if step % log_interval == 0 or step == config.steps:
                means = sums / count
                timing = {
                    "sample_ms": 1e3 * sampling / count / members,
                    "update_ms": 1e3 * updating / count / members,
                }
                metrics = [
                    {k: v[m].float().mean().item() for k, v in means.items()} | timing
                    for m in range(members)
                ]
                sums, count, sampling, updating = None, 0, 0.0, 0.0
    state = optimizer.state_dict()["state"]
    order = list(leaves)
    results = []
    for m, b in enumerate(built):
        result = _unstack(m, b, stacked, state, order, configs[m], metrics[m], datas[m], in_keys,
                          goal_keys)  # fmt: skip
        if paths is not None:
            _save(result.checkpoint, paths[m])
        results.append(result)
    return results


def _member(data, config, seed, augment, generator, *, in_keys, goal_keys, **buffer) -> dict:
    """One member as :func:`train_policy` starts it, from ``seed``: its loss and policy,
    its buffer and generators, and a generator where that run's global one would be."""
    torch.manual_seed(seed)
    loss, policy = make_loss(data, config, in_keys=in_keys, goal_keys=goal_keys)
    # Every learner but CRR gets its batches cast (CRRLoss casts each batch itself).
    dtype = None if config.learner == "crr" else next(policy.parameters()).dtype
    if generator is None:
        generator = make_generator(seed=int(torch.randint(2**62, ())))
    sampler = make_generator(seed=int(torch.randint(2**62, (), generator=generator)))
    rb = offline_buffer(
        data, batch_size=config.batch_size, dtype=dtype, augment=augment,
        relabel_ratio=config.relabel_ratio, generator=generator, sampler_generator=sampler,
        **buffer,
    )  # fmt: skip
    draws = torch.Generator()
    draws.set_state(torch.get_rng_state())
    return {"loss": loss, "policy": policy, "buffer": rb, "transforms": generator,
            "sampler": sampler, "torch": draws}  # fmt: skip


def _unstack(m, member, stacked, state, order, config, metrics, data, in_keys, goal_keys):
    """Member ``m``'s :class:`TrainResult`: its loss takes its slice of ``stacked``, a fresh
    Adam its slice of the stacked optimizer's ``state`` (leaves in ``order``)."""
    loss, policy = member["loss"], member["policy"]
    own = TensorDict.from_module(loss)
    with torch.no_grad():
        own.update_(stacked[m])
    optimizer = adam(loss, config.lr, fused=config.fast)
    key_of = {id(p): key for key, p in own.items(True, True)}
    for p in optimizer.param_groups[0]["params"]:
        if id(p) not in key_of:
            raise RuntimeError(f"a parameter of {type(loss).__name__} is not in its state")
        leaf = state[order.index(key_of[id(p)])]
        optimizer.state[p] = {
            k: v.clone() if k == "step" else v[m].clone() for k, v in leaf.items()
        }
    shapes = {
        key_str(k): list(data.get(k).shape[1:]) for k in [*policy.in_keys, "action"]
        if data.get(k, None) is not None
    }  # fmt: skip
    weights = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
    checkpoint = {
        "config": dataclasses.asdict(config),
        "in_keys": [key_str(k) for k in in_keys],
        "goal_keys": {key_str(g): _plain(s) for g, s in (goal_keys or {}).items()},
        "shapes": shapes,
        "policy": {**policy_checkpoint(policy, data), "state_dict": weights},
        "format": _CHECKPOINT_FORMAT,
        "step": config.steps,
        "loss": loss.state_dict(),
        "optimizer": optimizer.state_dict(),
        "rng": {name: member[name].get_state() for name in ("torch", "transforms", "sampler")},
    }
    return TrainResult(policy, loss, optimizer, config.steps, {**metrics, "steps": config.steps},
                       checkpoint)  # fmt: skip


def _stack(batches: list[TensorDictBase]) -> TensorDictBase:
    """The members' batches stacked ``[K, B]``; members whose batches carry different
    entries (one relabels, one does not) share the entries they all carry."""
    keys = [set(b.keys(True, True)) for b in batches]
    if any(k != keys[0] for k in keys[1:]):
        common = sorted(set.intersection(*keys), key=str)
        batches = [b.select(*common) for b in batches]
    return torch.stack(batches)


def _patched(module, name: str, value):
    """``module.name`` set to ``value`` for the duration of the context."""

    @contextlib.contextmanager
    def patch():
        old = getattr(module, name)
        setattr(module, name, value)
        try:
            yield
        finally:
            setattr(module, name, old)

    return patch()
