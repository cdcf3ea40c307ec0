"""The offline training loop: Adam, Polyak target updates, logging and callbacks."""

from __future__ import annotations

import importlib.util
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Literal

import torch
from torchrl.data import TensorDictReplayBuffer
from torchrl.objectives import LossModule, SoftUpdate
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_edas.objectives import CRRLoss

__all__ = [
    "COMPILE_SAVING_S",
    "COMPILE_WARMUP_S",
    "ForeachSoftUpdate",
    "adam",
    "cache_pandas_lookup",
    "compile_pays",
    "soft_update",
    "train_offline",
]

# The warm-up of a compiled CRR step on an empty compile cache and the time a compiled full
# step then saves against the eager default, both in CPU seconds (batch 256, networks
# 128 x 128, one torch thread, AMD EPYC): the "break-even, cold cache" line of
# ``python benchmarks/speed/vs_d3rlpy.py --num-cells 128 128 --repeats 7 --compiled`` at
# 1df2c27 (benchmarks/results/vs_d3rlpy.txt), 76.1 s / 7.50 ms = 10,145 steps. Losses
# without a measured saving are not compiled by ``compile="auto"``.
COMPILE_WARMUP_S = {CRRLoss: 76.1}
COMPILE_SAVING_S = {CRRLoss: 0.0075}


def compile_pays(loss: LossModule, steps: int) -> bool:
    """Whether ``steps`` compiled steps of ``loss`` save more time than compiling costs.

    The break-even is :data:`COMPILE_WARMUP_S` over :data:`COMPILE_SAVING_S`, measured once on
    a CPU for each loss class with a measured saving (a subclass counts as its class); a loss
    of another class is never worth it here. The warm-up is that of an empty compile cache:
    with torch's on-disk cache already holding the run's kernels it is shorter, so the choice
    errs towards eager.

    Examples:
        >>> from torchrl.objectives import BCLoss
        >>> loss = CRRLoss.__new__(CRRLoss)  # the class is what decides
        >>> compile_pays(loss, 100), compile_pays(loss, 100_000)
        (False, True)
        >>> compile_pays(BCLoss.__new__(BCLoss), 100_000)
        False
    """
    for cls, warmup in COMPILE_WARMUP_S.items():
        if isinstance(loss, cls):
            return steps * COMPILE_SAVING_S[cls] > warmup
    return False


def cache_pandas_lookup() -> bool:
    """Makes tensordict's per-output ``importlib.util.find_spec("pandas")`` a dictionary look-up,
    and says whether pandas can be imported.

    tensordict 0.14's ``TensorDict.from_any``, which ``TensorDictModule`` calls on every
    output tensor, asks ``find_spec("pandas")`` each time: a search of ``sys.path`` unless
    pandas is in ``sys.modules`` (``benchmarks/speed/from_any_find_spec.py`` measures it).
    This imports pandas once where it is installed, and otherwise records it in
    ``sys.modules`` as ``None``, Python's own mark of a module that cannot be imported
    (``import pandas`` raises ``ModuleNotFoundError`` as it would anyway). Nothing else
    changes: the same tensors, the same numbers.

    Examples:
        >>> import importlib.util
        >>> installed = cache_pandas_lookup()
        >>> (importlib.util.find_spec("pandas") is not None) == installed
        True
    """
    return _cache_lookup("pandas")


def _cache_lookup(name: str) -> bool:
    """``name`` imported where it is installed, else marked absent (``None``) in sys.modules."""
    if name not in sys.modules:
        if importlib.util.find_spec(name) is None:
            sys.modules[name] = None
        else:
            importlib.import_module(name)
    return sys.modules[name] is not None


def adam(loss: LossModule, lr: float, *, fused: bool = False) -> torch.optim.Adam:
    """Adam over ``loss``'s parameters with its multi-tensor (``foreach``) kernels, or with
    its ``fused`` kernel.

    torch picks the per-tensor loop on a CPU by default; the multi-tensor one computes the
    same numbers, one kernel per operation for all parameters instead of one per parameter
    (docs/design-notes-lab.md, "CRRLoss against d3rlpy's CRR"). The fused one does every
    operation in one kernel, faster again, but rounds differently (``TrainConfig.fast``).
    """
    kernel = {"fused": True} if fused else {"foreach": True}
    return torch.optim.Adam(loss.parameters(), lr=lr, **kernel)


