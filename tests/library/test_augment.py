import pytest
import torch
from _synthetic import position_bounds
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import (
    Bounded,
    Composite,
    LazyMemmapStorage,
    LazyTensorStorage,
    ReplayBuffer,
    SamplerWithoutReplacement,
    SliceSampler,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.transforms import RenameTransform

from torchrl_edas import EquivariantAugment, TranslationBounds, augment

TRAJ = ("collector", "traj_ids")


def make_data(n=60, traj_len=10, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(n, 2, generator=g, dtype=dtype)
    vel = torch.randn(n, 2, generator=g, dtype=dtype)
    return TensorDict(
        {
            "position": pos,
            "velocity": vel,
            "goal": torch.randn(n, 2, generator=g, dtype=dtype),
            "action": torch.randn(n, 2, generator=g, dtype=dtype),
            "collector": {"traj_ids": torch.arange(n) // traj_len},
            "next": {
                "position": pos + 0.1 * vel,
                "velocity": 0.9 * vel,
                "reward": torch.randn(n, 1, generator=g, dtype=dtype),
                "done": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        batch_size=[n],
    )


def pm_bounds(dtype=torch.float32):
    return position_bounds([-0.3, -0.5], [0.3, 0.2], dtype=dtype)


def transform(**kwargs):
    kwargs.setdefault("goal_keys", {"goal": "position"})
    return EquivariantAugment(pm_bounds(), **kwargs)


def check_translation(before, after, offsets, bounds, goal_keys, ignore=()):
    """Every invariant of a joint translation, for one batch."""
    for key in bounds.keys:
        u = offsets[key]
        lo, hi = bounds[key]
        assert bool(((u >= lo.to(u.dtype)) & (u <= hi.to(u.dtype))).all()), key
        torch.testing.assert_close(after[key], before[key] + u)
        torch.testing.assert_close(
            after["next", key] - after[key], before["next", key] - before[key]
        )
    for goal, state in goal_keys.items():
        torch.testing.assert_close(after[goal] - after[state], before[goal] - before[state])
    touched = set(bounds.keys) | {("next", k) for k in bounds.keys} | set(goal_keys)
    for key in before.keys(include_nested=True, leaves_only=True):
        if key not in touched and key not in ignore:
            assert torch.equal(after[key], before[key]), key


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 40),
    dim=st.integers(1, 5),
    data_seed=st.integers(0, 10_000),
    lows=st.lists(st.floats(-5, 5), min_size=5, max_size=5),
    widths=st.lists(st.one_of(st.just(0.0), st.floats(0, 3)), min_size=5, max_size=5),
    float64=st.booleans(),
)
def test_translation_invariants_hold_for_random_bounds_and_data(
    n, dim, data_seed, lows, widths, float64
):
    dtype = torch.float64 if float64 else torch.float32
    g = torch.Generator().manual_seed(data_seed)
    s = torch.randn(n, dim, generator=g, dtype=dtype)
    data = TensorDict(
        {
            "s": s,
            "g": torch.randn(n, dim, generator=g, dtype=dtype),
            "other": torch.randn(n, 3, generator=g, dtype=dtype),
            "next": {"s": s + torch.randn(n, dim, generator=g, dtype=dtype), "r": torch.ones(n, 1)},
        },
        [n],
    )
    low = torch.tensor(lows[:dim])
    bounds = TranslationBounds({"s": (low, low + torch.tensor(widths[:dim]))})
    t = EquivariantAugment(bounds, goal_keys={"g": "s"}, generator=torch.Generator().manual_seed(1))
    out = t(data.clone())
    offsets = out["edas", "offset"]
    assert offsets["s"].dtype == dtype
    check_translation(data, out, offsets, bounds, {"g": "s"})
    # A zero-width dimension is translated by exactly its (single) bound.
    zero = bounds.width["s"] == 0
    assert torch.equal(offsets["s"][:, zero], low[zero].to(dtype).expand(n, -1))


def test_zero_width_bounds_are_the_identity():
    bounds = TranslationBounds({"position": ([0.0, 0.0], [0.0, 0.0])})
    data = make_data()
    out = EquivariantAugment(bounds, goal_keys={"goal": "position"})(data.clone())
    assert (out.exclude("edas") == data).all()
    assert bool((out["edas", "offset", "position"] == 0).all())


def test_one_offset_per_element_shared_by_linked_keys():
    data = make_data()
    t = transform(generator=torch.Generator().manual_seed(0))
    out = t(data.clone())
    u = out["edas", "offset", "position"]
    assert u.shape == (60, 2)
    torch.testing.assert_close(out["position"] - data["position"], out["goal"] - data["goal"])
    torch.testing.assert_close(out["next", "position"] - data["next", "position"], u)
    # Elements get different offsets.
    assert u.unique(dim=0).shape[0] == 60


def test_next_goal_moves_when_present():
    data = make_data()
    data["next", "goal"] = data["goal"].clone()
    t = transform()
    out = t(data.clone())
    torch.testing.assert_close(
        out["next", "goal"], data["goal"] + out["edas", "offset", "position"]
    )


def test_replay_with_given_offsets_reproduces_the_call():
    data = make_data()
    t = transform()
    first = t(data.clone())
    offsets = first["edas", "offset"].clone()
    again = t(data.clone(), offsets=offsets)
    assert (first == again).all()
    assert torch.equal(again["edas", "offset", "position"], offsets["position"])
    custom = offsets.clone()
    custom["position"] = torch.full((60, 2), 5.0)
    out = t(data.clone(), offsets=custom)
    torch.testing.assert_close(out["position"], data["position"] + 5.0)


def test_seeded_generator_reproduces_exactly_and_draws_fresh_offsets():
    data = make_data()
    t1 = transform(generator=torch.Generator().manual_seed(7))
    t2 = transform(generator=torch.Generator().manual_seed(7))
    a1, a2 = t1(data.clone()), t2(data.clone())
    assert (a1 == a2).all()
    b1 = t1(data.clone())
    assert not torch.equal(a1["position"], b1["position"])


@pytest.mark.parametrize("p", [0.0, 0.3, 1.0])
def test_p_is_the_probability_an_element_is_translated(p):
    n = 4000
    data = make_data(n=n, traj_len=1)
    t = transform(p=p, generator=torch.Generator().manual_seed(0))
    out = t(data.clone())
    moved = (out["position"] != data["position"]).any(-1)
    assert moved.float().mean().item() == pytest.approx(p, abs=0.03)
    unmoved = ~moved
    assert torch.equal(out["goal"][unmoved], data["goal"][unmoved])
    assert torch.equal(out["next", "position"][unmoved], data["next", "position"][unmoved])


@pytest.mark.parametrize("p", [1.0, 0.5])
def test_per_trajectory_offsets_are_shared_within_a_trajectory(p):
    data = make_data(n=200, traj_len=10)
    perm = torch.randperm(200, generator=torch.Generator().manual_seed(0))
    batch = data[perm]
    t = transform(traj_key=TRAJ, p=p, generator=torch.Generator().manual_seed(0))
    u = t(batch.clone())["edas", "offset", "position"]
    ids = batch[TRAJ]
    firsts = []
    for traj in ids.unique():
        rows = u[ids == traj]
        assert torch.equal(rows, rows[:1].expand_as(rows))
        firsts.append(rows[0])
    assert torch.stack(firsts).unique(dim=0).shape[0] > 1


def rb_with(storage, sampler=None, batch_size=32, **kwargs):
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size)
    rb.extend(make_data(**kwargs))
    return rb


@pytest.mark.parametrize("storage", ["tensor", "memmap"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_replay_buffer_sampling_translates_and_storage_stays_raw(storage, dtype, tmp_path):
    store = (
        LazyTensorStorage(60)
        if storage == "tensor"
        else LazyMemmapStorage(60, scratch_dir=tmp_path)
    )
    rb = rb_with(store, SamplerWithoutReplacement(), dtype=dtype)
    raw = make_data(dtype=dtype)
    t = transform(generator=torch.Generator().manual_seed(0))
    rb.append_transform(t)
    seen = []
    for _ in range(2):
        batch = rb.sample()
        index = batch["index"]
        before = raw[index]
        check_translation(before, batch, batch["edas", "offset"], t.bounds, {"goal": "position"})
        assert batch["position"].dtype == dtype
        assert batch["edas", "offset", "position"].dtype == dtype
        seen.append(batch["edas", "offset", "position"])
    assert not torch.equal(seen[0], seen[1])
    stored = rb.storage[torch.arange(60)]
    assert torch.equal(stored["position"], raw["position"])
    assert torch.equal(stored["next", "position"], raw["next", "position"])


def test_extend_through_the_transform_is_the_identity():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(60), batch_size=8, transform=transform())
    data = make_data()
    rb.extend(data)
    assert torch.equal(rb.storage[torch.arange(60)]["position"], data["position"])


def test_inside_compose_and_with_slice_sampler():
    t = transform(traj_key=TRAJ, generator=torch.Generator().manual_seed(0))
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(200),
        sampler=SliceSampler(slice_len=10, traj_key=TRAJ),
        batch_size=40,
        transform=Compose(t, RenameTransform(["goal"], ["desired_goal"])),
    )
    raw = make_data(n=200)
    rb.extend(raw)
    batch = rb.sample()
    assert rb.transform[0] is t
    ids = batch[TRAJ]
    u = batch["edas", "offset", "position"]
    for traj in ids.unique():
        rows = u[ids == traj]
        assert torch.equal(rows, rows[:1].expand_as(rows))
    # SliceSampler returns indices of shape [batch, 1].
    before = raw[batch["index"].squeeze(-1)]
    torch.testing.assert_close(
        batch["desired_goal"] - batch["position"], before["goal"] - before["position"]
    )


def test_plain_replay_buffer_with_tensordict_items():
    rb = ReplayBuffer(storage=LazyTensorStorage(60), batch_size=16, transform=transform())
    rb.extend(make_data())
    assert rb.sample()["position"].shape == (16, 2)


def test_dumps_and_loads_restore_the_bounds(tmp_path):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(60), batch_size=8, transform=transform())
    rb.extend(make_data())
    rb.dumps(tmp_path / "rb")
    other = EquivariantAugment(
        TranslationBounds(
            {"position": ([-9.0, -9.0], [9.0, 9.0]), "velocity": ([0.0, 0.0], [1.0, 1.0])}
        ),
        goal_keys={"goal": "position"},
    )
    rb2 = TensorDictReplayBuffer(storage=LazyTensorStorage(60), batch_size=8, transform=other)
    rb2.loads(tmp_path / "rb")
    assert other.bounds == pm_bounds()
    assert len(rb2) == 60
    batch = rb2.sample()
    assert bool((batch["edas", "offset", "velocity"] == 0).all())
    assert batch["position"].shape == (8, 2)


class _TinyEnv(EnvBase):
    def __init__(self):
        super().__init__(batch_size=[])
        self.observation_spec = Composite(position=Unbounded(2))
        self.action_spec = Bounded(-1, 1, (2,))
        self.reward_spec = Unbounded(1)

    def _reset(self, td):
        return TensorDict({"position": torch.zeros(2)}, [])

    def _step(self, td):
        return TensorDict(
            {
                "position": torch.zeros(2),
                "reward": torch.zeros(1),
                "done": torch.zeros(1, dtype=torch.bool),
            },
            [],
        )

    def _set_seed(self, seed):
        return seed


def test_inside_an_env_is_a_clear_error():
    env = TransformedEnv(_TinyEnv(), EquivariantAugment(pm_bounds()))
    with pytest.raises(RuntimeError, match="replay-buffer transform"):
        env.reset()


@pytest.mark.parametrize(
    "drop, match",
    [
        ("velocity", "'velocity' not found"),
        (("next", "position"), "'next.position' not found"),
        ("next", "'next.position' not found"),
        ("goal", "'goal' not found"),
    ],
)
def test_missing_keys_are_named(drop, match):
    data = make_data()
    del data[drop]
    with pytest.raises(KeyError, match=match):
        transform()(data)


def test_missing_traj_key_is_named():
    data = make_data()
    del data[TRAJ]
    with pytest.raises(KeyError, match=r"traj_key 'collector\.traj_ids' not found"):
        transform(traj_key=TRAJ)(data)


@pytest.mark.parametrize(
    "key, shape, match",
    [
        ("position", (60, 3), r"'position' has shape \(60, 3\), expected \(60, 2\)"),
        ("goal", (60, 1), r"'goal' \(it moves with 'position'\) has shape \(60, 1\)"),
        (("next", "velocity"), (60, 2, 1), r"'next.velocity' .* has shape \(60, 2, 1\)"),
    ],
)
def test_shape_mismatches_are_named(key, shape, match):
    data = make_data()
    del data[key]
    data.set(key, torch.zeros(shape))
    with pytest.raises(ValueError, match=match):
        transform()(data)


def test_integer_state_is_an_error():
    data = make_data()
    data["position"] = data["position"].long()
    with pytest.raises(TypeError, match=r"'position' is torch\.int64"):
        transform()(data)


def test_bad_offsets_are_named():
    t = transform()
    data = make_data()
    with pytest.raises(KeyError, match="'velocity'"):
        t(data.clone(), offsets=TensorDict({"position": torch.zeros(60, 2)}, [60]))
    with pytest.raises(ValueError, match=r"offsets\['position'\] has shape \(60, 3\)"):
        t(
            data.clone(),
            offsets=TensorDict(
                {"position": torch.zeros(60, 3), "velocity": torch.zeros(60, 2)}, [60]
            ),
        )


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"goal_keys": {"goal": "orientation"}}, ValueError, "'orientation', which has no bounds"),
        ({"goal_keys": {"velocity": "position"}}, ValueError, "'velocity' is a state key"),
        ({"p": 1.5}, ValueError, "p must be a probability"),
        ({"generator": 3}, TypeError, "torch.Generator"),
        ({"goal_keys": [("goal", "position")]}, TypeError, "goal_keys must be a mapping"),
        ({"goal_keys": "goal"}, TypeError, "goal_keys must be a mapping"),
    ],
)
def test_constructor_validation(kwargs, error, match):
    with pytest.raises(error, match=match):
        EquivariantAugment(pm_bounds(), **kwargs)
    with pytest.raises(TypeError, match="TranslationBounds"):
        EquivariantAugment({"position": (0.0, 1.0)})


