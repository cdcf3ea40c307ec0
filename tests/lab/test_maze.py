"""Point Maze tasks (Gymnasium-Robotics' PointMaze_*, OGBench's pointmaze-*): the maze and its
split, the expert, the datasets, the simulator's verdict on translations, the evaluators."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_edas import EquivariantAugment, TranslationBounds
from torchrl_edas.experiments.evaluation import evaluate_splits
from torchrl_edas.experiments.plots import plot_maze
from torchrl_edas.experiments.tasks import (
    MazeEvaluator,
    MazeTask,
    maze_dataset,
    maze_expert_policy,
    maze_split_evaluators,
    ogbench_task_evaluator,
    replay_translations,
    translation_error,
    translation_validity,
)
from torchrl_edas.experiments.tasks.maze import GYMNASIUM_SUCCESS_RADIUS
from torchrl_edas.experiments.tasks.maze.data import _collect
from torchrl_edas.experiments.tasks.maze.physics import MazePhysics
from torchrl_edas.utils import make_generator

OGBENCH = "pointmaze-medium-navigate-v0"


@pytest.fixture(scope="module")
def tasks():
    ids = ["PointMaze_Open-v3", "PointMaze_UMaze-v3", "PointMaze_Medium-v3", OGBENCH]
    return {env_id: MazeTask(env_id) for env_id in ids}


@pytest.fixture(scope="module")
def umaze_data(tasks):
    return maze_dataset("PointMaze_UMaze-v3", 20, steps=250, task=tasks["PointMaze_UMaze-v3"])


def _ends(data, n):
    return data["next", "observation"].reshape(n, -1, data["observation"].shape[-1])[:, -1]


def _in(cells, group):
    return (cells[:, None] == group).all(-1).any(-1)


# ----- the maze --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("env_id", "message"),
    [
        ("CartPole-v1", "no Point Maze env"),
        ("AntMaze_UMaze-v4", "no Point Maze env"),
        ("PointMaze_Nowhere-v3", "no env 'PointMaze_Nowhere-v3' is registered"),
        ("pointmaze-teleport-v0", "teleport maze is not supported"),
        ("pointmaze-medium-nothing-else-v0", "expected an OGBench"),
    ],
)
def test_wrong_env_ids_are_named(env_id, message):
    with pytest.raises(ValueError, match=message):
        MazeTask(env_id)


@pytest.mark.parametrize(
    ("env_id", "module"), [("PointMaze_UMaze-v3", "gymnasium_robotics"), (OGBENCH, "ogbench")]
)
def test_a_missing_maze_package_is_named(env_id, module, monkeypatch):
    monkeypatch.setitem(sys.modules, module, None)  # its import raises ImportError
    with pytest.raises(ImportError, match=f"needs {module.replace('_', '-')}, which is not"):
        MazeTask(env_id)


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match=r"train_fraction \+ test_fraction must be <= 1"):
        MazeTask("PointMaze_Open-v3", train_fraction=0.6, test_fraction=0.5)
    with pytest.raises(ValueError, match=r"corner \(0, 0\) is not a free cell"):
        MazeTask("PointMaze_Open-v3", corner=(0, 0))
    with pytest.raises(ValueError, match="start_region"):
        MazeTask("PointMaze_Open-v3", start_region="test")


def test_a_maze_too_small_for_distinct_train_and_test_goals_is_refused():
    """Two free cells: the train and test goal cells would be neighbours, which the goals'
    noise nearly spans. Three in a row leave one cell between them, as Open does."""
    import gymnasium as gym

    rows = {2: [[1] * 4, [1, 0, 0, 1], [1] * 4], 3: [[1] * 5, [1, 0, 0, 0, 1], [1] * 5]}
    for cells, maze_map in rows.items():
        env_id = f"PointMaze_TestRow{cells}-v3"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="gymnasium_robotics.envs.maze.point_maze:PointMazeEnv",
                         kwargs={"maze_map": maze_map}, max_episode_steps=100)  # fmt: skip
    with pytest.raises(
        ValueError,
        match=r"'PointMaze_TestRow2-v3': its 2 free cells leave the "
        r"train and test goal cells neighbours \(1 train, 1 test, 1 cell apart\)",
    ):
        MazeTask("PointMaze_TestRow2-v3")
    task = MazeTask("PointMaze_TestRow3-v3")
    assert task.train_cells.tolist() == [[1, 1]] and task.test_cells.tolist() == [[1, 3]]


def test_the_env_leaves_no_maze_file_behind(tasks):
    """gymnasium-robotics writes each env's maze to a temp file it never deletes; we do."""
    env = tasks["PointMaze_UMaze-v3"].make_env()
    leftover = Path(env.unwrapped.tmp_xml_file_path)
    assert leftover.name.endswith(".xml") and not leftover.exists()
    env.close()


