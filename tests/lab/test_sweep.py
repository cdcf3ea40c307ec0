"""Sweeps: the grid, cached cells that resume, failures reported, rliable's aggregates, and
(slow) Ray: the same numbers as one process, retried workers, a killed driver, a cluster,
and no listener beyond the loopback address."""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import importlib.util
import json
import os
import pickle
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _cells import cell_result
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from torchrl_edas import EquivariantAugment, TranslationBounds
from torchrl_edas.experiments.aggregate import (
    aggregate,
    collect,
    update_results_page,
    write_summary,
)
from torchrl_edas.experiments.config import CertifiedConfig, parse_config, with_values
from torchrl_edas.experiments.recipes import RECIPES, TaskRecipe
from torchrl_edas.experiments.stages import Stages, load_stage
from torchrl_edas.experiments.sweep import (
    REFUSED,
    Cell,
    SweepConfig,
    grid,
    run_sweep,
    sweep_training,
)
from torchrl_edas.experiments.training import LEARNERS, TrainConfig

ROOT = Path(__file__).resolve().parents[2]
GRID = {"tasks": ("point_mass",), "seeds": (0,), "learners": ("crr", "bc_mse")}


def quick(tmp: Path, **kwargs) -> SweepConfig:
    """The sweep's --quick budgets on a small grid (seconds per cell); ``kwargs`` name a
    nested field with a dot (``**{"train.steps": 200}``)."""
    cfg = with_values(
        SweepConfig(output_dir=str(tmp), progress=False, quick=True), SweepConfig.QUICK
    )
    return with_values(cfg, {**GRID, "engine": "serial", **kwargs})


def returns(root: Path) -> dict[str, dict]:
    return {
        Cell(**r["cell"]).name: {s: r["returns"][s]["normalized_return"] for s in r["returns"]}
        for r in collect(root)
    }


def test_the_grid_and_its_mistakes_are_named():
    cells = grid(SweepConfig(variants=("none", "edas", "oracle"), seeds=(0, 1)))
    # 3 tasks x 2 seeds x 6 learners x 3 variants, less noisy Point Mass's oracle (it has none)
    assert len(cells) == 3 * 2 * 6 * 3 - 2 * 6
    assert len({c.name for c in cells}) == len(cells)
    # The uncertified bounds only where a task certifies (noisy Point Mass translates by them)
    learned = grid(SweepConfig(variants=("edas_learned",), learners=("crr",), seeds=(0,)))
    assert [c.name for c in learned] == [
        "point_mass/seed-0/crr-edas_learned",
        "reacher/seed-0/crr-edas_learned",
    ]
    # The checked wider box only where the task has a support to check against (the mazes)
    tasks = ("point_mass", "maze_umaze")
    checked = grid(
        SweepConfig(tasks=tasks, variants=("edas_valid",), learners=("crr",), seeds=(0,))
    )
    assert [c.name for c in checked] == ["maze_umaze/seed-0/crr-edas_valid"]
    for field, value in (("tasks", "cheetah"), ("variants", "flip"), ("learners", "ppo")):
        with pytest.raises(ValueError, match=f"unknown {field} \\['{value}'\\]"):
            grid(SweepConfig(**{field: (value,)}))
    with pytest.raises(ValueError, match="engine must be 'ray' or 'serial', got 'dask'"):
        grid(SweepConfig(engine="dask"))
    with pytest.raises(ValueError, match=re.escape("address='127.0.0.1:6379' needs engine='ray'")):
        grid(SweepConfig(engine="serial", address="127.0.0.1:6379"))


# The sweep's defaults before its training moved into ``train``: every one kept.
SWEEP_DEFAULTS = {
    "num_trajectories": 100, "dynamics_steps": 3000, "bound_steps": 1500, "held_out": 20,
    "ensemble": None, "eval_episodes": 50, "augment_p": 1.0, "train.steps": 1500,
    "train.batch_size": 256, "train.lr": 3e-4, "train.num_cells": (128, 128),
    "train.relabel_ratio": 0.5, "train.fast": True,
}  # fmt: skip
SWEEP_QUICK = {
    "num_trajectories": 4, "dynamics_steps": 20, "bound_steps": 10, "held_out": 2,
    "ensemble": 2, "train.steps": 5, "train.batch_size": 32, "train.num_cells": (16,),
    "eval_episodes": 2,
}  # fmt: skip


def _get(cfg, name: str):
    head, _, rest = name.partition(".")
    return _get(getattr(cfg, head), rest) if rest else getattr(cfg, name)


