"""CRR on Point Mass after a behaviour-cloning warm-up of the critic, then each weighting.

Companion of ``crr_critic_study.py`` (same networks, data, probes and simulated advantage):
CRRLoss with ``beta = 1e6`` (every weight 1: behaviour cloning while the critic learns) for
``warmup`` updates, then, from copies of that state (networks and Adam moments), ``switch``
more updates with each weighting. Prints and writes, for the warm-up and each weighting, the
train-goal success, the critic's diagnostics and its advantage against the simulated one.

    python benchmarks/studies/crr_critic_warmup.py [--warmup 15000] [--switch 3000] [--out DIR]
        [--num-trajectories 100] [--simulate 512] [--eval-goals 50]
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import crr_update, output_folder
from crr_critic_study import critic_vs_simulation, diagnostics, mc_return, networks
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from torchrl_edas import CRRLoss
from torchrl_edas.experiments.evaluation import GoalEnvEvaluator
from torchrl_edas.experiments.tasks import PointMassTask, point_mass_dataset

WEIGHTINGS = {
    "exp": {"beta": 1.0},
    "exp_norm": {"beta": 1.0, "normalize_advantage": True},
    "binary": {"weight_type": "binary"},
    "exp_beta0.1": {"beta": 0.1},
}


def train(loss, optim, updater, rb, steps: int) -> None:
    for _ in range(steps):
        crr_update(loss, optim, updater, rb.sample())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--warmup", type=int, default=15000)
    parser.add_argument("--switch", type=int, default=3000)
    parser.add_argument("--num-trajectories", type=int, default=100)
    parser.add_argument("--simulate", type=int, default=512, help="probe states simulated")
    parser.add_argument("--eval-goals", type=int, default=50, help="train-goal episodes")
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--out", default="crr_critic_warmup")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = output_folder(args.out)

    task = PointMassTask()
    data = point_mass_dataset(args.num_trajectories, cache_dir=args.cache_dir)
    returns = mc_return(data, 0.99, 300)
    idx = torch.randperm(len(data), generator=torch.Generator().manual_seed(1))[:2048]
    probe = data[idx]
    evaluator = GoalEnvEvaluator(
        task, task.sample_goals(args.eval_goals, split="train"), steps=300, seed=0
    )
    torch.manual_seed(0)
    loss = CRRLoss(*networks(128), beta=1e6)
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(len(data)),
        batch_size=256,
        generator=torch.Generator().manual_seed(0),
    )
    rb.extend(data)
    start = time.perf_counter()
    train(loss, optim, updater, rb, args.warmup)
    print("warm-up", args.warmup, "steps", time.perf_counter() - start, flush=True)
    results = {"warmup_steps": args.warmup, "switch_steps": args.switch}

    def measure(current: CRRLoss, tag: str) -> None:
        diag = diagnostics(current, probe, returns[idx].float())
        versus = critic_vs_simulation(current, task, probe[: args.simulate], 0.99)
        with current.actor_network_params.to_module(current.actor_network):
            success = evaluator(current.actor_network)["success_rate"]
        results[tag] = {"success_rate": success, **diag, **versus}
        print(tag, json.dumps(results[tag]), flush=True)

    measure(loss, "bc_warmup")
    for name, weighting in WEIGHTINGS.items():
        branch = copy.deepcopy(loss)
        for key, value in weighting.items():
            setattr(branch, key, value)
        branch_optim = torch.optim.Adam(branch.parameters(), lr=3e-4)
        branch_optim.load_state_dict(optim.state_dict())
        train(branch, branch_optim, SoftUpdate(branch, tau=0.005), rb, args.switch)
        measure(branch, name)
        (out / "crr_critic_warmup.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
