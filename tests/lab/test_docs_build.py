"""The documentation site builds with `mkdocs build --strict` (API pages from the docstrings)."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("mkdocstrings") is None,
    reason='mkdocs and mkdocstrings are not installed: pip install -e ".[docs]"',
)


def test_mkdocs_build_strict(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    # `python -m mkdocs` runs the mkdocs of this interpreter, whatever is first on PATH.
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    for page in ["index.html", "tutorial/index.html", "api/augment/index.html"]:
        assert (site / page).is_file(), f"{page} was not built"
    # mkdocstrings rendered the docstrings, not just the page titles.
    assert "goal_keys" in (site / "api/augment/index.html").read_text()
