"""EquivariantAugment with TorchRL's OfflineToOnlineReplayBuffer: offline rows translated,
online rows untouched, one offset entry across both halves."""

import pytest
import torch
from _synthetic import position_bounds, walled
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, OfflineToOnlineReplayBuffer, ReplayBuffer
from torchrl.envs import EnvBase, TransformedEnv

from torchrl_edas import DynamicsModel, EquivariantAugment, TranslationBounds, ValidityCheck

OFFSET = ("edas", "offset")
ONLINE = 1000  # online rows' ids start here, the offline ones at 0


def rows(n, first_id, seed, dtype=torch.float32):
    """Transitions tagged by ``id``, so a mixed batch tells which half each row came from."""
    g = torch.Generator().manual_seed(seed)
    position = torch.randn(n, 2, generator=g, dtype=dtype)
    velocity = torch.randn(n, 2, generator=g, dtype=dtype)
    goal = torch.randn(n, 2, generator=g, dtype=dtype)
    return TensorDict(
        {
            "id": torch.arange(first_id, first_id + n),
            "position": position,
            "velocity": velocity,
            "goal": goal,
            "next": {"position": position + 0.1 * velocity, "velocity": velocity, "goal": goal},
        },
        batch_size=[n],
    )


def transform(**kwargs):
    bounds = position_bounds([1.0, 1.0], [2.0, 2.0])  # every offline row moves, by >= 1
    return EquivariantAugment(
        bounds, goal_keys={"goal": "position"}, generator=torch.Generator().manual_seed(0), **kwargs
    )


def mixed(t, *, fraction=0.5, batch_size=16, online=True, n=50):
    offline = ReplayBuffer(storage=LazyTensorStorage(n), transform=t)
    offline.extend(rows(n, 0, seed=0))
    rb = OfflineToOnlineReplayBuffer(
        offline, online_capacity=n, offline_fraction=fraction, batch_size=batch_size
    )
    if online:
        rb.online_buffer.append_transform(t.untranslated())
        rb.extend(rows(n, ONLINE, seed=1))
    return rb


def check_rows(batch, rb):
    """Offline rows moved by their recorded offset, goals and steps with them; online rows
    exactly as stored, with a zero offset."""
    is_online = batch["id"] >= ONLINE
    for half, mask in (("offline", ~is_online), ("online", is_online)):
        if not mask.any():
            continue
        part = batch[mask]
        buffer = rb.online_buffer if half == "online" else rb.offline_buffer
        raw = buffer.storage[:][part["id"] - (ONLINE if half == "online" else 0)]
        u = part[OFFSET, "position"]
        assert (part[OFFSET, "velocity"] == 0).all()
        if half == "online":
            assert (u == 0).all() and u.dtype == raw["position"].dtype
            assert (part.exclude("edas") == raw).all()
        else:
            assert (u >= 1).all()
            for key in ("position", "goal", ("next", "position"), ("next", "goal")):
                torch.testing.assert_close(part[key] - u, raw[key])
            assert (part["velocity"] == raw["velocity"]).all()


def test_offline_rows_are_translated_and_online_rows_untouched():
    rb = mixed(transform())
    before = rb.online_buffer.storage[:].clone()
    batch = rb.sample()
    assert batch.batch_size == (16,) and int((batch["id"] >= ONLINE).sum()) == 8
    check_rows(batch, rb)
    assert (rb.online_buffer.storage[:] == before).all()


@settings(max_examples=40, deadline=None)
@given(fraction=st.floats(0.01, 0.99), batch_size=st.integers(1, 40), anneal=st.booleans())
def test_every_split_concatenates_with_one_offset_entry(fraction, batch_size, anneal):
    rb = mixed(transform(), fraction=fraction, batch_size=batch_size)
    if anneal:  # the offline share annealed to 0: online rows alone, zero offsets
        rb.anneal(step=1, total_steps=1)
    batch = rb.sample()
    n_offline = 0 if anneal else round(fraction * batch_size)
    assert int((batch["id"] < ONLINE).sum()) == n_offline
    check_rows(batch, rb)


def test_before_any_online_data_every_row_is_offline_and_translated():
    t = transform()
    rb = mixed(t, online=False)
    rb.online_buffer.append_transform(t.untranslated())
    batch = rb.sample()
    assert (batch["id"] < ONLINE).all()
    check_rows(batch, rb)


