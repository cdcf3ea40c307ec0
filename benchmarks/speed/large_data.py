"""Peak memory of steps 1-2 and of a sweep cell's training, against the data's size.

For each size and each storage a fresh process builds a dataset of Point Mass's layout (the
keys, dtypes and trajectories of ``point_mass_dataset``: float64 states, 250-step
trajectories in order, a goal per trajectory, a force law that is translation-equivariant in
position), chunk by chunk, either into a TensorDict in memory or into a TorchRL
``TensorDictReplayBuffer`` on ``LazyMemmapStorage``; then it fits the dynamics model, learns
the bounds, and trains a sweep cell's learner (CRR, hindsight relabelling 0.5, EDAS by the
learned bounds, 128 x 128, batch 256) from that TensorDict or buffer. A thread samples the
process's anonymous resident memory (``RssAnon``: what the process itself holds, not the
file pages the kernel maps in and may drop) every 10 ms; the kernel's own peak of the whole
resident set (``VmHWM``, file pages included) is printed too.

Printed per run: the data's size, the process's anonymous memory before the data (imports),
its peak in each phase, the peak's growth over that baseline as a multiple of the data's
size, and each phase's time. ``--baseline REV`` runs the same with the package as it was at
git revision REV, side by side.

    python benchmarks/speed/large_data.py [--sizes 1000000 10000000] [--storages memory memmap]
        [--steps 300] [--baseline REV] [--output benchmarks/results/large_data.json]
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository
EPISODE = 250
CHUNK = 1 << 16
STATE_KEYS = ["position", "velocity"]


def status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


class PeakSampler:
    """The largest ``RssAnon`` seen since the last :meth:`phase`, sampled every 10 ms."""

    def __init__(self) -> None:
        self.peak, self._stop = status_kib("RssAnon"), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            self.peak = max(self.peak, status_kib("RssAnon"))

    def phase(self) -> int:
        peak = max(self.peak, status_kib("RssAnon"))
        self.peak = status_kib("RssAnon")
        return peak

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def chunk(start: int, rows: int, generator):
    """Rows ``start .. start + rows`` of the dataset (``start`` and ``rows`` multiples of the
    episode length): damped point masses under random forces, goals drawn per trajectory."""
    import torch
    from tensordict import TensorDict

    from torchrl_edas.experiments.tasks import PointMassTask

    n_traj = rows // EPISODE
    shape = (n_traj, EPISODE)
    position = torch.empty(*shape, 2, dtype=torch.float64)
    velocity = torch.empty_like(position)
    p = torch.rand(n_traj, 2, generator=generator, dtype=torch.float64) * 0.5 - 0.25
    v = torch.zeros(n_traj, 2, dtype=torch.float64)
    action = torch.rand(*shape, 2, generator=generator, dtype=torch.float64) * 2 - 1
    for t in range(EPISODE):
        position[:, t], velocity[:, t] = p, v
        v = v + 0.02 * (action[:, t] - 2.0 * v)
        p = p + 0.02 * v
    next_position = torch.cat([position[:, 1:], p[:, None]], 1)
    next_velocity = torch.cat([velocity[:, 1:], v[:, None]], 1)
    goal = (torch.rand(n_traj, 1, 2, generator=generator, dtype=torch.float64) * 0.5 - 0.25).expand(
        *shape, 2
    )
    last = torch.zeros(*shape, 1, dtype=torch.bool)
    last[:, -1] = True
    flags = {"done": last, "truncated": last, "terminated": torch.zeros_like(last)}
    traj = torch.arange(start // EPISODE, start // EPISODE + n_traj)[:, None].expand(shape)
    reward = PointMassTask().reward(next_position, goal)
    td = TensorDict(
        {
            "position": position,
            "velocity": velocity,
            "goal": goal.clone(),
            "action": action,
            "done": torch.zeros_like(last),
            "truncated": torch.zeros_like(last),
            "terminated": torch.zeros_like(last),
            "step_count": torch.arange(EPISODE)[None, :, None].expand(*shape, 1).clone(),
            "collector": {"traj_ids": traj.clone()},
            "next": {
                "position": next_position,
                "velocity": next_velocity,
                "goal": goal.clone(),
                "reward": reward.to(torch.float64),
                **flags,
            },
        },
        batch_size=shape,
    )
    return td.reshape(rows)


def dataset(size: int):
    """The whole dataset in memory, built chunk by chunk into preallocated tensors."""
    import torch

    g = torch.Generator().manual_seed(0)
    rows = CHUNK - CHUNK % EPISODE
    first = chunk(0, min(rows, size), g)
    data = first.apply(
        lambda v: torch.empty((size, *v.shape[1:]), dtype=v.dtype), batch_size=[size]
    )
    data[: len(first)] = first
    for start in range(len(first), size, rows):
        part = chunk(start, min(rows, size - start), g)
        data[start : start + len(part)] = part
    return data


def sweep_config(size: int, steps: int, output_dir: str):
    """A one-cell sweep (EDAS CRR, seed 0) on the synthetic task, at the sweep's widths."""
    from torchrl_edas.experiments.recipes import RECIPES, TaskRecipe
    from torchrl_edas.experiments.sweep import SweepConfig, sweep_training
    from torchrl_edas.experiments.tasks import PointMassTask

    RECIPES["synthetic"] = TaskRecipe(
        task=PointMassTask,
        dataset=lambda n, seed: dataset(n * EPISODE),
        eval_steps=300,
        certify=False,
    )
    return SweepConfig(
        output_dir=output_dir,
        tasks=("synthetic",),
        variants=("edas",),
        learners=("crr",),
        seeds=(0,),
        engine="serial",
        num_trajectories=size // EPISODE,
        dynamics_steps=steps,
        bound_steps=steps,
        train=sweep_training(steps=steps),
        eval_episodes=5,
        num_threads=1,
    )


