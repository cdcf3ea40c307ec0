"""What EquivariantAugment costs at rb.sample() time, measured side by side in one run.

For each batch size and state size, the same buffer is sampled with no transform, with an
identity Transform (TorchRL's own cost of having any transform), with two references, and with
EquivariantAugment; all are interleaved repeat after repeat and the medians compared. The
references: ``draw`` only draws the ``[batch, dim]`` uniform numbers and keeps them (the least
any random translation must do), ``arith`` the arithmetic any translation must do (the draw,
its ``lerp`` into the bounds and the three adds, read with tensordict's private getters and
kept, not written back), ``naive`` is the textbook version (one draw, one ``lerp``,
then ``td.set(k, td.get(k) + u)`` for the state, next state and goal). Then the memory of the
materialized ``augment(copies=M)`` is compared with on-the-fly augmentation, which stores nothing.

``--baseline REV`` adds EquivariantAugment as ``augment.py`` was at git revision REV
(``edas@REV``), so a change is timed before and after in the same run.

    python benchmarks/speed/augment_overhead.py [--repeats 30] [--calls 200] [--threads 1]
        [--batches 256 4096] [--dims 4 64] [--baseline REV]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import Identity, buffer, interleaved, module_at_revision, sample_seconds
from tensordict import TensorDict
from torchrl.envs.transforms import Transform

from torchrl_edas import EquivariantAugment, TranslationBounds, augment


class DrawOnly(Transform):
    def __init__(self, dim: int):
        super().__init__()
        self.shape = torch.Size([dim])

    def forward(self, tensordict):
        self.__dict__["u"] = torch.rand(tensordict.batch_size + self.shape)
        return tensordict


class Arithmetic(Transform):
    def __init__(self, bounds: TranslationBounds):
        super().__init__()
        self.__dict__["bounds"] = bounds.low["observation"], bounds.high["observation"]

    def forward(self, tensordict):
        low, high = self.__dict__["bounds"]
        u = torch.lerp(low, high, torch.rand(*tensordict.batch_size, low.shape[0]))
        nxt = tensordict._get_str("next", None)
        xs = (
            tensordict._get_str("observation", None),
            nxt._get_str("observation", None),
            tensordict._get_str("goal", None),
        )
        self.__dict__["out"] = [x + u for x in xs]
        return tensordict


class Naive(Transform):
    def __init__(self, bounds: TranslationBounds):
        super().__init__()
        self.low = bounds.low["observation"]
        self.high = bounds.high["observation"]

    def forward(self, tensordict):
        u = torch.lerp(self.low, self.high, torch.rand(tensordict.batch_size + self.low.shape))
        for key in ("observation", ("next", "observation"), "goal"):
            tensordict.set(key, tensordict.get(key) + u)
        return tensordict


def dataset(n: int, dim: int) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(n, dim, generator=g)
    return TensorDict(
        {
            "observation": obs,
            "goal": torch.randn(n, dim, generator=g),
            "action": torch.randn(n, 2, generator=g),
            "next": {
                "observation": obs + 0.01,
                "reward": torch.zeros(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        batch_size=[n],
    )


def bounds_for(dim: int) -> TranslationBounds:
    # Half the dimensions translatable (positions), half not (velocities), as in Point Mass.
    half = dim // 2
    high = torch.cat([torch.full((half,), 0.3), torch.zeros(dim - half)])
    return TranslationBounds({"observation": (-high, high)})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batches", type=int, nargs="+", default=[256, 4096])
    parser.add_argument("--dims", type=int, nargs="+", default=[4, 64], help="state sizes")
    parser.add_argument("--size", type=int, default=100_000, help="transitions in the buffer")
    parser.add_argument("--copies", type=int, default=10, help="M for augment(copies=M)")
    parser.add_argument("--baseline", metavar="REV", help="also time augment.py at revision REV")
    args = parser.parse_args()
    baseline = (
        module_at_revision("torchrl_edas/augment.py", args.baseline).EquivariantAugment
        if args.baseline
        else None
    )
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), buffer of {args.size} transitions")
    print(f"medians of {args.repeats} interleaved repeats of {args.calls} rb.sample() calls")
    if baseline is not None:
        print(f"baseline: EquivariantAugment at {args.baseline}")
    print()
    names = (
        "none",
        "identity",
        "draw",
        "arith",
        "naive",
        "edas",
        *(("baseline",) if baseline else ()),
    )
    print(
        f"{'batch':>6} {'dim':>4}"
        + "".join(f"{n + ' us':>12}" for n in names)
        + "".join(f"{n + '/ident':>15}" for n in names[2:])
        + f"{'edas/naive':>12}{'edas/arith':>12}"
    )
    for batch in args.batches:
        for dim in args.dims:
            data = dataset(args.size, dim)
            rbs = {
                "none": buffer(data, batch, None),
                "identity": buffer(data, batch, Identity()),
                "draw": buffer(data, batch, DrawOnly(dim)),
                "arith": buffer(data, batch, Arithmetic(bounds_for(dim))),
                "naive": buffer(data, batch, Naive(bounds_for(dim))),
                "edas": buffer(
                    data,
                    batch,
                    EquivariantAugment(bounds_for(dim), goal_keys={"goal": "observation"}),
                ),
            }
            if baseline is not None:
                rbs["baseline"] = buffer(
                    data, batch, baseline(bounds_for(dim), goal_keys={"goal": "observation"})
                )
            for rb in rbs.values():
                sample_seconds(rb, 20)
            timers = {
                name: functools.partial(sample_seconds, rb, args.calls) for name, rb in rbs.items()
            }
            times = interleaved(timers, args.repeats)
            med = {name: statistics.median(t) * 1e6 for name, t in times.items()}
            print(
                f"{batch:>6} {dim:>4}"
                + "".join(f"{med[n]:>12.1f}" for n in names)
                + "".join(f"{med[n] / med['identity']:>15.3f}" for n in names[2:])
                + f"{med['edas'] / med['naive']:>12.3f}{med['edas'] / med['arith']:>12.3f}"
            )

    data = dataset(args.size, 4)
    stored = data.bytes()
    materialized = augment(
        data, bounds_for(4), copies=args.copies, goal_keys={"goal": "observation"}
    )
    print(
        f"\nmemory, 4-dim state, {args.size} transitions: storage {stored / 2**20:.1f} MiB; "
        "on-the-fly EquivariantAugment adds 0 bytes of storage (one [batch, dim] draw per call); "
        f"augment(copies={args.copies}) holds {materialized.bytes() / 2**20:.1f} MiB "
        f"({materialized.bytes() / stored:.1f}x the dataset)"
    )


if __name__ == "__main__":
    main()
