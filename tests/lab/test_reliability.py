"""The lab's side of docs/reliability.md: cached stages damaged, killed, shared or repeated, and a
sweep's cells killed and damaged."""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_edas.experiments.stages import Stages, check_manifest
from torchrl_edas.experiments.tasks import point_mass_dataset

ROOT = Path(__file__).resolve().parents[2]


def dataset() -> TensorDict:
    return TensorDict(
        {"position": torch.arange(3000.0).reshape(1000, 3), "next": {"x": torch.ones(1000, 2)}},
        [1000],
    )


def results(kind: str):
    if kind == "json":
        return {"bounds": [0.1, 0.2]}
    if kind == "torch":
        return torch.nn.Linear(3, 2)
    return dataset()


def same(a, b, kind: str) -> bool:
    if kind == "torch":
        return all(torch.equal(a.state_dict()[k], b.state_dict()[k]) for k in a.state_dict())
    if kind == "tensordict":
        return bool((a == b).all())
    return a == b


def files_of(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file())


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete"])
@pytest.mark.parametrize("kind", ["json", "torch", "tensordict"])
def test_every_damaged_file_of_a_stage_is_named_and_the_stage_recomputed(
    tmp_path, capsys, kind, damage
):
    torch.manual_seed(0)
    stages = Stages(tmp_path, {})
    first = stages.run("stage", lambda: results(kind), kind=kind, seed_key="s")
    folder = tmp_path / "stages" / "stage"
    for path in files_of(folder):
        original = path.read_bytes()
        if damage == "truncate":
            path.write_bytes(original[: len(original) // 2])
        elif damage == "flip":
            path.write_bytes(bytes([original[0] ^ 0xFF]) + original[1:])
        else:
            path.unlink()
        calls = []

        def compute(calls=calls):
            calls.append(1)
            return results(kind)

        again = Stages(tmp_path, {}).run("stage", compute, kind=kind, seed_key="s")
        err = capsys.readouterr().err
        name = path.relative_to(folder)
        assert f"stage 'stage' at {folder} is damaged" in err, (name, err)
        assert str(name) in err or "manifest.json" in err, (name, err)
        assert calls == [1], f"{name}: not recomputed"
        assert same(again, first, kind), name
        assert check_manifest(folder) is None


def test_a_truncated_memmap_is_never_read_as_zeros(tmp_path, capsys):
    """The issue's row: half a cached dataset, zero-filled back to full size on load."""
    stages = Stages(tmp_path, {})
    data = point_mass_dataset(2, steps=30, seed=0)
    stages.run("dataset", lambda: data, kind="tensordict")
    memmap = tmp_path / "stages" / "dataset" / "result" / "position.memmap"
    memmap.write_bytes(memmap.read_bytes()[: memmap.stat().st_size // 2])
    loaded = Stages(tmp_path, {}).run("dataset", lambda: data, kind="tensordict")
    assert "position.memmap has" in capsys.readouterr().err
    assert torch.equal(loaded["position"], data["position"])


def test_a_resumed_run_names_the_stages_it_loads(tmp_path, capsys):
    Stages(tmp_path, {}).run("dynamics", lambda: {"mse": 0.1})
    capsys.readouterr()
    assert Stages(tmp_path, {}).run("dynamics", lambda: {"mse": 9.0}) == {"mse": 0.1}
    path = tmp_path / "stages" / "dynamics"
    assert f"stage 'dynamics': loaded from {path}" in capsys.readouterr().out


def test_a_setting_added_since_an_earlier_run_is_compared_as_its_default(tmp_path):
    # The code now records "fast"; the earlier runs, made before it existed, ran without it.
    for name in ("a", "b", "c"):
        Stages(tmp_path / name, {"steps": 3}).run("x", lambda: 1)
    with pytest.raises(ValueError, match=r"fields \['fast'\] differ"):
        Stages(tmp_path / "a", {"steps": 3, "fast": False})  # no default given: it differs
    with pytest.raises(ValueError, match=r"fields \['fast'\] differ"):
        Stages(tmp_path / "b", {"steps": 3, "fast": True}, defaults={"fast": False})
    stages = Stages(tmp_path / "c", {"steps": 3, "fast": False}, defaults={"fast": False})
    assert stages.run("x", lambda: 2) == 1
    assert json.loads((tmp_path / "c" / "config.json").read_text())["fast"] is False


def _open_stages(folder: str, answer) -> None:
    try:
        Stages(folder, {})
        answer.send("")
    except Exception as error:  # the refusal, sent back whole
        answer.send(f"{type(error).__name__}: {error}")


def _in_another_process(folder: Path) -> str:
    """What ``Stages(folder)`` gives in a second process (forked: it starts at once)."""
    context = multiprocessing.get_context("fork")
    mine, theirs = context.Pipe()
    child = context.Process(target=_open_stages, args=(str(folder), theirs))
    child.start()
    child.join(60)
    return mine.recv()


def test_a_second_process_is_refused_the_folder(tmp_path):
    stages = Stages(tmp_path, {})
    refused = _in_another_process(tmp_path)
    assert f"{tmp_path} is in use by another run (process {os.getpid()})" in refused
    del stages
    assert _in_another_process(tmp_path) == ""


def test_what_a_killed_stage_was_writing_is_cleared(tmp_path):
    root = tmp_path / "stages"
    root.mkdir()
    (root / ".train_edas.x1y2").mkdir()
    (root / ".train_edas.x1y2" / "result.pt").write_bytes(b"half")
    Stages(tmp_path, {})
    assert list(root.iterdir()) == []


@pytest.mark.slow
def test_fault_injection_suite_ends_with_the_uninterrupted_results(tmp_path):
    """The main job (--quick) killed at every stage boundary and at random points, resumed
    each time, and every cached file truncated in turn: benchmarks/studies/fault_injection.py."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks/studies/fault_injection.py"),
         "--kills", "20", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=1500, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((tmp_path / "fault_injection.json").read_text())
    kills = [r for r in report["rows"] if r["fault"] == "SIGKILL"]
    damaged = [r for r in report["rows"] if r["fault"] == "truncated to half"]
    resumed = [r for r in report["rows"] if r["fault"] == "truncated to half, resumed"]
    boundaries = [r for r in kills if "just after stage" in r["where"]]
    assert len(kills) >= 20 and len(boundaries) >= 12
    # Every file of every stage truncated and named; one per stage resumed and recomputed.
    assert len(damaged) >= 3 * len(boundaries) and all(r["got"] == "named" for r in damaged)
    assert len(resumed) == len(boundaries)
    assert all(r["got"] == "named and recomputed" for r in resumed)
    assert all(r["final results equal the reference"] is True for r in kills + resumed)
    assert report["all_hold"]
    assert (tmp_path / "fault_injection.md").exists()


def test_every_usual_mistake_gets_an_error_or_a_warning_that_names_it(tmp_path):
    """benchmarks/studies/mistakes.py, whose table docs/reliability.md shows: no row silent."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks/studies/mistakes.py"), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = {r["input"]: r["got"] for r in json.loads((tmp_path / "mistakes.json").read_text())}
    assert "no error" not in rows.values()
    assert rows["`TranslationBounds(bounds.to_dict())`"].startswith("TypeError: ")
    assert "from_dict" in rows["`TranslationBounds(bounds.to_dict())`"]
    assert "too few to refute any width" in rows["`certify_bounds` on 5 held-out transitions"]
    page = (ROOT / "docs/reliability.md").read_text()
    # The page shows this table: every row's input, and its words up to the first number,
    # path or set (process ids, temporary paths and a set's order differ from run to run).
    for what, got in rows.items():
        assert f"| {what} | {re.split(r'[0-9/{]', got)[0]}" in page, what


@pytest.mark.slow
def test_sweep_fault_suite_ends_with_the_uninterrupted_summary(tmp_path):
    """A tiny Point Mass sweep with a Ray worker killed mid-cell, its driver killed and the
    sweep rerun, a cell's result truncated, one emptied: summary.json byte-identical to the
    uninterrupted run's each time (benchmarks/studies/sweep_faults.py; each fault on a copy
    of the uninterrupted run's stages less the cells it computes)."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks/studies/sweep_faults.py"), "--train-steps", "50",
         "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=900, cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((tmp_path / "sweep_faults.json").read_text())
    assert [r["fault"] for r in report["rows"]] == [
        "Ray worker SIGKILL",
        "driver SIGKILL, rerun",
        "result.json truncated to half",
        "result.json emptied ({})",
    ]
    for row in report["rows"]:
        assert row["holds"] is True and row["summary.json identical"] is True, row
    worker, driver = report["rows"][:2]
    assert "attempts {'point_mass/seed-" in worker["got"]  # the killed cell ran twice
    assert "killed run: interrupted" in driver["got"] and ", 0 alive after it;" in driver["got"]
    assert "1 of 3 cells recorded" in driver["got"]  # the rerun computed the rest
    assert report["all_hold"] and (tmp_path / "sweep_faults.md").exists()
