"""How a sweep's cells run: one after another here, or as Ray tasks (:func:`run_sweep`),
and the record of each run: ``runs/<run id>.json``, written when the run starts and again
as its cells end, with ``sweep.json`` the index of every run."""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import secrets
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Iterator
from pathlib import Path

from tqdm.auto import tqdm

from torchrl_edas.experiments.config import resolve_workers
from torchrl_edas.experiments.files import write_json
from torchrl_edas.experiments.stages import stage_seconds
from torchrl_edas.experiments.sweep.cells import run_cell, run_shared
from torchrl_edas.experiments.sweep.cluster import ray_init
from torchrl_edas.experiments.sweep.config import Busy, Cell, SweepConfig, _check_done, grid

__all__ = ["run_sweep"]

RUNS = "runs"
"""The folder of ``output_dir`` that holds each run's record."""
HEARTBEAT = 5.0
"""Seconds between two writes of a running run's record (its wall time, its Ray processes)
when no cell ends meanwhile: a killed run's record is at most this much behind."""
# What a record keeps that sweep.json's index of the runs leaves out.
_RECORD_ONLY = ("process", "ray_processes")


def run_sweep(cfg: SweepConfig) -> dict:
    """Runs every cell of ``cfg``'s grid that has no ``result.json`` yet; writes and returns
    ``sweep.json``. A ``result.json`` made with other settings (``--train.steps``, say) is
    refused, naming the fields, before anything runs; so is a field the grid decides
    (:data:`~torchrl_edas.experiments.sweep.config.REFUSED`, :meth:`SweepConfig.check`).

    Each run has a record, ``runs/<run id>.json`` (:class:`_Run`), written before its first
    cell starts and rewritten as each of its cells ends (and every :data:`HEARTBEAT`
    seconds): the run's id, process id, host and start time, its ``status`` (``running``,
    ``finished``, ``interrupted``: its process was killed, found by a later run; ``stopped:
    <exception>``), its wall time so far, the cells it computed, each cell's seconds and
    ``attempts`` (a cell whose Ray worker died and was run again has 2 or more), its
    failures (``{cell name: the error}``) and the cells it skipped as ``busy`` (another run
    held them: ``{cell name: why}``), the cells it found done. A local Ray instance's
    processes are recorded with their start times; a run that finds the record of an
    interrupted one on this machine ends those of them that still run (the same process id,
    start time and command line: never a process that only reuses an id) and says so.

    ``sweep.json`` holds the grid, ``stage_seconds`` (the compute time of every stage its
    cells and shared stages hold, whichever run computed them: what one process would take
    for the grid) and ``runs``: every run's record (less its processes), oldest first, each
    naming its file (``record``); it is written when a run starts and when it ends. The sum
    of a run's cell and shared-stage seconds (``single_process_seconds``) is what one process
    would have taken for them, measured while the others ran beside them. A failure stops no
    other cell. A damaged ``result.json`` is named and its cell computed again.

    ``not_done`` (``{cell name: why, in one line}``) holds every cell of the grid that has no
    whole result when the run ends (a busy cell that the other run finished meanwhile is
    done); each is printed. Empty: every cell is done (the example exits 0 only then).
    """
    cells = grid(cfg)
    root = Path(cfg.output_dir)
    root.mkdir(parents=True, exist_ok=True)
    done = _check_done(cfg, cells)
    todo = [c for c in cells if c not in done]
    serial = cfg.engine == "serial" or not todo  # nothing to do: no Ray
    summary = {
        "grid": {f: list(getattr(cfg, f)) for f in ("tasks", "variants", "learners", "seeds")},
        "cells": len(cells),
    }
    _end_interrupted(root)
    with _Run(cfg, root, todo, done, local_ray=not serial and cfg.address is None) as run:
        waiting = {c.name: f"to compute (run {run.id})" for c in todo}
        _write_index(root, {**summary, "stage_seconds": _stage_seconds(root, cells),
                            "not_done": waiting})  # fmt: skip
        (_serial if serial else _on_ray)(cfg, todo, run)
    summary["stage_seconds"] = _stage_seconds(root, cells)
    finished = set(_check_done(cfg, cells, quiet=True))
    why = {**{n: f"failed: {_last_line(e)}" for n, e in run.data["failures"].items()},
           **{n: f"busy: {_last_line(e)}" for n, e in run.data["busy"].items()}}  # fmt: skip
    summary["not_done"] = {
        c.name: why.get(c.name, f"no whole {c.name}/result.json")
        for c in cells
        if c not in finished
    }
    summary = _write_index(root, summary)
    if summary["not_done"]:
        print(f"{len(summary['not_done'])} of {len(cells)} cells not done:", file=sys.stderr)
        for name, reason in summary["not_done"].items():
            print(f"  {name}: {reason}", file=sys.stderr)
    return summary


