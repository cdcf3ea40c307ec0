"""The analysis scripts of ``benchmarks/`` that docs/results.md quotes, on tiny runs."""

from __future__ import annotations

import importlib.util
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
        assert row["episodes"] == 4
        for share in ("better_share", "worse_share"):  # shares of the 4 paired episodes
            assert row[share] * 4 == pytest.approx(round(row[share] * 4))
        assert row["better_share"] + row["worse_share"] <= 1


def test_augment_overhead_prints_every_configuration():
    out = script("benchmarks/speed/augment_overhead.py", "--repeats", "1", "--calls", "2",
                 "--size", "5000", "--copies", "2").stdout  # fmt: skip
    rows = [line.split() for line in out.splitlines() if line.strip()[:1].isdigit()]
    assert [(r[0], r[1]) for r in rows] == [("256", "4"), ("256", "64"), ("4096", "4"),
                                            ("4096", "64")]  # fmt: skip
    # none, identity, draw, arith, naive, edas times, then 4 ratios to identity and 2 to refs.
    assert all(len(r) == 2 + 6 + 4 + 2 and all(float(x) > 0 for x in r[2:]) for r in rows)
    for r in rows:  # each ratio is that of the printed times (rounded to 0.1 us)
        t = dict(zip(["none", "identity", "draw", "arith", "naive", "edas"], map(float, r[2:8])))
        pairs = [(n, "identity") for n in ("draw", "arith", "naive", "edas")]
        pairs += [("edas", "naive"), ("edas", "arith")]
        for (num, den), ratio in zip(pairs, map(float, r[8:]), strict=True):
            # Times printed to 0.1 us (relative errors add up in a ratio), ratios to 0.001.
            expected = t[num] / t[den]
            rounding = 0.05 / t[den] + 0.05 / t[num]
            assert abs(ratio - expected) <= rounding * expected + 5e-4 + 1e-9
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
    ratio = re.compile(r"^  CRRLoss (eager|loop): (.*)$")
    for m in filter(None, map(ratio.match, out.splitlines())):  # of the printed rates
        for value, other in re.findall(r"([\d.]+)x (\S.*?)(?:,|$)", m[2]):
            # The rates are printed to 0.1 (each off by up to 0.05: relative errors add up in
            # a ratio) and the ratio to 0.01 (off by up to 0.005): both bounds, summed.
            expected = rates["CRRLoss", m[1]] / rates[other, m[1]]
            rounding = 0.05 / rates[other, m[1]] + 0.05 / rates["CRRLoss", m[1]]
            assert abs(float(value) - expected) <= rounding * expected + 0.005 + 1e-9, m[0]
    assert "CRRLoss / plain CRR eager: eager" in out
    assert "TD3BCLoss / plain TD3BC eager: eager" in out


def test_reacher_bounds_reports_the_wrist_against_its_range_and_the_shoulder(tmp_path):
    """The ratios are those of the bounds the script learned and of the data's own ranges,
    recomputed here from the dataset (the wrist is angle 1, the shoulder angle 0)."""
    from torchrl_edas import TranslationBounds
    from torchrl_edas.experiments.tasks import reacher_dataset

    script("benchmarks/studies/reacher_bounds.py", "--num-trajectories", "3", "--dynamics-steps",
           "20", "--bound-steps", "20", "--lambda-e", "1e-3", "--objective", "relative",
           "--out", str(tmp_path), "--stem", "rb")  # fmt: skip
    report = json.loads((tmp_path / "rb.json").read_text())
    assert report["command"]["objective"] == "relative" and (tmp_path / "rb.png").exists()
    (row,) = report["rows"]
    data = reacher_dataset(3, seed=0)
    span = (data["position"].amax(0) - data["position"].amin(0)).tolist()
    assert row["angle_ranges"] == pytest.approx(span)
    shoulder, wrist = TranslationBounds(**row["bounds"]).width["position"].tolist()
    assert row["wrist_over_range"] == pytest.approx(wrist / span[1])
    assert row["wrist_over_shoulder"] == pytest.approx(wrist / shoulder)
    speed = (data["velocity"].amax(0) - data["velocity"].amin(0)).tolist()
    widths = TranslationBounds(**row["bounds"]).width["velocity"].tolist()
    assert row["velocity_over_range"] == pytest.approx([w / r for w, r in zip(widths, speed)])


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


