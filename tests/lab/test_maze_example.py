"""The maze example and the maze benchmarks end to end: ``--quick`` on mazes of every size
(the evaluation over the maze's own episode length), refusals in one line that leave no
folder, and the grid-width curve against the simulator."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

OGBENCH = "pointmaze-medium-navigate-v0"


def test_grid_curve_benchmark_measures_each_grid_against_the_truth(tmp_path):
    root = Path(__file__).resolve().parents[2]
    command = [sys.executable, str(root / "benchmarks/studies/maze_grid_curve.py"), "--env-ids",
               "PointMaze_UMaze-v3", "--trajectories", "4", "--steps", "60", "--held-out", "2",
               "--dynamics-steps", "20", "--ensemble", "2", "--cells", "0.25", "0.5",
               "--batches", "2", "--out", str(tmp_path), "--name", "curve"]  # fmt: skip
    subprocess.run(command, check=True, capture_output=True, text=True, cwd=root)
    rows = json.loads((tmp_path / "curve.json").read_text())["rows"]
    assert [(r["grid"], r.get("width")) for r in rows] == [
        ("none", None), ("cells", 0.25), ("cells", 0.5), ("std", 0.15)
    ]  # fmt: skip
    assert rows[1]["cell_in_maze_cells"] == [0.25, 0.25]
    for row in rows:
        assert 0 <= row["valid_plain_atol"] <= row["valid"] <= 1 and 0 < row["translated"] <= 1
    assert rows[0]["translated"] == 1.0  # the box alone translates everything it draws
    assert (tmp_path / "curve.png").stat().st_size > 0
    command[command.index("0.5")] = "1.5"
    run = subprocess.run(command, capture_output=True, text=True, cwd=root)
    last = run.stderr.strip().splitlines()[-1]  # after gymnasium-robotics' own notice
    assert run.returncode != 0 and "Traceback" not in run.stderr
    error = "support grid width must be in (0, 1] maze cells, got 1.5"
    assert last == f"maze_grid_curve.py: error: {error}"


def _quick(env_id: str, out: Path, *args: str) -> subprocess.CompletedProcess:
    root = Path(__file__).resolve().parents[2]
    command = [sys.executable, str(root / "examples/point_maze.py"), "--quick", "--no-progress",
               "--env-id", env_id, "--output-dir", str(out), *args]  # fmt: skip
    return subprocess.run(command, capture_output=True, text=True, cwd=root)


def _quick_runs(env_id: str, tmp_path: Path) -> None:
    """The example's --quick run ends with its results, evaluated over the maze's own
    episode length (the expert needs more than 200 steps on the larger mazes)."""
    run = _quick(env_id, tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["config"]["eval_steps"] is None
    assert results["config"]["support_cell"] == 0.25


def test_quick_runs_on_umaze(tmp_path):
    _quick_runs("PointMaze_UMaze-v3", tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["PointMaze_Medium-v3", OGBENCH])
def test_quick_runs_on_larger_mazes(env_id, tmp_path):
    _quick_runs(env_id, tmp_path)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env-id", "PointMaze_Nowhere-v3"], "no env 'PointMaze_Nowhere-v3' is registered"),
        (
            ["--env-id", "PointMaze_Medium-v3", "--eval-steps", "20"],
            "the expert never reaches the goal of episodes",
        ),
        (
            ["--env-id", "PointMaze_UMaze-v3", "--support-cell", "2"],
            "support grid width must be in (0, 1] maze cells, got 2.0",
        ),
    ],
)
def test_a_refused_maze_run_says_why_in_one_line_and_leaves_no_folder(args, message, tmp_path):
    run = _quick(args[1], tmp_path / "run", *args[2:])
    assert run.returncode == 2
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("point_maze.py: error: ") and message in last, run.stderr[-1000:]
    assert "Traceback" not in run.stderr
    assert not (tmp_path / "run").exists()
