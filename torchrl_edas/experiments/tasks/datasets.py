"""The paper's offline datasets, collected locally with a noisy scripted controller."""

from __future__ import annotations

import hashlib
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from tqdm.auto import tqdm

from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.experiments.stages import atomic_folder, check_manifest, write_manifest
from torchrl_edas.experiments.tasks.base import GoalTask
from torchrl_edas.experiments.tasks.env import GoalEnv
from torchrl_edas.experiments.tasks.point_mass import PointMassTask
from torchrl_edas.experiments.tasks.reacher import ReacherTask
from torchrl_edas.experiments.tasks.scripted import scripted_policy

__all__ = ["collect", "noisy_point_mass_dataset", "point_mass_dataset", "reacher_dataset"]

TRAJ_KEY = ("collector", "traj_ids")
STEP_KEY = "step_count"


def collect(
    task: GoalTask,
    goals: torch.Tensor,
    *,
    steps: int,
    seed: int = 0,
    noise_std: float = 0.5,
    noise_fade: float = 0.1,
    settle_steps: int | None = None,
    progress: bool = False,
) -> TensorDict:
    """Runs the noisy scripted controller from random starts, one trajectory per goal.

    Returns the transitions flattened to batch ``[len(goals) * steps]``, trajectory by
    trajectory, with TorchRL's keys (``("next", ...)``, reward, ``done``/``terminated``/
    ``truncated``: truncated at the last step of each trajectory), the trajectory index
    at ``("collector", "traj_ids")`` and the step within it at ``"step_count"`` (``[.., 1]``,
    as TorchRL's ``StepCounter`` counts it: 0 at the first transition). The env's
    ``"success"`` flag is left out: it would go stale once a goal is relabelled or translated.

    Args:
        task: the :class:`GoalTask`.
        goals: ``[N, d]``, the goal of each trajectory.

    Keyword Args:
        steps: transitions per trajectory.
        seed: seeds starts and noise.
        noise_std, noise_fade: the controller's action noise (see ``ScriptedController``).
        settle_steps: if given, each trajectory ends ``settle_steps`` transitions after the
            first one that reaches its goal (the env's success flag), truncated there; a
            trajectory that never reaches it keeps all ``steps``. The result then has fewer
            than ``len(goals) * steps`` transitions. ``None`` (default): all ``steps``.
        progress: show a progress bar.

    Examples:
        >>> import torch
        >>> from torchrl_edas.experiments.tasks import PointMassTask
        >>> data = collect(PointMassTask(), torch.zeros(2, 2, dtype=torch.float64), steps=4)
        >>> data.batch_size, data["collector", "traj_ids"].tolist()
        (torch.Size([8]), [0, 0, 0, 0, 1, 1, 1, 1])
    """
    if goals.ndim != 2 or goals.shape[-1] != task.position_dim:
        raise ValueError(f"goals must be [N, {task.position_dim}], got {tuple(goals.shape)}")
    if settle_steps is not None and not (isinstance(settle_steps, int) and settle_steps >= 0):
        raise ValueError(
            f"settle_steps must be a non-negative integer or None, got {settle_steps!r}"
        )
    n = len(goals)
    env = GoalEnv(task, batch_size=(n,), max_steps=steps, seed=seed)
    generator = Seeds(seed).generator("data/policy")
    policy = scripted_policy(task, noise_std=noise_std, noise_fade=noise_fade, generator=generator)
    td = env.reset(TensorDict({env.goal_key: goals}, batch_size=[n]), set_state=True)
    frames, successes = [], []
    for _ in tqdm(range(steps), desc=f"collect {task.domain}", disable=not progress):
        td = env.step(policy(td))
        successes.append(td.get(("next", env.success_key)).reshape(n))
        frames.append(td.exclude(env.success_key, ("next", env.success_key)))
        td = env.step_mdp(td)
    data = torch.stack(frames, dim=1)
    data.set(TRAJ_KEY, torch.arange(n).unsqueeze(-1).expand(n, steps).clone())
    data.set(STEP_KEY, torch.arange(steps).expand(n, steps).unsqueeze(-1).clone())
    if settle_steps is None:
        return data.reshape(-1)
    success = torch.stack(successes, dim=1)
    first = torch.where(success.any(1), success.float().argmax(1), steps - 1)
    last = (first + settle_steps).clamp_max(steps - 1)
    step = torch.arange(steps).expand(n, steps)
    for key in ("done", "truncated"):
        flag = data.get(("next", key))
        flag[step == last[:, None]] = True
    return data[step <= last[:, None]]


