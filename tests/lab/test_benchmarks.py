"""The analysis scripts of ``benchmarks/`` that docs/results.md quotes, on tiny runs."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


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
    script("benchmarks/studies/paired_gain.py", str(run), "--out", str(tmp_path))
    rows = json.loads((tmp_path / "paired_gain_crr_reacher.json").read_text())
    returns = json.loads((run / "results.json").read_text())["variants"]
    assert [r["pair"] for r in rows] == ["edas - none", "bc_edas - bc_none"]
    for row, (better, base) in zip(rows, [("edas", "none"), ("bc_edas", "bc_none")]):
        expected = returns[better]["test"]["normalized_return"]
        expected -= returns[base]["test"]["normalized_return"]
        assert row["gain"] == pytest.approx(expected, abs=1e-9)
        assert row["ci95"][0] <= row["gain"] <= row["ci95"][1]
        assert row["episodes"] == 4 and 0 <= row["better_share"] + row["worse_share"] <= 1


def test_augment_overhead_prints_every_configuration():
    out = script("benchmarks/speed/augment_overhead.py", "--repeats", "1", "--calls", "2",
                 "--size", "5000", "--copies", "2").stdout  # fmt: skip
    rows = [line.split() for line in out.splitlines() if line.strip()[:1].isdigit()]
    assert [(r[0], r[1]) for r in rows] == [("256", "4"), ("256", "64"), ("4096", "4"),
                                            ("4096", "64")]  # fmt: skip
    # none, identity, draw, arith, naive, edas times, then 4 ratios to identity and 2 to refs.
    assert all(len(r) == 2 + 6 + 4 + 2 and all(float(x) > 0 for x in r[2:]) for r in rows)
    assert "augment(copies=2) holds" in out and "(2.0x the dataset)" in out


def test_crr_throughput_times_every_loss_and_its_plain_reference():
    out = script("benchmarks/speed/crr_throughput.py", "--threads", "1", "--repeats", "1",
                 "--steps", "1", "--warmup", "1").stdout  # fmt: skip
    rate = re.compile(r"^  (\S.*?)\s+(eager|loop)\s+([\d.]+)  \(")
    rates = {(m[1], m[2]): float(m[3]) for m in map(rate.match, out.splitlines()) if m is not None}
    names = ["CRRLoss", "TD3BCLoss", "IQLLoss"]
    expected = {(n, "eager") for n in [*names, "plain CRR", "plain TD3BC"]}
    expected |= {(n, "loop") for n in names}
    assert set(rates) == expected and all(r > 0 for r in rates.values())
    assert "CRRLoss / plain CRR eager: eager" in out
    assert "TD3BCLoss / plain TD3BC eager: eager" in out


@pytest.mark.slow
def test_reacher_bounds_reports_the_wrist_against_its_range_and_the_shoulder(tmp_path):
    script("benchmarks/studies/reacher_bounds.py", "--dynamics-steps", "20", "--lambda-e", "1e-3",
           "--objective", "relative", "--out", str(tmp_path), "--stem", "rb")  # fmt: skip
    report = json.loads((tmp_path / "rb.json").read_text())
    assert report["command"]["objective"] == "relative" and (tmp_path / "rb.png").exists()
    (row,) = report["rows"]
    assert row["wrist_over_range"] == pytest.approx(row["wrist_width"] / row["angle_ranges"][1])
    assert row["wrist_over_shoulder"] == pytest.approx(row["wrist_width"] / row["shoulder_width"])


def test_augment_share_prints_the_share_of_a_full_step():
    out = script(
        "benchmarks/speed/augment_share.py", "--repeats", "1", "--calls", "3", "--steps", "2",
        "--num-cells", "8", "--size", "512", "--baseline", "HEAD",
    ).stdout  # fmt: skip
    for name in ("identity", "edas", "edas@HEAD"):
        assert re.search(rf"rb.sample\(\) with {re.escape(name)} +\d+\.\d us", out), out
    share = re.search(r"EDAS - identity: (-?\d+\.\d) us = (-?\d+\.\d+)% of a full step", out)
    assert share, out
    assert re.search(r"edas - edas@HEAD: -?\d+\.\d us = -?\d+\.\d+% of a full step", out), out


@pytest.mark.slow
def test_large_data_measures_every_storage_against_the_datas_size(tmp_path):
    out = tmp_path / "large.json"
    script(
        "benchmarks/speed/large_data.py", "--sizes", "2500", "--steps", "3", "--output", str(out)
    )
    runs = json.loads(out.read_text())["runs"]
    assert [r["storage"] for r in runs] == ["memory", "memmap", "sweep"]
    for run in runs:
        assert run["data_bytes"] > 2500 * 100  # Point Mass's layout: 143 bytes a transition
        peaks = [phase["peak_kib"] for phase in run["phases"].values()]
        assert min(peaks) >= run["baseline_kib"] * 0.9 and run["vmhwm_kib"] >= max(peaks)
    assert set(runs[0]["phases"]) == {"data", "dynamics", "bounds", "train"}
    assert set(runs[2]["phases"]) == {"cell"}
