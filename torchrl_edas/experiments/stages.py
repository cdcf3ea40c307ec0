"""Cached stages of an experiment: run once, saved atomically, verified, loaded on a re-run.

A killed or repeated run resumes where the last one stopped. Everything the examples cache
(stages, datasets) is written by :func:`atomic_folder`, so a crash never leaves half a file,
with a :func:`write_manifest` of every file's size and SHA-256, which :func:`check_manifest`
verifies before anything is loaded: a truncated or corrupted file is named and recomputed,
never read as data.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import random
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.record.loggers import Logger, get_logger

from torchrl_edas.experiments.files import write_json
from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.utils import make_generator

__all__ = [
    "Stages",
    "atomic_folder",
    "check_manifest",
    "load_stage",
    "seed_everything",
    "stage_folder",
    "stage_seconds",
    "start_run",
    "write_manifest",
]

MANIFEST = "manifest.json"
STAGES = "stages"  # the folder of a run's stages, one folder each

T = TypeVar("T")


@contextlib.contextmanager
def atomic_folder(path: str | Path, *, keep_existing: bool = False) -> Iterator[Path]:
    """A temporary folder next to ``path``, renamed to ``path`` when the block succeeds.

    What the block writes appears at ``path`` whole or not at all: a crash leaves only the
    temporary folder, which is removed. An older ``path`` is replaced; with
    ``keep_existing``, a ``path`` that another process finished first is kept instead.

    Examples:
        >>> import tempfile
        >>> target = Path(tempfile.mkdtemp()) / "stage"
        >>> with atomic_folder(target) as tmp:
        ...     _ = (tmp / "result.json").write_text("{}")
        >>> sorted(p.name for p in target.iterdir())
        ['result.json']
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        yield tmp
        if keep_existing:
            try:
                os.replace(tmp, path)
            except OSError:
                if not path.exists():
                    raise
        else:
            shutil.rmtree(path, ignore_errors=True)
            os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_manifest(folder: str | Path) -> None:
    """Writes ``folder/manifest.json``: the size and SHA-256 of every file below ``folder``.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> _ = (folder / "result.json").write_text("{}")
        >>> write_manifest(folder)
        >>> check_manifest(folder) is None
        True
        >>> _ = (folder / "result.json").write_text("{")
        >>> check_manifest(folder)
        'result.json has 1 bytes, 2 when written'
    """
    folder = Path(folder)
    files = {
        str(p.relative_to(folder)): {"bytes": p.stat().st_size, "sha256": _sha256(p)}
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != MANIFEST
    }
    write_json(folder / MANIFEST, files, indent=1)


def check_manifest(folder: str | Path) -> str | None:
    """``None`` if every file :func:`write_manifest` recorded is there, whole and unchanged;
    else what is wrong, naming the first damaged file."""
    folder = Path(folder)
    try:
        files = json.loads((folder / MANIFEST).read_text())
    except FileNotFoundError:
        return f"it has no {MANIFEST} (written by torchrl_edas < 0.2, or not by it)"
    except ValueError as err:
        return f"its {MANIFEST} does not parse ({err})"
    for name, expected in files.items():
        path = folder / name
        if not path.is_file():
            return f"{name} is missing"
        size = path.stat().st_size
        if size != expected["bytes"]:
            return f"{name} has {size} bytes, {expected['bytes']} when written"
        if _sha256(path) != expected["sha256"]:
            return f"{name} has other contents than when written (SHA-256 differs)"
    return None


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def seed_everything(seed: int) -> torch.Generator:
    """Seeds Python, NumPy and torch; returns a ``torch.Generator`` seeded with ``seed``.

    Examples:
        >>> g = seed_everything(3); x = torch.rand(1); _ = seed_everything(3)
        >>> torch.equal(x, torch.rand(1)), g.initial_seed()
        (True, 3)
    """
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - the global state is what libraries draw from
    torch.manual_seed(seed)
    return make_generator(seed=seed)


def field_defaults(config: Any) -> dict[str, Any]:
    """The default of each field of the dataclass ``config`` that has one, as JSON gives it
    back (tuples as lists).

    Examples:
        >>> import dataclasses
        >>> @dataclasses.dataclass
        ... class Config:
        ...     steps: int
        ...     cells: tuple = (8, 8)
        >>> field_defaults(Config)
        {'cells': [8, 8]}
    """
    fields = dataclasses.fields(config)
    defaults = {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}
    return json.loads(json.dumps(defaults))