class ForeachSoftUpdate(SoftUpdate):
    """TorchRL's :class:`~torchrl.objectives.SoftUpdate`, without its per-step copies.

    ``SoftUpdate`` lerps ``target.data`` towards ``source.data``: two ``.data`` views of each
    parameter TensorDict, rebuilt at every step, cost a measurable share of a CRR update
    (docs/design-notes-lab.md, "Fast by default, compiled when it pays";
    benchmarks/speed/vs_d3rlpy.py).
    This lerps the parameter TensorDicts themselves under ``no_grad``: the same
    multi-tensor kernel on the same tensors, so the same numbers, bit for bit.

    Examples:
        >>> import torch
        >>> from torchrl.modules import MLP, ValueOperator
        >>> from torchrl.objectives import DQNLoss
        >>> loss = DQNLoss(ValueOperator(MLP(in_features=3, out_features=2, num_cells=[4]),
        ...                              in_keys=["observation"]), action_space="one-hot")
        >>> updater = ForeachSoftUpdate(loss, tau=0.5)
        >>> with torch.no_grad():
        ...     _ = loss.value_network_params.apply(lambda p: p.add_(1.0))
        >>> updater.step()
        >>> target, online = loss.target_value_network_params, loss.value_network_params
        >>> torch.allclose(target["module", "0", "bias"], online["module", "0", "bias"] - 0.5)
        True
    """

    def _step(self, p_source, p_target) -> None:
        with torch.no_grad():
            p_target.lerp_(p_source, 1 - self.eps)


def soft_update(loss: LossModule, tau: float) -> SoftUpdate | None:
    """A :class:`ForeachSoftUpdate` of ``loss``'s targets at rate ``tau``, or None if it has
    none."""
    # TorchRL's own test for target networks (SoftUpdate raises without them).
    has_targets = any(
        name.startswith("target_") and name.endswith("_params") for name, _ in loss.named_children()
    )
    return ForeachSoftUpdate(loss, tau=tau) if has_targets else None


