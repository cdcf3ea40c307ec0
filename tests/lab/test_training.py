"""The lab's training entry point: learners by name, TorchRL losses, the loop."""

from __future__ import annotations

import dataclasses
import functools
import json
import subprocess
import sys
import warnings

import pytest
import torch
from _synthetic import point_batch, position_bounds, walled
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from torchrl_edas import EquivariantAugment, TranslationBounds, export_policy
from torchrl_edas.experiments.training import LEARNERS, TrainConfig, make_loss, train_policy

KEYS = ["position", "velocity", "goal"]
KEYS_MOVED = ["position", "goal", ("next", "position")]


def batch(n: int = 64, seed: int = 0) -> TensorDict:
    return point_batch(n, seed, transitions=True)


def test_behaviour_cloning_trains_the_actor_alone_on_float64_data():
    """``learner="bc"`` is TorchRL's BCLoss: no critic, no target update, no warning, and
    the policy learns the data's action law."""
    data = batch(512)
    data["action"] = (-5.0 * data["position"]).float()
    config = TrainConfig(learner="bc", num_cells=(32,), batch_size=64, lr=3e-3)

    def error(actor) -> float:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return (actor(data.float())["action"] - data["action"]).abs().mean().item()

    torch.manual_seed(0)
    untrained = error(
        train_policy(
            data, dataclasses.replace(config, steps=1), in_keys=KEYS, progress=False
        ).policy
    )
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        trained = train_policy(
            data, dataclasses.replace(config, steps=400), in_keys=KEYS, progress=False
        ).policy
    assert trained.__class__.__name__ == "ProbabilisticActor"
    assert error(trained) < 0.1 < untrained


@pytest.mark.parametrize("learner", LEARNERS)
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_every_learner_trains_on_translated_float64_batches(learner, monkeypatch):
    data = batch(256)
    bounds = TranslationBounds({"position": ([-0.5, -0.5], [0.5, 0.5])})
    config = TrainConfig(learner=learner, steps=3, batch_size=16, num_cells=(8,))
    torch.manual_seed(0)
    before = make_loss(data, config, in_keys=KEYS, goal_keys={"goal": "position"})[1]
    seen = []  # every batch the loss is given
    call = LossModule.__call__

    def spy(self, td, *args, **kwargs):
        seen.append(td.clone())
        return call(self, td, *args, **kwargs)

    monkeypatch.setattr(LossModule, "__call__", spy)
    torch.manual_seed(0)
    policy = train_policy(
        data,
        config,
        in_keys=KEYS,
        augment=functools.partial(EquivariantAugment, bounds, goal_keys={"goal": "position"}),
        goal_keys={"goal": "position"},
        generator=torch.Generator().manual_seed(0),
        progress=False,
    ).policy
    monkeypatch.undo()
    # The loss saw translated batches: each row, against the data's (positions within 0.15
    # of the origin), moved by up to 0.5, its goal (at the origin) with it, next - state kept.
    assert len(seen) == config.steps
    for seen_batch in seen:
        raw = data[seen_batch["index"]]
        position, goal, after = (seen_batch[k].double() for k in KEYS_MOVED)
        moved = position - raw["position"]
        assert moved.abs().max() > 0.3, "the loss was given untranslated batches"
        torch.testing.assert_close(goal, moved, rtol=0, atol=1e-6)
        step = raw["next", "position"] - raw["position"]
        torch.testing.assert_close(after - position, step, rtol=0, atol=1e-6)
    # The same initialization, then trained: the parameters moved, and stayed finite.
    moved = [not torch.equal(p, q) for p, q in zip(before.parameters(), policy.parameters())]
    assert any(moved)
    assert all(torch.isfinite(p).all() for p in policy.parameters())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action, untrained = (actor(data.float())["action"] for actor in (policy, before))
    assert action.shape == (256, 2) and not torch.equal(action, untrained)


