"""Does the critic matter? CRR's weights on the goal-conditioned Point Mass dataset.

Trains CRRLoss on ``point_mass_dataset()`` (no augmentation) under several weightings and
records, on a fixed batch of the data, what the exp / binary weights are made of:

- ``q_rmse``: RMSE of the critic's Q(s, a) against the discounted Monte Carlo return of the
  data (the behaviour policy's return; the tail after the last step is bootstrapped with
  ``r_T / (1 - gamma)``, the mass being at rest at the goal), i.e. the critic's accuracy;
- ``q_action_std``: per state, the std of Q(s, a_j) over 32 policy actions: the one-step
  action gap as the critic sees it;
- ``adv_std``: the batch std of the advantage A that the weights are computed from;
- ``sign_agreement``: the fraction of states where the two critics of the ensemble give A
  the same sign (0.5: the sign is noise, as far as the critics know);
- weight mean / std / clip fraction and ``ess``, the effective sample size (sum w)^2 /
  (N sum w^2): 1 is behaviour cloning, small is a few actions imitated;
- the final success rate on the train goal (the origin) from 50 random starts;
- at the end, on ``--simulate`` probe states, the critic's advantage against a simulated
  one: Q(s, a_j) by running a_j for one step and then the noise-free scripted controller
  (the dataset's controller without its noise), for the dataset action and the policy's
  samples. Its std is the true one-step action gap; the correlation and sign agreement
  (where the simulated A is not exactly 0) say whether the critic's advantage carries it.

    python benchmarks/studies/crr_critic_study.py [--steps 3000] [--configs bc exp binary ...]
        [--probe-every 500] [--cells 256] [--simulate 512] [--num-trajectories 100]
        [--eval-goals 50] [--breakdown] [--out crr_critic_study]

Writes ``crr_critic_study.json`` and ``crr_critic_study.png`` to ``--out``, and CSV logs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import matplotlib
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import step_mdp
from torchrl.objectives import HardUpdate, SoftUpdate
from torchrl.record.loggers import CSVLogger
from tqdm import tqdm

from torchrl_edas import CRRLoss
from torchrl_edas.experiments.evaluation import GoalEnvEvaluator
from torchrl_edas.experiments.tasks import (
    GoalEnv,
    PointMassTask,
    point_mass_dataset,
    scripted_policy,
)

matplotlib.use("Agg")
import matplotlib.pyplot as plt

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import actor_and_qvalue, crr_update, output_folder

OBS_KEYS = ["position", "velocity", "goal"]
# name -> (CRRLoss keywords, discount, target updater)
CONFIGS = {
    "bc": ({"beta": 1e6}, 0.99, "soft"),
    "exp": ({}, 0.99, "soft"),
    "exp_beta0.1": ({"beta": 0.1}, 0.99, "soft"),
    "binary": ({"weight_type": "binary"}, 0.99, "soft"),
    "exp_norm": ({"normalize_advantage": True}, 0.99, "soft"),
    "exp_norm_g0.9": ({"normalize_advantage": True}, 0.9, "soft"),
    "binary_g0.9": ({"weight_type": "binary"}, 0.9, "soft"),
    "exp_norm_hard": ({"normalize_advantage": True}, 0.99, "hard"),
}


def networks(cells: int):
    """The actor and critic: two hidden layers of ``cells`` on position, velocity and goal."""
    return actor_and_qvalue(OBS_KEYS, 6, 2, [cells, cells])


def mc_return(data: TensorDict, gamma: float, steps: int) -> torch.Tensor:
    """Discounted return-to-go per transition, trajectories of ``steps`` stored in order."""
    reward = data["next", "reward"].reshape(-1, steps)
    ret = reward[:, -1] / (1 - gamma)
    out = torch.empty_like(reward)
    for t in range(steps - 1, -1, -1):
        ret = reward[:, t] + gamma * ret
        out[:, t] = ret
    return out.reshape(-1)


@torch.no_grad()
def diagnostics(loss: CRRLoss, batch: TensorDict, returns: torch.Tensor) -> dict:
    td = loss._inputs(batch)
    with loss.actor_network_params.to_module(loss.actor_network):
        dist = loss.actor_network.get_dist(td)
    params = loss.qvalue_network_params
    q_data = loss._qvalues(td, params)  # [2, N]
    actions = dist.sample((32,))
    td_pi = td.select(*loss.qvalue_network.in_keys).expand(32, *td.batch_size).clone(False)
    td_pi.set("action", actions)
    q_pi = loss._qvalues(td_pi, params)  # [2, 32, N]
    adv_members = q_data - q_pi[:, : loss.n_action_samples].mean(1)
    adv = adv_members.mean(0)
    weight = loss._weight(adv)
    return {
        "q_rmse": (q_data.mean(0) - returns).pow(2).mean().sqrt().item(),
        "q_mean": q_data.mean().item(),
        "q_action_std": q_pi.mean(0).std(0).mean().item(),
        "critic_disagreement": (q_data[0] - q_data[1]).abs().mean().item(),
        "adv_std": adv.std().item(),
        "adv_abs_mean": adv.abs().mean().item(),
        "sign_agreement": (adv_members[0].sign() == adv_members[1].sign()).float().mean().item(),
        "weight_mean": weight.mean().item(),
        "weight_std": weight.std().item(),
        "weight_clip_fraction": loss._clipped(adv).float().mean().item(),
        "ess": (weight.sum() ** 2 / (len(weight) * weight.pow(2).sum())).item(),
    }


@torch.no_grad()
def simulated_q(task, probe: TensorDict, actions: torch.Tensor, gamma: float, horizon: int):
    """Q(s, a_j) by simulation: a_j for one step, then the noise-free scripted controller.

    ``actions`` is ``[J, N, 2]``; returns ``[J, N]``. The tail after ``horizon`` steps is
    bootstrapped with ``r / (1 - gamma)`` (the controller holds the mass at the goal).
    """
    j, n = actions.shape[:2]
    env = GoalEnv(task, batch_size=(j * n,), max_steps=horizon + 2)
    init = TensorDict(
        {k: probe[k].repeat(j, 1).double() for k in (env.position_key, env.velocity_key)},
        [j * n],
    ).set(env.goal_key, probe["goal"].repeat(j, 1).double())
    td = env.reset(init, set_state=True)
    policy = scripted_policy(task)
    ret = torch.zeros(j * n, dtype=torch.float64)
    for t in range(horizon):
        if t == 0:
            td.set(env.action_key, actions.reshape(j * n, -1).double())
        else:
            td = policy(td)
        td = env.step(td)
        reward = td["next", env.reward_key].reshape(-1)
        ret += gamma**t * reward
        td = step_mdp(td)
    ret += gamma**horizon * reward / (1 - gamma)
    return ret.reshape(j, n).float()


@torch.no_grad()
def critic_vs_simulation(loss: CRRLoss, task, probe: TensorDict, gamma: float) -> dict:
    """The critic's advantage of the dataset actions against the simulated one."""
    td = loss._inputs(probe)
    with loss.actor_network_params.to_module(loss.actor_network):
        sampled = loss.actor_network.get_dist(td).sample((loss.n_action_samples,))
    actions = torch.cat([td["action"].unsqueeze(0), sampled], 0)
    td_q = td.select(*loss.qvalue_network.in_keys).expand(actions.shape[0], *td.batch_size)
    td_q = td_q.clone(False).set("action", actions)
    q_critic = loss._qvalues(td_q, loss.qvalue_network_params).mean(0)
    q_true = simulated_q(task, probe, actions, gamma, horizon=300)
    adv_critic = q_critic[0] - q_critic[1:].mean(0)
    adv_true = q_true[0] - q_true[1:].mean(0)
    corr = torch.corrcoef(torch.stack([adv_critic, adv_true]))[0, 1]
    return {
        "true_q_action_std": q_true[1:].std(0).mean().item(),
        "true_adv_std": adv_true.std().item(),
        "critic_adv_std": adv_critic.std().item(),
        "q_rmse_vs_simulated": (q_critic - q_true).pow(2).mean().sqrt().item(),
        "adv_rmse_vs_simulated": (adv_critic - adv_true).pow(2).mean().sqrt().item(),
        "adv_corr_vs_simulated": corr.item(),
        # Near the goal every action keeps the reward, so the simulated A is often exactly 0:
        # the sign is compared where it exists.
        "simulated_flat_fraction": (adv_true.abs() < 1e-6).float().mean().item(),
        "adv_sign_vs_simulated": _same_sign(adv_critic, adv_true),
    }