@pytest.mark.parametrize("env_id", ["PointMaze_Medium-v3", OGBENCH])
def test_cells_and_positions_convert_as_the_env_converts(tasks, env_id):
    """Cell centres and the cell of a position agree with the env's own conversions."""
    task = tasks[env_id]
    env = task.make_env().unwrapped
    if task.backend == "gymnasium":
        to_xy, to_cell = env.maze.cell_rowcol_to_xy, env.maze.cell_xy_to_rowcol
    else:
        to_xy, to_cell = env.ij_to_xy, env.xy_to_ij
    for cell in task.free_cells:
        assert task.cell_to_xy(cell).tolist() == list(to_xy(cell.numpy()))
    points = task.sample_positions(200, generator=make_generator(seed=0))
    expected = torch.tensor([list(to_cell(p.numpy())) for p in points])
    assert torch.equal(task.xy_to_cell(points), expected)


def test_bfs_paths_are_shortest_valid_paths(tasks):
    task = tasks["PointMaze_Medium-v3"]
    for start in task.free_cells.tolist():
        for goal in task.free_cells.tolist():
            path = task.shortest_path(start, goal)
            assert path[0].tolist() == start and path[-1].tolist() == goal
            assert task.is_free(path).all()
            steps = (path[1:] - path[:-1]).abs().sum(-1)
            assert (steps == 1).all(), (start, goal, path.tolist())
            i, j = (task._cell_index(torch.tensor(c)) for c in (start, goal))
            assert len(path) - 1 == task.cell_distance[i, j]
    # UMaze's only way from one arm to the other is round the bend.
    assert len(tasks["PointMaze_UMaze-v3"].shortest_path((1, 1), (3, 1))) == 7
    with pytest.raises(ValueError, match=r"goal \[0, 0\] is not a free cell"):
        task.shortest_path((1, 1), (0, 0))


@pytest.mark.parametrize("env_id", ["PointMaze_Open-v3", "PointMaze_Medium-v3", OGBENCH])
def test_train_and_test_cells_are_the_near_and_far_thirds(tasks, env_id):
    task = tasks[env_id]
    n = len(task.free_cells)
    assert len(task.train_cells) == len(task.test_cells) == round(n / 3)
    assert not _in(task.train_cells, task.test_cells).any()
    corner = task._cell_index(torch.tensor(task.corner))
    distance = task.cell_distance[corner]
    near, far = (distance[task._cell_index(c)] for c in (task.train_cells, task.test_cells))
    assert near.max() <= far.min()
    assert task.is_free(task.train_cells).all() and task.is_free(task.test_cells).all()


def test_reward_is_the_envs_sparse_reward(tasks):
    task = tasks["PointMaze_Medium-v3"]
    env = task.make_env().unwrapped
    generator = make_generator(seed=0)
    achieved = task.sample_positions(500, generator=generator)
    goal = achieved + torch.randn(500, 2, generator=generator, dtype=torch.float64) * 0.4
    achieved[0] = 0.0
    goal[0] = torch.tensor([GYMNASIUM_SUCCESS_RADIUS, 0.0], dtype=torch.float64)
    expected = env.compute_reward(achieved.numpy(), goal.numpy(), {})
    reward = task.reward(achieved, goal)
    assert reward.shape == (500, 1) and reward.dtype == torch.float64
    assert reward.squeeze(-1).tolist() == expected.tolist()
    assert reward[0].item() == 1.0  # the boundary counts, as the env counts it


