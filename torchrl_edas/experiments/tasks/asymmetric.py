"""Planar point masses that break a mirror on purpose: the systems discovery must not fool.

:class:`PlanarMass` is a 2-D mass, damped, pushed by two motors, stepped by semi-implicit
Euler as MuJoCo steps the suite's Point Mass (0.02 s a step). Each of its asymmetries
breaks some mirrors and keeps others:

- ``gravity``: a constant pull along ``-y`` breaks every map that moves ``y`` (the mirror in
  ``y``, the half turn, the swaps); the mirror in ``x`` holds.
- ``gain_negative``: the ``x`` motor pushes ``-x`` weaker than ``+x``: the mirror in ``y``
  holds, none that moves ``x`` does.
- ``wall_right``: one wall, at ``x = wall_right``, none on the left (nor in ``y``): the mirror
  in ``y`` holds (about any centre), none that moves ``x`` does.

With none of them (and ``box``, walls at ``+-box`` on both axes) the square's eight symmetries
hold. :func:`planar_dataset` collects trajectories of a noisy PD controller to random goals.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from tensordict import TensorDict

from torchrl_edas.experiments.seeds import Seeds

__all__ = ["ASYMMETRIC_SYSTEMS", "PlanarMass", "planar_dataset"]


@dataclasses.dataclass(frozen=True)
class PlanarMass:
    """A damped 2-D point mass; ``step`` maps ``(position, velocity, action)`` to the next.

    ``v' = v + dt * (force(a) - damping * v + gravity) / mass``, ``p' = p + dt * v'``; a
    wall clamps ``p'`` and stops the velocity into it. ``force(a) = gain * a`` per axis, the
    ``x`` motor's gain ``gain_negative`` for ``a_x < 0``. Actions are clipped to ``[-1, 1]``.

    Attributes:
        dt, mass, damping, gain: the physics (seconds, kg, N s / m, N per unit action).
        gravity: the pull along ``-y`` (m/s^2).
        gain_negative: the ``x`` motor's gain for negative actions (``None``: ``gain``).
        box: walls at ``+-box`` on both axes (``None``: no box).
        wall_right: a wall at ``x = wall_right`` only (``None``: none).
        dims: how many axes (``x``, ``y``, then more, each with its own motor).

    Examples:
        >>> import torch
        >>> zero = torch.zeros(1, 2, dtype=torch.float64)
        >>> push = torch.tensor([[-1.0, 1.0]], dtype=torch.float64)
        >>> PlanarMass().step(zero, zero, push)[1].tolist()
        [[-0.02, 0.02]]
        >>> PlanarMass(gain_negative=0.4).step(zero, zero, push)[1].tolist()
        [[-0.008, 0.02]]
        >>> PlanarMass(dims=3).step(torch.zeros(1, 3), torch.zeros(1, 3), torch.ones(1, 3))[1]
        tensor([[0.0200, 0.0200, 0.0200]])
    """

    dt: float = 0.02
    mass: float = 1.0
    damping: float = 1.0
    gain: float = 1.0
    gravity: float = 0.0
    gain_negative: float | None = None
    box: float | None = None
    wall_right: float | None = None
    dims: int = 2

    def __post_init__(self) -> None:
        for name in ("dt", "mass", "gain"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PlanarMass: {name} must be > 0, got {getattr(self, name)}")
        if self.damping < 0:
            raise ValueError(f"PlanarMass: damping must be >= 0, got {self.damping}")
        if self.gain_negative is not None and not self.gain_negative > 0:
            raise ValueError(f"PlanarMass: gain_negative must be > 0, got {self.gain_negative}")
        if not (isinstance(self.dims, int) and self.dims >= 2):
            raise ValueError(f"PlanarMass: dims must be an integer >= 2, got {self.dims!r}")
        if self.box is not None and not self.box > 0:
            raise ValueError(f"PlanarMass: box must be > 0, got {self.box}")

    def step(
        self, position: torch.Tensor, velocity: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step of ``[N, dims]`` positions, velocities and actions."""
        for name, value in (("position", position), ("velocity", velocity), ("action", action)):
            if value.ndim != 2 or value.shape[-1] != self.dims:
                raise ValueError(
                    f"PlanarMass.step: {name} must be [N, {self.dims}], got {tuple(value.shape)}"
                )
        a = action.clamp(-1.0, 1.0)
        gain = torch.full_like(a, self.gain)
        if self.gain_negative is not None:
            gain[a[:, 0] < 0, 0] = self.gain_negative
        force = gain * a - self.damping * velocity
        force[:, 1] -= self.gravity * self.mass
        v = velocity + self.dt * force / self.mass
        p = position + self.dt * v
        low = torch.full_like(p, -math.inf)
        high = torch.full_like(p, math.inf)
        if self.box is not None:
            low, high = low.clamp_min(-self.box), high.clamp_max(self.box)
        if self.wall_right is not None:
            high[:, 0] = high[:, 0].clamp_max(self.wall_right)
        # An inelastic wall: the mass stops at it, its velocity into the wall gone.
        v = torch.where((p > high) & (v > 0) | (p < low) & (v < 0), torch.zeros_like(v), v)
        return torch.minimum(torch.maximum(p, low), high), v