def test_goal_env_speed_rolls_both_envs_to_the_goal_and_prints_their_ratios():
    out = script("benchmarks/speed/goal_env_speed.py", "--envs", "2", "--steps", "300").stdout
    row = re.compile(r"^(.+?) +build +([\d.]+) s  rollout +([\d.]+) s  success ([\d.]+)$")
    rows = {m[1]: [float(x) for x in m.groups()[1:]] for m in map(row.match, out.splitlines()) if m}
    assert list(rows) == ["GoalEnv (batched)", "SerialEnv x DMControlEnv"], out
    (b_ours, r_ours, s_ours), (b_dmc, r_dmc, s_dmc) = rows.values()
    assert s_ours == s_dmc == 1.0  # the noise-free controller reaches every goal in both
    ratios = re.search(r"build ([\d.]+)x, rollout ([\d.]+)x, total ([\d.]+)x", out)
    for printed, num, den in zip(map(float, ratios.groups()), (b_dmc, r_dmc, b_dmc + r_dmc),
                                 (b_ours, r_ours, b_ours + r_ours)):  # fmt: skip
        assert printed == pytest.approx(num / den, rel=0.01 / den + 0.01 / num, abs=0.06)


def test_vs_d3rlpy_times_its_own_side_and_names_the_missing_peer():
    proc = script("benchmarks/speed/vs_d3rlpy.py", "--repeats", "1", "--steps", "1", "--warmup",
                  "1", "--transitions", "600", "--num-cells", "8")  # fmt: skip
    names = re.findall(r"^ *(.+?): update +[\d.]+ ms, full step +[\d.]+ ms", proc.stdout, re.M)
    ours = ["ours", "ours fast=False", "ours, TorchRL SoftUpdate"]
    if importlib.util.find_spec("d3rlpy") is None:
        assert names == ours and "d3rlpy is not installed" in proc.stderr
        assert " / d3rlpy" not in proc.stdout
    else:
        assert names == ["d3rlpy", *ours] and proc.stdout.count(" / d3rlpy rate") == 3


@pytest.mark.slow
def test_vs_d3rlpy_against_d3rlpy():
    pytest.importorskip("d3rlpy", reason="d3rlpy is a benchmark extra: pip install d3rlpy==2.8.1")
    out = script("benchmarks/speed/vs_d3rlpy.py", "--repeats", "1", "--steps", "2", "--warmup",
                 "1", "--transitions", "600", "--num-cells", "8").stdout  # fmt: skip
    rates = re.findall(r"/ d3rlpy rate: update ([\d.]+)x, full step ([\d.]+)x", out)
    assert len(rates) == 3 and all(float(x) > 0 for pair in rates for x in pair)


def test_bound_fitting_writes_the_fits_it_prints(tmp_path):
    args = ["--num-trajectories", "3", "--dynamics-steps", "10", "--bound-steps", "10"]
    out = script("benchmarks/studies/bound_fitting.py", *args, "--out", str(tmp_path)).stdout
    from torchrl_edas import TranslationBounds

    result = json.loads((tmp_path / "bounds.json").read_text())
    assert result["transitions"] == 900 and (tmp_path / "bounds.png").stat().st_size > 0
    for name in ("equivariance", "entropy"):
        bounds = TranslationBounds(**result[name]["bounds"])
        assert str(bounds) in out  # the printed bounds are the written ones
        low, high = bounds["position"]
        check = result[name]["check"]
        assert check["position_low"] == pytest.approx(low.tolist())
        cover = bool((low <= -0.28).all() and (high >= 0.28).all())
        assert check["positions_cover_arena"] is cover
        assert len(result[name]["history"]["step"]) == len(result[name]["history"]["loss"]) > 0


