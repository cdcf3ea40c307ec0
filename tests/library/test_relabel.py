"""Hindsight relabelling, alone and composed with EquivariantAugment in one replay buffer."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

from torchrl_edas import EquivariantAugment, HindsightRelabel, TranslationBounds

TRAJ, STEP = ("collector", "traj_ids"), "step_count"


class GoalReaching:
    """The sparse goal reward of the lab's tasks, without their physics: 1 within
    ``success_radius`` of the goal, the distance wrapped at 2 pi along ``periodic`` axes."""

    def __init__(self, success_radius: float, periodic: tuple[bool, bool], span, goal_span):
        self.success_radius, self.periodic = success_radius, periodic
        self.span, self.goal_span = span, goal_span

    def reward(self, achieved: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        diff = goal - achieved
        wrapped = torch.remainder(diff + math.pi, 2 * math.pi) - math.pi
        diff = torch.where(torch.tensor(self.periodic), wrapped, diff)
        near = diff.norm(dim=-1) < self.success_radius
        return near.unsqueeze(-1).to(torch.promote_types(achieved.dtype, torch.float32))


# A point mass in a 0.6 m arena, every trajectory heading for the centre (the paper's data);
# a two-joint arm whose shoulder angle wraps, each trajectory with its own goal.
POINT_MASS = GoalReaching(0.03, (False, False), span=(0.27, 0.27), goal_span=(0.0, 0.0))
REACHER = GoalReaching(0.1, (True, False), span=(math.pi, 2.5), goal_span=(math.pi, 2.0))


def goal_dataset(task: GoalReaching, trajectories: int, steps: int, *, seed: int = 0):
    """Offline goal-reaching data laid out like the lab's (trajectory by trajectory, TorchRL's
    keys, float64): a damped 2-D point driven from uniform random starts towards its goal by
    a noisy, saturated proportional controller, slowly enough that most trajectories are
    still on their way after ``steps`` (no achieved state repeats)."""
    f64 = torch.float64
    g = torch.Generator().manual_seed(seed)
    span, goal_span = torch.tensor(task.span, dtype=f64), torch.tensor(task.goal_span, dtype=f64)
    p = (torch.rand(trajectories, 2, generator=g, dtype=f64) * 2 - 1) * span
    goal = (torch.rand(trajectories, 2, generator=g, dtype=f64) * 2 - 1) * goal_span
    v = torch.zeros_like(p)
    rows = []
    for _ in range(steps):
        noise = 0.5 * torch.randn(trajectories, 2, generator=g, dtype=f64)
        a = (3 * (goal - p) / span + noise).clamp(-1, 1)
        v_next = 0.8 * v + 0.2 * 0.005 * span * a
        p_next = p + v_next
        rows.append((p, v, a, p_next, v_next))
        p, v = p_next, v_next
    position, velocity, action, next_position, next_velocity = (
        torch.stack(x, 1).reshape(trajectories * steps, 2) for x in zip(*rows)
    )
    n = trajectories * steps
    goal = goal.repeat_interleave(steps, 0)
    last = (torch.arange(n) % steps == steps - 1).unsqueeze(-1)
    no = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {
            "position": position,
            "velocity": velocity,
            "goal": goal,
            "action": action,
            "done": no,
            "terminated": no,
            "truncated": no,
            "next": {
                "position": next_position,
                "velocity": next_velocity,
                "goal": goal,
                "reward": task.reward(next_position, goal),
                "done": last,
                "terminated": no,
                "truncated": last,
            },
            TRAJ: torch.arange(trajectories).repeat_interleave(steps),
            STEP: torch.arange(steps).repeat(trajectories).unsqueeze(-1),
        },
        batch_size=[n],
    )


@pytest.fixture(scope="module")
def pm_data():
    return goal_dataset(POINT_MASS, 10, 120)


def _buffer(data, *transforms, batch_size=256, sampler=None):
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(len(data)), batch_size=batch_size, sampler=sampler
    )
    rb.extend(data)
    for transform in transforms:
        rb.append_transform(transform)
    return rb


def _raw_rows(data, batch):
    """The storage rows of the sampled elements, found by (trajectory, step)."""
    steps = int(data[STEP].max()) + 1
    key = data[TRAJ] * steps + data[STEP].squeeze(-1)
    where = torch.empty(int(key.max()) + 1, dtype=torch.long)
    where[key] = torch.arange(len(data))
    return data[where[batch[TRAJ] * steps + batch[STEP].squeeze(-1)]]


@pytest.mark.parametrize("strategy", ["future", "final", "episode", "random"])
def test_relabelled_goals_are_achieved_states(pm_data, strategy):
    task = POINT_MASS
    relabel = HindsightRelabel(
        pm_data, reward_fn=task.reward, ratio=0.5, strategy=strategy,
        generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    batch = _buffer(pm_data, relabel).sample()
    raw = _raw_rows(pm_data, batch)
    mask = relabel.last_relabelled
    assert 0.35 < mask.float().mean() < 0.65
    assert torch.equal(batch["goal"][~mask], raw["goal"][~mask])
    assert torch.equal(batch["next", "reward"][~mask], raw["next", "reward"][~mask])
    assert torch.equal(batch["next", "goal"], batch["goal"])
    torch.testing.assert_close(
        batch["next", "reward"], task.reward(batch["next", "position"], batch["goal"])
    )
    # every new goal is some achieved next state: of the same trajectory, at or after the step
    achieved = pm_data["next", "position"]
    hits = (batch["goal"][mask][:, None] == achieved[None]).all(-1)
    assert hits.any(-1).all()
    if strategy == "random":
        return
    rows = hits.float().argmax(-1)
    assert torch.equal(pm_data[TRAJ][rows], batch[TRAJ][mask])
    new_step, step = pm_data[STEP][rows], batch[STEP][mask]
    if strategy == "future":
        assert (new_step >= step).all() and (new_step > step).any()
    if strategy == "final":
        assert (new_step == 119).all()


def test_ratio_zero_and_one(pm_data):
    task = POINT_MASS
    for ratio in (0.0, 1.0):
        relabel = HindsightRelabel(pm_data, reward_fn=task.reward, ratio=ratio)
        batch = _buffer(pm_data, relabel).sample()
        assert bool(relabel.last_relabelled.all()) == (ratio == 1.0)
        assert bool(relabel.last_relabelled.any()) == (ratio == 1.0)
    # relabelling reaches goals the data never had: with "future", most goals are off-centre
    assert (batch["goal"].norm(dim=-1) > task.success_radius).float().mean() > 0.2


def test_relabel_with_slice_sampler(pm_data):
    task = POINT_MASS
    relabel = HindsightRelabel(pm_data, reward_fn=task.reward, ratio=1.0, strategy="final")
    sampler = SliceSampler(slice_len=20, traj_key=TRAJ)
    batch = _buffer(pm_data, relabel, batch_size=60, sampler=sampler).sample()
    final = pm_data.reshape(10, 120)["next", "position"][:, -1]
    torch.testing.assert_close(batch["goal"], final[batch[TRAJ]])


@pytest.mark.parametrize(
    ("task", "make"),
    [
        (POINT_MASS, lambda: goal_dataset(POINT_MASS, 10, 120)),
        (REACHER, lambda: goal_dataset(REACHER, 10, 60)),
    ],
    ids=["point_mass", "reacher"],
)
def test_relabel_then_augment_stays_consistent(task, make):
    """HER then EDAS in one buffer: goal - state is untouched by the translation, and the
    reward is the task's reward on every sample, relabelled or not."""
    data = make()
    # arena-sized for the point mass; the reacher's shoulder only, over the full circle
    high = [math.pi, 0.0] if task.periodic[0] else [0.3, 0.3]
    bounds = TranslationBounds(
        {"position": ([-h for h in high], high), "velocity": ([0.0] * 2, [0.0] * 2)}
    )
    relabel = HindsightRelabel(
        data, reward_fn=task.reward, ratio=0.5, generator=torch.Generator().manual_seed(1)
    )
    augment = EquivariantAugment(
        bounds, goal_keys={"goal": "position"}, generator=torch.Generator().manual_seed(2)
    )
    rb = _buffer(data, relabel, augment, batch_size=512)
    for _ in range(3):
        batch = rb.sample()
        raw = _raw_rows(data, batch)
        u = batch["edas", "offset", "position"]
        mask = relabel.last_relabelled
        assert mask.any() and (~mask).any() and (u[:, 0] != 0).all()
        # the state was translated, and the (relabelled) goal moved with it
        torch.testing.assert_close(batch["position"] - u, raw["position"])
        # untranslated, each goal is the data's goal or a later achieved state of the same
        # trajectory: goal - state is what it was before the translation
        goal_before = batch["goal"] - u
        torch.testing.assert_close(goal_before[~mask], raw["goal"][~mask])
        achieved = data["next", "position"]
        close = (goal_before[mask][:, None] - achieved[None]).abs().amax(-1) < 1e-9
        rows = close.float().argmax(-1)
        assert close.any(-1).all()
        assert torch.equal(data[TRAJ][rows], batch[TRAJ][mask])
        assert (data[STEP][rows] >= batch[STEP][mask]).all()
        torch.testing.assert_close(batch["next", "goal"], batch["goal"])
        # the reward is the task's, before and after the translation, on every sample
        expected = task.reward(batch["next", "position"], batch["goal"])
        assert torch.equal(batch["next", "reward"], expected)
        assert torch.equal(expected, task.reward(raw["next", "position"], goal_before))
        # the storage keeps the raw data
        assert torch.equal(rb.storage[:]["goal"], data["goal"])