ASYMMETRIC_SYSTEMS = {
    "gravity": PlanarMass(gravity=0.5, box=0.3),
    "unequal_gains": PlanarMass(gain_negative=0.4, box=0.3),
    "wall_one_side": PlanarMass(wall_right=0.1),
    "symmetric": PlanarMass(box=0.3),
}
"""The study's systems: three that break mirrors, and the symmetric box as their control."""


def planar_dataset(
    system: PlanarMass,
    num_trajectories: int = 100,
    *,
    steps: int = 150,
    seed: int = 0,
    goal_range: float = 0.25,
    kp: float = 20.0,
    kd: float = 4.0,
    noise_std: float = 0.5,
) -> TensorDict:
    """Trajectories of a noisy PD controller, each to its own goal, in the lab's layout.

    Starts and goals are uniform in ``[-goal_range, goal_range]^dims``, starts at rest; the
    action is ``clip(kp (goal - p) - kd v + noise)`` with Gaussian ``noise_std``. Goals
    beyond a wall keep the mass pressed against it. float64.

    Returns:
        a TensorDict ``[num_trajectories * steps]`` with ``"position"``, ``"velocity"``,
        ``"goal"``, ``"action"`` and ``("next", "position"/"velocity")``.

    Examples:
        >>> data = planar_dataset(PlanarMass(wall_right=0.1), 4, steps=100)
        >>> data.batch_size, bool((data["next", "position"][:, 0] <= 0.1).all())
        (torch.Size([400]), True)
    """
    if num_trajectories < 1 or steps < 1:
        raise ValueError(
            f"planar_dataset: need num_trajectories, steps >= 1, got {num_trajectories}, {steps}"
        )
    g = Seeds(seed).generator("data/planar")
    r, d = goal_range, system.dims
    position = (torch.rand(num_trajectories, d, generator=g, dtype=torch.float64) * 2 - 1) * r
    goal = (torch.rand(num_trajectories, d, generator=g, dtype=torch.float64) * 2 - 1) * r
    velocity = torch.zeros_like(position)
    frames = []
    for _ in range(steps):
        noise = noise_std * torch.randn(num_trajectories, d, generator=g, dtype=torch.float64)
        action = (kp * (goal - position) - kd * velocity + noise).clamp(-1.0, 1.0)
        p, v = system.step(position, velocity, action)
        frames.append(
            TensorDict(
                {
                    "position": position,
                    "velocity": velocity,
                    "goal": goal,
                    "action": action,
                    "next": {"position": p, "velocity": v, "goal": goal},
                },
                [num_trajectories],
            )
        )
        position, velocity = p, v
    return torch.stack(frames, dim=1).reshape(-1)
