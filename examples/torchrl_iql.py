"""Offline IQL written the way TorchRL's ``sota-implementations/iql`` is, on the project's data,
with EDAS appended to its replay buffer: what standardized inputs change.

    python examples/torchrl_iql.py              # 4 runs: raw or standardized inputs x none/EDAS
    python examples/torchrl_iql.py --help

Nothing here comes from the lab's training loop: the networks are TorchRL's ``MLP``,
``ProbabilisticActor`` and ``ValueOperator``, the loss TorchRL's ``IQLLoss``, the targets
TorchRL's ``SoftUpdate``, the batches a ``TensorDictReplayBuffer`` with
:class:`~torchrl_edas.EquivariantAugment` appended: the ~40 lines a TorchRL user adds to their
own script. The only other change is :func:`~torchrl_edas.standardize_inputs` around each
network (``--standardize``): the inputs scaled by the data's statistics, the goal like the
position it lives in. The data are Point Mass's (every trajectory ends at (0, 0), the only
goal, with its sparse reward); test goals lie elsewhere in the arena. The bounds come from
the library's steps 1 and 2 (:class:`~torchrl_edas.DynamicsModel`,
:class:`~torchrl_edas.BoundLearner`). Results: docs/how-to/standardize-inputs.md.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import IQLLoss, SoftUpdate
from torchrl.record.loggers import get_logger
from tqdm.auto import tqdm

from torchrl_edas import BoundLearner, DynamicsModel, EquivariantAugment, standardize_inputs
from torchrl_edas.experiments.config import ExperimentConfig, parse_config
from torchrl_edas.experiments.evaluation import evaluate_splits, split_evaluators
from torchrl_edas.experiments.files import write_json
from torchrl_edas.experiments.plots import plot_returns
from torchrl_edas.experiments.results import format_table, versions
from torchrl_edas.experiments.tasks import PointMassTask, point_mass_dataset

OBS_KEYS = ["position", "velocity", "goal"]
GOAL_KEYS = {"goal": "position"}


@dataclasses.dataclass
class Config(ExperimentConfig):
    """TorchRL-style offline IQL on Point Mass, raw or standardized inputs, with or without
    EDAS (docs/how-to/standardize-inputs.md)."""

    output_dir: str = "runs/torchrl_iql"
    """Folder for results.json, the figure and the logs."""
    num_trajectories: int = 100
    """Point Mass trajectories in the dataset."""
    steps: int = 1500
    """IQL gradient steps per run."""
    batch_size: int = 256
    """Transitions per step."""
    num_cells: tuple[int, ...] = (128, 128)
    """Hidden layers of the actor, the critics and the value network."""
    lr: float = 3e-4
    """Adam's learning rate (sota-implementations/iql's)."""
    temperature: float = 3.0
    """IQL's inverse temperature (sota-implementations/iql's)."""
    expectile: float = 0.7
    """IQL's expectile (sota-implementations/iql's)."""
    tau: float = 0.005
    """SoftUpdate's rate."""
    dynamics_steps: int = 3000
    """Steps of the dynamics model (EDAS step 1)."""
    bound_steps: int = 1500
    """Steps of the bound learner (EDAS step 2)."""
    eval_episodes: int = 50
    """Evaluation episodes per split."""
    runs: tuple[str, ...] = ("raw", "raw_edas", "standardized", "standardized_edas")
    """Which of raw, raw_edas, standardized, standardized_edas to train."""

    QUICK: ClassVar[dict[str, Any]] = {
        "num_trajectories": 4,
        "steps": 5,
        "batch_size": 32,
        "num_cells": (16,),
        "dynamics_steps": 20,
        "bound_steps": 10,
        "eval_episodes": 2,
    }


def make_replay_buffer(data, batch_size, bounds=None):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=batch_size)
    rb.extend(data)
    if bounds is not None:  # the one line EDAS adds
        rb.append_transform(EquivariantAugment(bounds, goal_keys=GOAL_KEYS))
    return rb