def test_noisy_bounds_sweep_fits_every_variant_of_the_relative_objective(tmp_path):
    script("benchmarks/studies/noisy_bounds_sweep.py", "--seeds", "0", "--num-trajectories", "3",
           "--dynamics-steps", "10", "--bound-steps", "10", "--out", str(tmp_path))  # fmt: skip
    rows = json.loads((tmp_path / "noisy_bounds_sweep.json").read_text())["rows"]
    variants = [(r["tolerance"], r["contain_identity"]) for r in rows]
    assert variants == [("shared", True), ("shared", False), ("per_dim", True), ("per_dim", False)]
    for r in rows:
        assert r["x_over_y"] == pytest.approx((r["x"][1] - r["x"][0]) / (r["y"][1] - r["y"][0]))
        if r["contain_identity"]:
            assert r["x"][0] <= 0 <= r["x"][1] and r["y"][0] <= 0 <= r["y"][1]


@pytest.mark.slow  # a minute on tiny input, most of it imports
def test_certified_bounds_then_certify_statistics_read_the_same_stages(tmp_path):
    cache = tmp_path / "cache"
    script("benchmarks/studies/certified_bounds.py", "--tasks", "point_mass", "--seeds", "0",
           "--num-trajectories", "3", "--held-out", "2", "--ensemble", "2", "--dynamics-steps",
           "10", "--bound-steps", "10", "--cache", str(cache), "--out", str(tmp_path))  # fmt: skip
    numbers = json.loads((tmp_path / "certified_bounds.json").read_text())
    rows = numbers["rows"]
    assert [r["dim"] for r in rows] == ["position[0]", "position[1]", "velocity[0]", "velocity[1]"]
    for r in rows:  # a certificate only narrows the learned interval
        assert r["certified"] <= r["learned"] + 1e-9
        assert r["learned_share"] == pytest.approx(r["learned"] / r["data_span"])
    claims = {"positions reach the test goals (+-0.25)", "velocities below 5% of their range"}
    assert set(numbers["claims"]["point_mass-0"]) == claims
    out = script("benchmarks/studies/certify_statistics.py", "--tasks", "point_mass",
                 "--held-out", "2", "--widths", "2", "--cache", str(cache)).stdout  # fmt: skip
    widths = re.findall(r"^(\S+\[\d\]) +([\d.e+-]+) ", out, re.M)
    assert [name for name, _ in widths] == [r["dim"] for r in rows for _ in range(2)]
    for (_, width), learned in zip(widths, [r["learned"] for r in rows for _ in range(2)]):
        assert float(width) in (
            pytest.approx(learned, rel=2e-3),
            pytest.approx(learned / 2, rel=2e-3),
        )
    missing = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks/studies/certify_statistics.py"), "--tasks",
         "reacher", "--cache", str(cache)], capture_output=True, text=True, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert (
        missing.returncode != 0 and "run benchmarks/studies/certified_bounds.py" in missing.stderr
    )


@pytest.mark.slow  # a minute on tiny input, most of it imports
def test_crr_critic_study_records_each_probe_and_the_simulated_advantage(tmp_path):
    script("benchmarks/studies/crr_critic_study.py", "--configs", "exp", "binary", "--steps", "2",
           "--probe-every", "1", "--cells", "8", "--simulate", "4", "--num-trajectories", "2",
           "--eval-goals", "2", "--out", str(tmp_path))  # fmt: skip
    results = json.loads((tmp_path / "crr_critic_study.json").read_text())
    assert list(results) == ["exp", "binary"] and (tmp_path / "crr_critic_study.png").exists()
    for name, res in results.items():
        assert [h["step"] for h in res["history"]] == [1, 2]
        assert res["config"]["loss"] == ({"weight_type": "binary"} if name == "binary" else {})
    # binary weights are 0 or 1: their effective sample size is their mean
    last = results["binary"]["history"][-1]
    assert last["ess"] == pytest.approx(last["weight_mean"], rel=1e-4)


