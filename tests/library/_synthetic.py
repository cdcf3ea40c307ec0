"""The synthetic data of the tests, in one place (library-level: torch, tensordict and the
library only, so that the layer test can run them where the lab is not installed).

- :func:`double_integrator`: a damped 2-D double integrator for the physics of steps 1 and 2:
  ``p' = p + dt * v``, ``v' = v + dt * (a - c * v)``; translating the position is a symmetry
  of the dynamics, translating the velocity is not (the position update and the damping
  depend on it).
- :func:`walled`: a 2-D mass that a wall stops, where translations are valid only in places;
  :func:`wall_models` and the ``wall_check`` fixture judge them.
- :func:`point_batch`: a goal-reaching point near the origin, the lab's layout (float64).
- :func:`position_bounds`: translations of the positions in a box, velocities fixed.
"""

import pytest
import torch
from tensordict import TensorDict

from torchrl_edas import DynamicsModel, TranslationBounds, ValidityCheck

DT, DAMPING = 0.1, 0.5
WALL = 1.0


def double_integrator(
    n: int = 4000,
    *,
    seed: int = 0,
    scale: float = 1.0,
    noise: float = 0.0,
    disturbance: float = 0.0,
    dtype=torch.float64,
) -> TensorDict:
    """``n`` independent transitions from states and actions uniform in [-1, 1]^2.

    Where ``x > 0``, ``noise`` adds i.i.d. zero-mean Gaussian noise and ``disturbance`` a
    fixed random field of ``x`` (sums of sines, zero-mean over ``x``; an unknown force that
    differs from place to place) to ``s'``, both with that standard deviation in units of the
    typical one-step change of each coordinate. ``scale`` multiplies every state coordinate
    (units change; physics does not).
    """
    g = torch.Generator().manual_seed(seed)
    p, v, a = (torch.rand(n, 2, generator=g, dtype=dtype) * 2 - 1 for _ in range(3))
    p_next = p + DT * v
    v_next = v + DT * (a - DAMPING * v)
    noisy = (p[:, :1] > 0).to(dtype)
    step_p, step_v = (p_next - p).std(0), (v_next - v).std(0)
    kick = noise * torch.randn(n, 4, generator=g, dtype=dtype)
    if disturbance:
        # Two smooth waves (one to two half-periods over x in [0, 1]): a model can learn the
        # force, so what is left to find is that it changes along x and not along y.
        waves = 2
        freq = torch.rand(waves, 4, generator=g, dtype=dtype) * torch.pi + torch.pi
        phase = torch.rand(waves, 4, generator=g, dtype=dtype) * 2 * torch.pi
        amp = torch.randn(waves, 4, generator=g, dtype=dtype) * (2 / waves) ** 0.5
        field = (amp * torch.sin(freq * p[:, :1, None] + phase)).sum(1)
        kick = kick + disturbance * field
    p_next = p_next + noisy * kick[:, :2] * step_p
    v_next = v_next + noisy * kick[:, 2:] * step_v
    return TensorDict(
        {
            "position": p * scale,
            "velocity": v * scale,
            "action": a,
            "next": {"position": p_next * scale, "velocity": v_next * scale},
        },
        batch_size=[n],
    )


def walled(n: int, seed: int) -> TensorDict:
    """A 2-D mass moving by ``0.1 * a`` per step that a wall at ``x = 1`` stops: translations
    along y are valid anywhere, along x only where the step stays clear of the wall."""
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1
    a = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1
    return TensorDict(
        {"position": p, "action": a, "next": {"position": wall_step(p, a)}}, batch_size=[n]
    )


def wall_step(p: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """:func:`walled`'s physics: the next position."""
    nxt = p + 0.1 * a
    return torch.stack([nxt[:, 0].clamp(max=WALL), nxt[:, 1]], -1)


def wall_models(data: TensorDict, keys, seeds, steps: int = 1500) -> list[DynamicsModel]:
    """One :class:`DynamicsModel` (64, 64) fitted on ``data`` per seed."""
    models = []
    for seed in seeds:
        model = DynamicsModel(state_keys=keys, num_cells=(64, 64))
        model.fit(data, steps=steps, seed=seed, progress=False)
        models.append(model)
    return models


@pytest.fixture(scope="module")
def wall_check() -> ValidityCheck:
    """Two models of :func:`walled`, calibrated on held-out transitions (a few seconds)."""
    models = wall_models(walled(4000, 0), ["position"], seeds=(0, 1))
    return ValidityCheck(models, state_keys=["position"]).calibrate(walled(2000, 1))


def point_batch(n: int = 64, seed: int = 0, *, transitions: bool = False) -> TensorDict:
    """A goal-reaching point in float64: positions uniform within 0.15 of the origin, small
    velocities, the goal at the origin, actions uniform in [-1, 1] (float32). With
    ``transitions``, also the lab's layout of a dataset: trajectories of 16 steps
    (``("collector", "traj_ids")``, ``"step_count"``), ``next`` (the position moved by
    ``0.01 * action``), the reward (minus the distance to the goal), done and terminated."""
    g = torch.Generator().manual_seed(seed)
    position = 0.3 * torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.15
    velocity = 0.05 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    action = torch.rand(n, 2, generator=g) * 2 - 1
    goal = torch.zeros(n, 2, dtype=torch.float64)
    data = TensorDict(
        {"position": position, "velocity": velocity, "goal": goal, "action": action}, [n]
    )
    if transitions:
        false = torch.zeros(n, 1, dtype=torch.bool)
        data["collector", "traj_ids"] = torch.arange(n) // 16
        data["step_count"] = (torch.arange(n) % 16)[:, None]
        data["next"] = TensorDict(
            {
                "position": position + 0.01 * action.double(),
                "velocity": velocity,
                "goal": goal,
                "reward": -(position - goal).norm(dim=-1, keepdim=True),
                "done": false,
                "terminated": false,
            },
            [n],
        )
    return data


def position_bounds(low, high, *, dtype=torch.float32) -> TranslationBounds:
    """Positions translated within ``[low, high]``, velocities not at all (both 2-D)."""
    return TranslationBounds(
        {
            "position": (torch.tensor(low, dtype=dtype), torch.tensor(high, dtype=dtype)),
            "velocity": (torch.zeros(2, dtype=dtype), torch.zeros(2, dtype=dtype)),
        }
    )