def test_augment_materializes_m_translated_copies():
    data = make_data()
    original = data.clone()

    def run():
        return augment(
            data,
            pm_bounds(),
            copies=4,
            goal_keys={"goal": "position"},
            generator=torch.Generator().manual_seed(0),
        )

    out = run()
    assert out.batch_size == (240,)
    assert (data == original).all()
    stacked = torch.cat([original] * 4)
    offsets = TensorDict(
        {
            "position": out["position"] - stacked["position"],
            "velocity": out["velocity"] - stacked["velocity"],
        },
        [240],
    )
    check_translation(stacked, out, offsets, pm_bounds(), {"goal": "position"})
    copies = offsets["position"].reshape(4, 60, 2)
    assert not torch.allclose(copies[0], copies[1])
    assert (run() == out).all()


def test_augment_with_traj_key_shares_offsets_per_trajectory_and_copy():
    data = make_data(n=40, traj_len=10)
    out = augment(data, pm_bounds(), copies=2, traj_key=TRAJ, goal_keys={"goal": "position"})
    u = (out["position"] - torch.cat([data, data])["position"]).reshape(2, 4, 10, 2)
    torch.testing.assert_close(u, u[:, :, :1].expand_as(u))
    assert not torch.allclose(u[0], u[1])


@pytest.mark.parametrize("copies", [0, 1.5])
def test_augment_validates_copies(copies):
    with pytest.raises(ValueError, match="copies must be a positive integer"):
        augment(make_data(), pm_bounds(), copies=copies)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_offsets_are_created_on_the_data_device():
    data = make_data().to("cuda")
    t = transform()
    out = t(data)
    assert out["position"].device.type == "cuda"
    assert out["edas", "offset", "position"].device.type == "cuda"


