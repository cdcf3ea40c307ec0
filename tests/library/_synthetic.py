"""A synthetic system for the physics tests of steps 1 and 2: a damped 2-D double integrator.

``p' = p + dt * v``, ``v' = v + dt * (a - c * v)``: translating the position is a symmetry of
the dynamics, translating the velocity is not (the position update and the damping depend on it).
"""

import torch
from tensordict import TensorDict

DT, DAMPING = 0.1, 0.5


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