def sweep_child(size: int, steps: int, output_dir: str, part: str) -> dict:
    """``part`` "shared": the task's shared stages (its dataset saved memory-mapped, as every
    sweep saves it); "cell": one cell from them, the process that is measured."""
    from torchrl_edas.experiments.sweep import Cell, run_cell, run_shared

    sampler = PeakSampler()
    out = {"size": size, "storage": "sweep", "baseline_kib": sampler.phase(), "phases": {}}
    cfg = sweep_config(size, steps, output_dir)
    start = time.perf_counter()
    if part == "shared":
        run_shared(cfg, "synthetic", 0)
    else:
        cell = run_cell(cfg, Cell("synthetic", 0, "crr", "edas"))
        out["cell_seconds"] = cell["seconds"]
    out["phases"][part] = {"peak_kib": sampler.phase(), "seconds": time.perf_counter() - start}
    sampler.stop()
    out["vmhwm_kib"] = status_kib("VmHWM")
    return out


def child(size: int, storage: str, steps: int, scratch: str) -> dict:
    import torch
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

    torch.set_num_threads(1)
    from torchrl_edas import BoundLearner, DynamicsModel, EquivariantAugment
    from torchrl_edas.experiments.tasks import PointMassTask
    from torchrl_edas.experiments.training import TrainConfig, train_policy

    sampler = PeakSampler()
    base = sampler.phase()
    out = {"size": size, "storage": storage, "baseline_kib": base, "phases": {}}
    g = torch.Generator().manual_seed(0)
    rows = CHUNK - CHUNK % EPISODE
    start_time = time.perf_counter()
    if storage == "memmap":
        data = TensorDictReplayBuffer(storage=LazyMemmapStorage(size, scratch_dir=scratch))
        for start in range(0, size, rows):
            data.extend(chunk(start, min(rows, size - start), g))
        nbytes = sum(
            v.numel() * v.element_size() for v in data.storage[: len(data)].values(True, True)
        )
    else:
        data = dataset(size)
        nbytes = data.bytes()
    out["data_bytes"] = int(nbytes)

    def phase(name: str, started: float) -> None:
        out["phases"][name] = {
            "peak_kib": sampler.phase(),
            "seconds": time.perf_counter() - started,
        }

    phase("data", start_time)
    torch.manual_seed(0)
    t = time.perf_counter()
    model = DynamicsModel(state_keys=STATE_KEYS)
    model.fit(data, steps=steps, seed=0, progress=False)
    phase("dynamics", t)
    t = time.perf_counter()
    bounds = BoundLearner(state_keys=STATE_KEYS).fit(
        data, model, steps=steps, seed=0, progress=False
    )
    phase("bounds", t)
    t = time.perf_counter()
    config = TrainConfig(learner="crr", steps=steps, num_cells=(256, 256), relabel_ratio=0.5)
    if "ReplayBuffer" not in str(inspect.signature(train_policy).parameters["data"].annotation):
        # A baseline from before train_policy took buffers gets the storage's TensorDict.
        data = data if storage == "memory" else data.storage[: len(data)]
    goals = {"goal": "position"}
    if "augment" in inspect.signature(train_policy).parameters:
        edas = {"augment": functools.partial(EquivariantAugment, bounds, goal_keys=goals)}
    else:  # a baseline from before the transform was passed whole
        edas = {"bounds": bounds}
    train_policy(
        data,
        config,
        in_keys=[*STATE_KEYS, "goal"],
        **edas,
        goal_keys=goals,
        reward_fn=PointMassTask().reward,
        generator=torch.Generator().manual_seed(0),
        progress=False,
    )
    phase("train", t)
    sampler.stop()
    out["vmhwm_kib"] = status_kib("VmHWM")
    return out


