"""Point Mass with its data in one half of the arena: does a mirror carry a policy across?

The train starts lie in ``x >= margin`` and the train goal is a point of that half (by
default ``(0.15, 0)``); the test episodes are the train ones mirrored, ``x -> -x``. No
transition of the data reaches the test half (up to the controller's noise), so only an
augmentation that maps the data there (the mirror, or a translation by ``-0.3`` in ``x``)
can help a policy reach the test goal.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_edas.experiments.evaluation import GoalEnvEvaluator
from torchrl_edas.experiments.seeds import Seeds, make_generator
from torchrl_edas.experiments.tasks.datasets import collect
from torchrl_edas.experiments.tasks.point_mass import PointMassTask

__all__ = ["HalfArenaPointMass", "half_arena_dataset", "mirrored_evaluators"]


class HalfArenaPointMass(PointMassTask):
    """Point Mass whose train starts lie in ``x >= margin`` and whose train goal is one point
    of that half, ``train_goal`` (the example's task asks for one train goal, the arena's
    centre, too); test episodes are the train ones mirrored (:func:`mirrored_evaluators`).
    ``train_goal=None`` draws a train goal per episode, uniform in ``x >= margin`` (harder: a
    goal-conditioned policy over a half-plane of goals), the test goals their mirror half.

    Examples:
        >>> task = HalfArenaPointMass()
        >>> g = torch.Generator().manual_seed(0)
        >>> task.sample_goals(2, generator=g).tolist(), task.sample_goals(1, split="test").tolist()
        ([[0.15, 0.0], [0.15, 0.0]], [[-0.15, 0.0]])
        >>> spread = HalfArenaPointMass(train_goal=None)
        >>> train = spread.sample_goals(50, generator=g)
        >>> test = spread.sample_goals(50, split="test")
        >>> bool((train[:, 0] >= 0.05).all()), bool((test[:, 0] <= -0.05).all())
        (True, True)
        >>> bool((task.sample_starts(50, generator=g)[0][:, 0] >= 0.05).all())
        True
    """

    def __init__(
        self,
        *,
        margin: float = 0.05,
        train_goal: tuple[float, float] | None = (0.15, 0.0),
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if not 0 <= margin < self.goal_range:
            raise ValueError(f"margin must be in [0, goal_range={self.goal_range}), got {margin}")
        if train_goal is not None and not (
            len(train_goal) == 2
            and margin <= train_goal[0] <= self.goal_range
            and abs(train_goal[1]) <= self.goal_range
        ):
            raise ValueError(
                f"train_goal must be (x, y) with {margin} <= x <= {self.goal_range} and "
                f"|y| <= {self.goal_range}, got {train_goal}"
            )
        self.margin, self.train_goal = margin, train_goal

    def sample_starts(self, n, *, generator=None):
        r = self.start_range
        position = self._uniform([self.margin, -r], [r, r], n, generator)
        return position, torch.zeros_like(position)

    def sample_goals(self, n, *, split="train", generator=None):
        """The train goal (or goals uniform in ``x >= margin``), test goals their mirror."""
        self._check_split(split)
        g = self.goal_range
        if self.train_goal is not None:
            goals = torch.tensor([self.train_goal], dtype=torch.float64).expand(n, 2).clone()
        else:
            goals = self._uniform([self.margin, -g], [g, g], n, generator)
        if split != "train":
            goals[:, 0] = -goals[:, 0]
        return goals


def half_arena_dataset(
    num_trajectories: int = 100,
    *,
    seed: int = 0,
    steps: int = 300,
    noise_std: float = 0.5,
    task: HalfArenaPointMass | None = None,
    progress: bool = False,
) -> TensorDictBase:
    """Noisy scripted trajectories from right-half starts to right-half goals (each its own).

    The layout of :func:`~torchrl_edas.experiments.tasks.datasets.point_mass_dataset`.

    Examples:
        >>> data = half_arena_dataset(3, steps=200)
        >>> final = data["next", "position"].reshape(3, 200, 2)[:, -1]
        >>> bool((final[:, 0] > 0).all()), data.batch_size
        (True, torch.Size([600]))
    """
    task = task or HalfArenaPointMass()
    goals = task.sample_goals(
        num_trajectories, split="train", generator=Seeds(seed).generator("data/goals")
    )
    return collect(task, goals, steps=steps, seed=seed, noise_std=noise_std, progress=progress)


def mirrored_evaluators(
    task: HalfArenaPointMass, *, episodes: int, steps: int, seed: int
) -> dict[str, GoalEnvEvaluator]:
    """``{"train": ..., "test": ...}``: test episode ``i`` is train episode ``i`` mirrored
    (start and goal with ``x -> -x``), so both splits ask for the same journeys and a test
    success below the train one is what the mirror did not carry across. (The lab's matched
    starts translate the train displacement to the test goal, which leaves the arena here:
    the train goals are not at its centre.)

    Examples:
        >>> evaluators = mirrored_evaluators(HalfArenaPointMass(), episodes=4, steps=200, seed=0)
        >>> train, test = (evaluators[s].initial for s in ("train", "test"))
        >>> torch.equal(test["position"][:, 0], -train["position"][:, 0])
        True
        >>> torch.equal(test["goal"][:, 1], train["goal"][:, 1])
        True
    """
    seeds = Seeds(seed)
    goals = task.sample_goals(episodes, generator=seeds.generator("eval/goals/train"))
    train_seed, test_seed = seeds.child("eval/train"), seeds.child("eval/test")
    position, velocity = task.sample_starts(episodes, generator=make_generator(seed=train_seed))
    flip = torch.tensor([-1.0, 1.0])
    return {
        "train": GoalEnvEvaluator(
            task, goals, starts=(position, velocity), steps=steps, seed=train_seed
        ),
        "test": GoalEnvEvaluator(
            task,
            goals * flip,
            starts=(position * flip, velocity * flip),
            steps=steps,
            seed=test_seed,
        ),
    }