def test_learner_is_chosen_by_name_and_checked():
    with pytest.raises(ValueError, match=r"learner must be one of .*'crr'.*got 'sac'"):
        TrainConfig(learner="sac")
    with pytest.raises(ValueError, match="relabel_ratio must be in"):
        TrainConfig(relabel_ratio=1.5)


def test_relabelling_without_a_reward_function_is_refused():
    config = TrainConfig(steps=1, batch_size=8, num_cells=(8,), relabel_ratio=0.5)
    with pytest.raises(ValueError, match="relabel_ratio > 0 needs the task's reward_fn"):
        train_policy(batch(), config, in_keys=KEYS, progress=False)


GOALS = {"goal": "position"}
BOUNDS = position_bounds([-0.3, -0.3], [0.3, 0.3])


def _reward(achieved, goal):
    return -(achieved - goal).norm(dim=-1, keepdim=True)


def _run(config, **kwargs):
    torch.manual_seed(0)
    return train_policy(
        batch(256), config, in_keys=KEYS, augment=functools.partial(EquivariantAugment, BOUNDS,
        goal_keys=GOALS), goal_keys=GOALS, reward_fn=_reward,
        generator=torch.Generator().manual_seed(1), progress=False, **kwargs,
    )  # fmt: skip


@pytest.mark.parametrize("learner", ["crr", "bc", "iql"])
def test_a_run_resumed_from_its_checkpoint_ends_as_an_uninterrupted_one(tmp_path, learner):
    """Relabelling, translation, sampling, the actor's action samples and Adam all resume
    where they were: the parameters end bit-identical."""
    config = TrainConfig(learner=learner, steps=24, batch_size=16, num_cells=(8,))
    config = dataclasses.replace(config, relabel_ratio=0.5)
    whole = _run(config)
    path = tmp_path / "run.pt"
    _run(dataclasses.replace(config, steps=10), checkpoint=path, checkpoint_every=5)
    resumed = _run(config, resume=path)
    assert resumed.step == whole.step == 24
    for (name, a), b in zip(whole.loss.state_dict().items(), resumed.loss.state_dict().values()):
        assert torch.equal(a, b), name


