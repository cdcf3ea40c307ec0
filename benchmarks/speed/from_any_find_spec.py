"""tensordict's ``TensorDict.from_any`` looks pandas up on every module output: a reproducer.

``TensorDictModule`` writes each output tensor through ``TensorDict.from_any``, which, for a
plain ``torch.Tensor``, falls through its type checks to ``importlib.util.find_spec("pandas")``
(tensordict 0.14, ``base.py``). Where pandas is installed the first call imports it and the
later ones find it in ``sys.modules`` (a dictionary look-up); where it is not (the library's
own dependencies do not bring it), every call searches the whole of ``sys.path`` again.

Part 1 needs torch and tensordict alone, ready to paste into an upstream report: the cost of
``find_spec`` of a module that is not installed (``pandas`` itself where it is absent, else a
stand-in name that walks the same finders), of the same name once ``sys.modules`` marks it
absent (``None``: what ``cache_pandas_lookup`` does), and of ``from_any`` and a
``TensorDictModule`` forward here. Part 2 counts the look-ups in one eager CRR step of this
project (defaults, batch 256, networks ``--num-cells``, one torch thread), times the step,
and prints the share the look-ups would take without pandas.

    python benchmarks/speed/from_any_find_spec.py [--calls 2000] [--num-cells 128 128] \
        [--repeats 7] [--steps 20]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import timeit
from pathlib import Path

import torch


def part1(calls: int) -> dict[str, float]:
    """Microseconds per call of the look-ups, ``from_any`` and a module forward (torch and
    tensordict only)."""
    import tensordict
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    def us(fn) -> float:
        return min(timeit.repeat(fn, number=calls, repeat=3)) / calls * 1e6

    installed = importlib.util.find_spec("pandas") is not None
    absent = "pandas_not_installed_stand_in" if installed else "pandas"
    print(f"tensordict {tensordict.__version__}, torch {torch.__version__}, Python {sys.version}")
    print(
        f"pandas installed: {installed}; {len(sys.path)} sys.path entries, "
        f"{len(sys.meta_path)} meta path finders"
    )
    cost = {"miss": us(lambda: importlib.util.find_spec(absent))}
    sys.modules[absent] = None  # Python's mark of a module that cannot be imported
    cost["marked"] = us(lambda: importlib.util.find_spec(absent))
    del sys.modules[absent]
    x = torch.zeros(3)
    module = TensorDictModule(torch.nn.Identity(), in_keys=["x"], out_keys=["y"])
    td = TensorDict({"x": x}, [3])
    TensorDict.from_any(x)  # imports pandas where installed
    cost["from_any"] = us(lambda: TensorDict.from_any(x))
    cost["module"] = us(lambda: module(td))
    print(f"  find_spec({absent!r}), not installed: {cost['miss']:8.1f} us a call")
    print(f"  the same, marked None in sys.modules:  {cost['marked']:8.1f} us a call")
    print(f"  TensorDict.from_any(tensor), here:     {cost['from_any']:8.1f} us a call")
    print(f"  TensorDictModule(Identity) forward:    {cost['module']:8.1f} us a call")
    return cost


def part2(args: argparse.Namespace, miss_us: float) -> None:
    """Look-ups per CRR step, the step's time, and the look-ups' share without pandas."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
    from _common import POINT_MASS_GOALS, point_mass_like, seconds_per_call

    from torchrl_edas import CRRLoss, goal_conditioned_actor, goal_conditioned_qvalue
    from torchrl_edas.experiments.training import adam, offline_buffer, soft_update

    torch.manual_seed(0)
    data = point_mass_like(30_000)
    nets = {"in_keys": ["position", "velocity", "goal"], "num_cells": tuple(args.num_cells)}
    nets["goal_keys"] = POINT_MASS_GOALS
    loss = CRRLoss(goal_conditioned_actor(data, **nets), goal_conditioned_qvalue(data, **nets))
    loss.make_value_estimator(gamma=0.99)
    optimizer, updater = adam(loss, 3e-4, fused=True), soft_update(loss, 0.005)
    rb = offline_buffer(data, batch_size=256)

    def step() -> None:
        out = loss(rb.sample())
        optimizer.zero_grad(set_to_none=True)
        (out["loss_actor"] + out["loss_qvalue"]).backward()
        optimizer.step()
        updater.step()

    seconds_per_call(step, 5)
    calls, original = [0], importlib.util.find_spec

    def counting(name, package=None):
        calls[0] += name == "pandas"
        return original(name, package)

    importlib.util.find_spec = counting
    try:
        step()
    finally:
        importlib.util.find_spec = original
    ms = statistics.median(seconds_per_call(step, args.steps) for _ in range(args.repeats)) * 1e3
    spent = calls[0] * miss_us / 1e3
    print(f"\nCRR step (defaults), networks {tuple(args.num_cells)}, batch 256, 1 thread:")
    print(f"  find_spec('pandas') calls a step: {calls[0]}")
    print(
        f"  step {ms:.2f} ms with the look-up cheap (median of {args.repeats} x {args.steps}); "
        f"without pandas the calls add {calls[0]} x {miss_us:.1f} us = {spent:.2f} ms, "
        f"{spent / (ms + spent):.1%} of that step"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--num-cells", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cost = part1(args.calls)
    part2(args, cost["miss"])


if __name__ == "__main__":
    main()
