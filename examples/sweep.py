"""Every task x variant x learner x seed, on Ray, aggregated the way the field trusts (rliable).

    pip install -e ".[examples,sweep]"
    python examples/sweep.py                          # the full grid, a local Ray instance
    python examples/sweep.py --address 127.0.0.1:6379 # the cells on a Ray head on loopback
    python examples/sweep.py --address 10.0.0.5:6379 --allow-remote  # a cluster off this machine
    python examples/sweep.py --engine serial          # one process, no Ray
    python examples/sweep.py --train.steps 3000 --train.num-cells 256 256  # every cell's training
    python examples/sweep.py --help                   # every setting

Tasks: the examples' Point Mass, noisy Point Mass and Reacher, each built as its example
builds it (data, dynamics model, bounds: certified where the example certifies), once per
task and seed; cells: every learner (crr, bc, bc_mse, iql, td3bc, cql) with and without
EDAS (and the oracle where a task has one, ``--variants none edas oracle``), each trained and
evaluated in its own folder of ``--output-dir``. A finished cell is never recomputed: an
interrupted sweep resumes, a cell whose worker died is retried. Then rliable's aggregates
(IQM, stratified-bootstrap 95% CIs, probability of improvement, performance profiles) go to
``summary.md``, ``summary.json`` and figures in the output folder, and with
``--results-page docs/results.md`` into that page's sweep block. Results: docs/results.md.

An ``--address`` off this machine (not 127.0.0.0/8, ::1 or localhost; ``auto`` unless
RAY_ADDRESS or the last ``ray start`` is on loopback) is refused unless ``--allow-remote``,
which prints a warning of what it exposes (docs/how-to/sweeps.md, "On a cluster").

Every setting is checked before any work (one line naming the field and what it allows). The
exit status is 0 only when every cell of the grid is done; else 1, after the summary of the
cells that are, with one line per cell that is not: failed (the error) or busy (another run
into the same folder holds it; rerun when that one ends).
"""

from __future__ import annotations

import dataclasses
import shlex
import sys

from torchrl_edas.experiments.aggregate import update_results_page, write_summary
from torchrl_edas.experiments.config import parse_config
from torchrl_edas.experiments.sweep import SweepConfig, run_sweep


@dataclasses.dataclass
class Config(SweepConfig):
    """A sweep over the examples' tasks, every learner, with and without EDAS, on Ray.

    The examples' settings, every cell's training under --train.* (--train.steps,
    --train.num-cells, --train.fast, ...). The grid decides --seed, --train-seed,
    --train.learner and --bounds (--seeds, --learners, --variants): they are refused."""

    results_page: str | None = None
    """A markdown page with a <!-- BLOCK:begin --> ... <!-- BLOCK:end --> block that the
    summary tables replace (docs/results.md); None: the output folder only."""
    results_block: str = "sweep"
    """The BLOCK of results_page to replace."""
    reps: int = 2000
    """Bootstrap resamples of every confidence interval."""

    def check(self) -> None:
        super().check()
        if self.reps < 1:
            raise ValueError(f"reps must be an integer >= 1, got {self.reps}")


def main(cfg: Config) -> dict:
    """The sweep and its summary; raises SystemExit(1) after them when a cell of the grid is
    not done (run_sweep has printed each, with why)."""
    cfg.check()
    sweep = run_sweep(cfg)
    summary = None
    if len(sweep["not_done"]) < sweep["cells"]:  # no finished cell: nothing to summarize
        command = "python examples/sweep.py " + shlex.join(sys.argv[1:])
        summary = write_summary(cfg.output_dir, reps=cfg.reps, command=command.strip())
        print(summary["markdown"])
        if cfg.results_page is not None:
            update_results_page(cfg.results_page, summary["markdown"], block=cfg.results_block)
    if sweep["not_done"]:
        raise SystemExit(1)
    return {"sweep": sweep, "summary": summary}


if __name__ == "__main__":
    main(parse_config(Config))