def test_ogbench_task_reads_its_maze_and_tasks(tasks):
    task = tasks[OGBENCH]
    assert task.make_id == "pointmaze-medium-v0"
    assert (task.observation_dim, task.success_radius, task.max_episode_steps) == (2, 1.0, 1000)
    assert task.tasks.shape == (5, 2, 2)
    assert task.is_free(task.tasks.reshape(-1, 2)).all()


def test_the_planner_picks_ogbenchs_oracle_subgoal_for_every_pair_of_cells(tasks):
    """OGBench's experts follow its env's ``get_oracle_subgoal`` (a BFS toward the goal, the
    first nearer neighbour in its order); the planner's next cell is that subgoal for every
    start and goal cell, so the expert's way through the maze is the env's own."""
    task = tasks[OGBENCH]
    env = task.make_env().unwrapped
    cells = [tuple(c) for c in task.free_cells.tolist()]
    for start in cells:
        for goal in cells:
            path = task.shortest_path(start, goal)
            planned = task.cell_to_xy(path[min(1, len(path) - 1)])
            oracle, _ = env.get_oracle_subgoal(
                task.cell_to_xy(torch.tensor(start)).numpy(),
                task.cell_to_xy(torch.tensor(goal)).numpy(),
            )
            assert np.allclose(planned.numpy(), oracle), (start, goal)
    env.close()


# ----- the simulator and the expert ------------------------------------------------------


@pytest.mark.parametrize("env_id", ["PointMaze_Open-v3", OGBENCH])
def test_physics_steps_bit_for_bit_as_the_env(tasks, env_id):
    """The dataset's stepping equals the env's step, walls, clipping and velocity cap included
    (the constants copied from the envs' code are theirs)."""
    task = tasks[env_id]
    env = task.make_env().unwrapped
    if task.backend == "gymnasium":
        observation = env.reset(seed=0)[0]["observation"]
    else:
        observation = env.reset(options={"task_id": 1})[0]
    physics = MazePhysics(task, 1)
    physics.set_state(observation[None])
    rng = np.random.default_rng(0)
    speeds = []
    for t in range(300):
        if t % 25 == 0:  # long pushes reach the walls and the speed limit
            action = rng.uniform(-1.5, 1.5, 2)
        expected = env.step(action)[0]
        expected = expected["observation"] if task.backend == "gymnasium" else expected
        ours = physics.step(action[None])[0]
        assert np.array_equal(ours, expected), (t, ours, expected)
        speeds.append(np.abs(ours[2:]).max() if len(ours) == 4 else 0.0)
    if task.backend == "gymnasium":
        assert max(speeds) > 5.0  # the step after such a state clips the velocity


@pytest.mark.parametrize("env_id", ["PointMaze_Open-v3", "PointMaze_UMaze-v3"])
def test_noise_free_expert_reaches_test_goals_and_stops(tasks, env_id):
    task = tasks[env_id]
    generator = make_generator(seed=3)
    goals = task.sample_goals(40, split="test", generator=generator)
    starts = task.sample_starts(40, generator=generator)
    steps = task.max_episode_steps
    data = _collect(task, goals, starts, steps=steps, noise_std=0.0, generator=generator,
                    progress=False)  # fmt: skip
    end = _ends(data, 40)
    assert (task.distance(end[:, :2], goals) < 0.05).all()
    assert end[:, 2:].abs().max() < 0.05
    assert data["next", "reward"].reshape(40, steps).any(-1).all()


def test_expert_policy_reads_and_writes_the_env_keys(tasks):
    policy = maze_expert_policy(tasks[OGBENCH])
    assert policy.in_keys == ["observation", "desired_goal"] and policy.out_keys == ["action"]
    with pytest.raises(ValueError, match=r"observation must be \[..., 2\], got \(3, 4\)"):
        tasks[OGBENCH].expert_action(torch.zeros(3, 4), torch.zeros(3, 2))


# ----- the dataset -----------------------------------------------------------------------