@pytest.mark.slow
@settings(max_examples=1000, deadline=None)
@given(
    storage=st.sampled_from(["tensor", "memmap"]),
    sampler=st.sampled_from(["random", "without_replacement", "slice"]),
    float64=st.booleans(),
    p=st.floats(0.0, 1.0),
    per_trajectory=st.booleans(),
    slices=st.integers(1, 8),
    seed=st.integers(0, 2**31 - 1),
)
def test_soak_every_buffer_configuration_keeps_the_invariants(
    storage, sampler, float64, p, per_trajectory, slices, seed
):
    import tempfile

    dtype = torch.float64 if float64 else torch.float32
    raw = make_data(n=120, traj_len=10, dtype=dtype, seed=seed)
    with tempfile.TemporaryDirectory() as scratch:
        store = (
            LazyTensorStorage(120)
            if storage == "tensor"
            else LazyMemmapStorage(120, scratch_dir=scratch)
        )
        chosen = {
            "random": None,
            "without_replacement": SamplerWithoutReplacement(),
            "slice": SliceSampler(slice_len=5, traj_key=TRAJ),
        }[sampler]
        rb = TensorDictReplayBuffer(storage=store, sampler=chosen, batch_size=5 * slices)
        rb.extend(raw)
        t = transform(
            p=p,
            traj_key=TRAJ if per_trajectory else None,
            generator=torch.Generator().manual_seed(seed),
        )
        rb.append_transform(t)
        for _ in range(3):
            batch = rb.sample()
            before = raw[batch["index"].reshape(-1)]
            # A SliceSampler marks slice ends as truncated/done: TorchRL's doing, not ours.
            ignore = {("next", "done"), ("next", "truncated")} if sampler == "slice" else ()
            offsets = batch["edas", "offset"]
            check_translation(before, batch, offsets, t.bounds, {"goal": "position"}, ignore=ignore)
            if per_trajectory:
                u, ids = offsets["position"], batch[TRAJ]
                for traj in ids.unique():
                    rows = u[ids == traj]
                    assert torch.equal(rows, rows[:1].expand_as(rows))
        stored = rb.storage[torch.arange(120)]
        assert torch.equal(stored["position"], raw["position"])


