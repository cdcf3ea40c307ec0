"""The example scripts run end to end (``--quick``) and write the documented results.json.

The quick runs check plumbing (every stage, the layout, the resume), not learning: their
budgets are seconds. The slow test runs the Point Mass default and checks the paper's
claims on its numbers.
"""

from __future__ import annotations

import importlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_edas.experiments.config import parse_config

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = {  # script: (variants, figures)
    "crr_point_mass.py": (
        ("none", "edas", "oracle", "bc_edas"),
        ["fig2_augmentation", "fig3_bounds", "fig5c_returns"],
    ),
    "crr_reacher.py": (
        ("none", "edas", "oracle", "bc_none", "bc_edas"),
        ["fig4_bounds", "fig5d_returns"],
    ),
    "noisy_point_mass.py": (("none", "edas"), ["fig6b_bounds", "returns"]),
}
MAZE_VARIANTS = ("none", "edas", "edas_valid", "iql_none", "iql_edas", "iql_edas_valid")
STAGES = ["dataset", "dynamics", "bounds"]


def run(script: str, out: Path, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    cmd = [sys.executable, str(ROOT / "examples" / script), "--output-dir", str(out), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def check_layout(results: dict, variants: tuple[str, ...]) -> None:
    assert results["format"] == 1
    assert tuple(results["variants"]) == variants
    for splits in results["variants"].values():
        assert {"train", "test"} <= set(splits)
        for metrics in splits.values():
            # The headline success is one of the two named ones; reaching the goal at the
            # last step is reaching it at some step.
            assert metrics["success"] in (metrics["success_final"], metrics["success_any"])
            assert metrics["success_final"] <= metrics["success_any"]
            if "by_start_distance" in metrics:  # a share of episodes, and the bins' mean
                bins = metrics["by_start_distance"]
                n = sum(bins["count"])
                assert metrics["success"] * n == pytest.approx(round(metrics["success"] * n))
                mean = sum(c * r for c, r in zip(bins["count"], bins["normalized_return"]) if c)
                assert metrics["normalized_return"] == pytest.approx(mean / n)
    assert set(results["bounds"]) == {"low", "high"}
    for key, low in results["bounds"]["low"].items():
        high = results["bounds"]["high"][key]
        assert len(low) == len(high) and all(lo <= hi for lo, hi in zip(low, high))
    for stage in [*STAGES, *(f"train_{v}" for v in variants), *(f"eval_{v}" for v in variants)]:
        assert results["timings"][stage] >= 0, stage
    assert results["timings"]["total"] > 0
    assert {"torch", "torchrl", "tensordict", "torchrl_edas"} <= set(results["versions"])
    assert results["config"]["seed"] == results["seed"]
    for item in results["claims"].values():
        assert set(item) == {"claim", "value", "holds"} and isinstance(item["holds"], bool)


QUICK = ("--quick", "--no-progress", "--seed", "3")


@pytest.fixture(scope="module")
def quick_runs(tmp_path_factory):
    """``quick_runs(script)``: the folder and process of the script's quick run (seed 3), run
    once for the tests that read it or resume from a copy of it."""
    done = {}

    def get(script: str) -> tuple[Path, subprocess.CompletedProcess]:
        if script not in done:
            out = tmp_path_factory.mktemp(script.removesuffix(".py"))
            done[script] = out, run(script, out, *QUICK)
        return done[script]

    return get


@pytest.mark.parametrize("script", sorted(EXAMPLES))
def test_quick_run_writes_results_and_figures(script, quick_runs):
    variants, figures = EXAMPLES[script]
    tmp_path, proc = quick_runs(script)
    results = json.loads((tmp_path / "results.json").read_text())
    check_layout(results, variants)
    assert results["seed"] == 3 and results["config"]["quick"] is True
    assert results["resumed"] == []
    for name in figures:
        assert (tmp_path / f"{name}.png").stat().st_size > 0
        json.loads((tmp_path / f"{name}.json").read_text())
    assert "test return" in proc.stdout  # the final table
    if script != "noisy_point_mass.py":  # its bound objectives are the experiment
        certified = results["certificate"]["bounds"]
        assert results["bounds"] == certified  # the default: the certified bounds
    assert list((tmp_path / "logs").rglob("*.csv")), "no CSV metrics logged"


def test_rerun_resumes_from_cached_stages(tmp_path, quick_runs):
    shutil.copytree(quick_runs("crr_point_mass.py")[0], tmp_path, dirs_exist_ok=True)
    first = json.loads((tmp_path / "results.json").read_text())
    # A run killed after training: its evaluation is redone, nothing before it.
    (tmp_path / "stages" / "eval_none" / "seconds.json").unlink()
    run("crr_point_mass.py", tmp_path, *QUICK)
    second = json.loads((tmp_path / "results.json").read_text())
    stages = {p.name for p in (tmp_path / "stages").iterdir()}
    assert {"dataset", "dynamics", "bounds", "ensemble", "certified", "train_none"} <= stages
    assert set(second["resumed"]) == stages - {"eval_none"}
    assert second["variants"] == first["variants"]
    assert second["bounds"] == first["bounds"]


def test_changed_config_is_refused_in_the_same_folder(tmp_path, quick_runs):
    shutil.copytree(quick_runs("crr_point_mass.py")[0], tmp_path, dirs_exist_ok=True)
    script = str(ROOT / "examples" / "crr_point_mass.py")
    cmd = [sys.executable, script, "--output-dir", str(tmp_path), *QUICK, "--train.steps", "7"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode != 0 and "fields ['train'] differ" in proc.stderr


def test_reacher_learns_its_bounds_with_either_objective(tmp_path):
    args = ["--quick", "--no-progress", "--variants", "none", "edas", "edas_shoulder"]
    run("crr_reacher.py", tmp_path, *args, "--objective", "relative")
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["config"]["objective"] == "relative"
    assert list(results["variants"]) == ["none", "edas", "edas_shoulder"]
    assert "relative objective (Eq. 4)" in (tmp_path / "fig4_bounds.json").read_text()
    reacher = example_module("crr_reacher.py")
    bad = ["--output-dir", str(tmp_path / "bad"), "--objective", "entropy"]
    with pytest.raises(ValueError, match=r"objective must be one of .* got 'entropy'"):
        reacher.main(parse_config(reacher.Config, bad))
    assert not (tmp_path / "bad").exists()  # refused before anything ran


def test_shoulder_only_bounds_keep_the_shoulder_and_fix_the_rest():
    shoulder_only = example_module("crr_reacher.py").shoulder_only
    from torchrl_edas import TranslationBounds

    bounds = TranslationBounds(
        {"position": ([-4.5, -0.3], [4.8, 0.2]), "velocity": ([-0.1, -0.2], [0.1, 0.3])}
    )
    only = shoulder_only(bounds)
    assert only.low["position"].tolist() == [-4.5, 0.0]
    assert only.high["position"].tolist() == pytest.approx([4.8, 0.0])
    assert only.width["velocity"].tolist() == [0.0, 0.0]
    assert bounds.width["velocity"].tolist() != [0.0, 0.0]  # the input is left as it was


def example_module(script: str):
    """The example script as a module (its ``Config``, ``main``), imported in this process."""
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        return importlib.import_module(script.removesuffix(".py"))
    finally:
        sys.path.remove(str(ROOT / "examples"))


def _help(script: str, capsys, monkeypatch) -> str:
    """``script --help`` as the script's ``__main__`` parses it (``parse_config(Config)``)."""
    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit) as done:
        parse_config(example_module(script).Config, ["--help"])
    assert done.value.code == 0
    # tyro draws its help in a box: the text between the box's borders, as one line.
    return " ".join(capsys.readouterr().out.replace("│", " ").split())


def test_help_comes_from_the_config_docstrings(capsys, monkeypatch):
    text = _help("crr_point_mass.py", capsys, monkeypatch)
    assert "--train.steps" in text and "1,500 gradient steps of each offline policy" in text
    assert "--quick" in text and "--output-dir" in text and "--no-progress" in text
    assert "(default: 1500)" in text  # the script's own default, over EDASConfig's
    text = _help("noisy_point_mass.py", capsys, monkeypatch)
    assert "End each trajectory this many steps after it first reaches the goal" in text
    assert "--settle-steps {None}|INT" in text


def test_quick_applies_only_to_what_the_command_line_leaves_unset():
    from torchrl_edas.experiments.config import EDASConfig, parse_config

    args = ["--quick", "--train.steps", "7", "--train.num-cells", "4", "4"]
    quick = parse_config(EDASConfig, args)
    assert quick.train.steps == 7 and quick.train.num_cells == (4, 4)
    assert (
        quick.train.batch_size
        == EDASConfig.QUICK["train.batch_size"]
        != EDASConfig().train.batch_size
    )
    assert quick.dynamics_steps == EDASConfig.QUICK["dynamics_steps"]
    assert parse_config(EDASConfig, []).dynamics_steps == EDASConfig().dynamics_steps
    assert parse_config(EDASConfig, []).train == EDASConfig().train
    assert parse_config(EDASConfig, ["--lambda-e", "0.01"]).lambda_e == 0.01


@pytest.mark.slow
def test_the_maze_example_and_its_benchmarks_run_on_any_env_id(tmp_path):
    """A quick maze run (Open, every variant): the layout, the ground truth, the figures; then
    the two benchmarks that re-measure finished runs read its folder."""
    run("point_maze.py", tmp_path, "--quick", "--no-progress", "--env-id", "PointMaze_Open-v3")
    results = json.loads((tmp_path / "results.json").read_text())
    check_layout(results, MAZE_VARIANTS)
    assert results["config"]["env_id"] == "PointMaze_Open-v3"
    assert results["bounds"] == results["certificate"]["bounds"]
    for box in ("learned", "certified", "learned_positions"):
        for suffix in ("", "_valid_redraws0", "_valid_redraws1", "_valid_redraws3"):
            rate = results["validity"][f"{box}{suffix}"]
            # Shares of the quick run's 2 batches of 256: counts, not just numbers in [0, 1].
            assert rate["checked"] == round(rate["translated"] * 2 * 256)
            if rate["checked"]:
                valid = rate["valid"] * rate["checked"]
                assert valid == pytest.approx(round(valid))
    assert sum(results["check_vs_truth"].values()) == 3000
    for name in ("maze_validity", "returns"):
        assert (tmp_path / f"{name}.png").stat().st_size > 0
        json.loads((tmp_path / f"{name}.json").read_text())
    # The same run with another training seed: same data and bounds, other policies.
    reseeded = tmp_path / "train-seed-1"
    run("point_maze.py", reseeded, "--quick", "--no-progress", "--env-id", "PointMaze_Open-v3",
        "--train-seed", "1", "--variants", "none", "edas_valid")  # fmt: skip
    assert json.loads((reseeded / "results.json").read_text())["bounds"] == results["bounds"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    for script, *args in (
        ("benchmarks/studies/maze_success_precision.py", "--episodes", "4"),
        (
            "benchmarks/studies/maze_support_width.py",
            "--widths",
            "0.15",
            "--batches",
            "1",
            "--support-goals",
            "off",
            "on",
        ),
    ):
        name = Path(script).stem
        runs = [str(tmp_path)] + [str(reseeded)] * (name == "maze_success_precision")
        command = [sys.executable, str(ROOT / script), "--runs", *runs,
                   *args, "--out", str(tmp_path), "--name", name]  # fmt: skip
        proc = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
        assert proc.returncode == 0, proc.stderr[-3000:]
        rows = json.loads((tmp_path / f"{name}.json").read_text())["rows"]
        assert rows and all(0 <= row["valid" if "valid" in row else "success"] <= 1 for row in rows)
    precision = {row["variant"]: row for row in json.loads(
        (tmp_path / "maze_success_precision.json").read_text())["rows"]
        if row["run"] == str(tmp_path)}  # fmt: skip
    assert set(precision) == set(MAZE_VARIANTS)
    # The validity check's share of a full step, timed on the same run.
    command = [
        sys.executable,
        str(ROOT / "benchmarks/speed/validity_share.py"),
        "--run",
        str(tmp_path),
        "--repeats",
        "1",
        "--calls",
        "2",
        "--steps",
        "2",
        "--batch",
        "32",
    ]
    out = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    for redraws in (0, 1, 3):
        assert re.search(
            rf"edas\+validity, {redraws} redraws +[\d.]+ us, [\d.]+% of the", out.stdout
        )
    assert re.search(r"edas - identity: -?[\d.]+ us = -?[\d.]+% of a full step", out.stdout)
    assert precision["edas_valid"]["vs"]["baseline"] == "none"
    assert sum(c for _, c in precision["none"]["by_path_cells"].values()) == 4
    [summary] = json.loads((tmp_path / "maze_success_precision.json").read_text())["summary"]
    assert (summary["variant"], summary["baseline"]) == ("edas_valid", "none")
    assert summary["train_seeds"] == [None, 1] and len(summary["diffs"]) == 2
    assert summary["diffs"][0] == precision["edas_valid"]["vs"]["diff"]
    assert summary["ci"][0] <= summary["mean"] <= summary["ci"][1]
    support = json.loads((tmp_path / "maze_support_width.json").read_text())["rows"]
    assert [row["support_goals"] for row in support] == ["off", "on"]
    assert support[1]["goals_free"] >= max(0.9, support[0]["goals_free"])  # held in the support


@pytest.mark.slow
def test_point_mass_default_run_shows_the_papers_claims(tmp_path):
    """The README's main job with its defaults (seed 0): minutes on 2 CPU cores."""
    run("crr_point_mass.py", tmp_path, "--no-progress", timeout=1800)
    results = json.loads((tmp_path / "results.json").read_text())
    check_layout(results, ("none", "edas", "oracle", "bc_edas"))
    failed = {k: v for k, v in results["claims"].items() if not v["holds"]}
    assert not failed, json.dumps(failed, indent=2)


def test_the_lab_without_its_extras_names_the_install():
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        "import torchrl_edas  # the library needs no extra\n"
        "import torchrl_edas.experiments.plots\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert proc.returncode != 0
    assert (
        "needs matplotlib" in proc.stderr and 'pip install "torchrl_edas[examples]"' in proc.stderr
    )


@pytest.mark.slow
def test_the_torchrl_style_iql_script_runs_its_four_variants(tmp_path):
    run("torchrl_iql.py", tmp_path, "--quick", "--no-progress")
    results = json.loads((tmp_path / "results.json").read_text())
    assert list(results["variants"]) == ["raw", "raw_edas", "standardized", "standardized_edas"]
    assert set(results["bounds"]) == {"low", "high"}
    assert (tmp_path / "returns.png").stat().st_size > 0


@pytest.mark.slow
def test_the_torchrl_style_iql_script_trains_on_a_users_saved_dataset(tmp_path):
    """A dataset of one's own, saved with td.memmap(path), under keys of one's own."""
    from torchrl_edas.experiments.tasks import point_mass_dataset

    data = point_mass_dataset(2, steps=40)
    for old, new in (("position", "pos"), ("velocity", "vel"), ("goal", "target")):
        data.rename_key_(old, new)
        data["next"].rename_key_(old, new)
    data.memmap(tmp_path / "data")
    out = tmp_path / "run"
    keys = ["--state-keys", "pos", "vel", "--goal-key", "target", "--goal-state-key", "pos"]
    run("torchrl_iql.py", out, "--quick", "--no-progress", "--data", str(tmp_path / "data"), *keys)
    results = json.loads((out / "results.json").read_text())
    assert results["variants"] == {}  # no env to evaluate in
    assert list(results["final_losses"]) == ["raw", "raw_edas", "standardized", "standardized_edas"]
    assert set(results["bounds"]["low"]) == {"pos", "vel"}
    assert all((out / f"policy_{name}.pt").exists() for name in results["final_losses"])


@pytest.mark.slow
def test_the_sweep_script_runs_a_grid_in_one_process_and_fills_the_results_page(tmp_path):
    page = tmp_path / "results.md"
    page.write_text("# Results\n<!-- sweep:begin -->\nold\n<!-- sweep:end -->\n")
    args = ["--quick", "--no-progress", "--engine", "serial", "--tasks", "reacher"]
    args += ["--seeds", "0", "--learners", "td3bc", "--variants", "none", "edas", "oracle"]
    run("sweep.py", tmp_path / "sweep", *args, "--reps", "50", "--results-page", str(page))
    sweep = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert sweep["cells"] == 3 and len(sweep["runs"][-1]["computed"]) == 3
    text = page.read_text()
    assert "old" not in text and "| td3bc |" in text and "P(oracle > none), test" in text
    assert "Generated by `python examples/sweep.py --output-dir" in text  # what made them
