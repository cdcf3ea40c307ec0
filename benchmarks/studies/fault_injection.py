"""Faults injected into the main job (``examples/crr_point_mass.py --quick``), and what each gets.

1. A reference run, uninterrupted.
2. Kills (SIGKILL) of a run, resumed each time until it finishes: one just after each stage
   is renamed into place (every stage boundary), then ``--kills`` minus those at seeded
   random times during the run (mid-stage). The finished run's results must equal the
   reference's.
3. Every file of the reference run's cached stages, in turn, truncated to half, then the run
   resumed: the damaged stage must be named (with the file) and recomputed, and the results
   must equal the reference's.
4. The usual mistakes around the transform (saved bounds loaded into other keys,
   prefetching, slices without ``traj_key``, half precision, ``goal_keys`` as a list, a second
   run into a busy folder), each with what it gets: the error or warning, word for word.

Prints a markdown table and writes it with the rows as JSON to ``--out``
(docs/reliability.md shows a run of it).

    python benchmarks/studies/fault_injection.py [--kills 20] [--seed 0] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository
SCRIPT = ROOT / "examples" / "crr_point_mass.py"
ARGS = ["--quick", "--no-progress", "--workers", "1", "--logger", ""]


def command(out: Path) -> list[str]:
    return [sys.executable, str(SCRIPT), *ARGS, "--output-dir", str(out)]


def env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "MPLBACKEND": "Agg"}


def finish(out: Path) -> subprocess.CompletedProcess:
    proc = subprocess.run(command(out), capture_output=True, text=True, env=env(), timeout=900)
    if proc.returncode != 0:
        raise RuntimeError(f"run in {out} failed:\n{proc.stderr[-3000:]}")
    return proc


def numbers(out: Path) -> dict:
    doc = json.loads((out / "results.json").read_text())
    return {"variants": doc["variants"], "bounds": doc["bounds"], "claims": doc["claims"]}


def finished(out: Path) -> set[str]:
    root = out / "stages"
    return {p.parent.name for p in root.glob("*/manifest.json")} if root.exists() else set()


def kill_when(out: Path, stop) -> tuple[str, float]:
    """Starts a run in ``out`` and SIGKILLs it as soon as ``stop(elapsed)`` is true; returns
    what the run had finished (the stages) when it died, and when."""
    proc = subprocess.Popen(
        command(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env()
    )
    start = time.perf_counter()
    while proc.poll() is None and not stop(time.perf_counter() - start):
        time.sleep(0.005)
    elapsed = time.perf_counter() - start
    if proc.poll() is not None:
        return "finished before the kill", elapsed
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return f"killed at {elapsed:.2f} s, {len(finished(out))} stages done", elapsed


def mistakes(work: Path) -> list[dict]:
    """Each mistake of docs/reliability.md's second table, and what it gets, verbatim."""
    import warnings

    import torch
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

    from torchrl_edas import EquivariantAugment, TranslationBounds, augment
    from torchrl_edas.experiments.stages import Stages

    n = 200
    position = torch.rand(n, 2, generator=torch.Generator().manual_seed(0))
    data = TensorDict(
        {"position": position, "velocity": torch.zeros(n, 2), "goal": torch.zeros(n, 2),
         "collector": {"traj_ids": torch.arange(n) // 20},
         "next": {"position": position + 0.01, "velocity": torch.zeros(n, 2)}},
        [n],
    )  # fmt: skip
    pm = TranslationBounds({"position": ([-0.3] * 2, [0.3] * 2), "velocity": ([0.0] * 2,) * 2})

    def buffer(transform, **kwargs):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=20, **kwargs)
        rb.extend(data)
        rb.append_transform(transform)
        return rb

    def loads_into_other_keys():
        buffer(EquivariantAugment(pm, goal_keys={"goal": "position"})).dumps(work / "rb")
        other = TranslationBounds({"observation": ([-1.0] * 4, [1.0] * 4)})
        buffer(EquivariantAugment(other)).loads(work / "rb")

    def prefetch():
        rb = buffer(EquivariantAugment(pm, goal_keys={"goal": "position"}), prefetch=2)
        wrong = 0
        for _ in range(10):
            batch = rb.sample()
            moved = batch["position"] - data[batch["index"]]["position"]
            wrong += not torch.allclose(moved, batch["edas", "offset", "position"], atol=1e-6)
        return f"batch['edas', 'offset'] is the batch's own translation in {10 - wrong} of 10"

    def slices():
        sampler = SliceSampler(slice_len=10, traj_key=("collector", "traj_ids"))
        buffer(EquivariantAugment(pm, goal_keys={"goal": "position"}), sampler=sampler).sample()

    def busy_folder():
        code = f"from torchrl_edas.experiments.stages import Stages; Stages({str(work)!r}, {{}})"
        holder = Stages(work, {})
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        del holder
        said = next(line for line in proc.stderr.splitlines() if "in use by" in line)
        raise RuntimeError(said.split(": ", 1)[1])

    cases = {
        "`rb.dumps()`, then `rb.loads()` into a transform with other keys of the same size": (
            loads_into_other_keys
        ),
        "`ReplayBuffer(..., prefetch=2)`": prefetch,
        "`SliceSampler` without `traj_key`": slices,
        "float16 data": lambda: EquivariantAugment(pm, goal_keys={})(data.half()),
        "`augment(data, bounds, copies=3)` of goal-conditioned data without `goal_keys`": (
            lambda: augment(data, pm, copies=3)
        ),
        '`goal_keys=["goal"]` (a list)': lambda: EquivariantAugment(pm, goal_keys=["goal"]),
        "a second run into the folder of a running one": busy_folder,
    }
    rows = []
    for what, case in cases.items():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                out = case()
                got = out if isinstance(out, str) else "no error"
            except Exception as err:
                got = f"{type(err).__name__}: {err}"
        if caught and got == "no error":
            got = f"{caught[0].category.__name__}: {caught[0].message}"
        rows.append({"input": what, "got": got.replace("|", "\\|")})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20, help="kills in all (>= the stages)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the mid-stage kill times")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: tmp)")
    args = parser.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="fault_injection."))
    rows = []

    start = time.perf_counter()
    ref = work / "reference"
    timeline = {}  # when each stage of the uninterrupted run was in place

    def watch(elapsed: float) -> bool:
        for name in finished(ref) - set(timeline):
            timeline[name] = elapsed
        return False

    kill_when(ref, watch)
    wall = time.perf_counter() - start
    if not (ref / "results.json").exists():
        finish(ref)  # the uninterrupted run failed: rerun it for its error
    reference = numbers(ref)
    stages = sorted(timeline, key=timeline.get)
    print(f"reference run: {wall:.1f} s, {len(stages)} stages: {', '.join(stages)}")

    # Kills at every stage boundary: just after the stage's folder is renamed into place.
    chain = work / "boundaries"
    for name in stages:
        manifest = chain / "stages" / name / "manifest.json"
        what, _ = kill_when(chain, lambda _, m=manifest: m.exists())
        rows.append({"fault": "SIGKILL", "where": f"just after stage {name}", "got": what})
    finish(chain)
    boundary_equal = numbers(chain) == reference
    for row in rows:
        row["final results equal the reference"] = boundary_equal

    # Kills at seeded random times while stages run, each into a fresh folder, resumed.
    rng = random.Random(args.seed)
    for i in range(max(args.kills - len(stages), 0)):
        chain = work / f"random{i}"
        # While the uninterrupted run computed its stages (from a second before its first was
        # in place to its last).
        at = rng.uniform(timeline[stages[0]] - 1.0, timeline[stages[-1]])
        what, _ = kill_when(chain, lambda elapsed, at=at: elapsed >= at)
        done = finished(chain)
        running = next((n for n in stages if n not in done), "after the last stage")
        finish(chain)
        rows.append(
            {
                "fault": "SIGKILL",
                "where": f"{at:.2f} s after start (during {running})",
                "got": what,
                "final results equal the reference": numbers(chain) == reference,
            }
        )

    # Every cached file truncated to half, one at a time, on a copy of the reference; these
    # runs resume in this process (the example's main), which saves each one the imports.
    spec = importlib.util.spec_from_file_location("crr_point_mass", SCRIPT)
    module = sys.modules["crr_point_mass"] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    example = vars(module)
    files = sorted(p for p in (ref / "stages").rglob("*") if p.is_file())
    for path in files:
        copy = work / "damaged"
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(ref, copy)
        target = copy / path.relative_to(ref)
        target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
        err = io.StringIO()
        cfg = example["parse_config"](example["Config"], [*ARGS, "--output-dir", str(copy)])
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            example["main"](cfg)
        stage = path.relative_to(ref / "stages").parts[0]
        named = f"stage {stage!r} at {copy / 'stages' / stage} is damaged" in err.getvalue()
        file_named = str(Path(*path.relative_to(ref / "stages").parts[1:])) in err.getvalue()
        said = next((line for line in err.getvalue().splitlines() if "is damaged" in line), "")
        rows.append(
            {
                "fault": "truncated to half",
                "where": str(path.relative_to(ref)),
                "got": "named and recomputed" if named and file_named else f"NOT NAMED: {said}",
                "final results equal the reference": numbers(copy) == reference,
            }
        )

    header = ["fault", "where", "got", "final results equal the reference"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(str(r[h]) for h in header) + " |" for r in rows]
    table = "\n".join(lines)
    print(table)
    kills = sum(r["fault"] == "SIGKILL" for r in rows)
    ok = all(r["final results equal the reference"] for r in rows) and all(
        r["got"] == "named and recomputed" for r in rows if r["fault"] != "SIGKILL"
    )
    bad = mistakes(work / "mistakes")
    bad_table = "\n".join(
        ["| input | what it gets |", "| --- | --- |"]
        + [f"| {r['input']} | {r['got']} |" for r in bad]
    )
    print(bad_table)
    summary = (
        f"{kills} kills ({len(stages)} at stage boundaries), {len(rows) - kills} damaged files; "
        f"every final result equal to the uninterrupted run's: {ok}; "
        f"{time.perf_counter() - start:.0f} s in all"
    )
    print(summary)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fault_injection.md").write_text(f"{table}\n\n{summary}\n\n{bad_table}\n")
    (args.out / "fault_injection.json").write_text(
        json.dumps({"rows": rows, "mistakes": bad, "all_hold": ok, "summary": summary}, indent=1)
    )
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
