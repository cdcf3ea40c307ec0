"""The analysis scripts of ``benchmarks/`` that docs/results.md quotes, on tiny runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def script(path: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    cmd = [sys.executable, str(ROOT / path), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.mark.slow
def test_paired_gain_reproduces_the_runs_returns(tmp_path):
    """Re-evaluating a run's cached policies gives its results.json means (the script
    refuses otherwise), and the paired gain is the difference of those means."""
    run = tmp_path / "run"
    variants = ["none", "edas", "bc_none", "bc_edas"]
    script("examples/crr_reacher.py", "--quick", "--no-progress", "--output-dir", str(run),
           "--variants", *variants)  # fmt: skip
    script("benchmarks/paired_gain.py", str(run), "--out", str(tmp_path))
    rows = json.loads((tmp_path / "paired_gain_crr_reacher.json").read_text())
    returns = json.loads((run / "results.json").read_text())["variants"]
    assert [r["pair"] for r in rows] == ["edas - none", "bc_edas - bc_none"]
    for row, (better, base) in zip(rows, [("edas", "none"), ("bc_edas", "bc_none")]):
        expected = returns[better]["test"]["normalized_return"]
        expected -= returns[base]["test"]["normalized_return"]
        assert row["gain"] == pytest.approx(expected, abs=1e-9)
        assert row["ci95"][0] <= row["gain"] <= row["ci95"][1]
        assert row["episodes"] == 4 and 0 <= row["better_share"] + row["worse_share"] <= 1
