"""Offline to online on goal-conditioned Point Mass: what EDAS pretraining buys in env steps.

    python examples/offline_to_online.py --seeds 0 1 2   # the documented run (docs/results.md)
    python examples/offline_to_online.py --quick         # seconds: checks that it runs

Offline: the Point Mass dataset (noisy scripted trajectories, all ending at rest at (0, 0))
-> a dynamics model -> learned translation bounds -> goal-conditioned CRR pretrained on it,
with the translations (``edas``) or without (``none``). Online: the pretrained policy
collects episodes toward test goals (elsewhere in the arena) with TorchRL's ``Collector``
and CRR fine-tunes on an ``OfflineToOnlineReplayBuffer``: each batch half offline (hindsight
relabelled and, for ``edas``, translated), half online (untouched: EDAS translates the
offline stream only). Test-goal success is measured every ``--eval-every`` env steps.
Both variants share the data, the networks' initialization, the env's episodes and every
budget. Each seed is cached in ``--output-dir``/seed<k> (a re-run resumes); the figure of
test success against env steps, and its JSON, are in ``--output-dir``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Any, ClassVar

import torch
from matplotlib.figure import Figure
from torchrl.collectors import Collector
from torchrl.data import OfflineToOnlineReplayBuffer, ReplayBuffer, TensorStorage
from torchrl.envs import StepCounter, TransformedEnv
from tqdm.auto import tqdm

from torchrl_edas import (
    BoundLearner,
    CRRLoss,
    DynamicsModel,
    EquivariantAugment,
    HindsightRelabel,
    goal_conditioned_actor,
    goal_conditioned_qvalue,
)
from torchrl_edas.experiments.config import EDASConfig, example_training, parse_config
from torchrl_edas.experiments.evaluation import evaluate_splits
from torchrl_edas.experiments.example import Run
from torchrl_edas.experiments.plots import save_figure
from torchrl_edas.experiments.recipes import RECIPES
from torchrl_edas.experiments.results import results_document, write_results
from torchrl_edas.experiments.tasks import GoalEnv
from torchrl_edas.experiments.training import TrainConfig
from torchrl_edas.experiments.training.loop import adam, soft_update

RECIPE = RECIPES["point_mass"]  # keys, dataset, evaluation of the task
VARIANTS = ("none", "edas")


@dataclasses.dataclass
class Config(EDASConfig):
    """Offline CRR pretraining with or without EDAS, then online fine-tuning (docs/results.md)."""

    output_dir: str = "runs/offline_to_online"
    """Folder of the figure; each seed's results.json, logs and cached stages in seed<k>/."""
    train: TrainConfig = dataclasses.field(default_factory=lambda: example_training(steps=1000))
    """CRR's settings, both phases (``--train.steps``: offline pretraining steps)."""
    online_frames: int = 9000
    """Environment steps of online fine-tuning (30 episodes of 300 steps)."""
    envs: int = 4
    """Episodes collected at once (a batched GoalEnv)."""
    frames_per_batch: int = 300
    """Environment steps per Collector batch (over all envs)."""
    updates_per_batch: int = 25
    """CRR gradient steps after each Collector batch."""
    offline_fraction: float = 0.5
    """Share of each fine-tuning batch drawn from the offline dataset."""
    eval_every: int = 1500
    """Environment steps between test evaluations (a multiple of frames_per_batch)."""
    eval_episodes: int = 50
    """Test episodes per evaluation (test goals, starts matched to the train episodes')."""
    variants: tuple[str, ...] = VARIANTS
    """Which pretraining: none, edas."""
    seeds: tuple[int, ...] | None = None
    """Seeds run one after another, each in output_dir/seed<k>, drawn together in the
    figure (None: --seed alone)."""

    QUICK: ClassVar[dict[str, Any]] = {
        **EDASConfig.QUICK,
        "online_frames": 80,
        "envs": 2,
        "frames_per_batch": 40,
        "updates_per_batch": 2,
        "eval_every": 40,
        "eval_episodes": 2,
    }