def train_offline(
    loss: LossModule,
    buffer: TensorDictReplayBuffer,
    *,
    steps: int,
    lr: float = 3e-4,
    tau: float = 0.005,
    logger: Logger | None = None,
    prefix: str = "train",
    log_interval: int = 100,
    progress: bool = True,
    ignore: Sequence[str] = (),
    optimizer: torch.optim.Optimizer | None = None,
    start: int = 0,
    callbacks: Mapping[str, Callable[[int], Mapping[str, float]]] | None = None,
    callback_every: int | None = None,
    after_step: Callable[[int, torch.optim.Optimizer], None] | None = None,
    updater: SoftUpdate | None = None,
    compile: bool | Literal["auto"] = "auto",
) -> dict[str, float]:
    """Adam on ``loss_*`` of ``loss`` over ``steps`` buffer samples, Polyak targets.

    Target networks, where the loss has them (TorchRL's ``target_*_params``), follow the
    online ones through ``SoftUpdate``; a loss without them (``BCLoss``) trains as it is.

    Every ``log_interval`` steps the batch-averaged outputs of the loss are logged as
    ``<prefix>/<name>``, with the mean milliseconds of ``buffer.sample()`` (sampling and the
    buffer's transforms: relabelling, translation) as ``<prefix>/sample_ms`` and of the
    update (loss, backward, optimizer, targets) as ``<prefix>/update_ms``. Every
    ``callback_every`` steps each callback ``name: fn(step) -> {metric: value}`` runs (an
    evaluation, say: :func:`evaluation_callback`) and its metrics are logged as
    ``<prefix>/<name>/<metric>``.

    Args:
        loss: a TorchRL loss (``CRRLoss``, ``IQLLoss``, ...).
        buffer: where batches come from (augmented on the fly, if it has the transform).

    Keyword Args:
        steps: gradient steps. lr: Adam's learning rate. tau: ``SoftUpdate``'s rate.
        logger: a TorchRL logger. prefix: the metrics' namespace.
        progress: show a tqdm progress bar.
        ignore: ``loss_*`` entries logged but not minimized (CQL's ``loss_actor_bc``, the
            loss of its optional behaviour-cloning warm-up).
        optimizer: the optimizer to step (default: :func:`adam` at ``lr``); pass one to
            resume with its state.
        start: steps already done (a resumed run continues from ``start + 1``).
        callbacks, callback_every: see above.
        after_step: called as ``after_step(step, optimizer)`` after each update (a
            checkpoint writer, say).
        compile: run the loss's forward through ``torch.compile``; ``"auto"``: where the
            steps left to run pay for the warm-up (:func:`compile_pays`).
        updater: the target updater (default: a ``SoftUpdate`` at ``tau`` where the loss
            has targets). TorchRL's updaters copy the online networks into the targets when
            built, so a resumed run passes the one it built before loading its targets.

    Returns:
        the loss outputs of the last logged interval, averaged, plus ``"steps"``.

    Examples:
        >>> import torch
        >>> from torchrl_edas import CRRLoss, goal_conditioned_actor, goal_conditioned_qvalue
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> from torchrl_edas.experiments.training import offline_buffer
        >>> _ = torch.manual_seed(0)
        >>> data = point_mass_dataset(1, steps=20)
        >>> keys = ["position", "velocity", "goal"]
        >>> loss = CRRLoss(goal_conditioned_actor(data, in_keys=keys, num_cells=(8,)),
        ...                goal_conditioned_qvalue(data, in_keys=keys, num_cells=(8,)))
        >>> out = train_offline(loss, offline_buffer(data, batch_size=4), steps=3,
        ...                     progress=False)
        >>> out["steps"], "loss_actor" in out
        (3, True)
    """
    if steps < 1 or log_interval < 1:
        raise ValueError(f"steps and log_interval must be >= 1, got {steps}, {log_interval}")
    if not 0 <= start <= steps:
        raise ValueError(f"start must be in [0, steps={steps}], got {start}")
    if callbacks and (callback_every is None or callback_every < 1):
        raise ValueError(f"callbacks need callback_every >= 1, got {callback_every!r}")
    if optimizer is None:
        optimizer = adam(loss, lr)
    if updater is None:
        updater = soft_update(loss, tau)
    if not (isinstance(compile, bool) or compile == "auto"):
        raise ValueError(f"compile must be True, False or 'auto', got {compile!r}")
    if compile == "auto":
        compile = compile_pays(loss, steps - start)
    cache_pandas_lookup()  # eager TensorDictModules look pandas up on every output
    forward = torch.compile(loss) if compile else loss
    sums, count, metrics = None, 0, {}
    sampling = updating = 0.0
    bar = tqdm(range(start + 1, steps + 1), desc=prefix, disable=not progress)
    for step in bar:
        begin = time.perf_counter()
        batch = buffer.sample()
        sampled = time.perf_counter()
        out = forward(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_") and k not in ignore)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        if updater is not None:
            updater.step()
        sampling, updating = sampling + sampled - begin, updating + time.perf_counter() - sampled
        if after_step is not None:
            after_step(step, optimizer)
        out = out.detach()
        sums, count = (out if sums is None else sums + out), count + 1
        if step % log_interval == 0 or step == steps:
            # Some losses return per-sample diagnostics (TD3BCLoss's values): their batch mean.
            metrics = {k: v.float().mean().item() for k, v in (sums / count).items()}
            metrics |= {"sample_ms": 1e3 * sampling / count, "update_ms": 1e3 * updating / count}
            bar.set_postfix({k: f"{v:.3g}" for k, v in metrics.items() if k.startswith("loss_")})
            if logger is not None:
                for name, value in metrics.items():
                    logger.log_scalar(f"{prefix}/{name}", value, step=step)
            sums, count, sampling, updating = None, 0, 0.0, 0.0
        if callbacks and step % callback_every == 0:
            for name, callback in callbacks.items():
                for metric, value in callback(step).items():
                    metrics[f"{name}/{metric}"] = value
                    if logger is not None:
                        logger.log_scalar(f"{prefix}/{name}/{metric}", value, step=step)
    return {**metrics, "steps": steps}