def test_the_sweep_config_is_the_examples_with_one_home_per_setting(capsys):
    assert issubclass(SweepConfig, CertifiedConfig)
    names = {f.name for f in dataclasses.fields(SweepConfig)}
    # The training settings live in train alone (no flat steps, lr, num_cells, ... beside it)
    assert not names & {f.name for f in dataclasses.fields(TrainConfig)}
    default, quick_cfg = parse_config(SweepConfig, []), parse_config(SweepConfig, ["--quick"])
    assert {k: _get(default, k) for k in SWEEP_DEFAULTS} == SWEEP_DEFAULTS
    assert default.train == sweep_training() == TrainConfig(steps=1500, relabel_ratio=0.5)
    assert default.eval_steps is None  # each task's recipe's, as before
    assert SweepConfig.QUICK == SWEEP_QUICK
    assert {k: _get(quick_cfg, k) for k in SWEEP_QUICK} == SWEEP_QUICK
    assert quick_cfg.eval_steps is None
    argv = ["--train.steps", "7", "--train.num-cells", "8", "8", "--train.no-fast"]
    train = parse_config(SweepConfig, [*argv, "--train.lr", "1e-3", "--quick"]).train
    assert (train.steps, train.num_cells, train.fast, train.lr) == (7, (8, 8), False, 1e-3)
    assert train.batch_size == 32  # --quick's, for what the command line leaves
    with pytest.raises(SystemExit):
        parse_config(SweepConfig, ["--steps", "7"])  # gone: --train.steps
    assert "--steps" in capsys.readouterr().err
    # Every recorded name resolves, and every training setting but the learner is recorded.
    for name in SweepConfig.SHARED + SweepConfig.TRAINING:
        assert with_values(default, {name: _get(default, name)}) == default
    trained = {f"train.{f.name}" for f in dataclasses.fields(TrainConfig)} - {"train.learner"}
    assert trained <= set(SweepConfig.TRAINING)
    assert {"lambda_e", "held_out", "ensemble"} <= set(SweepConfig.SHARED)


@pytest.mark.parametrize(
    ("name", "value"),
    [("seed", 1), ("train_seed", 3), ("train.learner", "iql"), ("bounds", "learned")],
)
def test_a_field_the_grid_decides_is_refused_in_one_line(tmp_path, name, value):
    assert name in REFUSED
    out = tmp_path / "sweep"
    cfg = with_values(quick(out), {name: value})
    with pytest.raises(ValueError, match=f"^{re.escape(name)}={value!r} means nothing") as err:
        run_sweep(cfg)
    assert "\n" not in str(err.value) and REFUSED[name] in str(err.value)
    assert not out.exists()  # refused before anything ran


@given(learner=st.sampled_from(LEARNERS[1:]))
@settings(max_examples=5, deadline=None)
def test_any_learner_set_in_train_is_refused(learner):
    with pytest.raises(ValueError, match=f"train.learner='{learner}' means nothing"):
        grid(SweepConfig(train=sweep_training(learner=learner)))


def test_a_sweep_folder_recorded_with_flat_training_fields_is_refused_by_field(tmp_path):
    cfg = quick(tmp_path, learners=("crr",), variants=("none",))
    path = Cell("point_mass", 0, "crr", "none").folder(tmp_path) / "result.json"
    path.parent.mkdir(parents=True)
    # What the sweep recorded when its training settings were flat fields (these budgets).
    old = {"task": "point_mass", "seed": 0, "learner": "crr", "variant": "none"}
    old |= {"num_trajectories": 4, "dynamics_steps": 20, "bound_steps": 10, "held_out": 2}
    old |= {"ensemble": 2, "steps": 5, "batch_size": 32, "num_cells": [16]}
    old |= {"relabel_ratio": 0.5, "eval_episodes": 2, "augment_p": 1.0, "fast": False}
    cell = {k: old[k] for k in ("task", "seed", "learner", "variant")}  # a result of this cell
    path.write_text(json.dumps({"cell": cell, "returns": {}, "config": old | {"lr": 3e-4}}))
    # The flat names it has and the new ones it lacks at another value than their default
    flat = "'batch_size', 'fast', 'lr', 'num_cells', 'relabel_ratio', 'steps'"
    fields = f"[{flat}, 'train.batch_size', 'train.num_cells', 'train.steps']"
    hint = f"(fields {fields} differ) ([{flat}] are train.{{name}} now; the shared stages"
    with pytest.raises(ValueError, match=re.escape(hint)):
        run_sweep(cfg)