def test_checkpoints_load_with_weights_only_in_a_fresh_process_and_act_the_same(tmp_path):
    """A d3rlpy user's workflow: train from a TensorDict with the defaults, save, reload in a
    new process with weights_only=True and the library alone (the lab and its simulators
    not importable there), get the same actions; export and compare."""
    data = batch(256)
    torch.manual_seed(0)
    run = train_policy(
        data, TrainConfig(steps=5, batch_size=16, num_cells=(8,)), in_keys=KEYS,
        goal_keys=GOALS, checkpoint=tmp_path / "run.pt", progress=False,
    )  # fmt: skip
    torch.save(data.float()[:20].to_dict(), tmp_path / "obs.pt")
    code = (
        "import json, sys\n"
        "for name in ('torchrl_edas.experiments', 'dm_control', 'mujoco', 'gymnasium',\n"
        "             'gymnasium_robotics', 'ogbench'):\n"
        "    sys.modules[name] = None  # not importable: reloading must not need them\n"
        "import torch\n"
        "from tensordict import TensorDict\n"
        "from torchrl.envs.utils import ExplorationType, set_exploration_type\n"
        "from torchrl_edas import load_policy\n"
        "policy = load_policy(sys.argv[1])\n"
        "obs = TensorDict(torch.load(sys.argv[2], weights_only=True), [20])\n"
        "with set_exploration_type(ExplorationType.DETERMINISTIC):\n"
        "    print(json.dumps(policy(obs)['action'].tolist()))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "run.pt"), str(tmp_path / "obs.pt")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    reloaded = torch.tensor(json.loads(proc.stdout.splitlines()[-1]))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        live = run.policy(data.float()[:20])["action"]
    assert torch.equal(reloaded, live)
    program = torch.export.load(export_policy(run.policy, data.float()[:8], tmp_path / "p.pt2"))
    assert torch.equal(program.module()(*(data.float()[:20][k] for k in KEYS)), live)


@pytest.mark.parametrize("learner", LEARNERS)
def test_every_learners_checkpoint_carries_a_policy_the_library_reloads(learner):
    """The checkpoint's "policy" entry (the library's format) gives the trained policy's
    actions, with the TanhNormal or the deterministic actor the learner trains; the lab's
    load_policy agrees."""
    from torchrl_edas import load_policy as library_load_policy
    from torchrl_edas.experiments.training import load_policy

    config = TrainConfig(learner=learner, steps=3, batch_size=16, num_cells=(8,))
    run = _run(config)
    state = run.checkpoint
    assert state["format"] == 2 and state["policy"]["format"] == "torchrl_edas.policy/1"
    expected = "deterministic" if learner in ("bc_mse", "td3bc") else "TanhNormal"
    assert state["policy"]["spec"]["distribution"] == expected
    probe = batch(16, seed=5).float()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        live = run.policy(probe.clone())["action"]
        assert torch.equal(library_load_policy(state)(probe.clone())["action"], live)
        assert torch.equal(load_policy(state)(probe.clone())["action"], live)


def test_checkpoints_of_format_1_stay_readable_by_the_lab_and_are_refused_by_the_library():
    """A checkpoint written before checkpoints carried the policy part: the lab rebuilds its
    loss and reads it; the library says where to go."""
    from torchrl_edas import load_policy as library_load_policy
    from torchrl_edas.experiments.training import load_policy

    run = _run(TrainConfig(steps=3, batch_size=16, num_cells=(8,)))
    old = {k: v for k, v in run.checkpoint.items() if k != "policy"} | {"format": 1}
    probe = batch(16, seed=5).float()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        live = run.policy(probe.clone())["action"]
        assert torch.equal(load_policy(old)(probe.clone())["action"], live)
    with pytest.raises(ValueError, match="format 1, which carries no policy part"):
        library_load_policy(old)
    with pytest.raises(ValueError, match=r"not a train_policy checkpoint of format \(1, 2\)"):
        load_policy(old | {"format": 7})
    resumed = _run(TrainConfig(steps=5, batch_size=16, num_cells=(8,)), resume=old)
    assert resumed.step == 5


def test_callbacks_and_timings_reach_the_logger():
    calls = []

    def score(step, policy):
        calls.append(step)
        return {"return": float(step)}

    logged = []

    class Recorder:
        def log_scalar(self, name, value, step=None):
            logged.append((name, step))

    config = TrainConfig(steps=6, batch_size=8, num_cells=(8,))
    run = _run(config, callbacks={"eval": score}, callback_every=3, logger=Recorder())
    assert calls == [3, 6] and run.metrics["eval/return"] == 6.0
    names = {name for name, _ in logged}
    assert {"train/sample_ms", "train/update_ms", "train/eval/return", "train/loss_actor"} <= names
    assert run.metrics["sample_ms"] > 0 and run.metrics["update_ms"] > 0


def test_loss_settings_and_ready_losses_reach_the_loop():
    config = TrainConfig(steps=2, batch_size=8, num_cells=(8,))
    tuned = dataclasses.replace(config, loss_kwargs={"n_action_samples": 7, "max_weight": 5.0})
    run = _run(tuned)
    assert run.loss.n_action_samples == 7 and run.loss.max_weight == 5.0
    loss, _ = make_loss(batch(16), config, in_keys=KEYS, goal_keys=GOALS)
    loss.make_value_estimator(gamma=0.9)
    assert _run(config, loss=loss).loss is loss
    with pytest.raises(TypeError, match="LossModule with an actor_network"):
        _run(config, loss=torch.nn.Linear(2, 2))


@pytest.mark.parametrize("learner", ["crr", "iql"])
def test_fast_settings_are_the_default_and_train_the_same_networks_rounded_otherwise(learner):
    """fast, the default: CRR's critics in a loop, Adam's fused kernel; fast=False, the vmap
    and multi-tensor path, is the same algorithm, so the same networks up to float32 rounding
    after a few steps."""
    config = TrainConfig(learner=learner, steps=4, batch_size=16, num_cells=(8,))
    assert config.fast
    old, default = _run(dataclasses.replace(config, fast=False)), _run(config)
    assert default.optimizer.defaults["fused"] and not old.optimizer.defaults["fused"]
    assert old.optimizer.defaults["foreach"]
    if learner == "crr":
        assert default.loss.deactivate_vmap and not old.loss.deactivate_vmap
    for (name, a), b in zip(old.loss.state_dict().items(), default.loss.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=name)


def _compiles(monkeypatch, *, warmup: float = 1.0, saving: float = 0.25) -> list:
    """Records the losses ``torch.compile`` is asked for (returning them as they are), with a
    break-even of ``warmup / saving`` CRR steps."""
    from torchrl_edas import CRRLoss
    from torchrl_edas.experiments.training import loop

    compiled = []
    monkeypatch.setattr(loop.torch, "compile", lambda fn: compiled.append(fn) or fn)
    monkeypatch.setitem(loop.COMPILE_WARMUP_S, CRRLoss, warmup)
    monkeypatch.setitem(loop.COMPILE_SAVING_S, CRRLoss, saving)
    return compiled


@pytest.mark.parametrize(
    ("steps", "start", "compiled"), [(3, 0, False), (5, 0, True), (6, 2, False)]
)
def test_compile_auto_compiles_crr_from_the_break_even_of_the_steps_left(
    monkeypatch, steps, start, compiled
):
    """``compile="auto"`` (the default): compiled when the steps still to run, times the
    saving a step, pass the warm-up (here 1 s / 0.25 s = 4 steps); no real compile."""
    from torchrl_edas.experiments.training import loop, offline_buffer

    calls = _compiles(monkeypatch)
    assert TrainConfig().compile == "auto"
    if start == 0:
        result = _run(TrainConfig(steps=steps, batch_size=16, num_cells=(8,)))
        assert [c is result.loss for c in calls] == ([True] if compiled else [])
    else:  # a resumed run counts the steps it has left
        loss, _ = make_loss(batch(64), TrainConfig(num_cells=(8,)), in_keys=KEYS)
        rb = offline_buffer(batch(64), batch_size=16)
        loop.train_offline(loss, rb, steps=steps, start=start, progress=False)
        assert calls == []


def test_compile_auto_keeps_the_other_learners_and_the_main_jobs_budget_eager(monkeypatch):
    """Without a measured saving (IQL here) no budget compiles; with the measured constants
    the main job's 1,500 CRR steps stay eager and a long run compiles."""
    from torchrl_edas import CRRLoss
    from torchrl_edas.experiments.training.loop import compile_pays

    config = TrainConfig(learner="iql", steps=6, batch_size=16, num_cells=(8,))
    calls = _compiles(monkeypatch, warmup=0.0)
    _run(config)
    assert calls == []
    monkeypatch.undo()
    crr, _ = make_loss(batch(64), TrainConfig(num_cells=(8,)), in_keys=KEYS)
    assert isinstance(crr, CRRLoss) and not compile_pays(crr, 1500) and compile_pays(crr, 10**6)
    assert not compile_pays(make_loss(batch(64), config, in_keys=KEYS)[0], 10**6)


@pytest.mark.parametrize("value", ["yes", 1, None])
def test_a_compile_setting_other_than_true_false_or_auto_is_refused(value):
    from torchrl_edas.experiments.training import loop

    with pytest.raises(ValueError, match=f"compile must be True, False or 'auto', got {value!r}"):
        TrainConfig(compile=value)
    loss, _ = make_loss(batch(64), TrainConfig(num_cells=(8,)), in_keys=KEYS)
    with pytest.raises(ValueError, match="compile must be True, False or 'auto'"):
        loop.train_offline(loss, None, steps=1, compile=value)


def test_the_pandas_look_up_is_cached_installed_or_not(monkeypatch):
    """tensordict looks pandas up at every module output: a module that is not installed is
    marked absent in sys.modules (find_spec answers None at once), an installed one imported."""
    import importlib.util

    from torchrl_edas.experiments.training import loop

    absent = "a_module_that_is_not_installed"
    monkeypatch.delitem(sys.modules, absent, raising=False)
    assert not loop._cache_lookup(absent)
    assert sys.modules[absent] is None and importlib.util.find_spec(absent) is None
    with pytest.raises(ModuleNotFoundError):
        __import__(absent)
    del sys.modules[absent]
    assert loop._cache_lookup("json") and importlib.util.find_spec("json") is not None
    installed = importlib.util.find_spec("pandas") is not None
    assert loop.cache_pandas_lookup() is installed and "pandas" in sys.modules


def test_the_target_update_is_torchrls_soft_update_bit_for_bit(monkeypatch):
    """ForeachSoftUpdate lerps the parameter TensorDicts where SoftUpdate lerps their .data
    copies: every parameter and target ends the same after a run."""
    from torchrl.objectives import SoftUpdate

    from torchrl_edas.experiments.training import policy as training

    config = TrainConfig(steps=6, batch_size=16, num_cells=(8,))
    ours = _run(config)
    monkeypatch.setattr(training, "soft_update", lambda loss, tau: SoftUpdate(loss, tau=tau))
    theirs = _run(config)
    state = ours.loss.state_dict()
    assert sum(k.startswith("target_") for k in state) >= 6
    for (name, a), b in zip(state.items(), theirs.loss.state_dict().values()):
        assert torch.equal(a, b), name


@pytest.mark.slow
def test_the_compiled_update_trains_the_same_networks():
    """torch.compile of the loss's forward: close to the eager update, not bit for bit (the
    compiled kernels fuse and reorder floating-point work)."""
    config = TrainConfig(steps=4, batch_size=16, num_cells=(8,))
    eager = _run(config)
    compiled = _run(dataclasses.replace(config, compile=True))
    for (name, a), b in zip(eager.loss.state_dict().items(), compiled.loss.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=name)


def test_the_buffer_builds_the_augmentation_it_is_given_with_its_generator():
    """The factory's settings reach the transform whole (redraws was once dropped on the way
    when settings were relayed: the maze example's checked variants trained with one redraw,
    not six), and the transform draws from the buffer's generator."""
    from torchrl_edas.experiments.training import offline_buffer

    bounds = TranslationBounds({"position": ([-1.0, -1.0], [1.0, 1.0])})
    factory = functools.partial(
        EquivariantAugment, bounds, goal_keys={"goal": "position"}, redraws=4, p=0.25
    )
    generator = torch.Generator().manual_seed(0)
    rb = offline_buffer(batch(), batch_size=4000, augment=factory, generator=generator)
    (augment,) = [t for t in rb.transform if isinstance(t, EquivariantAugment)]
    assert augment.redraws == 4 and augment.p == 0.25 and augment.generator is generator
    moved = (rb.sample()["edas", "offset", "position"] != 0).any(-1).float().mean().item()
    assert moved == pytest.approx(0.25, abs=0.03)
    ready = EquivariantAugment(bounds, goal_keys={"goal": "position"})
    assert offline_buffer(batch(), batch_size=8, augment=ready).transform[-1] is ready
    with pytest.raises(TypeError, match="augment's factory must return a Transform, got"):
        offline_buffer(batch(), batch_size=8, augment=lambda generator: bounds)


def test_offline_buffer_takes_the_validity_check(wall_check):
    """(From the library's validity tests: the lab's buffer takes the library's check.)"""
    from torchrl_edas.experiments.training import offline_buffer

    data = walled(500, 9)
    bounds = TranslationBounds({"position": ([-0.5, -0.5], [0.5, 0.5])})
    augment = functools.partial(EquivariantAugment, bounds, goal_keys={}, validity=wall_check)
    rb = offline_buffer(data, batch_size=32, augment=augment)
    assert rb.transform[0].validity is wall_check
    assert rb.sample()["edas", "valid"].shape == (32, 1)