def _cached(name: str, cache_dir: str | Path | None, build: Callable[[], TensorDict]):
    if cache_dir is None:
        return build()
    path = Path(cache_dir) / name
    if path.exists():
        problem = check_manifest(path)
        if problem is None:
            return TensorDict.load_memmap(path)
        print(f"cached dataset {path} is damaged: {problem}; building it again", file=sys.stderr)
        shutil.rmtree(path)
    # Another process may cache the same data first: then theirs is kept.
    with atomic_folder(path, keep_existing=True) as tmp:
        build().memmap_(tmp)
        write_manifest(tmp)
    return TensorDict.load_memmap(path)


def point_mass_dataset(
    num_trajectories: int = 100,
    *,
    seed: int = 0,
    steps: int = 300,
    noise_std: float = 0.5,
    settle_steps: int | None = None,
    cache_dir: str | Path | None = None,
    task: PointMassTask | None = None,
    progress: bool = False,
) -> TensorDictBase:
    """The paper's Point Mass dataset (Fig. 2a): random starts, all ending at rest at (0, 0).

    A noisy PD controller (``task.scripted_action`` plus Gaussian noise that fades near the
    goal) drives the mass from uniform random starts in the arena to the centre, which is
    the goal of every transition (``"goal"`` and ``("next", "goal")``) and the only
    terminal state of the data. Reward ``1[|next position| < 0.03]``. float64, as dm_control.

    Args:
        num_trajectories: how many trajectories.

    Keyword Args:
        seed: seeds starts and noise; the same seed gives the same data.
        steps: transitions per trajectory, 0.02 s each (how many the controller needs:
            docs/design-notes.md, "How long the scripted controllers take").
        noise_std: action noise far from the goal.
        settle_steps: end each trajectory this many steps after it first reaches the goal
            (see :func:`collect`) instead of letting it sit there until ``steps``.
        cache_dir: if given, the data is saved there with ``tensordict``'s memmap on the
            first call and loaded from there on the next ones.
        task: a configured ``PointMassTask`` (default ``PointMassTask()``).
        progress: show a progress bar.

    Returns:
        A TensorDict of batch ``[num_trajectories * steps]`` with ``"position"``,
        ``"velocity"``, ``"goal"``, ``"action"``, ``("next", ...)`` of those,
        ``("next", "reward")``, ``("next", "done"/"terminated"/"truncated")``,
        ``("collector", "traj_ids")`` and ``"step_count"``.

    Examples:
        >>> data = point_mass_dataset(3, steps=200)
        >>> data.batch_size
        torch.Size([600])
        >>> final = data["next", "position"].reshape(3, 200, 2)[:, -1]
        >>> bool((final.norm(dim=-1) < 0.03).all())
        True
    """
    task = task or PointMassTask()
    goals = task.sample_goals(num_trajectories, split="train")
    settle = "" if settle_steps is None else f"-settle{settle_steps}"
    name = (
        f"point_mass-n{num_trajectories}-s{seed}-T{steps}{settle}-noise{noise_std}-"
        f"{_task_tag(task)}"
    )
    return _cached(
        name,
        cache_dir,
        lambda: collect(
            task,
            goals,
            steps=steps,
            seed=seed,
            noise_std=noise_std,
            settle_steps=settle_steps,
            progress=progress,
        ),
    )