def _last_line(error: str) -> str:
    """A traceback's last line: the exception and its message."""
    return error.strip().splitlines()[-1]


def _stage_seconds(root: Path, cells: list[Cell]) -> float:
    """The compute time of every stage the grid's cells and shared folders hold, as each
    stage recorded it when computed (in whichever run): what one process would take for the
    whole grid."""
    folders = {c.folder(root) for c in cells} | {c.shared(root) for c in cells}
    return sum(seconds for folder in folders for seconds in stage_seconds(folder).values())


class _Run:
    """The record of one :func:`run_sweep` call, ``<output_dir>/runs/<id>.json``.

    A file per run, rather than one ``sweep.json`` that every run rewrites: each running
    run rewrites only its own record (two runs into one folder never lose each other's
    lines), and a killed run's record stays as its last write left it. Written on entry,
    after each :meth:`cell` and :meth:`shared`, every :data:`HEARTBEAT` seconds from a
    thread, and on exit (``finished``, or ``stopped: <exception>``). A Ray worker notes each
    attempt of a task on a line of ``runs/<id>.attempts`` (:func:`_attempt`), so that a
    task Ray ran again counts twice.
    """

    def __init__(self, cfg: SweepConfig, root: Path, todo: list, done: list, *, local_ray: bool):
        stamp = datetime.datetime.now(datetime.timezone.utc)
        workers = None if cfg.engine == "serial" or cfg.address else resolve_workers(cfg.workers)
        self.id = f"{stamp:%Y%m%d-%H%M%S-%f}-{os.getpid()}-{secrets.token_hex(2)}"
        (root / RUNS).mkdir(exist_ok=True)
        self.path = root / RUNS / f"{self.id}.json"
        self.attempts = root / RUNS / f"{self.id}.attempts"
        self.local_ray = local_ray
        self._start = time.perf_counter()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ray: dict[tuple[int, int], dict] = {}
        self.data = {
            "run_id": self.id,
            "record": f"{RUNS}/{self.path.name}",
            "status": "running",
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": stamp.isoformat(timespec="microseconds"),
            "updated": stamp.isoformat(timespec="seconds"),
            "process": _identity(os.getpid()),
            "engine": cfg.engine,
            "address": cfg.address,
            "workers": workers,
            "grid": {f: list(getattr(cfg, f)) for f in ("tasks", "variants", "learners", "seeds")},
            "to_compute": sorted(c.name for c in todo),
            "computed": [],
            "found_done": sorted(c.name for c in done),
            "wall_seconds": 0.0,
            "cell_seconds": {},
            "attempts": {},
            "shared_seconds": {},
            "single_process_seconds": 0.0,
            "failures": {},
            "busy": {},
            "ray_processes": [],
        }

    def __enter__(self) -> _Run:
        self.write()
        self._thread = threading.Thread(target=self._beat, daemon=True, name="sweep-record")
        self._thread.start()
        return self

    def __exit__(self, kind, error, tb) -> None:
        self._stop.set()
        self._thread.join()
        if kind is not None:
            self.data["status"] = f"stopped: {kind.__name__}: {error}".splitlines()[0]
        else:
            self.data["status"] = "finished"
        self.write()

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT):
            self.write()

    def cell(self, name: str, *, result=None, failure=None, busy=None) -> None:
        """Records a cell's end: its result (a dict), its failure or why it was busy."""
        with self._lock:
            if result is not None:
                self.data["computed"] = sorted([*self.data["computed"], name])
                self.data["cell_seconds"][name] = result["seconds"]
            if failure is not None:
                self.data["failures"][name] = failure
            if busy is not None:
                self.data["busy"][name] = busy
        self.write()

    def shared(self, name: str, seconds: float) -> None:
        with self._lock:
            self.data["shared_seconds"][name] = seconds
        self.write()

    def write(self) -> None:
        with self._lock:
            data = self.data
            data["wall_seconds"] = time.perf_counter() - self._start
            now = datetime.datetime.now(datetime.timezone.utc)
            data["updated"] = now.isoformat(timespec="seconds")
            data["single_process_seconds"] = sum(data["cell_seconds"].values()) + sum(
                data["shared_seconds"].values()
            )
            data["attempts"] = _attempts(self.attempts) or data["attempts"]
            if self.local_ray:
                for proc in _ray_children(os.getpid()):
                    self._ray.setdefault((proc["pid"], proc["start"]), proc)
                data["ray_processes"] = list(self._ray.values())
            write_json(self.path, data)


