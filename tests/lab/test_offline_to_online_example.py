"""examples/offline_to_online.py in --quick mode: EDAS translates the offline rows of the
fine-tuning batches and leaves the online ones as collected; the results and the figure."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import pytest
import torch

from torchrl_edas.experiments.config import parse_config

ROOT = Path(__file__).resolve().parents[2]
OFFSET = ("edas", "offset")


def example():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        return importlib.import_module("offline_to_online")
    finally:
        sys.path.remove(str(ROOT / "examples"))


def is_row_of(rows: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Whether each row of ``rows`` is (to rounding) a row of ``table``."""
    exact = "donot_use_mm_for_euclid_dist"  # the matrix-product form rounds at 1e-8
    return (torch.cdist(rows.double(), table.double(), compute_mode=exact) < 1e-12).any(-1)


@pytest.mark.slow  # about 40 s: the dataset, the models, two variants' envs and evaluations
def test_quick_run_translates_only_the_offline_rows_and_writes_its_results(tmp_path, monkeypatch):
    module = example()
    sampled = {}  # variant -> [(batch, the buffer)], every fine-tuning batch

    class Spy(module.OfflineToOnlineReplayBuffer):
        def sample(self, batch_size=None):
            batch = super().sample(batch_size)
            variant = "edas" if OFFSET[0] in batch else "none"
            sampled.setdefault(variant, []).append((batch.clone(), self))
            return batch

    monkeypatch.setattr(module, "OfflineToOnlineReplayBuffer", Spy)
    cfg = parse_config(module.Config, ["--quick", "--no-progress", "--seed", "3"])
    out = tmp_path / "seed3"
    doc = module.main(module.dataclasses.replace(cfg, output_dir=str(out)))
    # 2 collector batches x 2 updates each, per variant.
    assert {k: len(v) for k, v in sampled.items()} == {"none": 4, "edas": 4}
    for variant, batches in sampled.items():
        for batch, rb in batches:
            data = rb.offline_buffer.storage[:]  # the run's dataset
            n = len(batch) // 2  # offline_fraction 0.5: the offline half first
            offline, online = batch[:n], batch[n:]
            stored = rb.online_buffer.storage[:]
            # Online rows exactly as stored (collected, or their hindsight copies), never
            # translated; half of what was stored has the env's test goals.
            for key in ("position", "goal", ("next", "position")):
                assert is_row_of(online[key], stored[key]).all()
            assert (stored["goal"].norm(dim=-1) >= 0.1 - 1e-6).float().mean() >= 0.5
            if variant == "none":
                assert OFFSET[0] not in batch
                assert is_row_of(offline["position"], data["position"]).all()
                continue
            u = batch[OFFSET, "position"]
            assert (u[n:] == 0).all() and (batch[OFFSET, "velocity"][n:] == 0).all()
            assert (u[:n] != 0).all()  # every offline row moved ...
            assert not is_row_of(offline["position"], data["position"]).any()
            # ... by its recorded offset, from a row of the dataset.
            assert is_row_of(offline["position"] - u[:n], data["position"]).all()
    # The results: a curve per variant, from 0 env steps to the budget, and the figure.
    results = json.loads((out / "results.json").read_text())
    assert results == json.loads(json.dumps(doc))
    for variant in ("none", "edas"):
        curve = results["curves"][variant]
        assert curve["env_steps"] == [0, 40, 80]
        assert all(0.0 <= s <= 1.0 for s in curve["test_success"])
        assert len(curve["test_normalized_return"]) == 3
        assert {"train", "test", "test_uniform"} <= set(results["variants"][variant])
    assert results["timings"]["finetune_edas"] > 0 and results["config"]["quick"] is True
    numbers = module.plot({3: results}, tmp_path / "fig")
    assert (tmp_path / "fig.png").stat().st_size > 0
    assert json.loads((tmp_path / "fig.json").read_text()) == numbers
    assert numbers["variants"]["edas"]["test_success_per_seed"] == [curve["test_success"]]