def noisy_point_mass_dataset(
    num_trajectories: int = 100,
    *,
    seed: int = 0,
    noise_scale: float = 0.01,
    keys: tuple[NestedKey, ...] = (("next", "position"), ("next", "velocity")),
    condition_key: NestedKey = "position",
    reward_key: NestedKey = ("next", "reward"),
    goal_key: NestedKey = "goal",
    cache_dir: str | Path | None = None,
    **kwargs,
) -> TensorDictBase:
    """The Point Mass data with uniform noise on every transition whose x > 0 (Fig. 6a).

    Noise ``U[-noise_scale, noise_scale]`` is added to ``keys`` (the next state) of the
    transitions whose ``condition_key[..., 0] > 0``; rewards are recomputed from the noisy
    next positions so they stay the task's reward. The noise is seeded by ``seed``.

    Args:
        num_trajectories: as :func:`point_mass_dataset` (further ``kwargs`` go there too).

    Keyword Args:
        noise_scale: half-width of the uniform noise (the mass moves at most 0.002 m a step).
        keys: the entries that get noise.
        condition_key: the entry whose first coordinate selects noisy transitions.
        reward_key, goal_key: where the recomputed reward goes and the goal it uses.
        cache_dir: as :func:`point_mass_dataset`.

    Examples:
        >>> clean = point_mass_dataset(2, steps=50)
        >>> noisy = noisy_point_mass_dataset(2, steps=50)
        >>> right = clean["position"][:, 0] > 0
        >>> changed = (noisy["next", "position"] != clean["next", "position"]).any(-1)
        >>> bool((changed == right).all())
        True
    """
    if noise_scale <= 0:
        raise ValueError(f"noise_scale must be > 0, got {noise_scale}")
    task = kwargs.get("task") or PointMassTask()

    def build() -> TensorDict:
        data = point_mass_dataset(num_trajectories, seed=seed, **kwargs).clone()
        noisy = data.get(condition_key)[..., 0] > 0
        generator = Seeds(seed).generator("data/noise")
        for key in keys:
            value = data.get(key)
            noise = torch.rand(value.shape, generator=generator, dtype=value.dtype) * 2 - 1
            data.set(key, torch.where(noisy.unsqueeze(-1), value + noise_scale * noise, value))
        next_position = data.get(unravel_key(("next", condition_key)))
        data.set(reward_key, task.reward(next_position, data.get(goal_key)))
        return data

    tag = "-".join(f"{k}{v}" for k, v in sorted(kwargs.items()) if k not in ("task", "progress"))
    name = f"noisy_point_mass-n{num_trajectories}-s{seed}-u{noise_scale}-{tag}-{_task_tag(task)}"
    return _cached(name, cache_dir, build)


def reacher_dataset(
    num_trajectories: int = 100,
    *,
    seed: int = 0,
    steps: int = 100,
    noise_std: float = 0.5,
    cache_dir: str | Path | None = None,
    task: ReacherTask | None = None,
    progress: bool = False,
) -> TensorDictBase:
    """The Planar Reacher (hard) dataset: each trajectory reaches its own *train* goal.

    Goals (target joint angles) are drawn from ``task.sample_goals(split="train")``, so
    the dataset's terminal states cover only the train half of the shoulder circle and test
    goals (the other half) are unseen (Fig. 5d). Starts are uniform over the shoulder circle.
    Same keys and layout as :func:`point_mass_dataset`; ``"goal"`` varies per trajectory.

    Args:
        num_trajectories: how many trajectories (and train goals).

    Keyword Args:
        seed: seeds goals, starts and noise.
        steps: transitions per trajectory (how many the controller needs:
            docs/design-notes.md, "How long the scripted controllers take").
        noise_std: action noise far from the goal.
        cache_dir: as :func:`point_mass_dataset`.
        task: a configured ``ReacherTask`` (default ``ReacherTask()``).
        progress: show a progress bar.

    Examples:
        >>> data = reacher_dataset(2, steps=100)
        >>> final = data.reshape(2, 100)[:, -1]
        >>> task = ReacherTask()
        >>> bool((task.distance(final["next", "position"], final["goal"]) < 0.1).all())
        True
    """
    task = task or ReacherTask()
    goals = task.sample_goals(
        num_trajectories, split="train", generator=Seeds(seed).generator("data/goals")
    )
    name = f"reacher-n{num_trajectories}-s{seed}-T{steps}-noise{noise_std}-{_task_tag(task)}"
    return _cached(
        name,
        cache_dir,
        lambda: collect(
            task, goals, steps=steps, seed=seed, noise_std=noise_std, progress=progress
        ),
    )


def _task_tag(task: GoalTask) -> str:
    # Different task settings must never share a cache entry.
    settings = repr((type(task).__name__, sorted(vars(task).items())))
    return hashlib.sha1(settings.encode()).hexdigest()[:10]