def test_dataset_layout(umaze_data, tasks):
    data, n, steps = umaze_data, 20, 250
    assert data.batch_size == (n * steps,)
    shapes = {
        "observation": (4,),
        "achieved_goal": (2,),
        "desired_goal": (2,),
        "action": (2,),
        ("next", "observation"): (4,),
        ("next", "achieved_goal"): (2,),
        ("next", "desired_goal"): (2,),
        ("next", "reward"): (1,),
        ("next", "done"): (1,),
        ("next", "terminated"): (1,),
        ("next", "truncated"): (1,),
        ("collector", "traj_ids"): (),
        "step_count": (1,),
    }
    assert set(data.keys(True, True)) == set(shapes)
    for key, shape in shapes.items():
        assert data[key].shape[1:] == shape, key
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        assert data[key].dtype == torch.float64, key
    assert (
        data["collector", "traj_ids"].tolist() == torch.arange(n).repeat_interleave(steps).tolist()
    )
    assert data["step_count"].squeeze(-1).tolist() == list(range(steps)) * n
    by_traj = data.reshape(n, steps)
    assert torch.equal(by_traj["next", "observation"][:, :-1], by_traj["observation"][:, 1:])
    assert torch.equal(data["achieved_goal"], data["observation"][:, :2])
    assert torch.equal(data["next", "desired_goal"], data["desired_goal"])
    assert (by_traj["desired_goal"] == by_traj["desired_goal"][:, :1]).all()
    done = by_traj["next", "done"].squeeze(-1)
    assert done[:, -1].all() and not done[:, :-1].any()
    assert torch.equal(by_traj["next", "truncated"], by_traj["next", "done"])
    assert not data["next", "terminated"].any()
    task = tasks["PointMaze_UMaze-v3"]
    expected = task.reward(data["next", "achieved_goal"], data["desired_goal"])
    assert torch.equal(data["next", "reward"], expected)
    assert data["action"].abs().max() <= 1.0


def test_every_trajectory_ends_at_rest_in_a_train_goal_cell(umaze_data, tasks):
    task = tasks["PointMaze_UMaze-v3"]
    end = _ends(umaze_data, 20)
    assert _in(task.xy_to_cell(end[:, :2]), task.train_cells).all()
    goals = umaze_data["desired_goal"].reshape(20, -1, 2)[:, -1]
    assert (task.distance(end[:, :2], goals) < 0.05).all()
    assert end[:, 2:].abs().max() < 0.05
    # ... while the states cover the whole maze.
    visited = task.xy_to_cell(umaze_data["observation"][:, :2]).unique(dim=0)
    assert len(visited) == len(task.free_cells)


def test_ogbench_dataset_ends_in_train_cells(tasks):
    task = tasks[OGBENCH]
    data = maze_dataset(OGBENCH, 4, steps=300, task=task)
    assert data["observation"].shape == (1200, 2)
    end = _ends(data, 4)
    assert _in(task.xy_to_cell(end), task.train_cells).all()


def test_same_seed_same_data_other_seed_other_data(umaze_data, tasks, tmp_path):
    task = tasks["PointMaze_UMaze-v3"]
    again = maze_dataset("PointMaze_UMaze-v3", 20, steps=250, task=task)
    assert (again == umaze_data).all()
    other = maze_dataset("PointMaze_UMaze-v3", 20, steps=250, task=task, seed=1)
    assert not torch.equal(other["observation"], umaze_data["observation"])
    cached = maze_dataset("PointMaze_UMaze-v3", 3, steps=50, task=task, cache_dir=tmp_path)
    loaded = maze_dataset("PointMaze_UMaze-v3", 3, steps=50, task=task, cache_dir=tmp_path)
    assert len(list(tmp_path.iterdir())) == 1
    assert (loaded == cached).all()
    assert (loaded == maze_dataset("PointMaze_UMaze-v3", 3, steps=50, task=task)).all()


