"""Helpers the benchmark scripts share: code as it was at a git revision."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import tempfile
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
