"""Helpers the benchmark scripts share: code at a git revision, Point Mass-sized data, buffers,
the CRR learner and its update, interleaved timing, output folders, a finished run of the maze
example."""

from __future__ import annotations

import functools
import importlib.util
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.transforms import Transform

from torchrl_edas import TranslationBounds

ROOT = Path(__file__).resolve().parents[1]
POINT_MASS_GOALS = {"goal": "position"}
# The tasks of certified_bounds.py and certify_statistics.py, built as the sweep builds them.
CERTIFIED_TASKS = ("reacher", "point_mass")


class Identity(Transform):
    """A transform that does nothing: what having any transform costs ``rb.sample()``."""

    def forward(self, tensordict):
        return tensordict


def output_folder(path: str | Path) -> Path:
    """``path`` as a folder that exists (made with its parents if need be)."""
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    return out


def finish_fault_study(
    out: Path, stem: str, table: str, summary: str, rows: list[dict], ok: bool, work: Path | None
) -> None:
    """Prints ``summary``, writes ``<stem>.md`` (the table, then the summary) and
    ``<stem>.json`` (``rows``, ``all_hold``, ``summary``) into ``out``, removes the scratch
    folder ``work`` (None: kept) and exits 0 when ``ok``, else 1: the end of every fault study."""
    print(summary)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text(f"{table}\n\n{summary}\n")
    (out / f"{stem}.json").write_text(
        json.dumps({"rows": rows, "all_hold": ok, "summary": summary}, indent=1)
    )
    if work is not None:
        shutil.rmtree(work, ignore_errors=True)
    sys.exit(0 if ok else 1)


def point_mass_bounds() -> TranslationBounds:
    """Point Mass's bounds as the paper reports them: positions over the arena (+-0.3), the
    velocities fixed."""
    return TranslationBounds(
        {"position": ([-0.3, -0.3], [0.3, 0.3]), "velocity": ([0.0, 0.0], [0.0, 0.0])}
    )


