"""CRR updates against d3rlpy's, side by side in one run (d3rlpy is a benchmark extra).

Both learners get the same data (Point Mass sizes: 2-d position, velocity and goal, 2-d
actions, 30,000 transitions in 100 trajectories), the same networks (``--num-cells``, ReLU;
two critics; soft targets at tau 0.005), batch 256, CRR's defaults (beta 1, 4 action samples,
mean advantage, exp weights, max weight 20), Adam at 3e-4, one torch thread. Timed,
interleaved repeat after repeat, medians compared:

- ``update``: one gradient step on a fixed batch (d3rlpy's ``algo.update(batch)``; ours:
  ``CRRLoss`` forward and backward, Adam and the target update as the lab's loop runs them:
  ``adam`` and ``soft_update`` of ``torchrl_edas.experiments.training``; ``ours fast``
  with what ``TrainConfig(fast=True)`` changes, the critics in a loop and Adam's fused
  kernel; ``ours, TorchRL SoftUpdate`` with TorchRL's own target updater);
- ``full``: sample a batch, then the update (d3rlpy's ``ReplayBuffer.sample_transition_batch``;
  ours: a TorchRL ``TensorDictReplayBuffer`` with ``EquivariantAugment``).

Without d3rlpy installed (or with ``--no-d3rlpy``) it says so and times our side alone.

``--compiled`` adds both learners compiled: d3rlpy's ``compile_graph=True`` and ours with
``torch.compile`` of the loss's forward, as ``TrainConfig(compile=True)`` (the optimizer
and the target update stay eager).

    pip install d3rlpy==2.8.1   # or: pip install -e ".[benchmarks]"
    python benchmarks/speed/vs_d3rlpy.py [--num-cells 128 128] [--repeats 10] [--steps 20] \
        [--warmup 20] [--transitions 30000] [--compiled] [--no-d3rlpy]
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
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

N, LENGTH, BATCH = 30_000, 300, 256
KEYS = ["position", "velocity", "goal"]


class Ours:
    """CRRLoss on TorchRL actors/critics, a TorchRL buffer with EquivariantAugment."""

    def __init__(
        self,
        data: TensorDict,
        cells: tuple[int, ...],
        compiled: bool,
        fast: bool = False,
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-cells", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--steps", type=int, default=20, help="steps per repeat")
    parser.add_argument("--warmup", type=int, default=20, help="steps before timing")
    parser.add_argument("--transitions", type=int, default=N, help="in trajectories of 300")
    parser.add_argument("--compiled", action="store_true")
    parser.add_argument("--no-d3rlpy", action="store_true", help="time our side alone")
    args = parser.parse_args()
    peer = not args.no_d3rlpy and importlib.util.find_spec("d3rlpy") is not None
    if not peer and not args.no_d3rlpy:
        print(
            "d3rlpy is not installed (pip install d3rlpy==2.8.1, or the benchmarks extra): "
            "timing our side alone, no ratio to d3rlpy",
            file=sys.stderr,
        )
    torch.set_num_threads(1)
    torch.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002 - d3rlpy's sampler draws from NumPy's global state
    data = point_mass_like(args.transitions, LENGTH)
    cells = tuple(args.num_cells)
    learners = {
        **({"d3rlpy": D3rlpy(data, cells, False)} if peer else {}),
        "ours": Ours(data, cells, False),
        "ours, TorchRL SoftUpdate": Ours(data, cells, False, torchrl_soft_update=True),
        "ours fast": Ours(data, cells, False, fast=True),
    }
    if args.compiled:
        learners |= {
            **({"d3rlpy compiled": D3rlpy(data, cells, True)} if peer else {}),
            "ours compiled": Ours(data, cells, True),
            "ours fast compiled": Ours(data, cells, True, fast=True),
        }
    warm = {}
    for name, learner in learners.items():
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            seconds_per_call(learner.update, args.warmup)
            seconds_per_call(learner.full, args.warmup)
        warm[name] = time.perf_counter() - start
    timers = {
        (name, kind): functools.partial(seconds_per_call, getattr(learner, kind), args.steps)
        for name, learner in learners.items()
        for kind in ("update", "full")
    }
    med = {key: statistics.median(t) * 1e3 for key, t in interleaved(timers, args.repeats).items()}
    print(
        f"torch {torch.__version__}, 1 thread, networks {cells}, batch {BATCH}, medians of "
        f"{args.repeats} interleaved repeats of {args.steps} steps"
    )
    for name in learners:
        print(
            f"{name:>26}: update {med[name, 'update']:7.2f} ms, full step "
            f"{med[name, 'full']:7.2f} ms (warm-up {warm[name]:.1f} s)"
        )
    for name in learners:
        if name.startswith("ours") and peer:
            peer = "d3rlpy compiled" if "compiled" in name else "d3rlpy"
            print(
                f"{name} / {peer} rate: update {med[peer, 'update'] / med[name, 'update']:.2f}x"
                f", full step {med[peer, 'full'] / med[name, 'full']:.2f}x; full step / d3rlpy "
                f"eager {med['d3rlpy', 'full'] / med[name, 'full']:.2f}x"
            )


if __name__ == "__main__":
    main()
