"""Updates per second of a full CRRLoss step, side by side with TD3+BC, IQL and plain PyTorch.

One update = ``rb.sample()`` + loss + backward + optimizer step + SoftUpdate of the targets,
at batch 256 with 256x256 MLPs on goal-conditioned inputs (position, velocity, goal: 6 dims;
2-D actions). TorchRL's TD3BCLoss and IQLLoss get the same networks (copies of the same
initialisation) and the same buffer; a plain-PyTorch CRR step of the same size (the
prototype's kind of code) is the reference, and a plain-PyTorch TD3+BC step doing
TD3BCLoss's work measures what TorchRL's structures cost a loss TorchRL ships. Each TorchRL
loss runs eagerly with vmap over its critic ensemble (TorchRL's default), eagerly with a
Python loop instead (``deactivate_vmap``; faster on CPU), and, with ``--compile``, with its
update under ``torch.compile``. Configurations are interleaved repeat after repeat and medians
reported, so background load hits all alike.
``--baseline REV`` adds CRRLoss as it was at git revision REV (eager and loop), so a change to
``crr.py`` is timed before and after in the same run. ``--find-spec`` adds each TorchRL loss in
the loop mode with ``importlib.util.find_spec`` memoized while it runs (mode ``loop+spec``), which
measures what tensordict 0.14's ``TensorDict.from_any`` costs: it calls
``find_spec("pandas")``, a scan of ``sys.path`` when pandas is not installed, for every tensor a
TensorDictModule writes.

    python benchmarks/speed/crr_throughput.py [--threads 2 1] [--repeats 5] [--steps 40] [--compile]
        [--baseline REV] [--find-spec]
"""

from __future__ import annotations

import argparse
import copy
import functools
import importlib.util
import os
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import actor_and_qvalue, interleaved, module_at_revision, seconds_per_call
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import IQLLoss, SoftUpdate, TD3BCLoss

from torchrl_edas import CRRLoss

OBS_KEYS = ["position", "velocity", "goal"]
OBS, ACT, CELLS, BATCH, N = 6, 2, [256, 256], 256, 100_000


def dataset() -> TensorDict:
    g = torch.Generator().manual_seed(0)

    def rand(*shape):
        return torch.rand(*shape, generator=g) * 2 - 1

    false = torch.zeros(N, 1, dtype=torch.bool)
    state = {k: rand(N, 2) for k in OBS_KEYS}
    nxt = {k: v + 0.01 * rand(N, 2) for k, v in state.items()}
    nxt.update(reward=-rand(N, 1).abs(), done=false, terminated=false)
    return TensorDict({**state, "action": rand(N, ACT), "next": nxt}, [N])


def networks() -> dict[str, nn.Module]:
    """The networks every loss shares (each loss gets deep copies of this initialisation)."""
    torch.manual_seed(0)
    actor, qvalue = actor_and_qvalue(OBS_KEYS, OBS, ACT, CELLS)
    det = TensorDictSequential(
        TensorDictModule(MLP(OBS, ACT, num_cells=CELLS), OBS_KEYS, ["param"]),
        TensorDictModule(nn.Tanh(), ["param"], ["action"]),
    )
    value = ValueOperator(MLP(OBS, 1, num_cells=CELLS), in_keys=OBS_KEYS)
    return {"actor": actor, "det_actor": det, "qvalue": qvalue, "value": value}


LOSSES = {"CRRLoss": CRRLoss}


def make_loss(name: str, nets: dict[str, nn.Module], loop: bool):
    """``loop``: TorchRL's ``deactivate_vmap``, a Python loop over the critic ensemble."""
    nets = copy.deepcopy(nets)
    if name.startswith("CRRLoss"):
        return LOSSES[name](nets["actor"], nets["qvalue"], deactivate_vmap=loop)
    if name == "TD3BCLoss":
        spec = Bounded(-torch.ones(ACT), torch.ones(ACT), (ACT,))
        return TD3BCLoss(nets["det_actor"], nets["qvalue"], action_spec=spec, deactivate_vmap=loop)
    return IQLLoss(nets["actor"], nets["qvalue"], nets["value"], deactivate_vmap=loop)


class TorchRLStep:
    """rb.sample() + loss + backward + Adam + SoftUpdate for one TorchRL loss."""

    def __init__(self, name, nets, rb, compiled: bool, loop: bool = False):
        self.loss = make_loss(name, nets, loop)
        self.loss.make_value_estimator(gamma=0.99)
        self.updater = SoftUpdate(self.loss, tau=0.005)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=3e-4)
        self.rb = rb
        self.update = torch.compile(self._update) if compiled else self._update

    def _update(self, batch):
        out = self.loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        self.optim.step()
        return total.detach()

    def __call__(self):
        self.update(self.rb.sample())
        self.updater.step()


