"""A cart on a rail with hard limits and a swinging pole: a system the certificate was not tuned on.

The cart's position is a symmetry of the physics everywhere except at the rail's two ends, which a
few transitions touch; the pole's ``cos``/``sin`` are not (a translated pair leaves the unit
circle). :class:`CartRail` simulates it in float64 and replays any state (reset to it, step), so
a translated transition can be checked against what the physics does there.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

__all__ = ["CartRail", "cart_rail_dataset"]


class CartRail:
    """A cart-pole (Barto et al.'s equations, with friction) on a rail ``[-limit, limit]``.

    The observation is ``position = (x, cos theta, sin theta)`` and ``velocity = (x_dot,
    theta_dot)`` (``theta = 0``: the pole up). The action in ``[-1, 1]`` pushes the cart with
    ``force * action`` newtons; one step is ``dt`` seconds of semi-implicit Euler. A cart that
    would leave the rail stops at its end (position clipped, cart velocity zeroed: an
    inelastic stop), the only place where the dynamics depend on ``x``.

    :meth:`step` is a pure function of ``(position, velocity, action)`` (the simulator keeps no
    state between calls), so replaying a transition from a translated state is one call; a
    state whose ``(cos, sin)`` is off the unit circle is read as the angle ``atan2(sin, cos)``,
    a cart beyond a limit as one at that limit.

    Keyword Args:
        limit: the rail's half-length, m. force: N per unit of action. dt: s per step.
        cart_friction, pole_friction: linear damping of ``x_dot`` and ``theta_dot``, 1/s.

    Examples:
        >>> import torch
        >>> sim = CartRail()
        >>> position = torch.tensor([[0.0, 1.0, 0.0], [1.5, 1.0, 0.0]], dtype=torch.float64)
        >>> velocity = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
        >>> nxt, nv = sim.step(position, velocity, torch.ones(2, 1, dtype=torch.float64))
        >>> round(nxt[0, 0].item(), 4), nxt[1, 0].item(), nv[1, 0].item()  # the second: stopped
        (0.0049, 1.5, 0.0)
    """

    def __init__(
        self,
        *,
        limit: float = 1.5,
        force: float = 2.0,
        dt: float = 0.05,
        cart_friction: float = 1.0,
        pole_friction: float = 0.5,
        gravity: float = 9.8,
        cart_mass: float = 1.0,
        pole_mass: float = 0.1,
        pole_length: float = 0.5,
    ) -> None:
        values = {"limit": limit, "force": force, "dt": dt, "gravity": gravity,
                  "cart_mass": cart_mass, "pole_mass": pole_mass,
                  "pole_length": pole_length}  # fmt: skip
        for name, value in values.items():
            if not value > 0:
                raise ValueError(f"CartRail: {name} must be > 0, got {value}")
        if cart_friction < 0 or pole_friction < 0:
            raise ValueError(
                f"CartRail: frictions must be >= 0, got {cart_friction, pole_friction}"
            )
        self.limit, self.force, self.dt = limit, force, dt
        self.cart_friction, self.pole_friction = cart_friction, pole_friction
        self.gravity, self.cart_mass, self.pole_mass = gravity, cart_mass, pole_mass
        self.pole_length = pole_length

    def step(
        self, position: torch.Tensor, velocity: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The next ``(position [N, 3], velocity [N, 2])`` from states ``[N, 3]``, ``[N, 2]``
        and actions ``[N, 1]`` (clamped to ``[-1, 1]``, as a motor's control range is)."""
        n = position.shape[0]
        for name, value, size in (("position", position, 3), ("velocity", velocity, 2),
                                  ("action", action, 1)):  # fmt: skip
            if value.shape != (n, size):
                raise ValueError(f"CartRail.step: {name} must be [{n}, {size}], got "
                                 f"{tuple(value.shape)}")  # fmt: skip
        position, velocity = position.double(), velocity.double()
        x = position[:, 0].clamp(-self.limit, self.limit)
        theta = torch.atan2(position[:, 2], position[:, 1])
        x_dot, theta_dot = velocity[:, 0], velocity[:, 1]
        push = self.force * action[:, 0].double().clamp(-1.0, 1.0)
        m, total, length = self.pole_mass, self.cart_mass + self.pole_mass, self.pole_length
        sin, cos = theta.sin(), theta.cos()
        temp = (push + m * length * theta_dot**2 * sin) / total
        theta_acc = (self.gravity * sin - cos * temp) / (length * (4 / 3 - m * cos**2 / total))
        x_acc = temp - m * length * theta_acc * cos / total
        x_dot = x_dot + self.dt * (x_acc - self.cart_friction * x_dot)
        theta_dot = theta_dot + self.dt * (theta_acc - self.pole_friction * theta_dot)
        x = x + self.dt * x_dot
        theta = theta + self.dt * theta_dot
        stopped = x.abs() > self.limit
        x = x.clamp(-self.limit, self.limit)
        x_dot = torch.where(stopped, torch.zeros_like(x_dot), x_dot)
        return (
            torch.stack([x, theta.cos(), theta.sin()], -1),
            torch.stack([x_dot, theta_dot], -1),
        )

    def at_limit(self, position: torch.Tensor) -> torch.Tensor:
        """``[N]`` bool: carts at a rail's end (within 1e-9 m)."""
        return position[:, 0].abs() >= self.limit - 1e-9


def cart_rail_dataset(
    episodes: int = 40,
    steps: int = 150,
    *,
    seed: int = 0,
    simulator: CartRail | None = None,
    start_range: float = 0.8,
) -> TensorDict:
    """Random-action episodes of :class:`CartRail`, flattened to ``[episodes * steps]``.

    Starts: the cart uniform in ``[-start_range, start_range]`` at rest, the pole at a uniform
    angle and rest. Actions: uniform in ``[-1, 1]`` at every step. Keys: ``position``,
    ``velocity``, ``action`` and ``("next", "position")``, ``("next", "velocity")`` (float64
    all, the action too: a replay of the stored transition is exact).

    Examples:
        >>> data = cart_rail_dataset(2, 10, seed=0)
        >>> data.batch_size, data["position"].shape, data["next", "velocity"].shape
        (torch.Size([20]), torch.Size([20, 3]), torch.Size([20, 2]))
        >>> # Replayed, a transition is what was recorded; translated along x (away from the
        >>> # rail's ends), its step is the same: x is a symmetry there.
        >>> p, v, a = data["position"], data["velocity"], data["action"]
        >>> bool((CartRail().step(p, v, a)[0] == data["next", "position"]).all())
        True
        >>> moved = p + torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64)
        >>> step = CartRail().step(moved, v, a)[0] - moved
        >>> torch.allclose(step, data["next", "position"] - p)
        True
    """
    if episodes < 1 or steps < 1:
        raise ValueError(f"need episodes >= 1 and steps >= 1, got {episodes} and {steps}")
    sim = simulator or CartRail()
    if not 0 <= start_range <= sim.limit:
        raise ValueError(f"start_range must be in [0, {sim.limit}], got {start_range}")
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(episodes, generator=g, dtype=torch.float64) * 2 - 1) * start_range
    theta = (torch.rand(episodes, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    position = torch.stack([x, theta.cos(), theta.sin()], -1)
    velocity = torch.zeros(episodes, 2, dtype=torch.float64)
    rows = []
    for _ in range(steps):
        action = torch.rand(episodes, 1, generator=g, dtype=torch.float64) * 2 - 1
        nxt, nv = sim.step(position, velocity, action)
        rows.append((position, velocity, action, nxt, nv))
        position, velocity = nxt, nv
    # Episode by episode, step by step: [episodes, steps] flattened.
    p, v, a, np_, nv = (torch.stack([r[i] for r in rows], 1).flatten(0, 1) for i in range(5))
    return TensorDict(
        {"position": p, "velocity": v, "action": a,
         "next": {"position": np_, "velocity": nv}},
        [episodes * steps],
    )  # fmt: skip