def config_differences(
    old: Mapping[str, Any], new: Mapping[str, Any], defaults: Mapping[str, Any] | None = None
) -> list[str]:
    """The fields in which ``new`` differs from ``old``, a config recorded earlier; a field
    ``old`` lacks is compared as its entry in ``defaults`` (a setting added since).

    Examples:
        >>> config_differences({"steps": 3}, {"steps": 3, "fast": False}, {"fast": False})
        []
        >>> config_differences({"steps": 3}, {"steps": 3, "fast": True}, {"fast": False})
        ['fast']
        >>> config_differences({"steps": 3}, {"steps": 3, "fast": False})
        ['fast']
    """
    defaults = defaults or {}
    missing = object()

    def value(config: Mapping[str, Any], key: str) -> Any:
        return config.get(key, defaults.get(key, missing))

    return sorted(k for k in set(old) | set(new) if value(old, k) != value(new, k))


class Stages:
    """Runs named stages once: each result is saved in ``output_dir/stages/<name>``.

    A stage that finished in an earlier run is loaded instead of recomputed, so a re-run,
    or a run killed midway, resumes without redoing finished stages; each stage it loads is
    named on the console. Results are written to a temporary folder with a manifest of
    their files' sizes and checksums and renamed into place, so a killed stage leaves
    nothing behind; a stage whose files were damaged since (truncated, changed, missing) is
    named with its path and the file at fault, then computed again. The config of the first
    run is kept in ``output_dir/config.json``; a later run with a different config in the
    same folder is refused (naming the fields that differ) rather than mixing results of
    two configs, and so is a second process using the folder at the same time (a lock,
    ``output_dir/.lock``).

    Seeding happens here: before a stage computes, torch's global generator is seeded from
    ``seed`` and the stage's ``seed_key`` (its name by default), so a stage draws the same
    numbers whether the stages before it were computed or loaded. Stages that must start
    from the same initialization (variants trained on the same data and seed) share a
    ``seed_key``.

    Args:
        output_dir: the run's folder.
        config: the run's settings, a JSON-able dict.

    Keyword Args:
        seed: the run's seed.
        ignore: config entries that may change between runs (output folder, logger...).
        defaults: what a field recorded by a later version of the code is taken to be in a
            config written before it existed (its default, which must reproduce what the
            code did before: :func:`field_defaults`), so that adding a setting does not
            refuse the folders of earlier runs; a field missing from an old config and from
            ``defaults`` differs.

    Examples:
        >>> import tempfile
        >>> stages = Stages(tempfile.mkdtemp(), {"seed": 0})
        >>> stages.run("answer", lambda: {"x": 42})
        {'x': 42}
        >>> stages.run("answer", lambda: {"x": 0}), stages.resumed  # doctest: +ELLIPSIS
        stage 'answer': loaded from .../stages/answer
        ({'x': 42}, ['answer'])
    """

    KINDS = ("json", "torch", "checkpoint", "tensordict")

    def __init__(
        self,
        output_dir: str | Path,
        config: dict,
        *,
        seed: int = 0,
        ignore: Sequence[str] = (),
        defaults: Mapping[str, Any] | None = None,
    ) -> None:
        self.output_dir = Path(output_dir)
        self.root = self.output_dir / STAGES
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = _lock(self.output_dir / ".lock")
        # What a killed run was writing (atomic_folder's temporary folders): this process
        # holds the lock, so no other run is writing them any more.
        for leftover in self.root.glob(".*"):
            shutil.rmtree(leftover, ignore_errors=True)
        self.seed = seed
        self.timings: dict[str, float] = {}
        self.resumed: list[str] = []
        # Through JSON and back, so tuples compare equal to the lists a file gives back.
        kept = json.loads(json.dumps({k: v for k, v in config.items() if k not in ignore}))
        path = self.output_dir / "config.json"
        if path.exists() and any(self.root.iterdir()):
            old = json.loads(path.read_text())
            if differ := config_differences(old, kept, defaults):
                raise ValueError(
                    f"{self.output_dir} holds stages of a run with another config (fields "
                    f"{differ} differ); choose another --output-dir or delete that folder"
                )
        write_json(path, kept)

    def __del__(self) -> None:
        # At interpreter exit the module's globals may already be gone: the OS frees the
        # lock with the process then.
        if hasattr(self, "_lock") and _unlock is not None:  # __init__ may have failed
            _unlock(self._lock)

    def seed_of(self, key: str) -> int:
        """The seed of stages with ``seed_key=key``: the run's seed tree's child ``key``
        (:class:`~torchrl_edas.experiments.seeds.Seeds`)."""
        return Seeds(self.seed).child(key)

    def run(
        self,
        name: str,
        compute: Callable[[], T],
        *,
        kind: str = "json",
        seed_key: str | None = None,
    ) -> T:
        """The result of stage ``name``: loaded if it finished before, else computed and saved.

        Args:
            name: the stage's name (and folder).
            compute: makes the result.

        Keyword Args:
            kind: how the result is stored: ``"json"`` (JSON-able values), ``"torch"``
                (anything ``torch.save`` pickles, e.g. a trained module), ``"checkpoint"``
                (tensors, numbers, strings and containers of them, read back with
                ``weights_only=True``: a training run's state dicts) or ``"tensordict"`` (a
                TensorDict, memory-mapped).
            seed_key: seeds torch's global generator before ``compute`` (default ``name``).
        """
        if kind not in self.KINDS:
            raise ValueError(f"kind must be one of {self.KINDS}, got {kind!r}")
        path = stage_folder(self.output_dir, name)
        if path.exists():
            try:
                result = _read(path, name, kind)
                seconds = json.loads((path / "seconds.json").read_text())
            except _Damaged as err:
                problem = err.problem
            except Exception as err:
                problem = f"it does not load ({type(err).__name__}: {err})"
            else:
                print(f"stage {name!r}: loaded from {path}", flush=True)
                self.resumed.append(name)
                self.timings[name] = seconds
                return result
            print(
                f"stage {name!r} at {path} is damaged: {problem}; computing it again",
                file=sys.stderr,
                flush=True,
            )
        torch.manual_seed(self.seed_of(seed_key or name))
        start = time.perf_counter()
        result = compute()
        seconds = time.perf_counter() - start
        # What a killed run left of this stage (no seconds.json) makes way for the result.
        with atomic_folder(path) as tmp:
            _save(result, tmp, kind)
            write_json(tmp / "seconds.json", seconds, indent=None)
            write_manifest(tmp)
        self.timings[name] = seconds
        return _load(path, kind) if kind == "tensordict" else result