def test_dataset_refuses_bad_arguments(tasks):
    with pytest.raises(ValueError, match="task is for 'PointMaze_UMaze-v3', not for"):
        maze_dataset("PointMaze_Open-v3", 2, task=tasks["PointMaze_UMaze-v3"])
    with pytest.raises(ValueError, match="num_trajectories must be a positive integer"):
        maze_dataset("PointMaze_Open-v3", 0)
    with pytest.raises(ValueError, match="noise_std must be >= 0"):
        maze_dataset("PointMaze_Open-v3", 2, noise_std=-1.0)


# ----- ground truth ----------------------------------------------------------------------


def _wall_offsets(task, data):
    """Offsets that put each state's ball at the centre of the wall cell nearest to it."""
    walls = task.cell_to_xy(task.walls.nonzero())
    position = data["observation"][:, :2]
    nearest = walls[(position[:, None] - walls).norm(dim=-1).argmin(-1)]
    offsets = torch.zeros_like(data["observation"])
    offsets[:, :2] = nearest - position
    return offsets


@pytest.mark.parametrize("env_id", ["PointMaze_UMaze-v3", OGBENCH])
def test_ground_truth_zero_offsets_valid_walls_not(tasks, umaze_data, env_id):
    task = tasks[env_id]
    data = umaze_data if env_id != OGBENCH else maze_dataset(OGBENCH, 2, steps=300, task=task)
    n = len(data)
    assert translation_validity(task, data, torch.zeros(n, task.observation_dim)).all()
    inside = _wall_offsets(task, data)
    assert not translation_validity(task, data, inside).any()
    # The simulator alone is blind there: from a block's centre its nearest face is its
    # bottom, and the contact pushes along z only.
    assert translation_error(task, data, inside).median() < 1e-12


def test_ground_truth_velocity_offsets_are_not_valid(tasks, umaze_data):
    task = tasks["PointMaze_UMaze-v3"]
    n = len(umaze_data)
    r = torch.rand(n, 2, generator=make_generator(seed=0), dtype=torch.float64) * 2 - 1
    offsets = torch.zeros(n, 4, dtype=torch.float64)
    offsets[:, 2:] = 0.05 * (r.sign() + r)  # 0.05 to 0.1 m/s either way
    assert translation_validity(task, umaze_data, offsets).double().mean() < 0.001
    # Damping and the position update both see the offset: the error is about dt * du.
    error = translation_error(task, umaze_data, offsets)
    assert error.median() > 5e-4


def test_ground_truth_judges_velocity_offsets_alike_where_the_speed_clip_binds(tasks):
    """Where the env's speed clip binds, a small velocity offset is erased by the env itself:
    the truth accepts it as it accepts the same offset on a free step, and still rejects
    0.05 to 0.1 m/s offsets, and walls, there."""
    from torchrl_edas.experiments.tasks.maze import GYMNASIUM_VELOCITY_LIMIT, clip_erased

    task = tasks["PointMaze_Medium-v3"]
    data = maze_dataset("PointMaze_Medium-v3", 20, steps=300, task=task)
    fast = data[(data["observation"][:, 2:].abs() > GYMNASIUM_VELOCITY_LIMIT + 1e-3).any(-1)]
    n = len(fast)
    assert n > 20
    r = torch.rand(n, 2, generator=make_generator(seed=0), dtype=torch.float64) * 2 - 1
    small = torch.zeros(n, 4, dtype=torch.float64)
    small[:, 2:] = 1e-4 * r.sign()
    assert clip_erased(task, fast, small).max() == pytest.approx(1e-4)
    # The plain 1e-5 rejects them: the next velocity misses s' + u by the erased offset.
    assert (translation_error(task, fast, small) > 1e-5).double().mean() > 0.9
    assert translation_validity(task, fast, small).double().mean() > 0.95
    large = small.clone()
    large[:, 2:] = 0.05 * (r.sign() + r)
    assert translation_validity(task, fast, large).double().mean() < 0.001
    assert not translation_validity(task, fast, _wall_offsets(task, fast) + small).any()
    ogbench = maze_dataset(OGBENCH, 1, steps=20, task=tasks[OGBENCH])
    assert clip_erased(tasks[OGBENCH], ogbench, torch.ones(20, 2)).eq(0).all()


