"""The usual mistakes with the library, each run, and what it gets, word for word.

Each case builds its input (small synthetic data: a double integrator, a point driven to a
goal) and calls the library the wrong way; the row records the error or warning it gets
(``no error`` where it gets none, which the table would show). docs/reliability.md's table
is this script's output.

    python benchmarks/studies/mistakes.py [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import (
    LazyTensorStorage,
    OfflineToOnlineReplayBuffer,
    ReplayBuffer,
    SliceSampler,
    TensorDictReplayBuffer,
)

from torchrl_edas import (
    BoundLearner,
    DynamicsModel,
    EquivariantAugment,
    TranslationBounds,
    augment,
    certify_bounds,
    export_policy,
    exported_signature,
    goal_conditioned_actor,
    load_policy,
    save_policy,
    symmetry_report,
)
from torchrl_edas.experiments.stages import Stages
from torchrl_edas.experiments.training import load_policy as lab_load_policy

ROOT = Path(__file__).resolve().parents[2]  # the repository
KEYS = ["position", "velocity"]


def walk(n: int = 200, traj_len: int = 20) -> TensorDict:
    """A point's positions in [0, 1]^2 moving by 0.01 a step, goal (0, 0), trajectories of 20."""
    position = torch.rand(n, 2, generator=torch.Generator().manual_seed(0))
    return TensorDict(
        {"position": position, "velocity": torch.zeros(n, 2), "goal": torch.zeros(n, 2),
         "collector": {"traj_ids": torch.arange(n) // traj_len},
         "next": {"position": position + 0.01, "velocity": torch.zeros(n, 2)}},
        [n],
    )  # fmt: skip


def integrator(n: int, seed: int = 0, scale: float = 1.0) -> TensorDict:
    """A damped double integrator: ``n`` transitions from states and actions uniform in
    [-scale, scale]^2 (the velocity's and the action's scale 1)."""
    g = torch.Generator().manual_seed(seed)
    p = (torch.rand(n, 2, generator=g) * 2 - 1) * scale
    v, a = (torch.rand(n, 2, generator=g) * 2 - 1 for _ in range(2))
    nxt = {"position": p + 0.1 * v, "velocity": v + 0.1 * (a - 0.1 * v)}
    return TensorDict({"position": p, "velocity": v, "action": a, "next": nxt}, [n])


def reaching(n_traj: int = 40, steps: int = 50) -> TensorDict:
    """A point driven to a random goal per trajectory: its position tracks the goal, its
    velocity does not."""
    g = torch.Generator().manual_seed(0)
    goal = torch.rand(n_traj, 2, generator=g) * 2 - 1
    p, v, rows = torch.rand(n_traj, 2, generator=g) * 2 - 1, torch.zeros(n_traj, 2), []
    for _ in range(steps):
        v_next = 0.8 * v + 0.1 * (goal - p)
        rows.append({"position": p, "velocity": v, "goal": goal, "action": v_next - 0.8 * v,
                     "next": {"position": p + v_next, "velocity": v_next}})  # fmt: skip
        p, v = p + v_next, v_next
    return torch.stack([TensorDict(r, [n_traj]) for r in rows], 1).reshape(-1)


def fitted(data: TensorDict, steps: int, seed: int) -> DynamicsModel:
    model = DynamicsModel(state_keys=KEYS, num_cells=(32, 32))
    model.fit(data, steps=steps, seed=seed, progress=False)
    return model


def cases(work: Path) -> dict[str, Callable[[], object]]:
    """``{what the user does: the call}``; a call returns a string to record instead of an
    error (prefetching: how many batches carried their own offsets)."""
    data = walk()
    pm = TranslationBounds({"position": ([-0.3] * 2, [0.3] * 2), "velocity": ([0.0] * 2,) * 2})
    goals = {"goal": "position"}

    def buffer(transform, **kwargs):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=20, **kwargs)
        rb.extend(data)
        rb.append_transform(transform)
        return rb

    def loads_into_other_keys():
        (work / "rb").mkdir(parents=True, exist_ok=True)
        buffer(EquivariantAugment(pm, goal_keys=goals)).dumps(work / "rb")
        other = TranslationBounds({"observation": ([-1.0] * 4, [1.0] * 4)})
        buffer(EquivariantAugment(other)).loads(work / "rb")

    def prefetch():
        rb = buffer(EquivariantAugment(pm, goal_keys=goals), prefetch=2)
        wrong = 0
        for _ in range(10):
            batch = rb.sample()
            moved = batch["position"] - data[batch["index"]]["position"]
            wrong += not torch.allclose(moved, batch["edas", "offset", "position"], atol=1e-6)
        return f"batch['edas', 'offset'] is the batch's own translation in {10 - wrong} of 10"

    def slices():
        sampler = SliceSampler(slice_len=10, traj_key=("collector", "traj_ids"))
        buffer(EquivariantAugment(pm, goal_keys=goals), sampler=sampler).sample()

    def busy_folder():
        code = f"from torchrl_edas.experiments.stages import Stages; Stages({str(work)!r}, {{}})"
        holder = Stages(work, {})
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        del holder
        said = next(line for line in proc.stderr.splitlines() if "in use by" in line)
        raise RuntimeError(said.split(": ", 1)[1])

    # Steps 1 and 2 on a double integrator: two models of it, fitted with two seeds.
    train, held_out = integrator(2000), integrator(200, seed=1)
    models = [fitted(train, 300, seed) for seed in range(2)]
    learned = TranslationBounds({"position": ([-0.2] * 2, [0.2] * 2), "velocity": ([0.0] * 2,) * 2})
    with_nan = integrator(200)
    with_nan["velocity"][7, 1] = float("nan")
    narrow = integrator(500, scale=0.05)
    tight = TranslationBounds({"position": ([-0.1] * 2, [0.1] * 2), "velocity": ([0.0] * 2,) * 2})
    far = {"goal": torch.tensor([[0.5, 0.5], [-0.5, 0.4], [0.1, 0.0], [0.0, 0.12]])}

    def online_without_untranslated():
        offline = ReplayBuffer(storage=LazyTensorStorage(len(data)),
                               transform=EquivariantAugment(pm, goal_keys=goals))  # fmt: skip
        offline.extend(data)
        rb = OfflineToOnlineReplayBuffer(offline, online_capacity=len(data), batch_size=16)
        rb.extend(walk(50))  # no rb.online_buffer.append_transform(transform.untranslated())
        rb.sample()

    # A trained policy: the library's actor on the walk's inputs.
    example = data.select("position", "goal").set("action", torch.zeros(len(data), 2))
    actor = goal_conditioned_actor(example, in_keys=["position", "goal"], goal_keys=goals)
    plain = TensorDictModule(
        torch.nn.Linear(4, 2), in_keys=["position", "goal"], out_keys=["action"]
    )

    def foreign_program():
        program = torch.export.export(torch.nn.Linear(2, 2), (torch.zeros(1, 2),))
        torch.export.save(program, work / "foreign.pt2")
        exported_signature(work / "foreign.pt2")

    return {
        "`OfflineToOnlineReplayBuffer` with the transform on its offline half, without "
        "`transform.untranslated()` on `rb.online_buffer`": online_without_untranslated,
        "`export_policy(actor, td[0], path)` (one observation as the example)": (
            lambda: export_policy(actor, example[0], work / "policy.pt2")
        ),
        "`torchrl_edas.load_policy` of a lab checkpoint of format 1": (
            lambda: load_policy({"format": 1, "loss": {}})
        ),
        "`save_policy` of a policy that `goal_conditioned_actor` did not build": (
            lambda: save_policy(plain, example, work / "plain.pt")
        ),
        "`TranslationBounds({'position': {'low': 0, 'high': 1}})` (a pair as a mapping)": (
            lambda: TranslationBounds({"position": {"low": 0.0, "high": 1.0}})
        ),
        "`TranslationBounds.from_dict({'low': ...})` (no `high`)": (
            lambda: TranslationBounds.from_dict({"low": {"position": [0.0]}})
        ),
        "`to_dict()` of bounds whose key holds a `.`": (
            lambda: TranslationBounds({("a.b", "c"): (0.0, 1.0)}).to_dict()
        ),
        "`augment.untranslated()` on online rows whose `position` has 3 entries, not 2": (
            lambda: EquivariantAugment(pm, goal_keys=goals).untranslated()(
                walk(8).set("position", torch.zeros(8, 3))
            )
        ),
        "`torchrl_edas.load_policy` of a dict that is no policy": (
            lambda: load_policy({"weights": 1})
        ),
        "`save_policy(actor, example)` with an example lacking the policy's `goal`": (
            lambda: save_policy(actor, example.exclude("goal"), work / "nogoal.pt")
        ),
        "the lab's `load_policy` of a checkpoint of an unknown format": (
            lambda: lab_load_policy({"format": 7})
        ),
        "`exported_signature` of a program `export_policy` did not write": foreign_program,
        "`rb.dumps()`, then `rb.loads()` into a transform with other keys of the same size": (
            loads_into_other_keys
        ),
        "`ReplayBuffer(..., prefetch=2)`": prefetch,
        "`SliceSampler` without `traj_key`": slices,
        "float16 data": lambda: EquivariantAugment(pm, goal_keys={})(data.half()),
        "`augment(data, bounds, copies=3)` of goal-conditioned data without `goal_keys`": (
            lambda: augment(data, pm, copies=3)
        ),
        '`goal_keys=["goal"]` (a list)': lambda: EquivariantAugment(pm, goal_keys=["goal"]),
        "a second run into the folder of a running one": busy_folder,
        "`TranslationBounds(bounds.to_dict())`": lambda: TranslationBounds(pm.to_dict()),
        "`certify_bounds(bounds, held_out, [model])` (one model)": (
            lambda: certify_bounds(learned, held_out, models[:1], seed=0, steps=2)
        ),
        "`certify_bounds` on 5 held-out transitions": (
            lambda: certify_bounds(learned, integrator(5, seed=1), models, seed=0, steps=2)
        ),
        "`BoundLearner(...).fit(data, model)` with a model fitted 2 steps": (
            lambda: BoundLearner(state_keys=KEYS).fit(
                train, fitted(train, 2, 0), steps=2, seed=0, progress=False
            )
        ),
        "`goal_keys={'goal': 'velocity'}` where the goal is a position": (
            lambda: goal_conditioned_actor(
                reaching(), in_keys=["position", "velocity", "goal"], goal_keys={"goal": "velocity"}
            )
        ),
        "NaN in the data (`velocity`, transition 7)": (
            lambda: goal_conditioned_actor(with_nan, in_keys=KEYS)
        ),
        "test goals far from a narrow dataset (`symmetry_report(..., goals=)`)": (
            lambda: symmetry_report(tight, narrow, goals=far, goal_keys=goals, min_reachable=0.6)
        ),
    }


def run(work: Path) -> list[dict]:
    """Each case, and what it gets: the error, else the first warning, else its own words."""
    rows = []
    for what, case in cases(work).items():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                out = case()
                got = out if isinstance(out, str) and "\n" not in out else "no error"
            except Exception as err:
                got = f"{type(err).__name__}: {err}"
        if caught and got == "no error":
            got = f"{caught[0].category.__name__}: {caught[0].message}"
        # One line a row (TorchRL's KeyError spans several).
        rows.append({"input": what, "got": " ".join(got.split()).replace("|", "\\|")})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # the storages' "Initialized" lines
    with tempfile.TemporaryDirectory(prefix="mistakes.") as work:
        rows = run(Path(work))
    table = "\n".join(
        ["| input | what it gets |", "| --- | --- |"]
        + [f"| {r['input']} | {r['got']} |" for r in rows]
    )
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mistakes.md").write_text(table + "\n")
    (args.out / "mistakes.json").write_text(json.dumps(rows, indent=1) + "\n")
    silent = [r["input"] for r in rows if r["got"] == "no error"]
    if silent:
        print(f"silent: {silent}", file=sys.stderr)
    sys.exit(1 if silent else 0)


if __name__ == "__main__":
    main()
