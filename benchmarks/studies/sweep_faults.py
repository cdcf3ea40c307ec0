"""Faults injected into a sweep (``examples/sweep.py`` on a tiny Point Mass grid), and what
each gets; every time ``summary.json`` must be byte-identical to the uninterrupted run's.

1. A reference sweep, uninterrupted: point_mass, variants none and edas, learner crr,
   seeds 0 and 1 (4 cells, 2 shared-stage pairs), ``--quick`` budgets, on a local Ray
   instance of 2 workers.

Every fault then starts from a copy of the reference's stages (the shared ones: dataset,
dynamics, bounds, ensemble, certificate; and the cells'), without its run records and
summary, less the cells it needs computed (:data:`RECOMPUTE`): no fault computes the shared
stages again, and the sweep over the copy computes only those cells.

2. A Ray worker SIGKILLed in the middle of a cell (1 cell to compute, 1 worker): Ray runs
   the cell again (the run's record, ``runs/<id>.json``, counts its attempts), the sweep
   exits 0.
3. The driver SIGKILLed once its first cell is done (3 cells to compute, 1 worker: the
   second is computing then; its Ray instance left running), then the same command again:
   the second run marks the first's record interrupted (with the cells it finished), ends
   the Ray processes it recorded, finds the finished cell and computes the rest.
4. A copy with one cell's ``result.json`` truncated to half, then one with it emptied
   (``{}``), each swept again (in this process, no Ray): the damage named and the cell
   recomputed (its stages load).
Prints a markdown table and writes it with the rows as JSON to ``--out``
(docs/reliability.md shows a run of it; a single example's stages are
``fault_injection.py``'s).

    python benchmarks/studies/sweep_faults.py [--train-steps 50] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import finish_fault_study

ROOT = Path(__file__).resolve().parents[2]  # the repository
SCRIPT = ROOT / "examples" / "sweep.py"
GRID = ["--tasks", "point_mass", "--variants", "none", "edas", "--learners", "crr"]
GRID += ["--seeds", "0", "1"]
DAMAGED = "point_mass/seed-1/crr-edas"  # the cell whose result.json is damaged
# The cells each Ray fault's copy of the reference lacks: one for the worker to die in;
# three for the driver, on one worker: one finished before its kill, one computing at it
# (which the orphaned worker may still finish), one its Ray never starts (the rerun's).
RECOMPUTE = {
    "worker": ["point_mass/seed-0/crr-none"],
    "driver": ["point_mass/seed-0/crr-edas", "point_mass/seed-1/crr-none",
               "point_mass/seed-1/crr-edas"],
}  # fmt: skip


def arguments(out: Path, steps: int, extra: list[str], workers: int = 2) -> list[str]:
    return ["--quick", "--no-progress", *GRID, "--train.steps", str(steps), "--workers",
            str(workers), "--reps", "200", *extra, "--output-dir", str(out)]  # fmt: skip


def copy_reference(ref: Path, out: Path, recompute: list[str]) -> None:
    """``out``: the reference's task folders (every stage, shared and cells'), less the
    cells ``recompute`` names (a sweep over it computes those alone); its run records
    (``runs/``), ``sweep.json`` and aggregates stay behind."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    for task in GRID[1 : GRID.index("--variants")]:
        shutil.copytree(ref / task, out / task)
    for name in recompute:
        shutil.rmtree(out / name)


def env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "MPLBACKEND": "Agg"}


def start(out: Path, args: list[str]) -> subprocess.Popen:
    """The sweep as a user runs it, the leader of a new sid (its Ray processes share it)."""
    out.mkdir(parents=True, exist_ok=True)
    log = (out.parent / f"{out.name}.log").open("a")
    command = [sys.executable, str(SCRIPT), *args]
    return subprocess.Popen(command, cwd=ROOT, env=env(), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)  # fmt: skip


def log_tail(out: Path) -> str:
    return (out.parent / f"{out.name}.log").read_text()[-3000:]