def test_edas_valid_cells_read_the_held_out_data_the_shared_stages_collected(tmp_path, monkeypatch):
    # Point Mass with a support to check translations against, as a maze has.
    boxed = dataclasses.replace(RECIPES["point_mass"], support_dims=(0, 1))
    monkeypatch.setitem(RECIPES, "point_mass_box", boxed)
    collected, held_out = [], TaskRecipe.held_out

    def counted(self, *args, **kwargs):
        collected.append(args)
        return held_out(self, *args, **kwargs)

    monkeypatch.setattr(TaskRecipe, "held_out", counted)
    cfg = quick(tmp_path, tasks=("point_mass_box",), variants=("edas_valid",))
    assert not run_sweep(cfg)["runs"][-1]["failures"]
    assert len(collected) == 1  # by the shared stages, for both cells
    cell = Cell("point_mass_box", 0, "crr", "edas_valid").folder(tmp_path)
    first = json.loads((cell / "result.json").read_text())["returns"]
    shutil.rmtree(cell)
    again = run_sweep(cfg)["runs"][-1]
    assert again["computed"] == ["point_mass_box/seed-0/crr-edas_valid"]
    assert len(collected) == 1  # the resumed shared stages load them too
    assert json.loads((cell / "result.json").read_text())["returns"] == first


def test_load_stage_reads_without_the_lock_and_names_damage(tmp_path):
    stages = Stages(tmp_path, {})  # holds the folder's lock, as a running sweep would
    stages.run("answer", lambda: {"x": 42})
    assert load_stage(tmp_path, "answer") == {"x": 42}
    (tmp_path / "stages" / "answer" / "result.json").write_text("{}")
    with pytest.raises(ValueError, match=re.escape("result.json has 2 bytes")):
        load_stage(tmp_path, "answer")
    with pytest.raises(FileNotFoundError, match="stage 'missing' has not finished"):
        load_stage(tmp_path, "missing")


def test_aggregates_are_rliables_iqm_intervals_and_probability_of_improvement():
    none = [0.1, 0.2, 0.3, 0.9]
    results = [cell_result("a", "crr", "none", s, v) for s, v in enumerate(none)]
    results += [cell_result("a", "crr", "edas", s, v + 0.05) for s, v in enumerate(none)]
    results += [cell_result("b", "crr", "none", s, 0.5) for s in range(4)]
    results += [cell_result("b", "crr", "edas", s, 0.5) for s in range(4)]
    agg = aggregate(results, reps=200)["test"]
    cells = {(r["task"], r["variant"]): r for r in agg["cells"]}
    assert cells[("a", "none")]["iqm"] == pytest.approx(0.25)  # the middle two of four
    assert cells[("a", "edas")]["iqm"] == pytest.approx(0.30)
    for row in agg["cells"]:
        assert row["ci"][0] <= row["iqm"] <= row["ci"][1]
    assert cells[("a", "none")]["seeds"] == {"0": 0.1, "1": 0.2, "2": 0.3, "3": 0.9}
    improvement = {r["task"]: r for r in agg["improvement"]}
    # task a: of the 16 pairs (edas run, none run), edas is higher in 1 + 2 + 3 + 4
    a = improvement["a"]
    assert a["p"] == pytest.approx(10 / 16)
    assert a["ci"][0] <= a["p"] <= a["ci"][1]
    assert improvement["b"]["p"] == pytest.approx(0.5)  # ties count half
    assert improvement["all"]["p"] == pytest.approx((10 / 16 + 0.5) / 2)
    overall = {r["variant"]: r for r in agg["overall"]}
    pooled = none + [0.5] * 4
    assert overall["none"]["iqm"] == pytest.approx(stats.trim_mean(pooled, 0.25))
    profile = agg["profiles"]["crr/none"]["profile"]
    taus = np.array(agg["profiles"]["taus"])
    expected = [(np.array(pooled) > t).mean() for t in taus]
    assert profile == pytest.approx(expected)
    again = aggregate(results, reps=200)["test"]
    assert again == agg  # seeded: the same results give the same intervals


def _translated_by(monkeypatch) -> dict[str, list]:
    """``{folder name: [bounds]}``: the bounds of every EquivariantAugment made while the
    stages of that folder were the last ones opened (a cell's, as it trains)."""
    opened, made = [None], {}
    init_stages, init_augment = Stages.__init__, EquivariantAugment.__init__

    def stages(self, *args, **kwargs):
        init_stages(self, *args, **kwargs)
        opened[0] = self.output_dir.name

    def augment(self, *args, **kwargs):
        init_augment(self, *args, **kwargs)
        made.setdefault(opened[0], []).append(self.bounds)

    monkeypatch.setattr(Stages, "__init__", stages)
    monkeypatch.setattr(EquivariantAugment, "__init__", augment)
    return made


