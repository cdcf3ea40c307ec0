"""Faults injected into the main job (``examples/crr_point_mass.py --quick``), and what each gets.

1. A reference run, uninterrupted.
2. Kills (SIGKILL) of a run, resumed each time until it finishes: one just after each stage
   is renamed into place (every stage boundary), then ``--kills`` minus those at seeded
   random times while stages compute (mid-stage), in chains: each resumed run is killed
   again at a random time within the compute it has left, until a chain has taken its share
   of the kills; then it finishes. Each chain's results must equal the reference's.
3. Every file of the reference run's cached stages, in turn, truncated to half: the stage's
   check (``check_manifest``, which a resuming run calls first) must name the file. Then for
   each stage one of its files truncated and the run resumed: the stage must be named (with
   the file) and recomputed, and the results must equal the reference's. (A stage found
   damaged is recomputed whole, whichever file it was: one resume per stage shows the
   recompute, the per-file check shows that no file escapes the manifest.)
Prints a markdown table and writes it with the rows as JSON to ``--out``
(docs/reliability.md shows a run of it; the usual mistakes are ``mistakes.py``'s).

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

from torchrl_edas.experiments.stages import MANIFEST, check_manifest, stage_seconds

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import finish_fault_study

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
    # A stage's temporary folder (".<name>.<random>") holds its manifest just before the
    # rename: only the folders renamed into place are finished stages.
    found = root.glob("*/manifest.json") if root.exists() else []
    return {p.parent.name for p in found if not p.parent.name.startswith(".")}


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

    # Kills at seeded random times while stages compute, in chains: a run killed, resumed,
    # killed again within the compute it has left, and so on, then finished. A resumed run
    # spends `startup` (imports, loading the stages done) before it computes again.
    rng = random.Random(args.seed)
    seconds = stage_seconds(ref)
    startup = timeline[stages[0]] - seconds[stages[0]]
    left = max(args.kills - len(stages), 0)
    chains = [left // 2 + left % 2, left // 2] if left > 1 else [left]
    for c, kills in enumerate(k for k in chains if k):
        chain = work / f"random{c}"
        for _ in range(kills):
            todo = sum(seconds[n] for n in stages if n not in finished(chain))
            at = startup + rng.uniform(0.0, todo)
            what, _ = kill_when(chain, lambda elapsed, at=at: elapsed >= at)
            done = finished(chain)
            running = next((n for n in stages if n not in done), "after the last stage")
            rows.append(
                {"fault": "SIGKILL", "where": f"{at:.2f} s after a start (during {running})",
                 "got": what, "chain": chain.name}
            )  # fmt: skip
        finish(chain)
        equal = numbers(chain) == reference
        for row in rows:
            if row.pop("chain", None) == chain.name:
                row["final results equal the reference"] = equal

    # Every cached file truncated to half, one at a time, on a copy of the reference: the
    # stage's check names it.
    files = sorted(p for p in (ref / "stages").rglob("*") if p.is_file())
    for path in files:
        stage = path.relative_to(ref / "stages").parts[0]
        name = str(Path(*path.relative_to(ref / "stages" / stage).parts))
        copy = work / "damaged_check"
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(ref / "stages" / stage, copy)
        target = copy / name
        target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
        said = check_manifest(copy) or ""
        rows.append(
            {
                "fault": "truncated to half",
                "where": str(path.relative_to(ref)),
                "got": "named"
                if said.startswith(name) or (name == MANIFEST and MANIFEST in said)
                else f"NOT NAMED: {said}",
                "final results equal the reference": "(not resumed)",
            }
        )

    # One file of each stage truncated, then the run resumed; these runs resume in this
    # process (the example's main), which saves each one the imports.
    spec = importlib.util.spec_from_file_location("crr_point_mass", SCRIPT)
    module = sys.modules["crr_point_mass"] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    example = vars(module)
    for stage in stages:
        # The stage's result (its largest file), which the run must notice before loading.
        path = max((p for p in (ref / "stages" / stage).rglob("*") if p.is_file()),
                   key=lambda p: p.stat().st_size)  # fmt: skip
        copy = work / "damaged"
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(ref, copy)
        target = copy / path.relative_to(ref)
        target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
        err = io.StringIO()
        cfg = example["parse_config"](example["Config"], [*ARGS, "--output-dir", str(copy)])
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            example["main"](cfg)
        named = f"stage {stage!r} at {copy / 'stages' / stage} is damaged" in err.getvalue()
        file_named = str(Path(*path.relative_to(ref / "stages").parts[1:])) in err.getvalue()
        said = next((line for line in err.getvalue().splitlines() if "is damaged" in line), "")
        rows.append(
            {
                "fault": "truncated to half, resumed",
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
    expected = {"truncated to half": "named", "truncated to half, resumed": "named and recomputed"}
    ok = all(r["final results equal the reference"] in (True, "(not resumed)") for r in rows)
    ok = ok and all(r["got"] == expected[r["fault"]] for r in rows if r["fault"] in expected)
    resumed = sum(r["fault"] == "truncated to half, resumed" for r in rows)
    summary = (
        f"{kills} kills ({len(stages)} at stage boundaries), {len(rows) - kills - resumed} damaged "
        f"files named, {resumed} damaged stages resumed; "
        f"every final result equal to the uninterrupted run's: {ok}; "
        f"{time.perf_counter() - start:.0f} s in all"
    )
    scratch = work if args.work is None else None
    finish_fault_study(args.out, "fault_injection", table, summary, rows, ok, scratch)


if __name__ == "__main__":
    main()
