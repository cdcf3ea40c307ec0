"""Fig. 2: the Point Mass goals sit at the centre, and augmentation spreads them over the arena."""

import json
import math

import pytest
import torch

from torchrl_edas import TranslationBounds, augment
from torchrl_edas.experiments.plots import (
    coverage,
    plot_noisy_point_mass,
    plot_point_mass_augmentation,
    plot_reacher_goals,
)
from torchrl_edas.experiments.tasks import (
    PointMassTask,
    ReacherTask,
    noisy_point_mass_dataset,
    point_mass_dataset,
    reacher_dataset,
)

ARENA = PointMassTask.arena


@pytest.fixture(scope="module")
def data():
    return point_mass_dataset(100, seed=0)


@pytest.fixture(scope="module")
def bounds():
    return TranslationBounds(
        {"position": ([-ARENA] * 2, [ARENA] * 2), "velocity": ([0.0] * 2, [0.0] * 2)}
    )


def _terminal(data):
    return data[data["next", "done"].squeeze(-1)]


def test_augmented_terminal_states_spread_over_arena(data, bounds):
    terminal = _terminal(data)
    radius = PointMassTask.success_radius
    assert len(terminal) == 100
    assert terminal["next", "position"].norm(dim=-1).max() < radius
    assert terminal["next", "velocity"].norm(dim=-1).max() < 1e-3
    assert coverage(terminal["next", "position"], -ARENA, ARENA) <= 0.04  # one point
    spread = augment(
        terminal, bounds, copies=20, goal_keys={"goal": "position"},
        generator=torch.Generator().manual_seed(0),
    )["next"]  # fmt: skip
    position = spread["position"]
    assert position.abs().max() <= ARENA + radius
    assert coverage(position, -ARENA, ARENA) >= 0.95
    uniform_std = 2 * ARENA / math.sqrt(12)
    assert ((position.std(0) - uniform_std).abs() < 0.1 * uniform_std).all()
    # still at rest, and still at their (translated) goals
    assert spread["velocity"].norm(dim=-1).max() < 1e-3
    assert (spread["position"] - spread["goal"]).norm(dim=-1).max() < radius


def test_fig2_png_and_json(tmp_path, data, bounds):
    numbers = plot_point_mass_augmentation(
        data, bounds, tmp_path / "fig2", copies=5, generator=torch.Generator().manual_seed(0)
    )
    png, js = tmp_path / "fig2.png", tmp_path / "fig2.json"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert json.loads(js.read_text()) == numbers
    terminal = numbers["terminal"]
    assert terminal["original"]["n"] == 100 and terminal["translated"]["n"] == 500
    assert max(map(abs, terminal["original"]["max"] + terminal["original"]["min"])) < 0.03
    assert numbers["terminal_speed_max"] < 1e-3
    assert terminal["translated"]["arena_coverage_10x10"] >= 0.9
    assert (
        terminal["minus_start"]["arena_coverage_10x10"]
        > terminal["original"]["arena_coverage_10x10"]
    )
    assert numbers["bounds"] == bounds.to_dict()


def test_coverage_rejects_bad_shape():
    with pytest.raises(ValueError, match="points"):
        coverage(torch.zeros(3, 3), 0.0, 1.0)


def test_reacher_test_goals_unseen_until_shoulder_translation(tmp_path):
    task = ReacherTask()
    test = task.sample_goals(100, split="test", generator=torch.Generator().manual_seed(0))
    bounds = TranslationBounds({"position": ([-math.pi, 0.0], [math.pi, 0.0])})
    numbers = plot_reacher_goals(
        reacher_dataset(100, seed=0), bounds, test, tmp_path / "reacher",
        success_radius=task.success_radius, generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    assert numbers["test_goals_seen"]["data"] <= 0.02
    assert numbers["test_goals_seen"]["translated"] >= 0.5
    assert json.loads((tmp_path / "reacher.json").read_text()) == numbers
    assert (tmp_path / "reacher.png").stat().st_size > 10_000


def test_noisy_point_mass_plot(tmp_path, data):
    numbers = plot_noisy_point_mass(data, noisy_point_mass_dataset(100, seed=0), tmp_path / "n")
    right = (data["position"][:, 0] > 0).double().mean().item()
    assert numbers["noisy_fraction"] == numbers["x_positive_fraction"] == right
    assert 0 < numbers["noise_norm_max"] <= 0.01 * math.sqrt(2)
    assert (tmp_path / "n.png").exists() and (tmp_path / "n.json").exists()


def _iqm_figure(monkeypatch, tmp_path, rows):
    """plot_iqm's numbers and the figure it saves."""
    from torchrl_edas.experiments import plots
    from torchrl_edas.experiments.plots import plot_iqm

    saved, save = [], plots.save_figure
    monkeypatch.setattr(plots, "save_figure", lambda fig, *a: saved.append(fig) or save(fig, *a))
    numbers = plot_iqm(rows, tmp_path / "iqm")
    return numbers, saved[0]


def test_plot_iqm_marks_a_bar_whose_iqm_is_a_mean_of_fewer_than_4_runs(monkeypatch, tmp_path):
    from torchrl_edas.experiments.aggregate import MEAN_MARK, MEAN_NOTE

    rows = [
        {"task": "t", "learner": lr, "variant": v, "iqm": 0.5, "ci": [0.4, 0.6], "runs": n}
        for lr, v, n in (("crr", "none", 3), ("crr", "edas", 4), ("bc", "none", 6))
    ]
    numbers, fig = _iqm_figure(monkeypatch, tmp_path, rows)
    assert numbers["t"]["crr"]["none"] == {"iqm": 0.5, "ci": [0.4, 0.6], "runs": 3, "mean": True}
    assert not numbers["t"]["crr"]["edas"]["mean"] and not numbers["t"]["bc"]["none"]["mean"]
    assert json.loads((tmp_path / "iqm.json").read_text()) == numbers
    (ax,) = fig.axes
    marks = [t for t in ax.texts if t.get_text() == MEAN_MARK]
    assert len(marks) == 1  # above crr's none bar, the first learner's left bar
    bars = [b for c in ax.containers for b in getattr(c, "patches", [])]
    none_crr = min(bars, key=lambda b: b.get_x())
    assert marks[0].get_position()[0] == pytest.approx(none_crr.get_x() + none_crr.get_width() / 2)
    assert fig.get_supxlabel() == MEAN_NOTE
    # Four runs or more everywhere: no mark, no note.
    _, fig = _iqm_figure(monkeypatch, tmp_path, [{**r, "runs": 4} for r in rows])
    assert not fig.axes[0].texts and fig.get_supxlabel() == ""
    with pytest.raises(ValueError, match=r"rows\[1\] has no 'runs'"):
        _iqm_figure(
            monkeypatch, tmp_path, [rows[0], {k: v for k, v in rows[1].items() if k != "runs"}]
        )