def test_ground_truth_small_shifts_in_the_open_arena_are_valid(tasks):
    task = tasks["PointMaze_Open-v3"]
    data = maze_dataset("PointMaze_Open-v3", 10, steps=200, task=task)
    n = len(data)
    shift = (torch.rand(n, 2, generator=make_generator(seed=0), dtype=torch.float64) * 2 - 1) * 0.05
    assert translation_validity(task, data, shift).double().mean() > 0.95
    assert translation_error(task, data, shift).min() < 1e-12


def test_ground_truth_refuses_bad_shapes(tasks, umaze_data):
    task = tasks["PointMaze_UMaze-v3"]
    with pytest.raises(ValueError, match=r"offsets must be \[5000, 4\] .* got \(10, 4\)"):
        translation_validity(task, umaze_data, torch.zeros(10, 4))
    with pytest.raises(ValueError, match=r"data\['observation'\] must be \[..., 2\]"):
        translation_validity(tasks[OGBENCH], umaze_data, torch.zeros(len(umaze_data), 2))
    with pytest.raises(ValueError, match="one batch dimension"):
        translation_error(task, umaze_data.reshape(20, -1), torch.zeros(20, 250, 4))
    assert translation_validity(task, umaze_data[:0], torch.zeros(0, 4)).shape == (0,)


def _replay(task, data, low, high, batches=3):
    """replay_translations over batches of 50 drawn from ``data``, translated by a box."""
    generator = make_generator(seed=0)
    bounds = TranslationBounds({"observation": (low, high)})
    goals = {"desired_goal": ("observation", [0, 1]), "achieved_goal": ("observation", [0, 1])}
    augment = EquivariantAugment(bounds, goal_keys=goals, generator=make_generator(seed=1))

    def sample():
        return data[torch.randint(len(data), (50,), generator=generator)]

    return replay_translations(task, sample, augment, batches)


def test_replay_translations_replays_exactly_the_translated_transitions(tasks, umaze_data):
    task = tasks["PointMaze_UMaze-v3"]
    still = _replay(task, umaze_data, [0.0] * 4, [0.0] * 4)
    assert still.translated.shape == (150,) and not still.translated.any()
    assert still.rates()["checked"] == 0 and len(still.augmented) == 0
    # Velocity offsets are never valid (the ground truth's own test above): all replayed.
    velocity = _replay(task, umaze_data, [0.0, 0.0, 0.05, 0.05], [0.0, 0.0, 0.1, 0.1])
    assert velocity.translated.all() and velocity.rates()["checked"] == 150
    assert velocity.rates()["valid"] < 0.01
    # Positions only, a half-cell box: some translations hit a wall, some do not; the
    # augmented rows are the translated ones, each with the offset it was replayed with.
    half = _replay(task, umaze_data, [-0.5, -0.5, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0])
    assert 0.0 < half.rates()["valid"] < 1.0
    offset = half.augmented["edas", "offset", "observation"]
    assert len(half.valid) == len(half.augmented) == int(half.translated.sum())
    assert (offset[:, :2] != 0).all(-1).all() and (offset[:, 2:] == 0).all()
    again = _replay(task, umaze_data, [-0.5, -0.5, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0])
    assert torch.equal(again.valid, half.valid)  # seeded sample and augmentation
    with pytest.raises(ValueError, match="batches must be a positive integer"):
        _replay(task, umaze_data, [0.0] * 4, [0.0] * 4, batches=0)


# ----- evaluation ------------------------------------------------------------------------


def test_evaluator_gives_the_expert_full_marks(tasks):
    task = tasks["PointMaze_Open-v3"]
    goals = task.sample_goals(3, split="test", generator=make_generator(seed=0))
    starts = task.sample_starts(3, region="train", generator=make_generator(seed=1))
    evaluator = MazeEvaluator(task, goals, starts, steps=250, num_envs=2)  # one batch short
    result = evaluator(maze_expert_policy(task))
    assert (result["success_rate"], result["normalized_return"]) == (1.0, 1.0)
    episodes = result["episodes"]
    assert episodes.batch_size == (3,)
    assert torch.equal(episodes["return"], evaluator.reference_return)
    assert (episodes["final_distance"] < 0.05).all()

    def still(td):
        return td.set("action", torch.zeros(*td.batch_size, 2))

    result = evaluator(still)
    assert result["success_rate"] == 0.0 and result["normalized_return"] == 0.0
    evaluator.close()