def test_new_bounds_from_a_state_dict_take_effect_after_sampling():
    data = make_data()
    t = transform()
    t(data.clone())
    wide = EquivariantAugment(
        TranslationBounds(
            {"position": ([5.0, 5.0], [6.0, 6.0]), "velocity": ([0.0, 0.0], [0.0, 0.0])}
        ),
        goal_keys={"goal": "position"},
    )
    t.load_state_dict(wide.state_dict())
    assert bool((t(data.clone())["edas", "offset", "position"] >= 5.0).all())
    t64 = t.to(torch.float64)
    u = t64(make_data(dtype=torch.float64))["edas", "offset", "position"]
    assert u.dtype == torch.float64
    assert bool((u >= 5.0).all())


@pytest.mark.parametrize("dims", [[0, 1], slice(0, 2), [2, 0]])
def test_goal_sharing_some_coordinates_of_a_flat_observation(dims):
    n = 50
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(n, 4, generator=g)
    data = TensorDict(
        {
            "observation": obs,
            "desired_goal": torch.randn(n, 2, generator=g),
            "next": {"observation": obs + 0.1, "desired_goal": torch.randn(n, 2, generator=g)},
        },
        [n],
    )
    bounds = TranslationBounds({"observation": ([-1.0, -2.0, -3.0, 0.0], [1.0, 2.0, 3.0, 0.0])})
    t = EquivariantAugment(bounds, goal_keys={"desired_goal": ("observation", dims)})
    out = t(data.clone())
    index = [0, 1] if not isinstance(dims, list) else dims
    u = out["edas", "offset", "observation"]
    torch.testing.assert_close(out["desired_goal"], data["desired_goal"] + u[:, index])
    torch.testing.assert_close(
        out["next", "desired_goal"], data["next", "desired_goal"] + u[:, index]
    )
    torch.testing.assert_close(
        out["desired_goal"] - out["observation"][:, index],
        data["desired_goal"] - data["observation"][:, index],
    )
    assert "desired_goal" in repr(t)