def call(args: list[str], pythonpath: str | None) -> dict:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    proc = subprocess.run(
        [sys.executable, __file__, *args], env=env, capture_output=True, text=True, cwd=ROOT
    )
    if proc.returncode:
        raise RuntimeError(f"{' '.join(args)} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(size: int, storage: str, steps: int, pythonpath: str | None) -> dict:
    with tempfile.TemporaryDirectory(dir=os.environ.get("TMPDIR")) as scratch:
        if storage != "sweep":
            return call(["--child", str(size), storage, str(steps), scratch], pythonpath)
        call(["--sweep", str(size), str(steps), scratch, "shared"], pythonpath)
        result = call(["--sweep", str(size), str(steps), scratch, "cell"], pythonpath)
        from torchrl_edas.experiments.stages import stage_folder

        shared = Path(scratch) / "synthetic/seed-0/shared"
        dataset_folder = stage_folder(shared, "dataset") / "result"  # the memory-mapped data
        files = [f for f in dataset_folder.rglob("*") if f.is_file()]
        return result | {"data_bytes": sum(f.stat().st_size for f in files)}


def report(result: dict, label: str) -> str:
    mib = 1 / 1024
    data = result["data_bytes"] / 2**20
    base = result["baseline_kib"] * mib
    peak = max(p["peak_kib"] for p in result["phases"].values()) * mib
    phases = ", ".join(
        f"{name} {p['peak_kib'] * mib:.0f} MiB {p['seconds']:.1f} s"
        for name, p in result["phases"].items()
    )
    return (
        f"{label:>10} {result['storage']:>7} {result['size']:>10,}: data {data:7.0f} MiB, "
        f"anon baseline {base:4.0f} MiB, peak {peak:6.0f} MiB (+{(peak - base) / data:.2f}x data), "
        f"VmHWM {result['vmhwm_kib'] * mib:6.0f} MiB | {phases}"
    )


def main() -> None:
    if sys.argv[1:2] == ["--child"]:
        size, storage, steps, scratch = sys.argv[2:6]
        print(json.dumps(child(int(size), storage, int(steps), scratch)))
        return
    if sys.argv[1:2] == ["--sweep"]:
        size, steps, output_dir, part = sys.argv[2:6]
        print(json.dumps(sweep_child(int(size), int(steps), output_dir, part)))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    parser.add_argument(
        "--storages",
        nargs="+",
        default=["memory", "memmap", "sweep"],
        choices=["memory", "memmap", "sweep"],
        help="sweep: one sweep cell (EDAS CRR) in its own process, its dataset stage "
        "memory-mapped as every sweep stores it (built by a process of its own, not measured)",
    )
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--baseline", metavar="REV", help="also run the package at revision REV")
    parser.add_argument("--output", type=Path, default=ROOT / "benchmarks/results/large_data.json")
    args = parser.parse_args()
    for size in args.sizes:
        if size % EPISODE:
            parser.error(f"--sizes must be multiples of the episode length {EPISODE}, got {size}")
    versions = {"current": str(ROOT)}
    with tempfile.TemporaryDirectory() as old:
        if args.baseline:
            archive = subprocess.run(
                ["git", "archive", args.baseline, "torchrl_edas"],
                cwd=ROOT,
                capture_output=True,
                check=True,
            ).stdout
            subprocess.run(["tar", "-x", "-C", old], input=archive, check=True)
            versions[args.baseline] = old
        results = []
        for size in args.sizes:
            for storage in args.storages:
                for label, path in versions.items():
                    result = run(size, storage, args.steps, path) | {"version": label}
                    results.append(result)
                    print(report(result, label), flush=True)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps({"steps": args.steps, "runs": results}, indent=1) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