def finetune(cfg: Config, run: Run, variant: str, data, bounds, evaluators) -> dict:
    """Pretrains CRR offline (EDAS for ``edas``), then fine-tunes it online; the curve."""
    recipe, task, train = RECIPE, RECIPE.task(), cfg.train
    nets = {"in_keys": list(recipe.obs_keys), "num_cells": train.num_cells,
            "goal_keys": dict(recipe.goal_keys)}  # fmt: skip
    loss = CRRLoss(goal_conditioned_actor(data, **nets), goal_conditioned_qvalue(data, **nets),
                   beta=train.beta)  # fmt: skip
    loss.make_value_estimator(gamma=train.gamma)
    optimizer, target_update = adam(loss, train.lr), soft_update(loss, train.tau)

    def update(batch):
        out = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        (out["loss_actor"] + out["loss_qvalue"]).backward()
        optimizer.step()
        target_update.step()

    # The offline stream: hindsight relabelling, then (edas) EDAS's translations; both
    # variants draw the same batches from the same seeds. A ReplayBuffer: the samples of a
    # TensorDictReplayBuffer carry "index", which the online half lacks (TorchRL 0.14.1).
    generator = run.seeds.generator("train/transforms")
    offline = ReplayBuffer(storage=TensorStorage(data),
                           generator=run.seeds.generator("train/sampler"))  # fmt: skip
    relabel = HindsightRelabel(data, reward_fn=task.reward, ratio=train.relabel_ratio,
                               generator=generator)  # fmt: skip
    offline.append_transform(relabel)
    augment = EquivariantAugment(bounds, goal_keys=recipe.goal_keys, generator=generator)
    if variant == "edas":
        offline.append_transform(augment)
    for _ in tqdm(range(train.steps), desc=f"pretrain {variant}", disable=not cfg.progress):
        update(offline.sample(train.batch_size))

    # Online: test goals, the policy's own (sampled) actions, each segment stored with its
    # hindsight copy; EDAS on the offline half only.
    if cfg.frames_per_batch % cfg.envs or cfg.eval_steps % (cfg.frames_per_batch // cfg.envs):
        raise ValueError(
            f"frames_per_batch={cfg.frames_per_batch} must split into envs={cfg.envs} "
            f"segments that divide an episode (eval_steps={cfg.eval_steps} steps)"
        )
    rb = OfflineToOnlineReplayBuffer(offline, online_capacity=2 * cfg.online_frames,
                                     offline_fraction=cfg.offline_fraction,
                                     batch_size=train.batch_size)  # fmt: skip
    if variant == "edas":  # online rows: untranslated, a zero offset beside the offline ones'
        rb.online_buffer.append_transform(augment.untranslated())
    env = GoalEnv(task, batch_size=(cfg.envs,), max_steps=cfg.eval_steps, dtype=torch.float32,
                  goal_sampler=functools.partial(task.sample_goals, split="test"),
                  seed=run.seeds.child("online"))  # fmt: skip
    env = TransformedEnv(env, StepCounter())  # the dataset's step_count, for the same keys
    collector = Collector(
        env,
        loss.actor_network,
        frames_per_batch=cfg.frames_per_batch,
        total_frames=cfg.online_frames,
        auto_register_policy_transforms=False,
    )  # an MLP: no env transforms
    keys, policy = list(data.keys(True, True)), loss.actor_network
    dtype = data["position"].dtype  # the dataset's, for the two halves to concatenate
    curve = {"env_steps": [0], "test": [evaluate_splits(policy, {"test": evaluators["test"]})]}
    frames = 0
    for batch in tqdm(collector, desc=f"online {variant}", disable=not cfg.progress):
        online = hindsight(batch.select(*keys), task.reward)  # [envs, T] -> [2 * envs * T]
        rb.extend(online.apply(lambda x: x.to(dtype) if x.is_floating_point() else x))
        frames += batch.numel()
        for _ in range(cfg.updates_per_batch):
            update(rb.sample())
        collector.update_policy_weights_()
        if frames % cfg.eval_every == 0 or frames >= cfg.online_frames:
            curve["env_steps"].append(frames)
            curve["test"].append(evaluate_splits(policy, {"test": evaluators["test"]}))
    collector.shutdown()
    curve["final"] = evaluate_splits(policy, evaluators)
    return curve


def main(cfg: Config) -> dict:
    run = Run(cfg, "offline_to_online", known=VARIANTS)  # seeds, cached stages, logger
    recipe, keys = RECIPE, list(RECIPE.state_keys)
    data = run.dataset(
        lambda: recipe.dataset(cfg.num_trajectories, seed=cfg.seed, progress=cfg.progress)
    )
    # EDAS steps 1 and 2: a dynamics model f(s, a) -> s', then the widest translations
    # under which f stays equivariant (Eq. 2), used as learned.
    model = run.fit_dynamics(DynamicsModel(state_keys=keys), data, steps=cfg.dynamics_steps)
    bounds = run.fit_bounds(BoundLearner(state_keys=keys, lambda_e=cfg.lambda_e), data, model,
                            steps=cfg.bound_steps).bounds  # fmt: skip
    evaluators = recipe.evaluators(
        recipe.task(), episodes=cfg.eval_episodes, steps=cfg.eval_steps, seed=cfg.seed
    )  # train, test (starts matched to the train episodes'), test_uniform
    curves = {
        name: run.stages.run(  # cached; one seed_key, so both start from the same networks
            f"finetune_{name}",
            lambda name=name: finetune(cfg, run, name, data, bounds, evaluators),
            seed_key="finetune",
        )
        for name in cfg.variants
    }
    document = results_document(
        variants={name: c["final"] for name, c in curves.items()}, bounds=bounds.to_dict(),
        timings={**run.stages.timings}, config=dataclasses.asdict(cfg), seed=cfg.seed,
        resumed=run.stages.resumed, curves={n: _curve(c) for n, c in curves.items()},
    )  # fmt: skip
    write_results(run.output_dir, document)
    return document


def hindsight(segment, reward_fn):
    """Each env's segment ``[envs, T]`` (within one episode), and a copy of it relabelled
    toward the segment's last position (hindsight's ``final`` goal), reward recomputed."""
    copy = segment.clone()
    goal = segment["next", "position"][:, -1:].expand_as(segment["goal"])
    for key in ("goal", ("next", "goal")):
        copy[key] = goal
    copy["next", "reward"] = reward_fn(segment["next", "position"], goal)
    return torch.cat([segment, copy], dim=1).reshape(-1)


def _curve(curve: dict) -> dict:
    tests = curve["test"]
    return {
        "env_steps": curve["env_steps"],
        "test_success": [t["test"]["success"] for t in tests],
        "test_normalized_return": [t["test"]["normalized_return"] for t in tests],
    }


def plot(documents: dict[int, dict], path: Path) -> dict:
    """Test success against env steps: each seed thin, the mean thick; the numbers beside."""
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    numbers = {"seeds": sorted(documents), "variants": {}}
    for color, name in zip(("tab:gray", "tab:blue"), VARIANTS):
        runs = [d["curves"][name] for d in documents.values() if name in d["curves"]]
        if not runs:
            continue
        steps = runs[0]["env_steps"]
        per_seed = [r["test_success"] for r in runs]
        mean = [sum(v) / len(v) for v in zip(*per_seed)]
        for values in per_seed:
            ax.plot(steps, values, color=color, alpha=0.3, lw=1)
        ax.plot(steps, mean, color=color, lw=2.5, label=f"{name} pretraining")
        numbers["variants"][name] = {"env_steps": steps, "test_success_mean": mean,
                                     "test_success_per_seed": per_seed}  # fmt: skip
    ax.set(xlabel="online environment steps", ylabel="test-goal success", ylim=(-0.03, 1.03))
    ax.legend()
    save_figure(fig, path, numbers)
    return numbers


if __name__ == "__main__":
    cfg = parse_config(Config)
    documents = {}
    for seed in cfg.seeds if cfg.seeds is not None else (cfg.seed,):
        folder = str(Path(cfg.output_dir) / f"seed{seed}")
        documents[seed] = main(dataclasses.replace(cfg, seed=seed, seeds=None, output_dir=folder))
    numbers = plot(documents, Path(cfg.output_dir) / "success_vs_env_steps")
    print(json.dumps(numbers["variants"], indent=None)[:2000])
