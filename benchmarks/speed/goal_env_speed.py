"""Evaluating on 50 Point Mass goals: our batched GoalEnv vs TorchRL's DMControlEnv, side by side.

Both run the same noise-free scripted controller for ``steps`` steps from 50 starts: once
with ``GoalEnv(batch_size=(50,))`` (one compiled dm_control model, 50 MuJoCo states), once
with ``SerialEnv`` of 50 ``TransformedEnv(DMControlEnv, GoalConditioning)``. Build and
rollout times are reported separately, and the ratios printed.

    python benchmarks/speed/goal_env_speed.py [--envs 50] [--steps 300] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import DMControlEnv, SerialEnv, TransformedEnv

from torchrl_edas.experiments.tasks import GoalConditioning, GoalEnv, PointMassTask, scripted_policy


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def ready(env):
    # SerialEnv builds its workers lazily: the first reset belongs to the build.
    env.set_seed(0)
    env.reset()
    return env


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=50)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    task = PointMassTask()
    policy = scripted_policy(task)

    def make_one():
        return TransformedEnv(DMControlEnv(task.domain, task.task), GoalConditioning(task))

    results = {}
    for name, build in {
        "GoalEnv (batched)": lambda: GoalEnv(task, batch_size=(args.envs,), seed=0),
        "SerialEnv x DMControlEnv": lambda: SerialEnv(args.envs, make_one),
    }.items():
        env, build_s = timed(lambda build=build: ready(build()))
        rollout, run_s = timed(
            lambda env=env: env.rollout(args.steps, policy, break_when_any_done=False)
        )
        success = rollout["next", "success"][:, -1].float().mean().item()
        results[name] = (build_s, run_s)
        print(f"{name:26s} build {build_s:6.2f} s  rollout {run_s:6.2f} s  success {success:.2f}")
        env.close()
    (b_ours, r_ours), (b_dmc, r_dmc) = results.values()
    print(
        f"ratio DMControlEnv / GoalEnv: build {b_dmc / b_ours:.1f}x, "
        f"rollout {r_dmc / r_ours:.1f}x, "
        f"total {(b_dmc + r_dmc) / (b_ours + r_ours):.1f}x "
        f"({args.envs} episodes x {args.steps} steps, {args.threads} thread)"
    )


if __name__ == "__main__":
    main()
