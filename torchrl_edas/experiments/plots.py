"""The paper's figures, each saved as a PNG next to a JSON of the numbers it shows."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from tensordict import NestedKey, TensorDictBase

from torchrl_edas.augment import augment
from torchrl_edas.bounds import TranslationBounds, key_str
from torchrl_edas.experiments.aggregate import plot_iqm, plot_profiles  # a sweep's figures
from torchrl_edas.experiments.files import write_json

if TYPE_CHECKING:
    from torchrl_edas.experiments.tasks.maze import MazeTask

__all__ = [
    "coverage",
    "plot_bounds_history",
    "plot_iqm",
    "plot_maze",
    "plot_noisy_point_mass",
    "plot_point_mass_augmentation",
    "plot_profiles",
    "plot_reacher_goals",
    "plot_returns",
    "save_figure",
]


def save_figure(fig: Figure, path: str | Path, numbers: dict) -> tuple[Path, Path]:
    """Saves ``fig`` as ``path`` (``.png``, Agg) and ``numbers`` as the same name with ``.json``.

    Examples:
        >>> import tempfile
        >>> from matplotlib.figure import Figure
        >>> fig = Figure()
        >>> png, js = save_figure(fig, Path(tempfile.mkdtemp()) / "fig", {"x": 1})
        >>> png.suffix, js.read_text()
        ('.png', '{\\n  "x": 1\\n}')
    """
    path = Path(path).with_suffix(".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    return path, write_json(path.with_suffix(".json"), numbers)


def coverage(points: torch.Tensor, low: float, high: float, *, bins: int = 10) -> float:
    """Fraction of the ``bins x bins`` cells of the square ``[low, high]^2`` holding a point.

    Examples:
        >>> coverage(torch.tensor([[0.0, 0.0], [0.9, 0.9]]), 0.0, 1.0, bins=2)
        0.5
    """
    if points.ndim != 2 or points.shape[-1] != 2:
        raise ValueError(f"points must be [n, 2], got {tuple(points.shape)}")
    cell = ((points - low) / (high - low) * bins).floor().long()
    inside = ((cell >= 0) & (cell < bins)).all(-1)
    cells = (cell[inside, 0] * bins + cell[inside, 1]).unique()
    return len(cells) / bins**2


def _stats(points: torch.Tensor, arena: float) -> dict:
    return {
        "n": len(points),
        "mean": points.mean(0).tolist(),
        "std": points.std(0).tolist(),
        "min": points.min(0).values.tolist(),
        "max": points.max(0).values.tolist(),
        "arena_coverage_10x10": coverage(points, -arena, arena),
    }


def plot_point_mass_augmentation(
    data: TensorDictBase,
    bounds: TranslationBounds,
    path: str | Path,
    *,
    copies: int = 10,
    arena: float = 0.3,
    position_key: NestedKey = "position",
    velocity_key: NestedKey = "velocity",
    goal_key: NestedKey = "goal",
    traj_key: NestedKey = ("collector", "traj_ids"),
    generator: torch.Generator | None = None,
) -> dict:
    """Fig. 2 of the paper: trajectories (top) and terminal states, the goals (bottom).

    Columns: (a, d) the data; (b, e) every trajectory minus its start, so all start at the
    origin; (c, f) every trajectory translated by one offset from ``bounds``
    (:func:`~torchrl_edas.augment` with ``traj_key``; ``copies`` translated copies in the
    bottom row). The terminal state of a trajectory is its last ``("next", position_key)``.

    Args:
        data: transitions with batch ``[N]``, trajectories stored one after the other.
        bounds: translation bounds, e.g. arena-sized ones or those EDAS learned.
        path: where the PNG goes; the JSON (bounds, terminal-state statistics and their
            coverage of the arena per column) goes next to it.

    Keyword Args:
        copies: translated copies of the dataset for panel (f).
        arena: half-width of the square drawn (and over which coverage is measured).
        position_key, velocity_key, goal_key, traj_key: where those entries live.
        generator: seeds the translations.

    Returns:
        The numbers written to the JSON.

    Examples:
        >>> import tempfile, torch
        >>> from torchrl_edas.experiments.tasks import point_mass_dataset
        >>> data = point_mass_dataset(5, steps=200)
        >>> bounds = TranslationBounds({"position": ([-0.29] * 2, [0.29] * 2)})
        >>> out = plot_point_mass_augmentation(
        ...     data, bounds, Path(tempfile.mkdtemp()) / "fig2", copies=4,
        ...     generator=torch.Generator().manual_seed(0))
        >>> out["terminal"]["original"]["n"], out["terminal"]["translated"]["n"]
        (5, 20)
    """
    traj = data.get(traj_key)
    ids, counts = traj.unique_consecutive(return_counts=True)
    if len(ids) != len(traj.unique()):
        raise ValueError(f"{traj_key!r}: each trajectory must be stored contiguously")
    next_position = ("next", position_key)
    position = data.get(position_key)
    sizes = counts.tolist()
    pieces = position.split(sizes)
    starts = torch.stack([p[0] for p in pieces])
    ends = torch.stack([p[-1] for p in data.get(next_position).split(sizes)])
    shifted = augment(
        data, bounds, copies=copies, goal_keys={goal_key: position_key}, traj_key=traj_key,
        generator=generator,
    )  # fmt: skip
    shifted_ends = shifted.get(next_position).split(counts.repeat(copies).tolist())
    terminal = {
        "original": ends,
        "minus_start": ends - starts,
        "translated": torch.stack([p[-1] for p in shifted_ends]),
    }
    shifted_first = shifted[: len(data)].get(position_key).split(sizes)
    paths = {
        "original": pieces,
        "minus_start": [p - p[0] for p in pieces],
        "translated": shifted_first,
    }
    titles = {
        "original": "(a) data: every trajectory ends at (0, 0)",
        "minus_start": "(b) minus its start",
        "translated": "(c) translated by u ~ U[l, h]",
    }
    # A bare Figure draws with the Agg canvas and leaves pyplot's global state alone.
    fig = Figure(figsize=(13, 8.5))
    axes = fig.subplots(2, 3)
    for col, name in enumerate(paths):
        top, bottom = axes[0, col], axes[1, col]
        for p in paths[name]:
            top.plot(p[:, 0], p[:, 1], lw=0.7, alpha=0.7)
            # The arrow sits early on, where the mass still moves and the heading is clear.
            k = min(len(p) // 6, len(p) - 2)
            top.annotate(
                "", xy=p[k + 1].tolist(), xytext=p[k].tolist(),
                arrowprops={"arrowstyle": "-|>", "lw": 0.6, "color": "0.3"},
            )  # fmt: skip
        top.set_title(titles[name], fontsize=10)
        points = terminal[name]
        bottom.scatter(points[:, 0], points[:, 1], s=6, alpha=0.6)
        bottom.set_title(
            f"({'def'[col]}) goals: n={len(points)}, arena coverage "
            f"{coverage(points, -arena, arena):.2f}",
            fontsize=10,
        )
        for ax in (top, bottom):
            lim = 2 * arena if name == "minus_start" else arena
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_aspect("equal")
            ax.add_patch(Rectangle((-arena, -arena), 2 * arena, 2 * arena, fill=False, ls=":"))
            ax.set_xlabel("x")
            ax.set_ylabel("y")
    final_velocity = torch.stack([v[-1] for v in data.get(("next", velocity_key)).split(sizes)])
    numbers = {
        "trajectories": len(ids),
        "terminal_speed_max": final_velocity.norm(dim=-1).max().item(),
        "copies": copies,
        "bounds": bounds.to_dict(),
        "terminal": {name: _stats(points, arena) for name, points in terminal.items()},
    }
    save_figure(fig, path, numbers)
    return numbers


def plot_bounds_history(
    histories: dict[str, list[dict]],
    path: str | Path,
    *,
    keys: list[NestedKey] | None = None,
) -> dict:
    """Fig. 3 of the paper: the learned bounds over the iterations of :class:`BoundLearner`.

    One panel per entry of ``histories`` (e.g. ``{"equivariance (Eq. 2)": learner.history,
    "entropy only (ablation)": ablation.history}``), one colour per state dimension, the
    upper bound solid and the lower bound dashed.

    Args:
        histories: ``{title: BoundLearner.history}``; each entry holds ``"step"`` and
            ``"bounds"`` (a :class:`TranslationBounds`).
        path: where the PNG goes; the JSON holds every plotted number.

    Keyword Args:
        keys: the state keys to draw (default: all the bounds have).

    Returns:
        The numbers written to the JSON: per title, ``"step"`` and per dimension
        ``{"low": [...], "high": [...]}``.

    Examples:
        >>> import tempfile
        >>> history = [{"step": s, "bounds": TranslationBounds({"x": ([-s / 4], [s / 2])})}
        ...            for s in range(3)]
        >>> out = plot_bounds_history({"toy": history}, Path(tempfile.mkdtemp()) / "fig3")
        >>> out["toy"]["x[0]"]["high"]
        [0.0, 0.5, 1.0]
    """
    if not histories or any(not h for h in histories.values()):
        raise ValueError("histories must map titles to non-empty BoundLearner histories")
    numbers: dict = {}
    fig = Figure(figsize=(6 * len(histories), 4))
    axes = fig.subplots(1, len(histories), squeeze=False)[0]
    for ax, (title, history) in zip(axes, histories.items(), strict=True):
        first = history[0]["bounds"]
        entry = {"step": [h["step"] for h in history]}
        for key in keys or first.keys:
            low = torch.stack([h["bounds"].low.get(key).flatten() for h in history])
            high = torch.stack([h["bounds"].high.get(key).flatten() for h in history])
            for i in range(low.shape[-1]):
                name = f"{key_str(key)}[{i}]"
                entry[name] = {"low": low[:, i].tolist(), "high": high[:, i].tolist()}
                (line,) = ax.plot(entry["step"], entry[name]["high"], label=name)
                ax.plot(entry["step"], entry[name]["low"], ls="--", color=line.get_color())
        ax.axhline(0.0, color="0.6", lw=0.5)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("iteration")
        ax.set_ylabel("bound (solid: high, dashed: low)")
        ax.legend(fontsize=8)
        numbers[title] = entry
    save_figure(fig, path, numbers)
    return numbers


def plot_returns(variants: dict[str, dict[str, dict[str, float]]], path: str | Path) -> dict:
    """Fig. 5c of the paper: normalized return on train and test goals, per variant.

    Args:
        variants: ``{name: {"train": {"normalized_return": ...}, "test": {...}}}``, the
            ``"variants"`` entry of an example's ``results.json``.
        path: where the PNG goes; the JSON holds the plotted numbers.

    Returns:
        ``{name: {"train": return, "test": return}}``.

    Examples:
        >>> import tempfile
        >>> out = plot_returns({"none": {"train": {"normalized_return": 0.9},
        ...                              "test": {"normalized_return": 0.1}}},
        ...                    Path(tempfile.mkdtemp()) / "fig5c")
        >>> out
        {'none': {'train': 0.9, 'test': 0.1}}
    """
    if not variants:
        raise ValueError("variants is empty")
    numbers = {
        name: {split: float(splits[split]["normalized_return"]) for split in ("train", "test")}
        for name, splits in variants.items()
    }
    fig = Figure(figsize=(1.6 * len(numbers) + 2, 3.5))
    ax = fig.subplots()
    x = torch.arange(len(numbers), dtype=torch.float64)
    for offset, split, colour in ((-0.2, "train", "tab:red"), (0.2, "test", "tab:blue")):
        values = [numbers[name][split] for name in numbers]
        bars = ax.bar(
            (x + offset).tolist(), values, width=0.4, label=f"{split} goals", color=colour
        )
        ax.bar_label(bars, fmt="%.2f", fontsize=8)
    ax.set_xticks(x.tolist(), list(numbers))
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("normalized return")
    ax.legend(fontsize=8)
    save_figure(fig, path, numbers)
    return numbers


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def plot_reacher_goals(
    data: TensorDictBase,
    bounds: TranslationBounds,
    test_goals: torch.Tensor,
    path: str | Path,
    *,
    success_radius: float,
    copies: int = 10,
    position_key: NestedKey = "position",
    goal_key: NestedKey = "goal",
    done_key: NestedKey = ("next", "done"),
    generator: torch.Generator | None = None,
) -> dict:
    """Planar Reacher goals in joint space: train data, unseen test goals, after translation.

    Panels: (a) the dataset's terminal states (shoulder wrapped to ``[-pi, pi)``) with the
    test goals, (b) the terminal states of ``copies`` translated copies
    (:func:`~torchrl_edas.augment`) with the test goals. The JSON holds, per panel, the
    fraction of test goals with a terminal state within ``success_radius`` (wrapped
    shoulder distance): how many test goals the (augmented) data has seen.

    Examples:
        >>> import math, tempfile, torch
        >>> from torchrl_edas.experiments.tasks import ReacherTask, reacher_dataset
        >>> task = ReacherTask()
        >>> test = task.sample_goals(50, split="test", generator=torch.Generator().manual_seed(0))
        >>> bounds = TranslationBounds({"position": ([-math.pi, 0.0], [math.pi, 0.0])})
        >>> out = plot_reacher_goals(
        ...     reacher_dataset(20, steps=60), bounds, test, Path(tempfile.mkdtemp()) / "r",
        ...     success_radius=task.success_radius, generator=torch.Generator().manual_seed(0))
        >>> out["test_goals_seen"]["data"] < out["test_goals_seen"]["translated"]
        True
    """
    terminal = data[data.get(done_key).reshape(-1)]
    shifted = augment(
        terminal, bounds, copies=copies, goal_keys={goal_key: position_key}, generator=generator
    )
    next_position = ("next", position_key)
    ends = {"data": terminal.get(next_position), "translated": shifted.get(next_position)}
    fig = Figure(figsize=(11, 4.8))
    seen = {}
    for ax, (name, points) in zip(fig.subplots(1, 2), ends.items()):
        points = torch.stack([_wrap(points[:, 0]), points[:, 1]], -1)
        diff = test_goals[:, None] - points[None]
        diff[..., 0] = _wrap(diff[..., 0])
        seen[name] = (diff.norm(dim=-1).min(-1).values < success_radius).double().mean().item()
        ax.scatter(points[:, 0], points[:, 1], s=6, alpha=0.6, label=f"terminal states ({name})")
        ax.scatter(test_goals[:, 0], test_goals[:, 1], s=14, marker="x", c="C3", label="test goals")
        ax.set_title(f"{name}: {100 * seen[name]:.0f}% of test goals within the success radius")
        ax.set_xlim(-math.pi, math.pi)
        ax.set_xlabel("shoulder angle (rad)")
        ax.set_ylabel("wrist angle (rad)")
        ax.legend(loc="lower right", fontsize=8)
    numbers = {
        "terminal_states": {name: len(p) for name, p in ends.items()},
        "test_goals": len(test_goals),
        "success_radius": success_radius,
        "test_goals_seen": seen,
        "bounds": bounds.to_dict(),
    }
    save_figure(fig, path, numbers)
    return numbers


def plot_noisy_point_mass(
    clean: TensorDictBase,
    noisy: TensorDictBase,
    path: str | Path,
    *,
    position_key: NestedKey = "position",
    arena: float = 0.3,
) -> dict:
    """Fig. 6a: the noisy Point Mass data, next positions coloured by their added noise.

    Examples:
        >>> import tempfile
        >>> from torchrl_edas.experiments.tasks import noisy_point_mass_dataset, point_mass_dataset
        >>> clean, noisy = point_mass_dataset(3, steps=50), noisy_point_mass_dataset(3, steps=50)
        >>> out = plot_noisy_point_mass(clean, noisy, Path(tempfile.mkdtemp()) / "noisy")
        >>> out["noisy_fraction"] == out["x_positive_fraction"]
        True
    """
    next_position = ("next", position_key)
    noise = (noisy.get(next_position) - clean.get(next_position)).norm(dim=-1)
    points = noisy.get(next_position)
    fig = Figure(figsize=(6, 5.2))
    ax = fig.subplots()
    art = ax.scatter(points[:, 0], points[:, 1], c=noise, s=2, cmap="viridis")
    fig.colorbar(art, ax=ax, label="|noise| on the next position")
    ax.axvline(0.0, ls=":", c="0.4")
    ax.set_xlim(-arena, arena)
    ax.set_ylim(-arena, arena)
    ax.set_aspect("equal")
    ax.set_title("noisy Point Mass: noise on transitions with x > 0")
    numbers = {
        "transitions": len(noise),
        "noisy_fraction": (noise > 0).double().mean().item(),
        "x_positive_fraction": (clean.get(position_key)[:, 0] > 0).double().mean().item(),
        "noise_norm_max": noise.max().item(),
        "noise_norm_mean_where_noisy": noise[noise > 0].mean().item() if (noise > 0).any() else 0.0,
    }
    save_figure(fig, path, numbers)
    return numbers


def _maze_cells(task: MazeTask, points: torch.Tensor) -> dict:
    """Where ``points [n, 2]`` fall: the share of free cells, train and test goal cells that
    hold one, and the share of points inside wall cells (or outside the maze)."""
    cells = task.xy_to_cell(points.to(torch.float64))
    free = task.is_free(cells)
    held = cells[free].unique(dim=0)

    def share(group: torch.Tensor) -> float:
        return (group[:, None] == held).all(-1).any(-1).double().mean().item() if len(held) else 0.0

    return {
        "n": len(points),
        "free_cells_held": share(task.free_cells),
        "train_cells_held": share(task.train_cells),
        "test_cells_held": share(task.test_cells),
        "in_walls": (~free).double().mean().item() if len(points) else 0.0,
    }


def plot_maze(
    task: MazeTask,
    data: TensorDictBase,
    path: str | Path,
    *,
    accepted: torch.Tensor | None = None,
    rejected: torch.Tensor | None = None,
    max_points: int = 20000,
) -> dict:
    """A Point Maze and what a dataset covers, optionally with augmented samples.

    Draws the walls, the train goal cells (green) and test goal cells (blue) of ``task``,
    the positions of ``data`` (grey: its coverage), the ends of its trajectories (black
    crosses), and, if given, the positions of accepted (blue dots) and rejected (red
    crosses) augmented samples. Coordinates are the env's ``(x, y)``.

    Args:
        task: the :class:`~torchrl_edas.experiments.tasks.MazeTask`.
        data: transitions with ``"observation"`` (position first) and ``("next",
            "observation")``, ``("next", "done")`` at each trajectory's last step.
        path: where the PNG goes; the JSON (the split's cells and, per set of points, the
            share of free, train and test cells holding one and the share inside walls)
            goes next to it.

    Keyword Args:
        accepted, rejected: positions ``[n, 2]`` (or states ``[n, >= 2]``, position first).
        max_points: at most this many data positions are drawn (evenly strided); the
            numbers use all of them.

    Returns:
        The numbers written to the JSON.

    Examples:
        >>> import tempfile
        >>> from torchrl_edas.experiments.tasks import MazeTask, maze_dataset
        >>> task = MazeTask("PointMaze_UMaze-v3")
        >>> data = maze_dataset("PointMaze_UMaze-v3", 3, steps=200)
        >>> out = plot_maze(task, data, Path(tempfile.mkdtemp()) / "maze",
        ...                 rejected=torch.tensor([[0.0, 0.0]]))
        >>> out["ends"]["train_cells_held"] > 0, out["ends"]["test_cells_held"]
        (True, 0.0)
        >>> out["rejected"]["in_walls"]
        1.0
    """
    positions = data.get("observation")[:, :2].to(torch.float64)
    ends = data.get(("next", "observation"))[data.get(("next", "done")).reshape(-1)][:, :2]
    points = {"data": positions, "ends": ends.to(torch.float64)}
    for name, value in (("accepted", accepted), ("rejected", rejected)):
        if value is not None:
            value = torch.as_tensor(value)
            if value.ndim != 2 or value.shape[-1] < 2:
                raise ValueError(f"{name} must be [n, 2] (or [n, >= 2]), got {tuple(value.shape)}")
            points[name] = value[:, :2].to(torch.float64)
    fig = Figure(figsize=(0.55 * task.walls.shape[1] + 2, 0.55 * task.walls.shape[0] + 1))
    ax = fig.subplots()
    size = task.cell_size
    for cells, colour in (((task.walls).nonzero(), "0.35"), (task.train_cells, "tab:green"),
                          (task.test_cells, "tab:blue")):  # fmt: skip
        alpha = 1.0 if colour == "0.35" else 0.25
        for x, y in task.cell_to_xy(cells).tolist():
            ax.add_patch(
                Rectangle((x - size / 2, y - size / 2), size, size, color=colour, alpha=alpha, lw=0)
            )
    stride = max(1, len(positions) // max_points)
    shown = positions[::stride]
    ax.scatter(shown[:, 0], shown[:, 1], s=1, c="0.5", alpha=0.3, label="data positions")
    ax.scatter(ends[:, 0], ends[:, 1], s=12, c="k", marker="x", label="trajectory ends")
    styles = {"accepted": ("tab:blue", "."), "rejected": ("tab:red", "x")}
    for name, (colour, marker) in styles.items():
        if name in points:
            p = points[name]
            ax.scatter(p[:, 0], p[:, 1], s=6, c=colour, marker=marker, alpha=0.6, label=name)
    corners = task.cell_to_xy(torch.tensor([[0, 0], [n - 1 for n in task.walls.shape]]))
    low, high = corners.min(0).values - size / 2, corners.max(0).values + size / 2
    ax.set_xlim(low[0].item(), high[0].item())
    ax.set_ylim(low[1].item(), high[1].item())
    ax.set_aspect("equal")
    ax.set_title(f"{task.env_id}: green train goal cells, blue test goal cells", fontsize=9)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8)
    numbers = {
        "env_id": task.env_id,
        "transitions": len(positions),
        "free_cells": len(task.free_cells),
        "train_cells": task.train_cells.tolist(),
        "test_cells": task.test_cells.tolist(),
        **{name: _maze_cells(task, p) for name, p in points.items()},
    }
    save_figure(fig, path, numbers)
    return numbers