def test_success_is_any_step_and_the_last_step_has_its_own_name(tasks):
    """The expert reaches the goal, then the ball is driven away: success at some step, not
    at the last one; the headline success is the first (success_definition "any")."""
    task = tasks["PointMaze_Open-v3"]
    goals = task.sample_goals(3, split="test", generator=make_generator(seed=0))
    starts = task.sample_starts(3, region="train", generator=make_generator(seed=1))
    evaluator = MazeEvaluator(task, goals, starts, steps=250, num_envs=3)
    expert, calls = maze_expert_policy(task), []

    def reach_then_leave(td):
        calls.append(None)
        td = expert(td)
        if len(calls) > 150:  # away from the test cells, toward the top-left corner
            td.set("action", torch.tensor([-1.0, 1.0]).expand_as(td["action"]).clone())
        return td

    result = evaluator(reach_then_leave)
    episodes = result["episodes"]
    assert episodes["success_any"].all() and not episodes["success_final"].any()
    assert torch.equal(episodes["success"], episodes["success_any"])
    assert evaluator.success_definition == "any"
    assert (result["success_rate"], result["success_final_rate"]) == (1.0, 0.0)
    evaluator.close()


def test_evaluate_splits_bins_maze_episodes_by_start_distance(tasks):
    task = tasks["PointMaze_UMaze-v3"]
    evaluators = maze_split_evaluators(task, episodes=6, steps=200, num_envs=6)
    out = evaluate_splits(maze_expert_policy(task), evaluators, distance_bins=[2.0])
    for split, evaluator in evaluators.items():
        distance = (evaluator.starts[:, :2] - evaluator.goals).norm(dim=-1)
        near = int((distance < 2.0).sum())
        assert 0 < near < 6  # both bins hold episodes
        groups = out[split]["by_start_distance"]
        assert groups["bins"] == ["[0, 2)", "[2, inf)"]
        assert groups["count"] == [near, 6 - near]
        assert groups["success"] == [1.0, 1.0] and out[split]["success"] == 1.0
        evaluator.close()


def test_evaluator_refuses_bad_inputs_and_unreachable_goals(tasks):
    task = tasks["PointMaze_Open-v3"]
    goals = task.sample_goals(2, split="test", generator=make_generator(seed=0))
    with pytest.raises(ValueError, match=r"goals must be \[B>0, 2\], got \(2, 3\)"):
        MazeEvaluator(task, torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"starts must be \[2, 4\] .* got \(2, 2\)"):
        MazeEvaluator(task, goals, torch.zeros(2, 2))
    starts = task.sample_starts(2, region="train", generator=make_generator(seed=1))
    with pytest.raises(ValueError, match=r"the expert never reaches the goal of episodes \[0, 1\]"):
        MazeEvaluator(task, goals, starts, steps=3)


def test_split_evaluators_draw_goals_in_their_cells(tasks):
    task = tasks["PointMaze_UMaze-v3"]
    evaluators = maze_split_evaluators(task, episodes=3, steps=200, num_envs=3)
    for split, cells in (("train", task.train_cells), ("test", task.test_cells)):
        evaluator = evaluators[split]
        assert _in(task.xy_to_cell(evaluator.goals), cells).all()
        same = task.xy_to_cell(evaluator.starts[:, :2]) == task.xy_to_cell(evaluator.goals)
        assert not same.all(-1).any()
        assert evaluator(maze_expert_policy(task))["success_rate"] == 1.0
        evaluator.close()