def module_at_revision(path: str, rev: str) -> ModuleType:
    """The module in the repository file ``path`` as it was at git revision ``rev``.

    It is imported under a name of its own, so it runs beside the current version; its own
    imports resolve to the installed package.
    """
    source = subprocess.run(
        ["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    name = f"{Path(path).stem}_at_{rev}"
    with tempfile.TemporaryDirectory() as folder:
        file = Path(folder) / f"{name}.py"
        file.write_text(source)
        spec = importlib.util.spec_from_file_location(name, file)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return module


def point_mass_like(n: int, episode: int = 300) -> TensorDict:
    """``n`` transitions of Point Mass's sizes (2-d position, velocity, goal and action) in
    episodes of ``episode`` steps, seeded: a sparse reward within 0.03 of the goal."""
    g = torch.Generator().manual_seed(0)
    position = torch.rand(n, 2, generator=g) * 0.6 - 0.3
    velocity = torch.randn(n, 2, generator=g) * 0.05
    action = torch.rand(n, 2, generator=g) * 2 - 1
    goal = torch.zeros(n, 2)
    done = (torch.arange(n) % episode == episode - 1)[:, None]
    nxt = position + 0.02 * velocity
    return TensorDict(
        {
            "position": position,
            "velocity": velocity,
            "goal": goal,
            "action": action,
            "next": {
                "position": nxt,
                "velocity": velocity,
                "goal": goal,
                "reward": ((nxt - goal).norm(dim=-1, keepdim=True) < 0.03).float(),
                "done": done,
                "terminated": done,
            },
        },
        [n],
    )


def buffer(data: TensorDict, batch: int, transform: Transform | None) -> TensorDictReplayBuffer:
    """A TorchRL buffer over ``data`` sampling ``batch``, with ``transform`` if given."""
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=batch)
    rb.extend(data)
    if transform is not None:
        rb.append_transform(transform)
    return rb


def seconds_per_call(fn: Callable[[], Any], calls: int) -> float:
    """Mean seconds of ``fn()`` over ``calls`` calls."""
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls


def sample_seconds(rb: TensorDictReplayBuffer, calls: int) -> float:
    """Mean seconds of ``rb.sample()`` over ``calls`` calls."""
    return seconds_per_call(rb.sample, calls)


def interleaved(timers: dict[Any, Callable[[], float]], repeats: int) -> dict[Any, list[float]]:
    """``repeats`` rounds of every timer in turn (so a change in the machine's load hits all
    alike): each timer's measurements, one a round."""
    times: dict[Any, list[float]] = {name: [] for name in timers}
    for _ in range(repeats):
        for name, timer in timers.items():
            times[name].append(timer())
    return times


def crr_learner(data: TensorDict, *, in_keys, num_cells, goal_keys) -> tuple:
    """``(loss, optimizer, updater)``: CRRLoss on goal-conditioned TorchRL MLPs sized by
    ``data``, gamma 0.99, Adam at 3e-4, TorchRL's SoftUpdate at tau 0.005."""
    from torchrl.objectives import SoftUpdate

    from torchrl_edas import CRRLoss, goal_conditioned_actor, goal_conditioned_qvalue

    nets = {"in_keys": in_keys, "num_cells": tuple(num_cells), "goal_keys": goal_keys}
    loss = CRRLoss(goal_conditioned_actor(data, **nets), goal_conditioned_qvalue(data, **nets))
    loss.make_value_estimator(gamma=0.99)
    return loss, torch.optim.Adam(loss.parameters(), lr=3e-4), SoftUpdate(loss, tau=0.005)


def actor_and_qvalue(in_keys: list[str], obs: int, act: int, cells: list[int]) -> tuple:
    """A TanhNormal ``ProbabilisticActor`` and a ``ValueOperator`` on TorchRL MLPs of ``cells``
    over the ``obs`` dims of ``in_keys`` (built in that order, from torch's global seed)."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

    trunk = TensorDictModule(MLP(obs, 2 * act, num_cells=cells), in_keys, ["params"])
    split = TensorDictModule(NormalParamExtractor(), ["params"], ["loc", "scale"])
    actor = ProbabilisticActor(
        TensorDictSequential(trunk, split), in_keys=["loc", "scale"], distribution_class=TanhNormal
    )
    qvalue = ValueOperator(MLP(obs + act, 1, num_cells=cells), in_keys=[*in_keys, "action"])
    return actor, qvalue


def crr_update(loss, optimizer, updater, batch: TensorDict) -> None:
    """One CRR update on ``batch``: the loss, backward, the optimizer, the target update."""
    out = loss(batch)
    total = out["loss_actor"] + out["loss_qvalue"]
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    updater.step()


def crr_step_seconds(loss, optimizer, updater, rb: TensorDictReplayBuffer, n: int) -> float:
    """Mean seconds of a full CRR step (``rb.sample()``, the loss, backward, Adam, the target
    update) over ``n`` steps."""
    return seconds_per_call(lambda: crr_update(loss, optimizer, updater, rb.sample()), n)


def interleaved_medians(
    rbs: dict[str, TensorDictReplayBuffer],
    step: Callable[[int], float],
    *,
    repeats: int,
    calls: int,
    steps: int,
    warmup: int = 10,
) -> tuple[dict[str, float], float]:
    """Median microseconds of each buffer's ``sample()`` and of ``step(steps)``, measured in
    ``repeats`` interleaved rounds (so a change in the machine's load hits all alike), after
    a warm-up."""
    for rb in rbs.values():
        sample_seconds(rb, warmup)
    step(5)
    timers = {name: functools.partial(sample_seconds, rb, calls) for name, rb in rbs.items()}
    full = object()  # the step's key, unlike any buffer's name
    timers[full] = functools.partial(step, steps)
    medians = {name: statistics.median(t) * 1e6 for name, t in interleaved(timers, repeats).items()}
    return medians, medians.pop(full)


def write_rows(args, rows: list[dict], **extra: Any) -> None:
    """``{"settings": vars(args), "rows": rows, **extra}`` as ``<args.out>/<args.name>.json``:
    what the benchmarks that re-measure finished runs leave behind."""
    import json

    (output_folder(args.out) / f"{args.name}.json").write_text(
        json.dumps({"settings": vars(args), "rows": rows, **extra}, indent=2)
    )


def maze_run(path: str | Path) -> dict:
    """The pieces of a finished ``examples/point_maze.py`` run (``path``, its output dir): its
    config, task, dataset, held-out data, step 1's model and the ensemble's models (from the
    cached stages, opened with the run's own config), the learned and certified bounds, and
    ``wide``, the box its ``edas_valid`` filters (Eq. 2's positions, certified velocities)."""
    import json

    from torchrl_edas import TranslationBounds
    from torchrl_edas.experiments.pipeline import support_box
    from torchrl_edas.experiments.recipes import maze_recipe
    from torchrl_edas.experiments.seeds import Seeds
    from torchrl_edas.experiments.stages import load_stage
    from torchrl_edas.experiments.tasks import MazeTask

    config = json.loads((Path(path) / "config.json").read_text())
    task = MazeTask(config["env_id"])
    learned = TranslationBounds(**load_stage(path, "bounds")["bounds"])
    certified = TranslationBounds(**load_stage(path, "certified")["bounds"])
    recipe = maze_recipe(config["env_id"])
    return {
        "config": config,
        "task": task,
        "data": load_stage(path, "dataset", kind="tensordict").clone(),
        "held_out": recipe.held_out(config["held_out"], Seeds(config["seed"]), task=task),
        "models": list(load_stage(path, "ensemble", kind="torch").models),
        "learned": learned,
        "certified": certified,
        "wide": support_box(learned, certified, range(task.position_dim)),
    }