@pytest.mark.parametrize(
    "dims, match",
    [
        ([0, 4], r"dims \[0, 4\] must be distinct integers in \[0, 4\)"),
        ([1, 1], "must be distinct"),
        ([], "must be distinct"),
    ],
)
def test_bad_goal_dims_are_named(dims, match):
    bounds = TranslationBounds({"observation": ([0.0] * 4, [1.0] * 4)})
    with pytest.raises(ValueError, match=match):
        EquivariantAugment(bounds, goal_keys={"goal": ("observation", dims)})


def test_goal_dims_need_a_flat_state_and_the_right_goal_shape():
    bounds = TranslationBounds({"s": (torch.zeros(2, 2), torch.ones(2, 2))})
    with pytest.raises(ValueError, match="needs a flat feature shape"):
        EquivariantAugment(bounds, goal_keys={"goal": ("s", [0])})
    t = EquivariantAugment(
        TranslationBounds({"s": ([0.0] * 3, [1.0] * 3)}), goal_keys={"goal": ("s", [0, 1])}
    )
    data = TensorDict(
        {"s": torch.zeros(5, 3), "goal": torch.zeros(5, 3), "next": {"s": torch.zeros(5, 3)}}, [5]
    )
    with pytest.raises(ValueError, match=r"'goal' \(it moves with 's'\) has shape \(5, 3\)"):
        t(data)