def test_ogbench_evaluator_runs_its_five_tasks(tasks):
    task = tasks[OGBENCH]
    evaluator = ogbench_task_evaluator(task, steps=400)
    cells = task.xy_to_cell(torch.stack([evaluator.starts, evaluator.goals], 1))
    assert torch.equal(cells, task.tasks)
    assert evaluator(maze_expert_policy(task))["success_rate"] == 1.0
    evaluator.close()
    with pytest.raises(ValueError, match="is no OGBench env"):
        ogbench_task_evaluator(tasks["PointMaze_Open-v3"])


def test_plot_maze_writes_the_coverage(tasks, umaze_data, tmp_path):
    task = tasks["PointMaze_UMaze-v3"]
    inside = torch.tensor([[1.0, -1.0]])  # cell (3, 3)
    out = plot_maze(task, umaze_data, tmp_path / "maze", accepted=inside,
                    rejected=torch.tensor([[0.0, 0.0]]))  # fmt: skip
    assert (tmp_path / "maze.png").is_file() and (tmp_path / "maze.json").is_file()
    assert out["ends"]["train_cells_held"] > 0 and out["ends"]["test_cells_held"] == 0.0
    assert out["data"]["free_cells_held"] == 1.0
    assert out["accepted"]["in_walls"] == 0.0 and out["rejected"]["in_walls"] == 1.0
    with pytest.raises(ValueError, match=r"accepted must be \[n, 2\]"):
        plot_maze(task, umaze_data, tmp_path / "bad", accepted=torch.zeros(3))


# ----- slow: the expert on every pair of cells -------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["PointMaze_Medium-v3", "PointMaze_Large-v3", OGBENCH])
def test_noise_free_expert_reaches_every_goal_from_every_start(env_id):
    """From every free cell to every free cell (noisy positions in both), within the env's
    episode length."""
    task = MazeTask(env_id)
    generator = make_generator(seed=0)
    n = len(task.free_cells)
    pairs = torch.cartesian_prod(torch.arange(n), torch.arange(n))

    def noisy(cells):
        noise = torch.rand(len(cells), 2, generator=generator, dtype=torch.float64) * 2 - 1
        return task.cell_to_xy(cells) + task.goal_noise * noise

    goals = noisy(task.free_cells[pairs[:, 1]])
    starts = noisy(task.free_cells[pairs[:, 0]])
    starts = torch.cat([starts, starts.new_zeros(len(starts), task.observation_dim - 2)], -1)
    data = _collect(task, goals, starts, steps=task.max_episode_steps, noise_std=0.0,
                    generator=generator, progress=False)  # fmt: skip
    reached = data["next", "reward"].reshape(len(pairs), -1).any(-1)
    assert reached.all(), task.free_cells[pairs[~reached][:5]].tolist()


def test_validity_benchmark_measures_hand_set_and_learned_boxes(tmp_path):
    from torchrl_edas import TranslationBounds

    bounds = tmp_path / "bounds.pt"
    TranslationBounds({"observation": ([-0.05, -0.05, 0.0, 0.0], [0.05, 0.05, 0.0, 0.0])}).save(
        bounds
    )
    root = Path(__file__).resolve().parents[2]
    command = [sys.executable, str(root / "benchmarks/studies/maze_validity.py"), "--env-id",
               "PointMaze_UMaze-v3", "--trajectories", "3", "--steps", "50", "--bounds",
               str(bounds), "--out", str(tmp_path)]  # fmt: skip
    subprocess.run(command, check=True, capture_output=True, text=True, cwd=root)
    numbers = json.loads((tmp_path / "maze_validity_PointMaze_UMaze-v3.json").read_text())
    boxes = numbers["boxes"]
    assert boxes["zero"]["valid"] == 1.0 and boxes["velocities, 0.1"]["valid"] == 0.0
    assert boxes[f"learned ({bounds})"]["high"] == pytest.approx([0.05, 0.05, 0.0, 0.0])
    assert boxes[f"learned ({bounds})"]["valid"] == 1.0
    bad = tmp_path / "bad.pt"
    TranslationBounds({"position": ([-0.1], [0.1])}).save(bad)
    command[command.index(str(bounds))] = str(bad)
    run = subprocess.run(command, capture_output=True, text=True, cwd=root)
    assert run.returncode != 0 and "hold ['position'], not 'observation'" in run.stderr