def load_stage(output_dir: str | Path, name: str, *, kind: str = "json") -> Any:
    """The result of stage ``name`` that a :class:`Stages` of ``output_dir`` finished, read
    without taking that run's lock (many readers at once: the cells of a sweep sharing one
    dataset and bounds).

    Raises:
        FileNotFoundError: the stage never finished there.
        ValueError: its files were damaged since (naming the file at fault).

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> _ = Stages(folder, {}).run("answer", lambda: {"x": 42})
        >>> load_stage(folder, "answer")
        {'x': 42}
        >>> load_stage(folder, "other")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        FileNotFoundError: stage 'other' has not finished in .../stages/other
    """
    if kind not in Stages.KINDS:
        raise ValueError(f"kind must be one of {Stages.KINDS}, got {kind!r}")
    return _read(stage_folder(output_dir, name), name, kind)


def stage_folder(output_dir: str | Path, name: str) -> Path:
    """The folder of stage ``name`` of a :class:`Stages` of ``output_dir``:
    ``output_dir/stages/<name>``, holding its result (``result.json``, ``result.pt``, or the
    memory-mapped folder ``result`` of a TensorDict, by kind), ``seconds.json`` and the
    manifest. Read a stage with :func:`load_stage`; this names where it lives (to measure
    its files, say).

    Examples:
        >>> stage_folder("runs/crr", "dataset").as_posix()
        'runs/crr/stages/dataset'
    """
    return Path(output_dir) / STAGES / name


