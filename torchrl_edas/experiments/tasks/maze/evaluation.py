"""Evaluation on a Point Maze: :class:`MazeEvaluator` and the splits the examples report.

:class:`MazeEvaluator` runs TorchRL policies through TorchRL's ``GymWrapper`` of the env and
satisfies the :class:`~torchrl_edas.experiments.evaluation.GoalEvaluator` protocol (so
:func:`~torchrl_edas.experiments.evaluation.evaluate_splits` takes it);
:func:`maze_split_evaluators` builds the train and test goal splits, and
:func:`ogbench_task_evaluator` OGBench's own five evaluation tasks.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import DoubleToFloat, GymWrapper, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_edas.experiments.seeds import Seeds
from torchrl_edas.experiments.tasks.episodes import summarize_episodes
from torchrl_edas.experiments.tasks.maze.task import MazeTask, maze_expert_policy
from torchrl_edas.utils import make_generator

__all__ = ["MazeEvaluator", "maze_split_evaluators", "ogbench_task_evaluator"]


class _FixedReset(gym.Wrapper):
    """Resets its env to a set ``start`` state and ``goal``; OGBench's observation becomes
    Gymnasium's dict (``observation``, ``achieved_goal``, ``desired_goal``)."""

    def __init__(self, env: gym.Env, task: MazeTask) -> None:
        super().__init__(env)
        self.task = task
        self.start = np.zeros(task.observation_dim)
        self.goal = np.zeros(2)
        box = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.observation_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Box(
                    -np.inf, np.inf, shape=(task.observation_dim,), dtype=np.float64
                ),
                "achieved_goal": box,
                "desired_goal": box,
            }
        )

    def _dict(self, observation: np.ndarray) -> dict:
        observation = np.asarray(observation, dtype=np.float64)
        return {
            "observation": observation.copy(),
            "achieved_goal": observation[:2].copy(),
            "desired_goal": self.goal.copy(),
        }

    def reset(self, *, seed=None, options=None):
        unwrapped = self.env.unwrapped
        if self.task.backend == "gymnasium":
            _, info = self.env.reset(seed=seed)
            unwrapped.goal = self.goal.copy()
            unwrapped.update_target_site_pos()
            unwrapped.point_env.set_state(self.start[:2].copy(), self.start[2:].copy())
        else:
            # OGBench draws its reset noise from numpy's global generator: it is put back.
            state = np.random.get_state()  # noqa: NPY002
            try:
                _, info = self.env.reset(seed=seed)
            finally:
                np.random.set_state(state)  # noqa: NPY002
            unwrapped.set_goal(goal_xy=self.goal.copy())
            unwrapped.set_xy(self.start[:2].copy())
        return self._dict(self.start), info

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        if self.task.backend == "ogbench":
            observation = self._dict(observation)
        else:
            observation = self._dict(observation["observation"])
        return observation, reward, terminated, truncated, info