@settings(max_examples=20, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 6), min_size=1, max_size=5),
    ratio=st.floats(0.0, 1.0),
    strategy=st.sampled_from(["future", "final", "episode"]),
    seed=st.integers(0, 2**16),
)
def test_future_goals_stay_in_their_trajectory(lengths, ratio, strategy, seed):
    """Any layout of trajectories (shuffled rows too): goals come from the same trajectory."""
    traj = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    step = torch.cat([torch.arange(n) for n in lengths])
    perm = torch.randperm(len(traj), generator=torch.Generator().manual_seed(seed))
    traj, step = traj[perm], step[perm]
    # achieved next state encodes (trajectory, step), so a goal tells where it came from
    achieved = torch.stack([traj, step], -1).double()
    data = TensorDict(
        {
            "goal": torch.full((len(traj), 2), -1.0, dtype=torch.float64),
            "position": achieved - 0.5,
            "next": {"position": achieved, "reward": torch.zeros(len(traj), 1)},
            TRAJ: traj,
            STEP: step.unsqueeze(-1),
        },
        batch_size=[len(traj)],
    )

    def reward_fn(a, g):
        return (a == g).all(-1, keepdim=True).float()

    relabel = HindsightRelabel(
        data, reward_fn=reward_fn, ratio=ratio, strategy=strategy,
        generator=torch.Generator().manual_seed(seed),
    )  # fmt: skip
    out = relabel(data.clone())
    mask = relabel.last_relabelled
    goal = out["goal"][mask]
    assert torch.equal(goal[:, 0], data[TRAJ][mask].double())
    last = torch.tensor(lengths)[data[TRAJ][mask]] - 1
    if strategy == "future":
        assert (goal[:, 1] >= data[STEP][mask].squeeze(-1)).all()
    if strategy == "final":
        assert torch.equal(goal[:, 1].long(), last)
    assert (goal[:, 1] <= last).all()
    assert torch.equal(out["goal"][~mask], data["goal"][~mask])


def test_validation(pm_data):
    task = POINT_MASS
    with pytest.raises(ValueError, match="ratio"):
        HindsightRelabel(pm_data, reward_fn=task.reward, ratio=1.5)
    with pytest.raises(ValueError, match="strategy"):
        HindsightRelabel(pm_data, reward_fn=task.reward, strategy="past")
    with pytest.raises(KeyError, match="step_count"):
        HindsightRelabel(pm_data.exclude(STEP), reward_fn=task.reward)
    broken = pm_data.clone()
    broken[STEP][5] = 0
    with pytest.raises(ValueError, match=r"steps 0\.\.L-1"):
        HindsightRelabel(broken, reward_fn=task.reward)
    relabel = HindsightRelabel(pm_data[:100], reward_fn=task.reward)
    with pytest.raises(ValueError, match="not in source"):
        relabel(pm_data[200:210].clone())
    with pytest.raises(KeyError, match="traj_ids"):
        relabel(pm_data[:5].exclude(TRAJ))
