"""Goal-conditioned tasks, their physics, envs and datasets."""

import math

import numpy as np
import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict
from torchrl.envs import DMControlEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_edas.experiments.tasks import (
    BatchedPhysics,
    GoalConditioning,
    GoalEnv,
    PointMassTask,
    ReacherTask,
    noisy_point_mass_dataset,
    point_mass_dataset,
    reacher_dataset,
    scripted_policy,
)

TASKS = [PointMassTask(), ReacherTask()]


@pytest.fixture(scope="module")
def pm_data():
    return point_mass_dataset(100, seed=0)


@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.domain)
def test_physics_matches_dmcontrol_env(task):
    """Our batched stepping reproduces TorchRL's DMControlEnv step for step."""
    env = DMControlEnv(task.domain, task.task)
    td = env.reset()
    physics = BatchedPhysics(task.domain, task.task, batch=2)
    qpos = td["position"].numpy()[None].repeat(2, 0)
    physics.set_state(qpos, td["velocity"].numpy()[None].repeat(2, 0))
    rng = np.random.default_rng(0)
    for _ in range(50):
        action = rng.uniform(-1, 1, task.action_dim)
        td = env.step(td.set("action", torch.as_tensor(action)))["next"]
        qpos, qvel = physics.step(np.stack([action, action]))
        np.testing.assert_allclose(qpos[0], td["position"].numpy(), atol=1e-12)
        np.testing.assert_allclose(qvel[1], td["velocity"].numpy(), atol=1e-12)


@pytest.mark.parametrize("batch_size", [(), (4,)])
@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.domain)
def test_env_specs(task, batch_size):
    check_env_specs(GoalEnv(task, batch_size=batch_size, max_steps=7, seed=0))


def test_env_reset_honours_given_start_and_goal():
    task = PointMassTask()
    env = GoalEnv(task, batch_size=(2,), seed=0)
    given = env.reset().empty()
    given["position"] = torch.tensor([[0.1, -0.2], [0.0, 0.05]], dtype=torch.float64)
    given["velocity"] = torch.zeros(2, 2, dtype=torch.float64)
    given["goal"] = torch.tensor([[0.2, 0.2], [-0.1, 0.0]], dtype=torch.float64)
    td = env.reset(given, set_state=True)
    torch.testing.assert_close(td["position"], given["position"])
    torch.testing.assert_close(td["goal"], given["goal"])
    td = env.step(td.set("action", torch.zeros(2, 2, dtype=torch.float64)))
    torch.testing.assert_close(td["next", "goal"], given["goal"])


def test_env_rejects_bad_goal_sampler():
    env = GoalEnv(
        PointMassTask(), batch_size=(2,), goal_sampler=lambda n, generator: torch.zeros(n, 3)
    )
    with pytest.raises(ValueError, match="goals must be"):
        env.reset()