def processes_of(sid: int) -> list[int]:
    """The live (not zombie) processes whose sid (``/proc/<pid>/stat``) is ``sid``."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, ValueError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[3]) == sid and fields[0] not in ("Z", "X"):
                pids.append(int(stat.parent.name))
    return sorted(pids)


def cell_workers(sid: int) -> list[int]:
    """Ray workers of sid ``sid`` running a cell (Ray titles a busy worker by its task)."""
    out = []
    for pid in processes_of(sid):
        with contextlib.suppress(OSError):
            title = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="ignore")
            if title.startswith("ray::_cell_after_shared"):
                out.append(pid)
    return out


def end_all(sid: int) -> None:
    for pid in processes_of(sid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


def records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json"))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-steps", type=int, default=50, help="every cell's --train.steps")
    parser.add_argument("--eval-steps", type=int, default=None, help="--eval-steps (None: 300)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: tmp)")
    args = parser.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="sweep_faults."))
    extra = [] if args.eval_steps is None else ["--eval-steps", str(args.eval_steps)]
    rows, began = [], time.perf_counter()

    def same(out: Path) -> bool:
        return (out / "summary.json").read_bytes() == reference

    # 1. The reference, uninterrupted.
    ref = work / "reference"
    at = time.perf_counter()
    proc = start(ref, arguments(ref, args.train_steps, extra))
    if proc.wait(timeout=900) != 0:
        raise RuntimeError(f"the reference sweep failed:\n{log_tail(ref)}")
    reference = (ref / "summary.json").read_bytes()
    (run,) = records(ref)
    cells = run["computed"]
    print(f"reference: {len(run['computed'])} cells in {time.perf_counter() - at:.0f} s")

    # 2. A worker killed mid-cell.
    out = work / "worker"
    copy_reference(ref, out, RECOMPUTE["worker"])
    proc = start(out, arguments(out, args.train_steps, extra, workers=1))
    killed, deadline = None, time.monotonic() + 600
    while killed is None and proc.poll() is None and time.monotonic() < deadline:
        if busy := cell_workers(proc.pid):
            time.sleep(0.5)  # into the cell's work, not its first line
            with contextlib.suppress(ProcessLookupError):
                os.kill(busy[0], signal.SIGKILL)
                killed = busy[0]
        time.sleep(0.05)
    code = proc.wait(timeout=900)
    end_all(proc.pid)
    (run,) = records(out)
    again = {n: a for n, a in run["attempts"].items() if a > 1}
    got = f"worker {killed} killed; exit {code}; attempts {again or 'none above 1'}"
    got += f", {len(run['computed'])} computed, {len(run['failures'])} failed"
    ok = killed is not None and code == 0 and bool(again) and not run["failures"]
    ok = ok and run["computed"] == RECOMPUTE["worker"]
    rows.append({"fault": "Ray worker SIGKILL", "where": "a running cell", "got": got,
                 "holds": ok, "summary.json identical": code == 0 and same(out)})  # fmt: skip

    # 3. The driver killed once a cell is done, then the sweep run again.
    out = work / "driver"
    copy_reference(ref, out, RECOMPUTE["driver"])
    command = arguments(out, args.train_steps, extra, workers=1)
    proc = start(out, command)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        if any(r["computed"] for r in records(out)):
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    left = processes_of(proc.pid)  # its Ray instance, without its driver
    second = start(out, command)
    code = second.wait(timeout=900)
    after = processes_of(proc.pid)
    end_all(proc.pid)
    end_all(second.pid)
    first, last = records(out)
    got = (
        f"killed run: {first['status']}, {len(first['computed'])} of "
        f"{len(first['to_compute'])} cells recorded, {first['wall_seconds']:.0f} s; "
        f"{len(left)} of its processes left, {len(first.get('ray_processes_ended', []))} ended "
        f"by the next run, {len(after)} alive after it; next run: exit {code}, "
        f"{len(last['found_done'])} found done, {len(last['computed'])} computed"
    )
    ok = first["status"] == "interrupted" and first["computed"] and code == 0 and not after
    # The rerun computes what the killed run left (a cell was computing at the kill).
    ok = ok and first["to_compute"] == sorted(RECOMPUTE["driver"]) and last["computed"]
    ok = ok and sorted(first["computed"] + last["computed"]) == sorted(RECOMPUTE["driver"])
    ok = ok and sorted(last["found_done"] + last["computed"]) == sorted(cells)
    rows.append({"fault": "driver SIGKILL, rerun", "where": "after its first cell", "got": got,
                 "holds": bool(ok), "summary.json identical": code == 0 and same(out)})  # fmt: skip

    # 4. A cell's result truncated, then emptied: swept again in this process.
    spec = importlib.util.spec_from_file_location("sweep_example", SCRIPT)
    module = sys.modules["sweep_example"] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for fault, damage in (
        ("result.json truncated to half", lambda text: text[: len(text) // 2]),
        ("result.json emptied ({})", lambda text: "{}"),
    ):
        out = work / fault.split()[1]
        copy_reference(ref, out, [])
        path = out / DAMAGED / "result.json"
        path.write_text(damage(path.read_text()))
        argv = arguments(out, args.train_steps, [*extra, "--engine", "serial"])
        cfg = module.parse_config(module.Config, argv)
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                module.main(cfg)
                code = 0
            except SystemExit as stop:
                code = stop.code
        said = next((line for line in err.getvalue().splitlines() if "is damaged" in line), "")
        run = records(out)[-1]
        named = said.startswith(f"cell {DAMAGED} at {path} is damaged: result.json has")
        got = f"{said.split(': ', 1)[-1] if said else 'NOT NAMED'}; exit {code}; "
        got += f"computed {run['computed']}"
        ok = named and code == 0 and run["computed"] == [DAMAGED]
        rows.append({"fault": fault, "where": DAMAGED, "got": got, "holds": ok,
                     "summary.json identical": code == 0 and same(out)})  # fmt: skip

    header = ["fault", "where", "got", "holds", "summary.json identical"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(str(r[h]).replace("|", "/") for h in header) + " |" for r in rows]
    table = "\n".join(lines)
    print(table)
    ok = all(r["holds"] and r["summary.json identical"] for r in rows)
    summary = (
        f"{len(rows)} faults on a 4-cell sweep (--train.steps {args.train_steps}); every one "
        f"handled and summary.json byte-identical to the uninterrupted run's: {ok}; "
        f"{time.perf_counter() - began:.0f} s in all"
    )
    scratch = work if args.work is None else None
    finish_fault_study(args.out, "sweep_faults", table, summary, rows, ok, scratch)


if __name__ == "__main__":
    main()