def make_iql_model(data, cfg, standardize):
    obs_dim = sum(data[k].shape[-1] for k in OBS_KEYS)
    action_dim = data["action"].shape[-1]

    def maybe(module):
        return standardize_inputs(module, data, goal_keys=GOAL_KEYS) if standardize else module

    actor_net = maybe(
        TensorDictModule(
            MLP(in_features=obs_dim, out_features=2 * action_dim, num_cells=cfg.num_cells),
            in_keys=OBS_KEYS,
            out_keys=["params"],
        )
    )
    actor = ProbabilisticActor(
        TensorDictSequential(
            actor_net,
            TensorDictModule(NormalParamExtractor(), in_keys=["params"], out_keys=["loc", "scale"]),
        ),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
    )
    qvalue = maybe(
        ValueOperator(
            MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=cfg.num_cells),
            in_keys=[*OBS_KEYS, "action"],
        )
    )
    value = maybe(
        ValueOperator(
            MLP(in_features=obs_dim, out_features=1, num_cells=cfg.num_cells),
            in_keys=OBS_KEYS,
            out_keys=["state_value"],
        )
    )
    return actor, qvalue, value


def train(data, cfg, *, standardize, bounds, logger, name):
    torch.manual_seed(cfg.seed)
    actor, qvalue, value = make_iql_model(data, cfg, standardize)
    loss = IQLLoss(actor, qvalue, value, temperature=cfg.temperature, expectile=cfg.expectile)
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=cfg.tau)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
    rb = make_replay_buffer(data, cfg.batch_size, bounds)
    for step in tqdm(range(1, cfg.steps + 1), desc=name, disable=not cfg.progress):
        out = loss(rb.sample())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        updater.step()
        if logger is not None and step % 100 == 0:
            for key, v in out.items():
                if key.startswith("loss_"):
                    logger.log_scalar(f"{name}/{key}", v.item(), step=step)
    return actor


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.num_threads)
    start = time.perf_counter()
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    logger = get_logger(cfg.logger, logger_name=str(out / "logs"), experiment_name="iql") if (
        cfg.logger
    ) else None  # fmt: skip
    data = point_mass_dataset(cfg.num_trajectories, seed=cfg.seed)
    # dm_control's float64 to the networks' float32, at the edge; flags stay booleans.
    data = data.apply(lambda x: x.float() if x.is_floating_point() else x)
    bounds = None
    if any(run.endswith("_edas") for run in cfg.runs):
        torch.manual_seed(cfg.seed)
        model = DynamicsModel(state_keys=["position", "velocity"])
        model.fit(data, steps=cfg.dynamics_steps, seed=cfg.seed, progress=cfg.progress)
        learner = BoundLearner(state_keys=["position", "velocity"])
        bounds = learner.fit(data, model, steps=cfg.bound_steps, seed=cfg.seed,
                             progress=cfg.progress)  # fmt: skip
        print(bounds)
    evaluators = split_evaluators(
        PointMassTask(), episodes=cfg.eval_episodes, steps=300, seed=cfg.seed,
        test_starts="matched",
    )  # fmt: skip
    returns = {}
    for run in cfg.runs:
        actor = train(
            data,
            cfg,
            standardize=run.startswith("standardized"),
            bounds=bounds if run.endswith("_edas") else None,
            logger=logger,
            name=run,
        )
        returns[run] = evaluate_splits(actor, evaluators)
    print(format_table(returns))
    plot_returns(returns, out / "returns")
    results = {
        "variants": returns,
        "bounds": None if bounds is None else bounds.to_dict(),
        "config": dataclasses.asdict(cfg),
        "seconds": time.perf_counter() - start,
        "versions": versions(),
    }
    write_json(out / "results.json", results)
    return results


if __name__ == "__main__":
    main(parse_config(Config))