def _same(a: TranslationBounds, b: TranslationBounds) -> bool:
    return a.keys == b.keys and all(
        torch.allclose(x.double(), y.double(), rtol=0, atol=1e-6)
        for x, y in zip(a.flat(), b.flat(), strict=True)
    )


def test_a_serial_sweep_resumes_reports_failures_and_writes_its_summary(tmp_path, monkeypatch):
    cfg = quick(tmp_path, variants=("none", "edas", "edas_learned"))
    translated_by = _translated_by(monkeypatch)
    # A cell folder that holds another run's stages: that cell fails, the others finish.
    cell = Cell("point_mass", 0, "bc_mse", "edas_learned")
    broken = cell.folder(tmp_path)
    Stages(broken, {"something": "else"}).run("x", lambda: 1)
    first = run_sweep(cfg)
    run = first["runs"][-1]
    assert list(run["failures"]) == [cell.name]
    assert "holds stages of a run with another config" in run["failures"][cell.name]
    assert len(run["computed"]) == 5 and first["cells"] == 6
    done = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*/seed-*/*/result.json")}
    assert len(done) == 5
    # edas_learned trains with the bounds step 2 learned, edas with the certified ones (Point
    # Mass certifies, and its certificate narrows the velocities' range), none with neither.
    shared = Cell("point_mass", 0, "crr", "edas").shared(tmp_path)
    learned = TranslationBounds(**load_stage(shared, "bounds")["bounds"])
    certified = TranslationBounds(**load_stage(shared, "certified")["bounds"])
    assert not _same(learned, certified)
    assert sorted(translated_by) == ["bc_mse-edas", "crr-edas", "crr-edas_learned"]
    for name, used in translated_by.items():
        expected = learned if name.endswith("edas_learned") else certified
        assert all(_same(bounds, expected) for bounds in used), name

    (broken / "config.json").unlink()
    shutil.rmtree(broken / "stages")
    second = run_sweep(cfg)
    run = second["runs"][-1]
    assert run["computed"] == [cell.name]
    assert len(run["found_done"]) == 5 and not run["failures"]
    assert {p: p.stat().st_mtime_ns for p in done} == done  # finished cells never recomputed
    assert len(second["runs"]) == 2 and second["stage_seconds"] > 0

    with pytest.raises(ValueError, match=r"other settings \(fields \['train.steps'\] differ\)"):
        run_sweep(with_values(cfg, {"train.steps": cfg.train.steps + 1}))

    narrower = {"tasks": ["point_mass"], "seeds": [0], "learners": ["crr"], "variants": ["none"]}
    assert [Cell(**r["cell"]).name for r in collect(tmp_path, narrower)] == [
        "point_mass/seed-0/crr-none"
    ]  # a narrower grid's tables leave out what a wider sweep left in the folder

    summary = write_summary(tmp_path, reps=100, command="pytest")
    assert "| crr |" in summary["markdown"] and "| bc_mse |" in summary["markdown"]
    assert "P(edas > none), test" in summary["markdown"]
    for name in ("summary.json", "summary.md", "iqm.png", "iqm.json", "profiles.png"):
        assert (tmp_path / name).stat().st_size > 0
    page = tmp_path / "results.md"
    page.write_text("# Results\n<!-- sweep:begin -->\nold\n<!-- sweep:end -->\n")
    update_results_page(page, summary["markdown"])
    assert "old" not in page.read_text() and "| crr |" in page.read_text()

    # A cell finished before a setting existed (its config lacks it) counts as done at the
    # setting's default. Another grid over the same folder keeps the earlier runs' records.
    for path in [*tmp_path.glob("point_mass/seed-0/crr-*/result.json")]:
        result = json.loads(path.read_text())
        del result["config"]["train.fast"], result["config"]["augment_p"]
        path.write_text(json.dumps(result))
        (path.parent / "manifest.json").unlink()  # cells had none then
        folder_config = json.loads((path.parent / "config.json").read_text())
        del folder_config["train.fast"]
        (path.parent / "config.json").write_text(json.dumps(folder_config))
    third = run_sweep(dataclasses.replace(cfg, learners=("crr",)))
    assert third["runs"][-1]["computed"] == [] and len(third["runs"][-1]["found_done"]) == 3
    assert [r["grid"]["learners"] for r in third["runs"]] == [["crr", "bc_mse"]] * 2 + [["crr"]]