def test_env_rejects_bad_action_shape():
    env = GoalEnv(PointMassTask(), batch_size=(2,), seed=0)
    td = env.reset().set("action", torch.zeros(2, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="action"):
        env.step(td)


def test_point_mass_dataset_layout(pm_data):
    task = PointMassTask()
    assert pm_data.batch_size == (100 * 300,)
    traj = pm_data["collector", "traj_ids"]
    assert traj.dtype == torch.int64 and torch.equal(traj.unique(), torch.arange(100))
    by_traj = pm_data.reshape(100, 300)
    # one trajectory per row: next state of step t is the state of step t + 1
    torch.testing.assert_close(by_traj["next", "position"][:, :-1], by_traj["position"][:, 1:])
    done = by_traj["next", "done"].squeeze(-1)
    assert done[:, -1].all() and not done[:, :-1].any()
    assert not pm_data["next", "terminated"].any()
    assert (pm_data["goal"] == 0).all() and (pm_data["next", "goal"] == 0).all()
    expected = task.reward(pm_data["next", "position"], pm_data["goal"])
    torch.testing.assert_close(pm_data["next", "reward"], expected)
    for key in ["position", "velocity", "goal", "action", ("next", "position")]:
        assert pm_data[key].dtype == torch.float64, key
    assert pm_data["action"].abs().max() <= 1


def test_point_mass_dataset_ends_at_rest_at_centre(pm_data):
    task = PointMassTask()
    final = pm_data.reshape(100, 300)[:, -1]["next"]
    assert (final["position"].norm(dim=-1) < task.success_radius).all()
    assert final["velocity"].norm(dim=-1).max() < 1e-3
    starts = pm_data.reshape(100, 300)[:, 0]["position"]
    # random starts cover the arena, not just the centre
    assert (starts.abs().max(0).values > 0.2).all() and starts.std(0).min() > 0.1


def test_point_mass_dataset_is_seeded_and_cached(tmp_path, pm_data):
    small = point_mass_dataset(3, seed=1, steps=20, cache_dir=tmp_path)
    again = point_mass_dataset(3, seed=1, steps=20, cache_dir=tmp_path)
    assert isinstance(again["position"], MemoryMappedTensor)
    assert len(list(tmp_path.iterdir())) == 1
    assert (again == small).all()
    other = point_mass_dataset(3, seed=2, steps=20, cache_dir=tmp_path)
    assert not torch.equal(other["position"], small["position"])
    assert len(list(tmp_path.iterdir())) == 2
    assert torch.equal(point_mass_dataset(100, seed=0)["action"], pm_data["action"])


def test_settle_steps_end_each_trajectory_after_it_reaches_the_goal(pm_data, tmp_path):
    settle, task = 30, PointMassTask()
    short = point_mass_dataset(100, seed=0, settle_steps=settle, cache_dir=tmp_path)
    full = pm_data.reshape(100, 300)
    ids, steps = short["collector", "traj_ids"], short["step_count"].squeeze(-1)
    reached = (full["next", "position"].norm(dim=-1) < task.success_radius).float().argmax(1)
    assert torch.equal(torch.bincount(ids), (reached + settle + 1).clamp_max(300))
    for i in (0, 50, 99):  # a prefix of the full trajectory, counted from 0, truncated last
        mine = short[ids == i]
        assert torch.equal(steps[ids == i], torch.arange(len(mine)))
        assert (mine["action"] == full[i, : len(mine)]["action"]).all()
        truncated = mine["next", "truncated"].squeeze(-1)
        assert truncated[-1] and not truncated[:-1].any() and (mine["next", "done"][-1]).all()
        assert not mine["next", "terminated"].any()
    assert (
        len(list(tmp_path.iterdir())) == 1
        and point_mass_dataset(100, seed=0, settle_steps=settle, cache_dir=tmp_path).batch_size
        == short.batch_size
    )
    with pytest.raises(ValueError, match="settle_steps"):
        point_mass_dataset(2, steps=5, settle_steps=-1)


def test_noisy_point_mass_dataset(pm_data):
    scale = 0.01
    noisy = noisy_point_mass_dataset(100, seed=0, noise_scale=scale)
    right = pm_data["position"][:, 0] > 0
    delta = noisy["next", "position"] - pm_data["next", "position"]
    assert (delta[~right] == 0).all() and (delta[right] != 0).all()
    assert delta.abs().max() <= scale
    assert (noisy["position"] == pm_data["position"]).all()
    expected = PointMassTask().reward(noisy["next", "position"], noisy["goal"])
    torch.testing.assert_close(noisy["next", "reward"], expected)


def test_reacher_dataset_reaches_train_goals_only():
    task = ReacherTask()
    data = reacher_dataset(40, seed=0).reshape(40, 100)
    goals = data["goal"][:, 0]
    assert (data["goal"] == goals.unsqueeze(1)).all()  # one goal per trajectory
    low, high = task.train_shoulder
    assert ((goals[:, 0] >= low) & (goals[:, 0] < high)).all()
    final = data[:, -1]["next"]
    assert (task.distance(final["position"], final["goal"]) < task.success_radius).all()
    # the terminal shoulder angles (mod 2 pi) stay in the train half circle: test goals unseen
    shoulder = torch.remainder(final["position"][:, 0] + math.pi, 2 * math.pi) - math.pi
    test = task.sample_goals(200, split="test", generator=torch.Generator().manual_seed(1))
    gap = task.distance(
        torch.stack([shoulder, final["position"][:, 1]], -1)[:, None], test[None]
    ).min()
    assert gap > 0.0 and (test[:, 0].cos() <= 1e-9).all()
    starts = data[:, 0]["position"][:, 0]
    assert (starts.cos() < 0).any() and (starts.cos() > 0).any()


@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.domain)
def test_goal_translation_leaves_reward_unchanged(task):
    """The goal lives in joint coordinates: translating both keeps their distance."""
    g = torch.Generator().manual_seed(0)
    position, _ = task.sample_starts(64, generator=g)
    goal = task.sample_goals(64, split="test", generator=g)
    shift = torch.randn(64, task.position_dim, generator=g, dtype=torch.float64)
    torch.testing.assert_close(
        task.distance(position + shift, goal + shift), task.distance(position, goal)
    )


def test_task_validation():
    with pytest.raises(ValueError, match="start_range"):
        PointMassTask(start_range=0.5)
    with pytest.raises(ValueError, match="train_shoulder"):
        ReacherTask(train_shoulder=(0.0, 7.0))
    with pytest.raises(ValueError, match="split"):
        PointMassTask().sample_goals(2, split="val")
    with pytest.raises(ValueError, match="coordinates"):
        PointMassTask().distance(torch.zeros(2, 3), torch.zeros(2, 3))


@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.domain)
def test_goal_conditioning_over_dmcontrol_env(task):
    env = TransformedEnv(DMControlEnv(task.domain, task.task), GoalConditioning(task, seed=0))
    check_env_specs(env, seed=0)
    goal = task.sample_goals(1, split="test", generator=torch.Generator().manual_seed(0))[0]
    td = env.reset(TensorDict({"goal": goal}))
    assert torch.equal(td["goal"], goal)
    rollout = env.rollout(200, scripted_policy(task), tensordict=td, auto_reset=False)
    assert (rollout["next", "goal"] == goal).all()
    expected = task.reward(rollout["next", "position"], rollout["goal"])
    assert torch.equal(rollout["next", "reward"], expected)
    distance = task.distance(rollout["next", "position"], rollout["goal"])
    assert torch.equal(rollout["next", "success"].squeeze(-1), distance < task.success_radius)
    assert rollout["next", "success"][-1].all() and not rollout["success"][0].all()


def test_point_mass_physics_as_documented():
    """Full push: top speed gear / damping = 0.1 m/s, stopped by the joint limit at 0.29 m."""
    physics = BatchedPhysics("point_mass", "easy", batch=1)
    physics.set_state(np.zeros((1, 2)), np.zeros((1, 2)))
    speeds = []
    for _ in range(150):
        qpos, qvel = physics.step(np.array([[1.0, 0.0]]))
        speeds.append(qvel[0, 0])
    assert abs(max(speeds) - 0.1) < 0.005 and abs(qvel[0, 1]) < 1e-12
    for _ in range(300):
        qpos, qvel = physics.step(np.array([[1.0, 0.0]]))
    assert 0.28 < qpos[0, 0] < 0.30 and abs(qvel[0, 0]) < 0.01
    assert physics.control_timestep == 0.02
