"""Jobs in processes forked from this one: the variants of an example trained at once."""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import traceback
from collections.abc import Callable, Mapping
from typing import Any

from tqdm.auto import tqdm

__all__ = ["Scalars", "fork_available", "forked"]


def fork_available() -> bool:
    """Whether this platform can fork (Linux can; macOS and Windows default to spawn)."""
    return "fork" in multiprocessing.get_all_start_methods()


class Scalars:
    """Records ``log_scalar`` calls in a worker, for the parent's logger to replay."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, float, int | None]] = []

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        self.calls.append((name, value, step))


def forked(jobs: Mapping[str, Callable[[], Any]], workers: int, progress: bool) -> dict:
    """``{name: job()}``, each job in a process forked from this one, ``workers`` at once.

    A forked child inherits the jobs (closures over the data and the evaluators, whose
    MuJoCo states are costly to pickle: docs/design-notes-lab.md, "Variants train in parallel");
    only the results travel back, pickled.
    """
    ctx = multiprocessing.get_context("fork")
    pending, running, results = list(jobs), {}, {}
    bar = tqdm(total=len(jobs), desc="variants", disable=not progress)
    try:
        while pending or running:
            while pending and len(running) < workers:
                name = pending.pop(0)
                receive, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_child, args=(jobs[name], send), daemon=True)
                proc.start()
                send.close()
                running[receive] = (name, proc)
            for conn in multiprocessing.connection.wait(list(running)):
                name, proc = running.pop(conn)
                try:
                    ok, value = conn.recv()
                except EOFError:
                    ok, value = False, "the worker died without a result"
                proc.join()
                if not ok:
                    raise RuntimeError(f"variant {name!r} failed in its worker process:\n{value}")
                results[name] = value
                bar.set_postfix_str(f"{name} done")
                bar.update()
    finally:
        for _, proc in running.values():
            proc.kill()
        bar.close()
    return results


def _child(job: Callable[[], Any], conn) -> None:
    try:
        conn.send((True, job()))
    except BaseException:
        conn.send((False, traceback.format_exc()))
    finally:
        conn.close()