ONE = {"learners": ("crr",), "variants": ("none",)}  # one task, one learner: one cell


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"seeds": (-1,)}, "seeds [-1] are negative; choose integers >= 0"),
        ({"seeds": (0, 0)}, "seeds (0, 0) name 0 more than once; name each once"),
        ({"seeds": ()}, "seeds is empty; name one or more, integers >= 0"),
        ({"learners": ("crr", "crr")}, "learners ('crr', 'crr') name crr more than once"),
        ({"train.steps": 0}, "train.steps must be an integer >= 1, got 0"),
        ({"eval_episodes": 0}, "eval_episodes must be an integer >= 1, got 0"),
        ({"train.num_cells": (16, 0)}, "train.num_cells must be one or more integers >= 1"),
        ({"augment_p": 1.5}, "augment_p must be in [0, 1], got 1.5"),
        (
            {"tasks": ("noisy_point_mass",), "variants": ("oracle",)},
            "the grid has no cell: variants ['oracle'] apply to none of tasks ['noisy_point_mass']",
        ),
    ],
)
def test_every_input_is_checked_in_one_line_before_any_work(tmp_path, values, message):
    out = tmp_path / "sweep"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}") as err:
        run_sweep(quick(out, **{**ONE, **values}))
    assert "\n" not in str(err.value)
    assert not out.exists()  # refused before any stage ran


def test_an_output_dir_that_is_a_file_is_named(tmp_path):
    file = tmp_path / "taken"
    file.write_text("")
    for out, what in ((file, "is a file"), (file / "sweep", f"is below the file {file}")):
        message = f"output_dir={str(out)!r} {what}, not a folder; choose another --output-dir"
        with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
            run_sweep(quick(out, **ONE))