def _mlp(i: int, o: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(i, 256), nn.Tanh(), nn.Linear(256, 256), nn.Tanh(), nn.Linear(256, o)
    )


def _q(critics, obs, act):
    x = torch.cat([obs, act], -1)
    return torch.stack([c(x).squeeze(-1) for c in critics])


class PlainStep:
    """A plain-PyTorch update: the batch read from the buffer as tensors, then the target
    update as one ``_foreach_lerp_`` over the parameters."""

    def __init__(self, rb, compiled: bool, actor_out: int):
        torch.manual_seed(0)
        self.actor = _mlp(OBS, actor_out)
        self.critics = nn.ModuleList([_mlp(OBS + ACT, 1) for _ in range(2)])
        self.target_actor, self.target_critics = map(copy.deepcopy, (self.actor, self.critics))
        params = [*self.actor.parameters(), *self.critics.parameters()]
        self.optim = torch.optim.Adam(params, lr=3e-4)
        self.rb = rb
        self.update = torch.compile(self._update) if compiled else self._update

    def _step(self, loss):
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        return loss.detach()

    def __call__(self):
        b = self.rb.sample()
        obs = torch.cat([b[k] for k in OBS_KEYS], -1)
        next_obs = torch.cat([b["next", k] for k in OBS_KEYS], -1)
        alive = (~b["next", "terminated"]).float().squeeze(-1)
        self.update(obs, b["action"], next_obs, b["next", "reward"].squeeze(-1), alive)
        with torch.no_grad():
            for online, target in (
                (self.actor, self.target_actor),
                (self.critics, self.target_critics),
            ):
                torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), 0.005)


class PlainCRRStep(PlainStep):
    """The same CRR update written in plain PyTorch: the reference for CRRLoss's overhead.

    The same work as CRRLoss's default: 2 critics, 4 policy samples per state for the mean
    baseline, next actions from a target policy, Q(s, a) of the TD loss reused for the
    advantage; only the metadata CRRLoss logs (TD error, weight statistics) is left out.
    """

    def __init__(self, rb, compiled: bool):
        super().__init__(rb, compiled, 2 * ACT)

    @staticmethod
    def _dist(actor, obs):
        loc, scale = actor(obs).chunk(2, -1)
        base = torch.distributions.Normal(loc, nn.functional.softplus(scale) + 1e-4)
        return torch.distributions.TransformedDistribution(
            base, [torch.distributions.TanhTransform(cache_size=1)]
        )

    def _update(self, obs, act, next_obs, reward, alive):
        with torch.no_grad():
            next_act = self._dist(self.target_actor, next_obs).sample()
            target = reward + 0.99 * alive * _q(self.target_critics, next_obs, next_act).amin(0)
        q = _q(self.critics, obs, act)
        loss_q = ((q - target) ** 2).mean(-1).sum()
        dist = self._dist(self.actor, obs)
        with torch.no_grad():
            sampled = dist.sample((4,))
            # Reused, as CRRLoss.forward does, instead of a second pass of the critics.
            q_data = q.detach().mean(0)
            q_pi = _q(self.critics, obs.expand(4, *obs.shape), sampled).mean(0)
            weight = torch.exp(q_data - q_pi.mean(0)).clamp_max(20.0)
        log_prob = dist.log_prob(act.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1)
        return self._step(loss_q - (weight * log_prob).mean())


class PlainTD3BCStep(PlainStep):
    """TD3BCLoss's update in plain PyTorch: TorchRL's own overhead on a loss it ships.

    The same work as TD3BCLoss's forward: target actions smoothed by clipped noise (0.2,
    0.5), the min of 2 target critics, both critics evaluated on the policy's action with
    their parameters detached (TorchRL runs the ensemble and uses the first), ``alpha = 2.5``.
    """

    def __init__(self, rb, compiled: bool):
        super().__init__(rb, compiled, ACT)

    def _update(self, obs, act, next_obs, reward, alive):
        with torch.no_grad():
            noise = (torch.randn_like(act) * 0.2).clamp(-0.5, 0.5)
            next_act = (torch.tanh(self.target_actor(next_obs)) + noise).clamp(-1, 1)
            target = reward + 0.99 * alive * _q(self.target_critics, next_obs, next_act).amin(0)
        q = _q(self.critics, obs, act)
        loss_q = ((q - target) ** 2).mean(-1).sum()
        pi = torch.tanh(self.actor(obs))
        x = torch.cat([obs, pi], -1)
        q_pi = torch.stack(
            [
                torch.func.functional_call(
                    c, {n: p.detach() for n, p in c.named_parameters()}, (x,)
                ).squeeze(-1)
                for c in self.critics
            ]
        )[0]
        lmbd = 2.5 / q_pi.abs().mean().detach()
        loss_actor = (-lmbd * q_pi).mean() + nn.functional.mse_loss(pi, act)
        return self._step(loss_q + loss_actor)


