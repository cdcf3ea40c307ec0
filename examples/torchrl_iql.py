"""Offline IQL written the way TorchRL's ``sota-implementations/iql`` is, on the project's data,
with EDAS appended to its replay buffer: what standardized inputs change.

    python examples/torchrl_iql.py              # 4 runs: raw or standardized inputs x none/EDAS
    python examples/torchrl_iql.py --data PATH --state-keys pos vel --goal-key target \
        --goal-state-key pos                    # a dataset of your own (no evaluation)
    python examples/torchrl_iql.py --help

Nothing here comes from the lab's training loop: the networks are TorchRL's ``MLP``,
``ProbabilisticActor`` and ``ValueOperator``, the loss TorchRL's ``IQLLoss``, the targets
TorchRL's ``SoftUpdate``, the batches a ``TensorDictReplayBuffer`` with
:class:`~torchrl_edas.EquivariantAugment` appended: the ~40 lines a TorchRL user adds to their
own script. The only other change is :func:`~torchrl_edas.standardize_inputs` around each
network (``--standardize``): the inputs scaled by the data's statistics, the goal like the
position it lives in. The data are Point Mass's (every trajectory ends at (0, 0), the only
goal, with its sparse reward); test goals lie elsewhere in the arena. With ``--data`` the data
are a TensorDict saved with ``td.memmap(path)`` (TorchRL's transition layout: the state and
goal keys, ``"action"``, ``("next", key)``, ``("next", "reward")``, ``("next", "done")``), the
runs train the same way, and their policies are saved instead of evaluated (there is no env to
evaluate them in). The bounds come from
the library's steps 1 and 2 (:class:`~torchrl_edas.DynamicsModel`,
:class:`~torchrl_edas.BoundLearner`). Results: docs/how-to/standardize-inputs.md.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDict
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


@dataclasses.dataclass
class Config(ExperimentConfig):
    """TorchRL-style offline IQL on Point Mass, raw or standardized inputs, with or without
    EDAS (docs/how-to/standardize-inputs.md)."""

    output_dir: str = "runs/torchrl_iql"
    """Folder for results.json, the figure and the logs."""
    data: str | None = None
    """A dataset of your own: the folder of a TensorDict saved with ``td.memmap(path)``
    (default: Point Mass's, collected here, and evaluated on its train and test goals)."""
    state_keys: tuple[str, ...] = ("position", "velocity")
    """The data's state keys (nested ones dotted: ``observation.position``)."""
    goal_key: str = "goal"
    """The data's goal key."""
    goal_state_key: str = "position"
    """The state key whose coordinates the goal shares (EDAS translates it with them)."""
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


def key(name: str):
    """A dotted name as a TensorDict key: ``"a.b"`` is ``("a", "b")``."""
    return tuple(name.split(".")) if "." in name else name


def keys(cfg: Config):
    """The state keys, the networks' inputs (state, then goal) and the goal mapping."""
    state = [key(k) for k in cfg.state_keys]
    return state, [*state, key(cfg.goal_key)], {key(cfg.goal_key): key(cfg.goal_state_key)}


def make_replay_buffer(data, batch_size, goal_keys, bounds=None):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=batch_size)
    rb.extend(data)
    if bounds is not None:  # the one line EDAS adds
        rb.append_transform(EquivariantAugment(bounds, goal_keys=goal_keys))
    return rb


def make_iql_model(data, cfg, standardize):
    _, obs_keys, goal_keys = keys(cfg)
    obs_dim = sum(data[k].shape[-1] for k in obs_keys)
    action_dim = data["action"].shape[-1]

    def maybe(module):
        return standardize_inputs(module, data, goal_keys=goal_keys) if standardize else module

    actor_net = maybe(
        TensorDictModule(
            MLP(in_features=obs_dim, out_features=2 * action_dim, num_cells=cfg.num_cells),
            in_keys=obs_keys,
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
            in_keys=[*obs_keys, "action"],
        )
    )
    value = maybe(
        ValueOperator(
            MLP(in_features=obs_dim, out_features=1, num_cells=cfg.num_cells),
            in_keys=obs_keys,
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
    rb = make_replay_buffer(data, cfg.batch_size, keys(cfg)[2], bounds)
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
    return actor, {k: v.item() for k, v in out.items() if k.startswith("loss_")}


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.num_threads)
    start = time.perf_counter()
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    logger = get_logger(cfg.logger, logger_name=str(out / "logs"), experiment_name="iql") if (
        cfg.logger
    ) else None  # fmt: skip
    state_keys, _, _ = keys(cfg)
    if cfg.data is None:
        data = point_mass_dataset(cfg.num_trajectories, seed=cfg.seed)
    else:
        data = TensorDict.load_memmap(cfg.data).to_tensordict()
    # float64 (dm_control's) to the networks' float32, at the edge; flags stay booleans.
    data = data.apply(lambda x: x.float() if x.is_floating_point() else x)
    bounds = None
    if any(run.endswith("_edas") for run in cfg.runs):
        torch.manual_seed(cfg.seed)
        model = DynamicsModel(state_keys=state_keys)
        model.fit(data, steps=cfg.dynamics_steps, seed=cfg.seed, progress=cfg.progress)
        learner = BoundLearner(state_keys=state_keys)
        bounds = learner.fit(data, model, steps=cfg.bound_steps, seed=cfg.seed,
                             progress=cfg.progress)  # fmt: skip
        print(bounds)
    evaluators = None if cfg.data else split_evaluators(
        PointMassTask(), episodes=cfg.eval_episodes, steps=300, seed=cfg.seed,
        test_starts="matched",
    )  # fmt: skip
    returns, losses = {}, {}
    for run in cfg.runs:
        actor, losses[run] = train(
            data,
            cfg,
            standardize=run.startswith("standardized"),
            bounds=bounds if run.endswith("_edas") else None,
            logger=logger,
            name=run,
        )
        if evaluators is None:  # a user's dataset: keep the policy, there is no env here
            torch.save(actor.state_dict(), out / f"policy_{run}.pt")
        else:
            returns[run] = evaluate_splits(actor, evaluators)
    if returns:
        print(format_table(returns))
        plot_returns(returns, out / "returns")
    results = {
        "variants": returns,
        "final_losses": losses,
        "bounds": None if bounds is None else bounds.to_dict(),
        "config": dataclasses.asdict(cfg),
        "seconds": time.perf_counter() - start,
        "versions": versions(),
    }
    write_json(out / "results.json", results)
    return results


if __name__ == "__main__":
    main(parse_config(Config))