def _attempt(log: str, name: str) -> None:
    """Notes on a line of ``log`` (a run's ``.attempts``) that this process starts ``name``:
    one ``write`` of an ``O_APPEND`` file, whole however many processes append at once."""
    line = json.dumps({"name": name, "pid": os.getpid(), "host": socket.gethostname()})
    try:
        fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    except OSError:  # a node that does not see the folder: the record counts one attempt less
        return
    try:
        os.write(fd, (line + "\n").encode())
    finally:
        os.close(fd)


def _attempts(log: Path) -> dict[str, int]:
    """``{cell or shared stages' name: times started}`` from a run's ``.attempts``."""
    counts: dict[str, int] = {}
    with contextlib.suppress(FileNotFoundError):
        for line in log.read_text().splitlines():
            with contextlib.suppress(ValueError):  # a line being written
                name = json.loads(line)["name"]
                counts[name] = counts.get(name, 0) + 1
    return dict(sorted(counts.items()))


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Holds an exclusive lock on ``path`` (waiting for it): one run at a time rewrites
    ``sweep.json``."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with path.open("a+") as file:
        fcntl.flock(file, fcntl.LOCK_EX)
        yield


def _write_index(root: Path, summary: dict) -> dict:
    """Writes ``sweep.json``: ``summary`` and ``runs``, every run's record in the folder
    (less its processes), with the runs ``sweep.json`` lists that have no record (from before
    records, or whose file was deleted) kept as it lists them; returns what it wrote."""
    path = root / "sweep.json"
    with _locked(root / ".sweep.lock"):
        earlier = json.loads(path.read_text()) if path.exists() else {}
        # Every run is kept, each with the grid it ran: a wider grid's run adds to the record
        # of the narrower one's (its wall time and compute stay quoted), it does not replace it.
        runs = {
            r.get("run_id", i): {"grid": earlier.get("grid"), **r}
            for i, r in enumerate(earlier.get("runs", []))
        }
        for file in sorted((root / RUNS).glob("*.json")):
            with contextlib.suppress(OSError, ValueError):  # a record cut by hand: its old copy
                record = json.loads(file.read_text())
                runs[record["run_id"]] = {k: v for k, v in record.items() if k not in _RECORD_ONLY}
        legacy = [r for k, r in runs.items() if isinstance(k, int)]
        recorded = sorted((r for k, r in runs.items() if isinstance(k, str)),
                          key=lambda r: (r["started"], r["run_id"]))  # fmt: skip
        summary = {**summary, "runs": [*legacy, *recorded]}
        write_json(path, summary)
    return summary


def _end_interrupted(root: Path) -> None:
    """Marks ``interrupted`` every record of a run on this host that says ``running`` but
    whose process is gone, and ends the Ray processes it recorded that still run."""
    for file in sorted((root / RUNS).glob("*.json")):
        try:
            record = json.loads(file.read_text())
        except (OSError, ValueError):
            continue
        if record.get("status") != "running" or record.get("host") != socket.gethostname():
            continue  # another machine's process: this one cannot tell whether it runs
        if record.get("process") is None or _same(record["process"], _identity(record["pid"])):
            continue  # a run still under way (or one off Linux, whose processes go unnamed)
        ended = _end(record.get("ray_processes", []))
        record["status"] = "interrupted"
        record["ray_processes_ended"] = ended
        write_json(file, record)
        print(
            f"run {record['run_id']} (process {record['pid']}, started {record['started']}) "
            f"was interrupted with {len(record['computed'])} of its "
            f"{len(record['to_compute'])} cells computed, after {record['wall_seconds']:.0f} s; "
            f"ended {len(ended)} of its Ray processes left running{f' {ended}' if ended else ''}",
            file=sys.stderr,
            flush=True,
        )


# --- processes, as Linux's /proc gives them ------------------------------------------