PLAIN = {"plain CRR": PlainCRRStep, "plain TD3BC": PlainTD3BCStep}

_memoized_find_spec = functools.lru_cache(maxsize=None)(importlib.util.find_spec)


class FindSpecMemoized:
    """Runs a step with ``importlib.util.find_spec`` memoized (a diagnosis, not a fix)."""

    def __init__(self, step):
        self.step = step

    def __call__(self):
        original = importlib.util.find_spec
        importlib.util.find_spec = _memoized_find_spec
        try:
            self.step()
        finally:
            importlib.util.find_spec = original


def updates_per_second(step, steps: int) -> float:
    return 1 / seconds_per_call(step, steps)


def configurations(
    compile_too: bool, baseline: str | None, find_spec: bool = False
) -> list[tuple[str, str]]:
    """(loss, mode) pairs; modes: eager (vmap over critics), loop (no vmap), loop+spec (loop,
    find_spec memoized), compiled."""
    losses = ("CRRLoss", *([f"CRRLoss@{baseline}"] if baseline else []), "TD3BCLoss", "IQLLoss")
    plain = ("plain CRR", "plain TD3BC")
    configs = [(n, "eager") for n in (*losses, *plain)] + [(n, "loop") for n in losses]
    if find_spec:
        configs += [(n, "loop+spec") for n in losses]
    if compile_too:
        configs += [(n, "compiled") for n in (*losses, *plain)]
    return configs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    parser.add_argument("--repeats", type=int, default=5, help="interleaved rounds; medians")
    parser.add_argument("--steps", type=int, default=40, help="updates timed per round")
    parser.add_argument("--warmup", type=int, default=5, help="untimed updates (compilation)")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile'd steps")
    parser.add_argument("--baseline", metavar="REV", help="also time CRRLoss at git revision REV")
    parser.add_argument(
        "--find-spec", action="store_true", help="also time the loop mode, find_spec memoized"
    )
    args = parser.parse_args()
    if args.baseline:
        crr = module_at_revision("torchrl_edas/objectives/crr.py", args.baseline)
        LOSSES[f"CRRLoss@{args.baseline}"] = crr.CRRLoss

    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(N), batch_size=BATCH)
    rb.extend(dataset())
    nets = networks()
    steps = {}
    for name, mode in configurations(args.compile, args.baseline, args.find_spec):
        if name in PLAIN:
            steps[name, mode] = PLAIN[name](rb, mode == "compiled")
        else:
            step = TorchRLStep(name, nets, rb, mode == "compiled", mode.startswith("loop"))
            steps[name, mode] = FindSpecMemoized(step) if mode == "loop+spec" else step
    print(f"load average at start (1, 5, 15 min): {os.getloadavg()} on {os.cpu_count()} CPUs")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for step in steps.values():
            updates_per_second(step, args.warmup)
        rate = functools.partial(updates_per_second, steps=args.steps)
        rates = interleaved(
            {key: functools.partial(rate, s) for key, s in steps.items()}, args.repeats
        )
        med = {key: statistics.median(r) for key, r in rates.items()}
        print(
            f"\n{threads} thread(s), batch {BATCH}, MLPs {CELLS}, median of {args.repeats}"
            f" interleaved rounds x {args.steps} updates: updates/s (min-max)"
        )
        for (name, mode), value in med.items():
            r = rates[name, mode]
            print(f"  {name:18s} {mode:8s} {value:7.1f}  ({min(r):.1f}-{max(r):.1f})")
        for mode in sorted({m for _, m in steps}):
            crr = med["CRRLoss", mode]
            others = [n for n, m in steps if m == mode and n != "CRRLoss"]
            ratios = ", ".join(f"{crr / med[o, mode]:.2f}x {o}" for o in others)
            print(f"  CRRLoss {mode}: {ratios}")
        for loss, plain in (("CRRLoss", "plain CRR"), ("TD3BCLoss", "plain TD3BC")):
            ratios = ", ".join(
                f"{mode} {med[loss, mode] / med[plain, 'eager']:.2f}x" for mode in ("eager", "loop")
            )
            print(f"  {loss} / {plain} eager: {ratios}")
    print(f"load average at end: {os.getloadavg()} (other engineers share this machine)")


if __name__ == "__main__":
    main()