@pytest.mark.slow
def test_crr_critic_warmup_branches_every_weighting_from_the_warm_up(tmp_path):
    out = script("benchmarks/studies/crr_critic_warmup.py", "--warmup", "2", "--switch", "1",
                 "--num-trajectories", "2", "--simulate", "4", "--eval-goals", "2", "--out",
                 str(tmp_path)).stdout  # fmt: skip
    results = json.loads((tmp_path / "crr_critic_warmup.json").read_text())
    assert set(results) == {"warmup_steps", "switch_steps", "bc_warmup", "exp", "exp_norm",
                            "binary", "exp_beta0.1"} and "bc_warmup {" in out  # fmt: skip
    assert results["binary"]["ess"] == pytest.approx(results["binary"]["weight_mean"], rel=1e-4)


def test_every_benchmark_script_is_run_by_a_test():
    """A script added to benchmarks/speed or benchmarks/studies needs a test that runs it."""
    tests = "".join(p.read_text() for p in (ROOT / "tests").rglob("test_*.py"))
    scripts = sorted((ROOT / "benchmarks").glob("s*/*.py"))
    assert (
        scripts
        and [str(s.relative_to(ROOT)) for s in scripts if str(s.relative_to(ROOT)) not in tests]
        == []
    )


@pytest.mark.slow
def test_mirror_policies_trains_every_variant_and_writes_its_table(tmp_path):
    out = script("benchmarks/studies/mirror_policies.py", "--quick", "--seeds", "0",
                 "--eval-episodes", "2", "--runs", str(tmp_path / "runs"),
                 "--out", str(tmp_path)).stdout  # fmt: skip
    doc = json.loads((tmp_path / "mirror_policies.json").read_text())
    (run,) = doc["runs"]
    variants = {"none", "edas", "mirror", "mirror_edas"}
    # the learned variants train exactly when discovery accepted a mirror
    if run["discovery"]["candidates"] and any(
        c["accepted"] for c in run["discovery"]["candidates"]
    ):
        variants |= {"learned", "learned_edas"}
    assert set(run["success"]) == variants
    assert {r["variant"] for r in doc["rows"]} == variants
    assert (tmp_path / "mirror_policies.png").exists() and "none test < 0.1" in out


def test_from_any_find_spec_prints_the_look_ups_cost_and_share_of_a_step():
    out = script("benchmarks/speed/from_any_find_spec.py", "--calls", "20", "--repeats", "1",
                 "--steps", "2", "--num-cells", "16").stdout  # fmt: skip
    assert "find_spec" in out and "%" in out


@pytest.mark.slow
def test_batched_seeds_times_k_members_against_k_single_runs(tmp_path):
    out = tmp_path / "batched.txt"
    script("benchmarks/speed/batched_seeds.py", "--steps", "2", "--repeats", "1", "--ks", "1",
           "2", "--trajectories", "4", "--out", str(out))  # fmt: skip
    rows = [line.split() for line in out.read_text().splitlines() if line[:1].isdigit()]
    assert [r[0] for r in rows] == ["1", "2"] and all(r[-1] == "True" for r in rows)


@pytest.mark.slow
def test_certified_widths_certifies_each_size_with_and_without_the_effect_rule(tmp_path):
    script("benchmarks/studies/certified_widths.py", "--systems", "cart_rail", "--sizes", "60",
           "120", "--replay", "40", "--ensemble", "2", "--num-trajectories", "3",
           "--dynamics-steps", "20", "--bound-steps", "10", "--cache", str(tmp_path / "cache"),
           "--out", str(tmp_path))  # fmt: skip
    doc = json.loads((tmp_path / "certified_widths.json").read_text())
    cells = {(r["held_out"], r["effect"]) for r in doc["rows"]}
    assert cells == {(60, 0.0), (120, 0.0), (60, 0.5), (120, 0.5)}
    assert (tmp_path / "certified_widths.png").exists()


@pytest.mark.slow
def test_mirror_discovery_lists_every_candidate_of_a_system(tmp_path):
    script("benchmarks/studies/mirror_discovery.py", "--systems", "gravity", "--ensemble", "2",
           "--held-out", "6", "--dynamics-steps", "20", "--out", str(tmp_path))  # fmt: skip
    doc = json.loads((tmp_path / "mirror_discovery.json").read_text())
    assert "gravity" in json.dumps(doc) and (tmp_path / "mirror_discovery.md").exists()
