"""CRR updates against d3rlpy's, side by side in one run (d3rlpy is a benchmark extra).

Both learners get the same data (Point Mass sizes: 2-d position, velocity and goal, 2-d
actions, 30,000 transitions in 100 trajectories), the same networks (``--num-cells``, ReLU;
two critics; soft targets at tau 0.005), batch 256, CRR's defaults (beta 1, 4 action samples,
mean advantage, exp weights, max weight 20), Adam at 3e-4, one torch thread. Timed,
interleaved repeat after repeat, medians compared:

- ``update``: one gradient step on a fixed batch (d3rlpy's ``algo.update(batch)``; ours:
  ``CRRLoss`` forward and backward, Adam and the target update as the lab's loop runs them:
  ``adam`` and ``soft_update`` of ``torchrl_edas.experiments.training``. ``ours``: the
  defaults (``TrainConfig()``: the critics in a loop, Adam's fused kernel, pandas looked up
  once, ``cache_pandas_lookup``); ``ours fast=False``: ``TrainConfig(fast=False)``, the
  critics under ``vmap`` and Adam's multi-tensor kernel; ``ours, TorchRL SoftUpdate``: the
  defaults with TorchRL's own target updater);
- ``full``: sample a batch, then the update (d3rlpy's ``ReplayBuffer.sample_transition_batch``;
  ours: a TorchRL ``TensorDictReplayBuffer`` with ``EquivariantAugment``).

Without d3rlpy installed (or with ``--no-d3rlpy``) it says so and times our side alone.
Importing d3rlpy imports pandas, which makes tensordict's per-output ``find_spec("pandas")``
cheap for our side too (``benchmarks/speed/from_any_find_spec.py``); the defaults get the
same through ``cache_pandas_lookup``, as ``train_offline`` does.

``--compiled`` adds both learners compiled: d3rlpy's ``compile_graph=True`` and ours with the
defaults and ``torch.compile`` of the loss's forward, as ``TrainConfig(compile=True)`` (the
optimizer and the target update stay eager), twice: ``cold cache`` compiles into an empty
``TORCHINDUCTOR_CACHE_DIR`` (a fresh folder of this run, unless ``--cache-dir``), ``warm
cache`` again after ``torch._dynamo.reset()``, whose warm-up column is that of a fresh
process on the cache the cold one filled (what a second run of the same shapes pays). The
``break-even`` line divides each warm-up by the compiled step's saving against ``ours``,
both in CPU seconds (the machine is shared: wall seconds move with the others' load): the
steps from which compiling pays (``compile_pays``; ``COMPILE_WARMUP_S`` and
``COMPILE_SAVING_S`` in ``torchrl_edas/experiments/training/loop.py`` hold the cold one at
128 x 128).

    pip install d3rlpy==2.8.1   # or: pip install -e ".[benchmarks]"
    python benchmarks/speed/vs_d3rlpy.py [--num-cells 128 128] [--repeats 10] [--steps 20] \
        [--warmup 20] [--transitions 30000] [--compiled] [--cache-dir DIR] [--no-d3rlpy]
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

# The C++ compiler in this process, not in inductor's worker pool, so that its CPU time is
# counted (a shared machine: a warm-up's wall seconds depend on the others' load). Inductor
# reads it when its config is first imported.
os.environ.setdefault("TORCHINDUCTOR_COMPILE_THREADS", "1")
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import (
    POINT_MASS_GOALS,
    crr_update,
    interleaved,
    point_mass_bounds,
    point_mass_like,
    seconds_per_call,
)
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from torchrl_edas import (
    CRRLoss,
    EquivariantAugment,
    goal_conditioned_actor,
    goal_conditioned_qvalue,
)
from torchrl_edas.experiments.training import adam, soft_update
from torchrl_edas.experiments.training.loop import cache_pandas_lookup

N, LENGTH, BATCH = 30_000, 300, 256
KEYS = ["position", "velocity", "goal"]


class Ours:
    """CRRLoss on TorchRL actors/critics, a TorchRL buffer with EquivariantAugment."""

    def __init__(
        self,
        data: TensorDict,
        cells: tuple[int, ...],
        compiled: bool,
        fast: bool = True,
        torchrl_soft_update: bool = False,
    ) -> None:
        nets = {"in_keys": KEYS, "num_cells": cells, "goal_keys": POINT_MASS_GOALS}
        actor = goal_conditioned_actor(data, **nets)
        qvalue = goal_conditioned_qvalue(data, **nets)
        for net in (actor, qvalue):  # d3rlpy's encoders use ReLU; TorchRL's MLP, Tanh
            for name, module in net.named_modules():
                if isinstance(module, nn.Tanh):
                    parent = net.get_submodule(name.rsplit(".", 1)[0])
                    setattr(parent, name.rsplit(".", 1)[1], nn.ReLU())
        # What TrainConfig(fast=...) sets: the critics in a loop, Adam's fused kernel.
        self.loss = CRRLoss(actor, qvalue, deactivate_vmap=fast)
        self.loss.make_value_estimator(gamma=0.99)
        self.forward = torch.compile(self.loss) if compiled else self.loss
        self.optimizer = adam(self.loss, 3e-4, fused=fast)
        if torchrl_soft_update:
            self.updater = SoftUpdate(self.loss, tau=0.005)
        else:
            self.updater = soft_update(self.loss, 0.005)
        cache_pandas_lookup()  # as train_offline does
        self.rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=BATCH)
        self.rb.extend(data)
        transform = EquivariantAugment(point_mass_bounds(), goal_keys=POINT_MASS_GOALS)
        self.rb.append_transform(transform)
        self.batch = self.rb.sample()

    def update(self, batch=None) -> None:
        batch = self.batch if batch is None else batch
        crr_update(self.forward, self.optimizer, self.updater, batch)

    def full(self) -> None:
        self.update(self.rb.sample())


class D3rlpy:
    """d3rlpy 2.8.1's CRR on the same data and sizes."""

    def __init__(self, data: TensorDict, cells: tuple[int, ...], compiled: bool) -> None:
        import d3rlpy

        obs = torch.cat([data[k] for k in KEYS], -1).numpy()
        done = data["next", "done"].float().numpy()
        self.dataset = d3rlpy.dataset.MDPDataset(
            observations=obs,
            actions=data["action"].numpy(),
            rewards=data["next", "reward"].numpy(),
            terminals=done,
        )
        encoder = d3rlpy.models.encoders.VectorEncoderFactory(hidden_units=list(cells))
        self.algo = d3rlpy.algos.CRRConfig(
            batch_size=BATCH,
            n_critics=2,
            target_update_type="soft",
            tau=0.005,
            actor_encoder_factory=encoder,
            critic_encoder_factory=encoder,
            compile_graph=compiled,
        ).create(device="cpu:0")
        self.algo.build_with_dataset(self.dataset)
        self.batch = self.dataset.sample_transition_batch(BATCH)

    def update(self, batch=None) -> None:
        self.algo.update(self.batch if batch is None else batch)

    def full(self) -> None:
        self.update(self.dataset.sample_transition_batch(BATCH))