def _same_sign(critic: torch.Tensor, simulated: torch.Tensor) -> float:
    signed = simulated.abs() >= 1e-6
    return (critic[signed].sign() == simulated[signed].sign()).float().mean().item()


@torch.no_grad()
def breakdown(loss: CRRLoss, task, probe: TensorDict, gamma: float) -> dict:
    """Where the critic's advantage departs from the simulated one, by kind of state.

    Also simulates the scripted controller's own action and its reverse, to size the largest
    one-step action effect at these states.
    """
    td = loss._inputs(probe)
    with loss.actor_network_params.to_module(loss.actor_network):
        sampled = loss.actor_network.get_dist(td).sample((loss.n_action_samples,))
    scripted = task.scripted_action(
        probe["position"].double(), probe["velocity"].double(), probe["goal"].double()
    ).float()
    actions = torch.cat([td["action"].unsqueeze(0), sampled, scripted[None], -scripted[None]])
    td_q = td.select(*loss.qvalue_network.in_keys).expand(actions.shape[0], *td.batch_size)
    q_critic = loss._qvalues(td_q.clone(False).set("action", actions), loss.qvalue_network_params)
    q_critic = q_critic.mean(0)
    q_true = simulated_q(task, probe, actions, gamma, horizon=300)
    n = loss.n_action_samples
    adv_critic = q_critic[0] - q_critic[1 : n + 1].mean(0)
    adv_true = q_true[0] - q_true[1 : n + 1].mean(0)
    saturated = (td["action"].abs() > 0.999).any(-1)
    near = (probe["position"] - probe["goal"]).norm(dim=-1).float() <= 0.1
    groups = {"saturated": saturated, "not_saturated": ~saturated, "near": near, "far": ~near}
    out = {
        "true_q_scripted_minus_data": (q_true[n + 1] - q_true[0]).mean().item(),
        "true_scripted_at_least_data": (q_true[n + 1] >= q_true[0]).float().mean().item(),
        "true_q_scripted_minus_reversed": (q_true[n + 1] - q_true[n + 2]).mean().item(),
        "true_q_mean": q_true.mean().item(),
        "critic_q_mean": q_critic.mean().item(),
    }
    for name, mask in groups.items():
        out[name] = {
            "states": int(mask.sum()),
            "adv_critic": adv_critic[mask].mean().item(),
            "adv_simulated": adv_true[mask].mean().item(),
            "same_sign": _same_sign(adv_critic[mask], adv_true[mask]),
        }
    return out