def test_a_damaged_cell_result_is_named_and_computed_again(tmp_path, capsys):
    cfg = quick(tmp_path, **ONE)
    cell = Cell("point_mass", 0, "crr", "none")
    path = cell.folder(tmp_path) / "result.json"
    first = run_sweep(cfg)["runs"][-1]
    assert first["computed"] == [cell.name] and (path.parent / "manifest.json").exists()
    good = json.loads(path.read_text())
    text = path.read_text()
    damages = {
        "truncated": (text[: len(text) // 2], "result.json has"),
        "emptied": ("{}", "result.json has 2 bytes"),
        "emptied, no manifest": ("{}", "result.json lacks ['cell', 'returns']"),
        "cut, no manifest": (text[:10], "result.json does not parse (JSONDecodeError"),
    }
    for what, (damaged, problem) in damages.items():
        path.write_text(damaged)
        if "no manifest" in what:
            (path.parent / "manifest.json").unlink()
        capsys.readouterr()
        run = run_sweep(cfg)
        err = capsys.readouterr().err
        assert f"cell {cell.name} at {path} is damaged: {problem}" in err, what
        assert run["runs"][-1]["computed"] == [cell.name] and not run["not_done"], what
        again = json.loads(path.read_text())  # the cell's stages load: the same numbers
        assert again["returns"] == good["returns"] and again["config"] == good["config"], what
    assert returns(tmp_path)  # the aggregates read it


def _hold(folder: Path) -> subprocess.Popen:
    """Another process holding ``folder``'s lock, as a second run computing there would."""
    folder.mkdir(parents=True, exist_ok=True)
    code = (
        "import fcntl, os, sys, time\n"
        f"f = open({str(folder / '.lock')!r}, 'a+')\n"
        "fcntl.flock(f, fcntl.LOCK_EX); f.write(str(os.getpid())); f.flush()\n"
        "print('held', flush=True); time.sleep(120)\n"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    return holder


def _example():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import sweep as example  # examples/sweep.py
    finally:
        sys.path.remove(str(ROOT / "examples"))
    return example


def test_a_cell_another_run_holds_is_busy_not_failed_and_the_exit_status_says_so(tmp_path, capsys):
    example = _example()
    base = quick(tmp_path, **{**ONE, "learners": ("crr", "bc_mse")})
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    cfg = example.Config(**fields, reps=50)
    held = Cell("point_mass", 0, "bc_mse", "none")
    holder = _hold(held.folder(tmp_path))
    try:
        with pytest.raises(SystemExit) as code:
            example.main(cfg)
    finally:
        holder.kill()
        holder.wait()
    assert code.value.code == 1
    sweep = json.loads((tmp_path / "sweep.json").read_text())
    run = sweep["runs"][-1]
    assert run["failures"] == {} and list(run["busy"]) == [held.name]
    assert run["computed"] == ["point_mass/seed-0/crr-none"]
    err = capsys.readouterr().err
    assert f"1 of 2 cells not done:\n  {held.name}: busy: {held.folder(tmp_path)} is in use" in err
    # The other run gone, a rerun computes the busy cell and exits 0.
    assert example.main(cfg)["sweep"]["not_done"] == {}

    # A cell that fails: exit 1, the cell and its error in one line.
    failing = Cell("point_mass", 0, "crr", "edas")
    Stages(failing.folder(tmp_path), {"something": "else"}).run("x", lambda: 1)
    with pytest.raises(SystemExit):
        example.main(dataclasses.replace(cfg, variants=("none", "edas")))
    err = capsys.readouterr().err
    assert f"  {failing.name}: failed: ValueError: {failing.folder(tmp_path)} holds stages" in err


def _identity_of(pid: int) -> dict:
    """A process as a run records it: its pid, start time (clock ticks since boot), boot id
    and command line, read here from /proc."""
    start = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    args = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    return {"pid": pid, "start": start, "boot": boot, "cmdline": [a for a in args if a]}


def _sleeper() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)", "ray::IDLE"])


def _records(root: Path) -> list[dict]:
    out = []
    for path in sorted((root / "runs").glob("*.json")):
        with contextlib.suppress(ValueError, OSError):
            out.append(json.loads(path.read_text()))
    return out


RECORDED = {**ONE, "learners": ("crr", "bc_mse")}


def test_a_killed_run_leaves_its_record_and_the_next_ends_its_leftover_processes(tmp_path, capsys):
    # A serial sweep killed once its record names a finished cell.
    cmd = [sys.executable, str(ROOT / "examples" / "sweep.py"), "--quick", "--no-progress"]
    cmd += ["--engine", "serial", "--output-dir", str(tmp_path), "--tasks", "point_mass"]
    cmd += ["--seeds", "0", "--learners", "crr", "bc_mse", "--variants", "none"]
    cmd += ["--reps", "50"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "MPLBACKEND": "Agg"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 240
    while proc.poll() is None and time.monotonic() < deadline:
        if any(r["computed"] for r in _records(tmp_path)):
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read()[-3000:]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stderr.close()
    (record,) = _records(tmp_path)
    first, second = "point_mass/seed-0/crr-none", "point_mass/seed-0/bc_mse-none"
    assert record["status"] == "running" and record["pid"] == proc.pid
    assert record["host"] == socket.gethostname() and record["started"]
    assert record["computed"] == [first] and record["to_compute"] == sorted([first, second])
    assert 0 < record["cell_seconds"][first] < record["wall_seconds"]
    assert record["attempts"][first] == 1 and record["attempts"]["point_mass/seed-0/shared"] == 1
    # sweep.json, written when the run started, names it and where its record is.
    listed = json.loads((tmp_path / "sweep.json").read_text())["runs"][-1]
    assert listed["run_id"] == record["run_id"] and listed["status"] == "running"
    path = tmp_path / listed["record"]
    assert json.loads(path.read_text())["computed"] == [first]

    # What a local Ray instance would have left behind: its processes, recorded with their
    # start times. One still that process; one pid now another process (another start
    # time), one another command line: those two are not its to end.
    left, reused, other = _sleeper(), _sleeper(), _sleeper()
    try:
        for p in (left, reused, other):
            while len(_identity_of(p.pid)["cmdline"]) < 4:  # until python has exec'd
                time.sleep(0.01)
        moved = {**_identity_of(reused.pid)}
        moved["start"] -= 1
        renamed = {**_identity_of(other.pid), "cmdline": ["ray::raylet"]}
        record["ray_processes"] = [_identity_of(left.pid), moved, renamed]
        path.write_text(json.dumps(record))
        capsys.readouterr()
        summary = run_sweep(quick(tmp_path, **RECORDED))
        err = capsys.readouterr().err
        assert left.wait(timeout=30) == -signal.SIGTERM
        assert reused.poll() is None and other.poll() is None
    finally:
        for p in (left, reused, other):
            p.kill()
            p.wait()
    said = (
        f"run {record['run_id']} (process {proc.pid}, started {record['started']}) was "
        f"interrupted with 1 of its 2 cells computed, after {record['wall_seconds']:.0f} s; "
        f"ended 1 of its Ray processes left running [{left.pid}]"
    )
    assert said in err
    killed, now = summary["runs"]
    assert killed["run_id"] == record["run_id"] and killed["status"] == "interrupted"
    assert killed["computed"] == [first] and killed["ray_processes_ended"] == [left.pid]
    assert now["status"] == "finished" and now["computed"] == [second]
    assert now["found_done"] == [first] and not summary["not_done"]
    assert json.loads(path.read_text())["status"] == "interrupted"


@pytest.mark.slow
def test_a_maze_sweep_translates_its_wide_box_through_the_validity_check(tmp_path):
    from torchrl_edas import TranslationBounds
    from torchrl_edas.experiments.pipeline import support_box

    cfg = quick(tmp_path, tasks=("maze_umaze",), learners=("iql",),
                variants=("none", "edas", "edas_valid"))  # fmt: skip
    run = run_sweep(cfg)["runs"][-1]
    assert len(run["computed"]) == 3 and not run["failures"]
    shared = Cell("maze_umaze", 0, "iql", "none").shared(tmp_path)
    learned, certified, valid = (
        TranslationBounds(**load_stage(shared, name))
        for name in ("learned_bounds", "edas_bounds", "valid_bounds")
    )
    expected = support_box(learned, certified, [0, 1])
    assert all(torch.equal(a, b) for a, b in zip(valid.flat(), expected.flat(), strict=True))
    assert not torch.equal(valid.flat()[1], certified.flat()[1])  # wider on the positions
    for cell in ("iql-none", "iql-edas", "iql-edas_valid"):
        result = json.loads((tmp_path / "maze_umaze" / "seed-0" / cell / "result.json").read_text())
        assert set(result["returns"]) == {"train", "test"}


# --- Ray (slow) ------------------------------------------------------------------------


def _sockets():
    """The listener sampler of benchmarks/studies/sweep_listeners.py (one home for reading
    /proc's processes and sockets): descendants(pids), listeners(pids), loopback(address)."""
    spec = importlib.util.spec_from_file_location(
        "sweep_listeners", ROOT / "benchmarks/studies/sweep_listeners.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[str, dict]:
    """The quick grid's numbers from one process, one cell after another."""
    root = tmp_path_factory.mktemp("serial")
    assert not run_sweep(quick(root, **{"train.steps": 200}))["runs"][-1]["failures"]
    return returns(root)


# Run in a fresh process: Ray forks its services from the process that starts it, and a
# pytest process grown by the slow suite can be refused that fork (ENOMEM) on a loaded machine.
LOCAL_RAY = """
import json, os, pickle, sys
from torchrl_edas.experiments.sweep import ray_init, run_sweep
with open(sys.argv[1], "rb") as f:
    cfg = pickle.load(f)
ray_init(num_cpus=2)  # what run_sweep starts; it finds it running and shuts it down
import ray

@ray.remote
def pid():
    return os.getpid()

ray.get([pid.remote() for _ in range(2)])  # workers up, their servers listening
print("ready", flush=True)
sys.stdin.readline()  # the test reads the listening sockets meanwhile
summary = run_sweep(cfg)
print(json.dumps({"initialized": ray.is_initialized(), "run": summary["runs"][-1]}))
"""


@pytest.mark.slow
def test_local_ray_gives_the_numbers_of_one_process_and_listens_on_loopback_only(
    tmp_path, reference
):
    cfg = quick(tmp_path / "cells", **{"train.steps": 200, "engine": "ray", "workers": 2})
    (tmp_path / "cfg.pkl").write_bytes(pickle.dumps(cfg))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    proc = subprocess.Popen(
        [sys.executable, "-c", LOCAL_RAY, str(tmp_path / "cfg.pkl")], cwd=ROOT, env=env, text=True,
        stdin=subprocess.PIPE, stdout=subprocess.PIPE,
    )  # fmt: skip
    try:
        while proc.stdout.readline().strip() != "ready":
            assert proc.poll() is None, "the Ray driver exited before it was ready"
        sockets = _sockets()
        addresses = [a for _, a, _, _ in sockets.listeners(sockets.descendants({proc.pid}))]
        proc.stdin.write("go\n")
        proc.stdin.flush()
        out, _ = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 0
    assert addresses and all(sockets.loopback(a) for a in addresses), addresses
    done = json.loads(out.strip().splitlines()[-1])
    assert not done["initialized"]  # run_sweep shut down the instance it found
    assert not done["run"]["failures"] and done["run"]["workers"] == 2
    assert returns(tmp_path / "cells") == reference


def _start(out: Path, *args: str, extra_env: dict | None = None) -> subprocess.Popen:
    cmd = [sys.executable, str(ROOT / "examples" / "sweep.py"), "--quick", "--no-progress"]
    cmd += ["--output-dir", str(out), "--tasks", "point_mass", "--seeds", "0"]
    cmd += ["--learners", "crr", "bc_mse", "--train.steps", "200", "--workers", "2"]
    cmd += ["--reps", "50"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "MPLBACKEND": "Agg"}
    env.update(extra_env or {})
    return subprocess.Popen(
        [*cmd, *args], cwd=ROOT, env=env, start_new_session=True,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip


def _cell_workers(sid: int) -> list[int]:
    """Ray workers of sid ``sid`` running a cell (Ray titles a busy worker by its task)."""
    pids = []
    for cmdline in glob.glob("/proc/[0-9]*/cmdline"):
        pid = int(cmdline.split("/")[2])
        try:
            title = Path(cmdline).read_bytes().decode(errors="ignore")
            if title.startswith("ray::_cell_after_shared") and os.getsid(pid) == sid:
                pids.append(pid)
        except OSError:
            continue
    return pids


@pytest.mark.slow
def test_a_killed_worker_is_retried_and_a_killed_driver_resumes_to_the_same_numbers(
    tmp_path, reference
):
    # A worker killed in the middle of a cell: Ray runs the cell again, the sweep finishes.
    proc = _start(tmp_path / "worker")
    deadline, killed = time.monotonic() + 240, None
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        busy = _cell_workers(proc.pid)
        if busy:
            os.kill(busy[0], signal.SIGKILL)
            killed = busy[0]
        time.sleep(0.05)
    out, _ = proc.communicate(timeout=300)
    assert killed is not None, out[-3000:]
    assert proc.returncode == 0, out[-3000:]
    run = json.loads((tmp_path / "worker" / "sweep.json").read_text())["runs"][-1]
    assert not run["failures"] and len(run["computed"]) == len(reference)
    assert returns(tmp_path / "worker") == reference

    # The driver killed once a cell has finished: a second run computes only the rest.
    root = tmp_path / "driver"
    proc = _start(root)
    deadline = time.monotonic() + 240
    while not list(root.glob("*/seed-*/*/result.json")) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    time.sleep(2)
    # Ray's agents, left without their driver
    for pid in _sockets().descendants(_session(proc.pid)):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    finished = {p: p.stat().st_mtime_ns for p in root.glob("*/seed-*/*/result.json")}
    assert 1 <= len(finished) < len(reference)
    second = _start(root)
    out, _ = second.communicate(timeout=300)
    assert second.returncode == 0, out[-3000:]
    run = json.loads((root / "sweep.json").read_text())["runs"][-1]
    assert len(run["found_done"]) == len(finished) and not run["failures"]
    assert len(run["computed"]) == len(reference) - len(finished)
    assert {p: p.stat().st_mtime_ns for p in finished} == finished
    assert returns(root) == reference


def _session(sid: int) -> set[int]:
    pids = set()
    for stat in glob.glob("/proc/[0-9]*/stat"):
        pid = int(stat.split("/")[2])
        try:
            if os.getsid(pid) == sid:
                pids.add(pid)
        except OSError:
            continue
    return pids


def _still(recorded: dict) -> bool:
    """Whether the process ``recorded`` (a run record's) still runs: its pid, not a zombie,
    with its recorded start time."""
    try:
        fields = Path(f"/proc/{recorded['pid']}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] not in ("Z", "X") and int(fields[19]) == recorded["start"]


@pytest.mark.slow
def test_the_ray_processes_of_a_killed_driver_are_ended_by_the_next_run(tmp_path, capsys):
    proc = _start(tmp_path)
    try:
        deadline, record = time.monotonic() + 240, None
        while time.monotonic() < deadline and proc.poll() is None:
            records = _records(tmp_path)
            names = {Path(p["cmdline"][0]).name for r in records for p in r["ray_processes"]}
            if {"raylet", "gcs_server"} <= names:
                (record,) = records
                break
            time.sleep(0.05)
        assert record is not None, proc.stdout.read()[-3000:]
        os.kill(proc.pid, signal.SIGKILL)  # the driver only: its Ray instance is left
        proc.wait(timeout=60)
        left = [p for p in record["ray_processes"] if _still(p)]
        assert left, record["ray_processes"]
        capsys.readouterr()
        summary = run_sweep(quick(tmp_path, **{**ONE, "train.steps": 200}))
        assert not any(_still(p) for p in left), [p for p in left if _still(p)]
        assert f"run {record['run_id']} (process {proc.pid}" in capsys.readouterr().err
        killed = summary["runs"][0]
        assert killed["status"] == "interrupted"
        # Those that had not exited by themselves meanwhile, each one it had recorded.
        ended = killed["ray_processes_ended"]
        assert ended and set(ended) <= {p["pid"] for p in record["ray_processes"]}
        assert summary["runs"][-1]["status"] == "finished"
    finally:
        for pid in _sockets().descendants(_session(proc.pid)):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