def _identity(pid: int) -> dict | None:
    """``{"pid", "start", "boot", "cmdline"}`` of a running process (``start``: its start
    time in clock ticks since ``boot``, the kernel's boot id: a pid and a start time name one
    process), or None if it has exited, is a zombie, or this is not Linux."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # the name, in parentheses, may hold spaces
    if fields[0] in ("Z", "X"):
        return None
    args = [a for a in cmdline.decode(errors="replace").split("\0") if a]
    return {"pid": pid, "start": int(fields[19]), "boot": boot, "cmdline": args}


def _same(recorded: dict | None, now: dict | None) -> bool:
    """Whether ``now`` (:func:`_identity`'s) is the process ``recorded``: the same pid, boot
    and start time, and command line. A Ray worker retitles itself by its task (``ray::IDLE``,
    ``ray::_cell_after_shared``): of two such titles only the ``ray::`` is compared."""
    if recorded is None or now is None:
        return False
    if any(recorded[k] != now[k] for k in ("pid", "start", "boot")):
        return False
    a, b = " ".join(recorded["cmdline"]), " ".join(now["cmdline"])
    return a == b or (a.startswith("ray::") and b.startswith("ray::"))


def _ray_children(pid: int) -> list[dict]:
    """:func:`_identity` of every descendant of ``pid`` whose command line names Ray (the
    local instance's gcs_server, raylet, agents and workers)."""
    parent = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            parent[int(stat.parent.name)] = int(stat.read_text().rsplit(")", 1)[1].split()[1])
    found, new = set(), {pid}
    while new:
        new = {p for p, pp in parent.items() if pp in new} - found
        found |= new
    out = [_identity(p) for p in sorted(found)]
    return [p for p in out if p is not None and "ray" in " ".join(p["cmdline"]).lower()]


def _end(processes: list[dict], *, grace: float = 5.0) -> list[int]:
    """SIGTERMs each of ``processes`` (:func:`_identity`'s) that is still that process, then
    SIGKILLs what is left after ``grace`` seconds; returns the pids it signalled."""
    alive = [p for p in processes if p["pid"] != os.getpid() and _same(p, _identity(p["pid"]))]
    for proc in alive:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(proc["pid"], signal.SIGTERM)
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline and any(_same(p, _identity(p["pid"])) for p in alive):
        time.sleep(0.1)
    for proc in alive:
        if _same(proc, _identity(proc["pid"])):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(proc["pid"], signal.SIGKILL)
    return sorted(p["pid"] for p in alive)


# --- engines ------------------------------------------------------------------------


def _serial(cfg: SweepConfig, todo: list[Cell], run: _Run) -> None:
    shared = set()
    for cell in tqdm(todo, desc="cells", disable=not cfg.progress):
        pair = f"{cell.task}/seed-{cell.seed}"
        try:
            if pair not in shared:
                _attempt(run.attempts, f"{pair}/shared")
                seconds = run_shared(cfg, cell.task, cell.seed)
                shared.add(pair)
                run.shared(pair, seconds)
            _attempt(run.attempts, cell.name)
            result = run_cell(cfg, cell)
        except Busy as err:
            run.cell(cell.name, busy=str(err))
        except Exception:
            run.cell(cell.name, failure=traceback.format_exc())
        else:
            run.cell(cell.name, result=result)


def _on_ray(cfg: SweepConfig, todo: list[Cell], run: _Run) -> None:
    import ray

    local = cfg.address is None
    ray_init(
        cfg.address,
        num_cpus=resolve_workers(cfg.workers) if local else None,
        allow_remote=cfg.allow_remote,
    )
    try:
        run.write()  # the local instance's processes, before any cell runs
        options = {"num_cpus": 1, "max_retries": cfg.retries, "retry_exceptions": False}
        shared_task = ray.remote(**options)(_shared)
        cell_task = ray.remote(**options)(_cell_after_shared)
        log = str(run.attempts)
        shared = {
            pair: shared_task.remote(cfg, *pair, log)
            for pair in dict.fromkeys((c.task, c.seed) for c in todo)
        }
        # A cell's shared stages are an argument: Ray starts the cell when they are done.
        pending = {cell_task.remote(cfg, c, shared[(c.task, c.seed)], log): c for c in todo}
        pending.update({ref: pair for pair, ref in shared.items()})
        failed = 0
        bar = tqdm(total=len(todo), desc="cells", disable=not cfg.progress)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            what = pending.pop(ready[0])
            if isinstance(what, tuple):  # shared stages: their cells' failures say why
                with contextlib.suppress(ray.exceptions.RayError):
                    run.shared(f"{what[0]}/seed-{what[1]}", ray.get(ready[0]))
                continue
            try:
                run.cell(what.name, result=ray.get(ready[0]))
            except Busy as err:  # Ray's task error is also an instance of its cause
                run.cell(what.name, busy=str(getattr(err, "cause", err)))
            except ray.exceptions.RayError as err:
                run.cell(what.name, failure=str(err))
                failed += 1
            bar.set_postfix_str(f"{failed} failed" if failed else what.name)
            bar.update()
        bar.close()
    finally:
        if local:
            ray.shutdown()


def _shared(cfg: SweepConfig, task: str, seed: int, log: str) -> float:
    """:func:`run_shared`, as a Ray task that notes its attempt in ``log``."""
    _attempt(log, f"{task}/seed-{seed}/shared")
    return run_shared(cfg, task, seed)


def _cell_after_shared(cfg: SweepConfig, cell: Cell, shared_seconds: float, log: str) -> dict:
    """:func:`run_cell`, as a Ray task whose argument is its shared stages' task, noting its
    attempt in ``log``."""
    _attempt(log, cell.name)
    return run_cell(cfg, cell)