def test_without_untranslated_the_halves_do_not_concatenate():
    """TorchRL's own error, which untranslated() avoids: the online half lacks the offsets."""
    t = transform()
    rb = mixed(t, online=False)
    rb.extend(rows(50, ONLINE, seed=1))
    with pytest.raises(KeyError, match="incompatible"):
        rb.sample()


def test_as_the_mixed_buffers_transform_it_translates_every_row():
    """The documented behaviour: the mixed batch does not say where its rows came from."""
    offline = ReplayBuffer(storage=LazyTensorStorage(50))
    offline.extend(rows(50, 0, seed=0))
    rb = OfflineToOnlineReplayBuffer(
        offline, online_capacity=50, batch_size=16, transform=transform()
    )
    rb.extend(rows(50, ONLINE, seed=1))
    batch = rb.sample()
    assert int((batch["id"] >= ONLINE).sum()) == 8
    assert (batch[OFFSET, "position"] >= 1).all()  # online rows too
    online = batch[batch["id"] >= ONLINE]
    raw = rb.online_buffer.storage[:][online["id"] - ONLINE]
    torch.testing.assert_close(online["position"] - online[OFFSET, "position"], raw["position"])


def test_untranslated_records_false_validity_where_the_check_records_it():
    data = walled(200, 0)
    model = DynamicsModel(state_keys=["position"], num_cells=(8,))
    model.fit(data, steps=5, seed=0, progress=False)
    check = ValidityCheck([model], state_keys=["position"]).calibrate(walled(100, 1))
    bounds = TranslationBounds({"position": ([-0.1, -0.1], [0.1, 0.1])})
    t = EquivariantAugment(
        bounds, goal_keys={}, validity=check, redraws=0,
        generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    offline = ReplayBuffer(storage=LazyTensorStorage(200), transform=t)
    offline.extend(data)
    rb = OfflineToOnlineReplayBuffer(offline, online_capacity=100, batch_size=20)
    rb.online_buffer.append_transform(t.untranslated())
    rb.extend(walled(100, 2))
    batch = rb.sample()
    assert batch["edas", "valid"].shape == (20, 1)
    assert not batch["edas", "valid"][10:].any()
    assert (batch[OFFSET, "position"][10:] == 0).all()
    # Where an offline row was judged valid it moved; where not, its offset is zero.
    moved = (batch[OFFSET, "position"][:10] != 0).any(-1, keepdim=True)
    assert (moved == batch["edas", "valid"][:10]).all()


def test_untranslated_without_offset_key_records_nothing():
    t = transform(offset_key=None)
    rb = mixed(t)
    batch = rb.sample()
    assert "edas" not in batch
    online = batch[batch["id"] >= ONLINE]
    assert (online == rb.online_buffer.storage[:][online["id"] - ONLINE]).all()


def test_untranslated_keeps_an_offset_already_there():
    t = transform().untranslated()
    td = rows(4, 0, seed=0).set(OFFSET, TensorDict({"position": torch.ones(4, 2)}, [4]))
    out = t(td)
    assert (out[OFFSET, "position"] == 1).all() and (out[OFFSET, "velocity"] == 0).all()


@pytest.mark.parametrize(
    "change, error, match",
    [
        (lambda td: td.exclude("velocity"), KeyError, "'velocity' is missing in the sampled"),
        (
            lambda td: td.set("position", torch.zeros(8, 3)),
            ValueError,
            r"'position' is of shape \(8, 3\) in the sampled batch, expected \(8, 2\)",
        ),
    ],
)
def test_untranslated_names_a_missing_or_misshapen_state_key(change, error, match):
    with pytest.raises(error, match=match):
        transform().untranslated()(change(rows(8, 0, seed=0)))


def test_untranslated_refuses_an_environment():
    class Dummy(EnvBase):
        def _reset(self, td):
            return td

        def _step(self, td):
            return td

        def _set_seed(self, seed):
            return seed

    env = TransformedEnv(Dummy(), transform().untranslated())
    with pytest.raises(RuntimeError, match="replay-buffer transform"):
        env.transform._call(rows(2, 0, seed=0))