def stage_seconds(output_dir: str | Path) -> dict[str, float]:
    """``{name: seconds}``: the compute time every stage of ``output_dir`` recorded when it
    was computed (in whichever run), in the file system's order of the stages' folders; a
    folder with no stages gives ``{}``.

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> _ = Stages(folder, {}).run("answer", lambda: 42)
        >>> list(stage_seconds(folder))
        ['answer']
    """
    return {
        p.parent.name: json.loads(p.read_text())
        for p in (Path(output_dir) / STAGES).glob("*/seconds.json")
    }


class _Damaged(ValueError):
    """A stage whose files are not the ones its manifest recorded."""

    def __init__(self, name: str, path: Path, problem: str) -> None:
        super().__init__(f"stage {name!r} at {path} is damaged: {problem}")
        self.problem = problem


def _read(path: Path, name: str, kind: str) -> Any:
    """The one reading of a finished stage, :func:`load_stage`'s and a resuming
    :meth:`Stages.run`'s: its manifest verified, then its result loaded.

    Raises:
        FileNotFoundError: no stage at ``path``.
        _Damaged: a file differs from the manifest (a ValueError naming the file).
    """
    if not path.is_dir():
        raise FileNotFoundError(f"stage {name!r} has not finished in {path}")
    problem = check_manifest(path)
    if problem is not None:
        raise _Damaged(name, path, problem)
    return _load(path, kind)


# The folders this process has locked, with how many Stages use each: the lock is the
# process's, so a second Stages of the same folder here shares it instead of being refused.
_LOCKS: dict[Path, list] = {}


def _lock(path: Path) -> Path:
    """Takes (or shares) this process's exclusive lock on ``path``; :func:`_unlock` returns it."""
    path = path.resolve()
    if path in _LOCKS and _LOCKS[path][2] == os.getpid():
        _LOCKS[path][1] += 1
        return path
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        return path
    file = path.open("a+")
    try:
        fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        file.seek(0)
        holder = file.read().strip() or "unknown"
        file.close()
        raise RuntimeError(
            f"{path.parent} is in use by another run (process {holder}): wait for it to "
            "finish, or choose another --output-dir"
        ) from None
    file.seek(0)
    file.truncate()
    file.write(str(os.getpid()))
    file.flush()
    _LOCKS[path] = [file, 1, os.getpid()]
    return path


def _unlock(path: Path) -> None:
    held = _LOCKS.get(path)
    if held is None or held[2] != os.getpid():
        return  # not locked, or a forked child's inherited copy: the parent's to return
    held[1] -= 1
    if held[1] == 0:
        held[0].close()
        del _LOCKS[path]


def _save(result: Any, folder: Path, kind: str) -> None:
    if kind == "json":
        write_json(folder / "result.json", result)
    elif kind in ("torch", "checkpoint"):
        torch.save(result, folder / "result.pt")
    else:
        result.memmap(folder / "result")


def _load(folder: Path, kind: str) -> Any:
    if kind == "json":
        return json.loads((folder / "result.json").read_text())
    if kind == "checkpoint":
        return torch.load(folder / "result.pt", weights_only=True)
    if kind == "torch":
        # Our own files, written by _save: full unpickling is what restores a module.
        return torch.load(folder / "result.pt", weights_only=False)
    return TensorDict.load_memmap(folder / "result")


def start_run(cfg: Any, name: str) -> tuple[Stages, Logger | None]:
    """Threads, seeds, the cached stages of ``cfg.output_dir`` and the TorchRL logger.

    ``cfg`` is an :class:`~torchrl_edas.experiments.config.ExperimentConfig` (or a dataclass
    with its fields).

    Examples:
        >>> import tempfile
        >>> from torchrl_edas.experiments.config import ExperimentConfig
        >>> stages, logger = start_run(ExperimentConfig(output_dir=tempfile.mkdtemp()), "demo")
        >>> type(logger).__name__, stages.seed
        ('CSVLogger', 0)
    """
    torch.set_num_threads(cfg.num_threads)
    seed_everything(cfg.seed)
    stages = Stages(
        cfg.output_dir,
        dataclasses.asdict(cfg),
        seed=cfg.seed,
        ignore=("output_dir", "logger", "progress", "num_threads", "workers"),
        defaults=field_defaults(cfg),
    )
    logdir = str(Path(cfg.output_dir) / "logs")
    return stages, get_logger(cfg.logger, logger_name=logdir, experiment_name=name)
