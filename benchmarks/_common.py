"""Helpers the benchmark scripts share: code at a git revision, and writing a sweep's rows."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def module_at_revision(path: str, rev: str) -> ModuleType:
    """The module in the repository file ``path`` as it was at git revision ``rev``.

    It is imported under a name of its own, so it runs beside the current version; its own
    imports resolve to the installed package.
    """
    source = subprocess.run(
        ["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    name = f"{Path(path).stem}_at_{rev}"
    with tempfile.TemporaryDirectory() as folder:
        file = Path(folder) / f"{name}.py"
        file.write_text(source)
        spec = importlib.util.spec_from_file_location(name, file)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return module


def save_rows(
    out: Path, name: str, command: dict, rows: list[dict], plot: Callable[[list, Path], None]
) -> None:
    """Writes ``<name>.json`` (the command and the rows) and ``<name>.png`` to ``out``."""
    (out / f"{name}.json").write_text(json.dumps({"command": command, "rows": rows}))
    plot(rows, out / f"{name}.png")
    print(f"wrote {out / f'{name}.json'} and {out / f'{name}.png'}")
