"""Files the lab writes whole or not at all: a reader (another cell, a resumed run) sees the
old file or the new one, never half of one.

:func:`atomic_write` is the one temporary-file-and-rename; :func:`write_json` writes JSON
through it (a stage's ``result.json``, a cell's, ``sweep.json``, ``results.json``),
``train_policy``'s checkpoints write ``torch.save`` through it.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["atomic_write", "write_json"]


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Calls ``write(tmp)`` on a temporary path in ``path``'s folder, then renames it over
    ``path`` (``os.replace``, atomic on one file system); returns ``path``.

    The folder must exist. The temporary file is ``.<name>.<pid>.tmp``, hidden and named
    by the writing process, so that two processes writing the same file at once each rename
    a whole file of their own; if ``write`` raises, it is removed and ``path`` is left as it
    was.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "a.txt"
        >>> atomic_write(path, lambda tmp: tmp.write_text("whole")).read_text()
        'whole'
        >>> sorted(p.name for p in path.parent.iterdir())
        ['a.txt']
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return path


def write_json(path: str | Path, obj: Any, *, indent: int | None = 2) -> Path:
    """Writes ``json.dumps(obj, indent=indent)`` to ``path`` atomically
    (:func:`atomic_write`); returns ``path``.

    The bytes are exactly ``json.dumps``'s (no trailing newline), so a file that was written
    by ``path.write_text(json.dumps(obj, indent=indent))`` reads the same; ``indent=None``
    writes one line.

    Examples:
        >>> import tempfile
        >>> path = write_json(Path(tempfile.mkdtemp()) / "r.json", {"a": [1, 2]}, indent=None)
        >>> path.read_text()
        '{"a": [1, 2]}'
        >>> json.loads(write_json(path, {"a": (1, 2)}).read_text())
        {'a': [1, 2]}
    """
    text = json.dumps(obj, indent=indent)  # before any file is touched: a TypeError leaves none
    return atomic_write(path, lambda tmp: tmp.write_text(text))