def run(name, data, returns, probe, evaluator, args, logger) -> dict:
    kwargs, gamma, target = CONFIGS[name]
    torch.manual_seed(args.seed)
    actor, qvalue = networks(args.cells)
    loss = CRRLoss(actor, qvalue, **kwargs)
    loss.make_value_estimator(gamma=gamma)
    if target == "soft":
        updater = SoftUpdate(loss, tau=0.005)
    else:
        updater = HardUpdate(loss, value_network_update_interval=100)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(len(data)),
        batch_size=256,
        generator=torch.Generator().manual_seed(args.seed),
    )
    rb.extend(data)
    history = []
    start = time.perf_counter()
    for step in tqdm(range(1, args.steps + 1), desc=name, mininterval=10):
        crr_update(loss, optim, updater, rb.sample())
        if step % args.probe_every == 0 or step == args.steps:
            diag = {"step": step, **diagnostics(loss, probe, returns[name])}
            history.append(diag)
            for key, value in diag.items():
                if key != "step":
                    logger.log_scalar(f"{name}/{key}", value, step=step)
    seconds = time.perf_counter() - start
    with loss.actor_network_params.to_module(loss.actor_network):
        result = evaluator(loss.actor_network)
    versus = critic_vs_simulation(loss, evaluator.task, probe[: args.simulate], gamma)
    if args.breakdown:
        versus["breakdown"] = breakdown(loss, evaluator.task, probe[: args.simulate // 2], gamma)
    print(f"{name}: success {result['success_rate']:.2f}, last probe {history[-1]}, {versus}")
    return {
        "critic_vs_simulation": versus,
        "config": {"loss": kwargs, "gamma": gamma, "target": target},
        "success_rate": result["success_rate"],
        "normalized_return": result["normalized_return"],
        "train_seconds": seconds,
        "history": history,
    }


def plot(results: dict, path: Path) -> None:
    keys = ["q_rmse", "adv_std", "sign_agreement", "ess"]
    fig, axes = plt.subplots(1, len(keys) + 1, figsize=(4 * (len(keys) + 1), 3.2))
    for ax, key in zip(axes, keys, strict=False):
        for name, res in results.items():
            steps = [h["step"] for h in res["history"]]
            ax.plot(steps, [h[key] for h in res["history"]], label=name)
        ax.set_title(key)
        ax.set_xlabel("update")
    names = list(results)
    axes[-1].bar(range(len(names)), [results[n]["success_rate"] for n in names])
    axes[-1].set_xticks(range(len(names)), names, rotation=45, ha="right")
    axes[-1].set_title("train-goal success")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--probe-every", type=int, default=500)
    parser.add_argument("--cells", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--simulate", type=int, default=512, help="probe states simulated")
    parser.add_argument(
        "--breakdown", action="store_true", help="also break A down by kind of state"
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--num-trajectories", type=int, default=100)
    parser.add_argument("--eval-goals", type=int, default=50, help="train-goal episodes")
    parser.add_argument("--cache-dir", default=None, help="where point_mass_dataset caches")
    parser.add_argument("--out", default="crr_critic_study")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out = output_folder(args.out)

    task = PointMassTask()
    trajectories = args.num_trajectories
    # float64, as dm_control gives it: CRRLoss casts to the networks' dtype on entry.
    data = point_mass_dataset(trajectories, cache_dir=args.cache_dir)
    steps = len(data) // trajectories  # stored trajectory after trajectory
    probe_idx = torch.randperm(len(data), generator=torch.Generator().manual_seed(1))[:2048]
    probe = data[probe_idx]
    returns = {name: mc_return(data, CONFIGS[name][1], steps)[probe_idx] for name in args.configs}
    goals = task.sample_goals(args.eval_goals, split="train")
    evaluator = GoalEnvEvaluator(task, goals, steps=300, seed=args.seed)
    logger = CSVLogger(exp_name="crr_critic_study", log_dir=str(out))
    results = {}
    for name in args.configs:
        results[name] = run(name, data, returns, probe, evaluator, args, logger)
        (out / "crr_critic_study.json").write_text(json.dumps(results, indent=1))
    plot(results, out / "crr_critic_study.png")


if __name__ == "__main__":
    main()