class MazeEvaluator:
    """Runs policies on fixed (start, goal) pairs through TorchRL's ``GymWrapper`` of the env.

    The episodes run ``num_envs`` at a time in a gymnasium ``SyncVectorEnv`` (autoreset
    off) wrapped by TorchRL's ``GymWrapper``, each sub-env reset to its episode's start and
    goal, ``steps`` steps long, with deterministic actions (``ExplorationType.DETERMINISTIC``)
    and no gradients. The policy reads ``"observation"`` and ``"desired_goal"`` (also
    ``"achieved_goal"``) and writes ``"action"``. Gymnasium's envs run as registered
    (continuing task: the goal stays put once reached); OGBench's with
    ``terminate_at_goal=False``, so every episode runs all its steps; the time limit is one
    past ``steps`` so that no sub-env is done, hence reset, inside a rollout.

    Metrics, per episode then averaged, as the
    :class:`~torchrl_edas.experiments.evaluation.GoalEvaluator` protocol has them:

    - success (``success_definition = "any"``): ``success_any``, the goal was reached,
      within ``task.success_radius``, at some step (Gymnasium's ``info["success"]`` at any
      step; OGBench's success, which ends its episodes there); ``success_final``, at the
      last step, is reported too;
    - normalized return: ``min(1, R / R_ref)``, ``R`` the sum of :meth:`MazeTask.reward`
      over the episode and ``R_ref`` that of the noise-free expert from the same start to
      the same goal (computed once, here; a goal the expert never reaches is an error).

    Args:
        task: the :class:`MazeTask`.
        goals: ``[B, 2]`` goals.
        starts: ``[B, obs_dim]`` start states (default: ``task.sample_starts(B,
            region="all")``, seeded by ``seed``).

    Keyword Args:
        steps: episode length (default: the env's).
        seed: seeds the default starts.
        num_envs: sub-envs run side by side (default ``min(B, 25)``); each costs a MuJoCo
            model compilation (~0.1 s) once.
        dtype: observation dtype the policy sees (float32 for most networks).

    Examples:
        >>> task = MazeTask("PointMaze_Open-v3")
        >>> goals = task.sample_goals(2, split="test", generator=torch.Generator().manual_seed(0))
        >>> evaluator = MazeEvaluator(task, goals, steps=100)
        >>> result = evaluator(maze_expert_policy(task))
        >>> result["success_rate"], result["normalized_return"]
        (1.0, 1.0)
    """

    def __init__(
        self,
        task: MazeTask,
        goals: torch.Tensor,
        starts: torch.Tensor | None = None,
        *,
        steps: int | None = None,
        seed: int = 0,
        num_envs: int | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        goals = torch.as_tensor(goals, dtype=torch.float64)
        if goals.ndim != 2 or goals.shape[-1] != 2 or len(goals) == 0:
            raise ValueError(f"goals must be [B>0, 2], got {tuple(goals.shape)}")
        n = len(goals)
        if starts is None:
            starts = task.sample_starts(n, region="all", generator=make_generator(seed=seed))
        starts = torch.as_tensor(starts, dtype=torch.float64)
        if starts.shape != (n, task.observation_dim):
            raise ValueError(
                f"starts must be [{n}, {task.observation_dim}] like goals ({n} of them) for "
                f"{task.env_id!r}, got {tuple(starts.shape)}"
            )
        steps = task.max_episode_steps if steps is None else steps
        if not (isinstance(steps, int) and steps > 0):
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
        num_envs = min(n, 25) if num_envs is None else num_envs
        if not (isinstance(num_envs, int) and num_envs > 0):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.task, self.goals, self.starts, self.steps = task, goals, starts, steps
        self.initial = TensorDict(
            {"observation": starts, "desired_goal": goals}, batch_size=[n]
        ).to(dtype)
        num_envs = min(num_envs, n)
        kwargs = {"max_episode_steps": steps + 1}
        if task.backend == "ogbench":
            kwargs["terminate_at_goal"] = False
        self._vector = gym.vector.SyncVectorEnv(
            [lambda: _FixedReset(task.make_env(**kwargs), task) for _ in range(num_envs)],
            autoreset_mode=gym.vector.AutoresetMode.DISABLED,
        )
        self.env = GymWrapper(self._vector)
        if dtype != torch.float64:
            self.env = TransformedEnv(self.env, DoubleToFloat())
        self.reference_return = self._run(maze_expert_policy(task))["return"]
        unreachable = (self.reference_return <= 0).nonzero().squeeze(-1)
        if len(unreachable):
            i = unreachable[0].item()
            raise ValueError(
                f"the expert never reaches the goal of episodes {unreachable.tolist()} (e.g. "
                f"episode {i}: start {starts[i].tolist()}, goal {goals[i].tolist()}) within "
                f"{steps} steps"
            )

    success_definition = "any"
    """The headline success: the goal reached at some step, as both mazes' benchmarks count."""

    @property
    def start_distance(self) -> torch.Tensor:
        """float64 ``[B]``: each episode's distance from its start position to its goal."""
        return self.task.distance(self.starts[:, :2], self.goals)

    def _run(self, policy) -> dict[str, torch.Tensor]:
        n, width = len(self.goals), self._vector.num_envs
        returns, reached_any, reached_last, distances = [], [], [], []
        for first in range(0, n, width):
            # A short last batch repeats its last episode in the spare sub-envs.
            episodes = [min(first + i, n - 1) for i in range(width)]
            for env, i in zip(self._vector.envs, episodes, strict=True):
                env.start, env.goal = self.starts[i].numpy(), self.goals[i].numpy()
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                rollout = self.env.rollout(
                    self.steps, policy, auto_reset=True, break_when_any_done=False
                )
            keep = min(width, n - first)
            reached = rollout["next", "achieved_goal"][:keep].to(torch.float64)
            goal = rollout["next", "desired_goal"][:keep].to(torch.float64)
            reward = self.task.reward(reached, goal).squeeze(-1)
            returns.append(reward.sum(-1))
            reached_any.append(reward.amax(-1) > 0)
            reached_last.append(reward[:, -1] > 0)
            distances.append(self.task.distance(reached[:, -1], goal[:, -1]))
        return {
            "return": torch.cat(returns),
            "success_final": torch.cat(reached_last),
            "success_any": torch.cat(reached_any),
            "final_distance": torch.cat(distances),
        }

    def __call__(self, policy) -> dict:
        """Runs ``policy`` (a TensorDictModule, or any ``td -> td`` writing ``"action"``).

        Returns:
            :func:`~torchrl_edas.experiments.tasks.episodes.summarize_episodes`' result:
            ``success_rate`` (here ``success_any_rate``), ``success_final_rate``,
            ``success_any_rate``, ``normalized_return`` and ``episodes`` (batch ``[B]``:
            ``success``, ``success_final``, ``success_any``, ``return``,
            ``reference_return``, ``normalized_return``, ``final_distance``).
        """
        run = self._run(policy)
        return summarize_episodes(run, self.reference_return, success=self.success_definition)

    def close(self) -> None:
        """Closes the sub-envs."""
        self.env.close()


def _starts_away_from(
    task: MazeTask, goals: torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """Uniform starts over the free cells, redrawn where one falls in its goal's cell."""
    starts = task.sample_starts(len(goals), region="all", generator=generator)
    same = (task.xy_to_cell(starts[:, :2]) == task.xy_to_cell(goals)).all(-1)
    while same.any():
        starts[same] = task.sample_starts(int(same.sum()), region="all", generator=generator)
        same = (task.xy_to_cell(starts[:, :2]) == task.xy_to_cell(goals)).all(-1)
    return starts


def maze_split_evaluators(
    task: MazeTask,
    *,
    episodes: int,
    steps: int | None = None,
    seed: int = 0,
    num_envs: int | None = None,
) -> dict[str, MazeEvaluator]:
    """``{"train": MazeEvaluator, "test": MazeEvaluator}``: ``episodes`` seeded goals each.

    Train goals are drawn in the train goal cells, test goals in the test goal cells, both
    as the env draws them (a cell's centre plus its uniform noise); starts are uniform over
    all free cells, redrawn where one falls in its own goal's cell.

    Examples:
        >>> task = MazeTask("PointMaze_UMaze-v3")
        >>> evaluators = maze_split_evaluators(task, episodes=2, steps=150)
        >>> {split: e.reference_return.gt(0).all().item() for split, e in evaluators.items()}
        {'train': True, 'test': True}
    """
    out = {}
    for split in ("train", "test"):
        generator = Seeds(seed).generator(f"eval/goals/{split}")
        goals = task.sample_goals(episodes, split=split, generator=generator)
        starts = _starts_away_from(task, goals, generator)
        out[split] = MazeEvaluator(task, goals, starts, steps=steps, num_envs=num_envs)
    return out


def ogbench_task_evaluator(
    task: MazeTask,
    *,
    episodes_per_task: int = 1,
    steps: int | None = None,
    seed: int = 0,
    num_envs: int | None = None,
) -> MazeEvaluator:
    """A :class:`MazeEvaluator` of OGBench's evaluation tasks (5 per maze), in task order.

    Episode ``k * episodes_per_task + j`` is the ``j``-th of task ``k + 1``: OGBench's start
    and goal cells (``task.tasks``), each cell centre plus OGBench's uniform noise (+-1 in
    its 4-unit cells), seeded here instead of by numpy's global generator. Success as
    OGBench counts it: within its goal radius (1.0) at some step, in 1000 steps by default.

    Examples:
        >>> task = MazeTask("pointmaze-medium-navigate-v0")
        >>> evaluator = ogbench_task_evaluator(task, steps=400)
        >>> evaluator(maze_expert_policy(task))["success_rate"]
        1.0
    """
    if task.backend != "ogbench":
        raise ValueError(f"{task.env_id!r} is no OGBench env: it has no evaluation tasks")
    generator = make_generator(seed=seed)
    cells = task.tasks.repeat_interleave(episodes_per_task, dim=0)  # [B, 2 (start, goal), 2]

    def noisy(cell: torch.Tensor) -> torch.Tensor:
        noise = torch.rand(cell.shape, generator=generator, dtype=torch.float64) * 2 - 1
        return task.cell_to_xy(cell) + task.goal_noise * noise

    starts, goals = noisy(cells[:, 0]), noisy(cells[:, 1])
    return MazeEvaluator(task, goals, starts, steps=steps, num_envs=num_envs)