def commit() -> str:
    """The checkout's commit, with ``+changes`` where tracked files differ from it."""
    root = Path(__file__).resolve().parents[2]
    git = functools.partial(subprocess.run, cwd=root, capture_output=True, text=True)
    rev = git(["git", "rev-parse", "--short", "HEAD"]).stdout.strip() or "unknown"
    dirty = git(["git", "status", "--porcelain", "--untracked-files=no"]).stdout.strip()
    return rev + ("+changes" if dirty else "")


def cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (the C++ compiler's runs)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def cpu_seconds_per_call(fn, calls: int) -> float:
    """Mean CPU seconds of ``fn()`` over ``calls`` calls."""
    start = cpu_seconds()
    for _ in range(calls):
        fn()
    return (cpu_seconds() - start) / calls


def warm_up(learner, steps: int) -> tuple[float, float]:
    """Wall and CPU seconds of ``steps`` updates then ``steps`` full steps (a compiled learner
    compiles here)."""
    start, cpu = time.perf_counter(), cpu_seconds()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seconds_per_call(learner.update, steps)
        seconds_per_call(learner.full, steps)
    return time.perf_counter() - start, cpu_seconds() - cpu


def fresh_process_warm_up(args: argparse.Namespace, cache: str) -> tuple[float, float]:
    """The compiled learner's warm-up (wall, CPU seconds) in a new process on the compile
    cache ``cache``."""
    cmd = [sys.executable, __file__, "--warm-up-only", "--warmup", str(args.warmup)]
    cmd += ["--transitions", str(args.transitions), "--num-cells", *map(str, args.num_cells)]
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache}
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    wall, cpu = out.split()[-2:]
    return float(wall), float(cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-cells", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--steps", type=int, default=20, help="steps per repeat")
    parser.add_argument("--warmup", type=int, default=20, help="steps before timing")
    parser.add_argument("--transitions", type=int, default=N, help="in trajectories of 300")
    parser.add_argument("--compiled", action="store_true")
    parser.add_argument(
        "--cache-dir", help="compile cache of the cold row (default: a new empty folder)"
    )
    parser.add_argument("--no-d3rlpy", action="store_true", help="time our side alone")
    parser.add_argument("--warm-up-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002 - d3rlpy's sampler draws from NumPy's global state
    data = point_mass_like(args.transitions, LENGTH)
    cells = tuple(args.num_cells)
    if args.warm_up_only:  # the fresh process of fresh_process_warm_up
        print(*warm_up(Ours(data, cells, True), args.warmup))
        return
    peer = not args.no_d3rlpy and importlib.util.find_spec("d3rlpy") is not None
    if not peer and not args.no_d3rlpy:
        print(
            "d3rlpy is not installed (pip install d3rlpy==2.8.1, or the benchmarks extra): "
            "timing our side alone, no ratio to d3rlpy",
            file=sys.stderr,
        )
    cache = args.cache_dir or tempfile.mkdtemp(prefix="vs_d3rlpy_inductor_")
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache  # read by inductor at each compile
    learners = {
        **({"d3rlpy": D3rlpy(data, cells, False)} if peer else {}),
        "ours": Ours(data, cells, False),
        "ours fast=False": Ours(data, cells, False, fast=False),
        "ours, TorchRL SoftUpdate": Ours(data, cells, False, torchrl_soft_update=True),
    }
    if args.compiled:
        learners |= {
            **({"d3rlpy compiled": D3rlpy(data, cells, True)} if peer else {}),
            "ours compiled, cold cache": Ours(data, cells, True),
        }
    warm = {name: warm_up(learner, args.warmup) for name, learner in learners.items()}
    if args.compiled:
        torch._dynamo.reset()  # the warm row compiles again, from the cache the cold one filled
        learners["ours compiled, warm cache"] = Ours(data, cells, True)
        warm_up(learners["ours compiled, warm cache"], args.warmup)
        warm["ours compiled, warm cache"] = fresh_process_warm_up(args, cache)
    timers = {
        (name, kind): functools.partial(seconds_per_call, getattr(learner, kind), args.steps)
        for name, learner in learners.items()
        for kind in ("update", "full")
    }
    if args.compiled:  # the break-even in CPU seconds, as the warm-up: robust to the load
        for name in ("ours", "ours compiled, cold cache"):
            step = learners[name].full
            timers[name, "cpu"] = functools.partial(cpu_seconds_per_call, step, args.steps)
    med = {key: statistics.median(t) * 1e3 for key, t in interleaved(timers, args.repeats).items()}
    print(
        f"torch {torch.__version__}, 1 thread, networks {cells}, batch {BATCH}, medians of "
        f"{args.repeats} interleaved repeats of {args.steps} steps, at {commit()}"
    )
    for name in learners:
        print(
            f"{name:>26}: update {med[name, 'update']:7.2f} ms, full step "
            f"{med[name, 'full']:7.2f} ms (warm-up {warm[name][0]:.1f} s, "
            f"{warm[name][1]:.1f} s CPU)"
        )
    for name in learners:
        if name.startswith("ours") and peer:
            print(
                f"{name} / d3rlpy rate: update {med['d3rlpy', 'update'] / med[name, 'update']:.2f}x"
                f", full step {med['d3rlpy', 'full'] / med[name, 'full']:.2f}x"
            )
    if args.compiled:
        saving = (med["ours", "cpu"] - med["ours compiled, cold cache", "cpu"]) / 1e3
        for kind in ("cold", "warm"):
            wall, cpu = warm[f"ours compiled, {kind} cache"]
            steps = f"{cpu / saving:,.0f} steps" if saving > 0 else "never (no saving)"
            print(
                f"break-even, {kind} cache: warm-up {cpu:.1f} s CPU ({wall:.1f} s wall) / "
                f"saving {saving * 1e3:.2f} ms CPU a full step = {steps}"
            )
        print(f"compile cache: {cache}")


if __name__ == "__main__":
    main()