def test_nested_state_and_goal_keys_move_together():
    n = 6
    pos = torch.randn(n, 2)
    data = TensorDict(
        {
            ("agent", "pos"): pos,
            ("task", "goal"): torch.ones(n, 2),
            ("next", "agent", "pos"): pos + 0.5,
        },
        [n],
    )
    t = EquivariantAugment(
        TranslationBounds({("agent", "pos"): ([-1.0, -1.0], [1.0, 1.0])}),
        goal_keys={("task", "goal"): ("agent", "pos")},
    )
    out = t(data.clone())
    u = out["edas", "offset", "agent", "pos"]
    assert (u != 0).all()
    torch.testing.assert_close(out["agent", "pos"], pos + u)
    torch.testing.assert_close(
        out["next", "agent", "pos"] - out["agent", "pos"], torch.full((n, 2), 0.5)
    )
    torch.testing.assert_close(out["task", "goal"] - out["agent", "pos"], 1 - pos)
    del data["next", "agent"]
    with pytest.raises(KeyError, match=r"'next\.agent\.pos' not found"):
        t(data)


@settings(max_examples=30, deadline=None)
@given(data=st.data(), n=st.integers(1, 20), dim=st.integers(1, 5), seed=st.integers(0, 999))
def test_a_goal_of_some_coordinates_keeps_its_offset_to_them(data, n, dim, seed):
    """A goal sharing coordinates ``dims`` of a flat state moves by the offset of exactly
    those coordinates: ``goal - state[..., dims]`` is unchanged, for any dims and bounds."""
    dims = data.draw(st.lists(st.integers(0, dim - 1), min_size=1, max_size=dim, unique=True))
    low = torch.tensor(data.draw(st.lists(st.floats(-2, 0), min_size=dim, max_size=dim)))
    high = low + torch.tensor(data.draw(st.lists(st.floats(0, 2), min_size=dim, max_size=dim)))
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, dim, generator=g)
    before = TensorDict(
        {"obs": obs, "goal": torch.randn(n, len(dims), generator=g), ("next", "obs"): obs + 1},
        [n],
    )
    t = EquivariantAugment(
        TranslationBounds({"obs": (low, high)}),
        goal_keys={"goal": ("obs", dims)},
        generator=torch.Generator().manual_seed(seed),
    )
    after = t(before.clone())
    offset = after["edas", "offset", "obs"]
    torch.testing.assert_close(after["goal"], before["goal"] + offset[:, dims])
    torch.testing.assert_close(
        after["goal"] - after["obs"][:, dims], before["goal"] - before["obs"][:, dims]
    )
    torch.testing.assert_close(after["next", "obs"] - after["obs"], before["next", "obs"] - obs)


@settings(max_examples=30, deadline=None)
@given(
    n=st.integers(1, 30),
    lows=st.lists(st.floats(-3, 0), min_size=4, max_size=4),
    widths=st.lists(st.floats(0, 3), min_size=4, max_size=4),
    seed=st.integers(0, 999),
)
def test_recorded_offsets_replay_a_batch_through_a_state_dict_round_trip(n, lows, widths, seed):
    """A transform loaded from another's state dict has its bounds, and the offsets a batch
    records translate the untranslated batch to the same numbers, bit for bit."""
    low, high = torch.tensor(lows), torch.tensor(lows) + torch.tensor(widths)
    bounds = TranslationBounds({"position": (low[:2], high[:2]), "velocity": (low[2:], high[2:])})
    before = make_data(n, traj_len=5, seed=seed)
    original = EquivariantAugment(
        bounds, goal_keys={"goal": "position"}, generator=torch.Generator().manual_seed(seed)
    )
    after = original(before.clone())
    loaded = EquivariantAugment(pm_bounds(), goal_keys={"goal": "position"})
    loaded.load_state_dict(original.state_dict())
    assert loaded.bounds == original.bounds == bounds
    replayed = loaded(before.clone(), offsets=after["edas", "offset"])
    assert (replayed == after).all()
