"""The candidates of :func:`~torchrl_edas.symmetry_search.discover_mirrors` and their fit.

Which coordinates mirror together (:func:`coupled_groups`), the signed permutations of the
state tried from those groups, and for each the centre and the action map under which the
models are equivariant, ``f(M s, A a) = M f(s, a)`` (Gauss-Newton on the centre, least
squares on the action Jacobians rounded to the nearest signed permutation); with the
names a mirror is shown by (:func:`describe_state`, :func:`describe_action`).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from tensordict import TensorDict

from torchrl_edas.data import flatten, unflatten
from torchrl_edas.mirror import Mirror
from torchrl_edas.validity import ValidityCheck

__all__ = ["coupled_groups", "describe_action", "describe_state"]

# Central differences of the models, in standard deviations of each input: small next to
# the data's spread, large next to float32's rounding of the networks' outputs.
_FD_STEP = 1e-2


def coupled_groups(
    jacobian: torch.Tensor, coupling: float = 0.1, *, action_jacobian: torch.Tensor | None = None
) -> list[list[int]]:
    """The coordinates that must mirror together: connected components of the coupling graph.

    ``jacobian[j, i]`` is how much coordinate ``i`` moves the step of coordinate ``j``
    (nonnegative, in comparable units: step spreads per input standard deviation), and
    ``action_jacobian[j, k]`` how much action ``k`` does. ``i`` and ``j`` are linked when
    either moves the other's step by at least ``coupling`` of the largest influence of any
    input, state or action, on that step. Why: under a mirror that negates ``i`` but keeps
    ``j``, a linear coupling ``J[j, i]`` changes sign, so it must vanish; a position whose
    step is its velocity (``x' = x + dt v``) mirrors with that velocity. The action counts in
    the scale because it is what drives a velocity: next to it, the faint cross-terms a
    fitted model makes up between free axes stay below the threshold.

    Examples:
        >>> import torch
        >>> # x' = x + v, v' = v + a, y alone: x and v together, y apart.
        >>> coupled_groups(torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.5]]))
        [[0, 1], [2]]
    """
    if jacobian.ndim != 2 or jacobian.shape[0] != jacobian.shape[1]:
        raise ValueError(f"jacobian must be square [D, D], got {tuple(jacobian.shape)}")
    if not 0 < coupling < 1:
        raise ValueError(f"coupling must be in (0, 1), got {coupling}")
    d = len(jacobian)
    top = jacobian.amax(1, keepdim=True)
    if action_jacobian is not None:
        if action_jacobian.ndim != 2 or len(action_jacobian) != d:
            raise ValueError(
                f"action_jacobian must be [{d}, a], got {tuple(action_jacobian.shape)}"
            )
        if action_jacobian.shape[1]:
            top = torch.maximum(top, action_jacobian.amax(1, keepdim=True))
    # A step nothing moves (a constant coordinate) links to nothing.
    linked = (jacobian >= coupling * top) & (top > 0)
    linked = linked | linked.T
    parent = list(range(d))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for j, i in linked.nonzero().tolist():
        parent[root(i)] = root(j)
    groups: dict[int, list[int]] = {}
    for i in range(d):
        groups.setdefault(root(i), []).append(i)
    return sorted(groups.values())


def _check_groups(groups: Sequence[Sequence[int]], d: int) -> list[list[int]]:
    try:
        out = [sorted(int(i) for i in g) for g in groups]
    except (TypeError, ValueError):
        raise TypeError(f"groups must be lists of flat state indices, got {groups!r}") from None
    flat = [i for g in out for i in g]
    if any(not g for g in out) or sorted(flat) != list(range(d)):
        raise ValueError(
            f"groups must split the {d} flat state coordinates 0..{d - 1} into non-empty "
            f"groups, each coordinate in one, got {[list(g) for g in groups]}"
        )
    return sorted(out)


def _candidates(groups: list[list[int]], d: int) -> list[tuple[str, list[int], list[float]]]:
    """Per group: negate it; per pair of groups: negate both, and (equal sizes) the swaps with
    each pair of signs (``+ +``, ``- -``: the diagonal reflections, ``+ -``, ``- +``: the
    quarter turns), the k-th coordinate of one paired with the k-th of the other."""
    out = []
    for g in groups:
        perm, sign = list(range(d)), [1.0] * d
        for i in g:
            sign[i] = -1.0
        out.append((g, None, perm, sign))
    for g, h in itertools.combinations(groups, 2):
        perm, sign = list(range(d)), [1.0] * d
        for i in g + h:
            sign[i] = -1.0
        out.append((g, h, perm, sign))
        if len(g) != len(h):
            continue
        for sg, sh in ((1.0, 1.0), (-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0)):
            perm, sign = list(range(d)), [1.0] * d
            for i, j in zip(g, h, strict=True):
                perm[i], perm[j], sign[i], sign[j] = j, i, sg, sh
            out.append((g, h, perm, sign))
    return out


def _name(g, h, perm, sign, names) -> str:
    def grp(x):
        return ", ".join(names[i] for i in x)

    if h is None:
        return f"negate {grp(g)}"
    if all(perm[i] == i for i in g):
        return f"negate {grp(g)} and {grp(h)}"
    sg, sh = ("+" if sign[g[0]] > 0 else "-"), ("+" if sign[h[0]] > 0 else "-")
    return f"swap ({grp(g)}) <-> ({grp(h)}), signs {sg}{sh}"


def describe_state(mirror: Mirror, names: Sequence[str]) -> str:
    """The coordinates a mirror moves, e.g. ``"x -> -x @0.1"`` (``x -> 0.2 - x``: ``@``, the
    centre of a negated coordinate, shown when not 0) or ``"x -> y, y -> x"``."""
    parts = []
    for i, (p, s) in enumerate(zip(mirror.state_perm, mirror.state_sign, strict=True)):
        if p == i and s == 1.0:
            continue
        at = f" @{mirror.centre[p]:.3g}" if mirror.centre[p] != 0.0 and p == i else ""
        parts.append(f"{names[i]} -> {'-' if s < 0 else ''}{names[p]}{at}")
    return ", ".join(parts) or "identity"


def describe_action(mirror: Mirror, names: Sequence[str]) -> str:
    """The action map, e.g. ``"action[0] -> -action[0]"`` (``"identity"`` if it keeps all)."""
    parts = [
        f"{names[j]} -> {'-' if s < 0 else ''}{names[p]}"
        for j, (p, s) in enumerate(zip(mirror.action_perm, mirror.action_sign, strict=True))
        if not (p == j and s == 1.0)
    ]
    return ", ".join(parts) or "identity"


class _Models:
    """The ensemble as a function of flat states and actions: steps ``f(s, a) - s`` in units
    of the held-out data's step spread (``[M, N, D]``), angles wrapped first."""

    def __init__(self, models, check: ValidityCheck, state_keys, action_key, shapes, like):
        self.models, self.state_keys, self.action_key = models, state_keys, action_key
        self.shapes = shapes
        self.next_keys = check.next_keys
        self.scale = check.delta_scale.to(like.dtype)
        periods = check.periods.to(like.dtype)
        self.periods = periods if torch.isfinite(periods).any() else None

    def wrap(self, s: torch.Tensor) -> torch.Tensor:
        if self.periods is None:
            return s
        wrapped = torch.remainder(s + self.periods / 2, self.periods) - self.periods / 2
        return torch.where(torch.isfinite(self.periods), wrapped, s)

    @torch.no_grad()
    def steps(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        s = self.wrap(s)
        td = TensorDict(
            dict(zip(self.state_keys, unflatten(s, self.shapes), strict=True)), [len(s)]
        )
        td.set(self.action_key, a)
        out = []
        for model in self.models:
            pred = model(td.clone(False))
            nxt = flatten([pred.get(k) for k in self.next_keys], (len(s),)).to(s.dtype)
            out.append((nxt - s) / self.scale)
        return torch.stack(out)

    def mean_step(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.steps(s, a).mean(0)

    def jacobian(self, s, a, wrt: str, h: torch.Tensor) -> torch.Tensor:
        """``[N, D, K]``: d(mean step, in step units)/d(input), by central differences of
        width ``h [K]`` in the input's own units (``wrt``: ``"state"`` or ``"action"``)."""
        x = s if wrt == "state" else a
        k = x.shape[-1]
        eye = torch.eye(k, dtype=x.dtype) * h
        xs = torch.cat([x[None] + eye[:, None], x[None] - eye[:, None]]).reshape(-1, k)
        other = (a if wrt == "state" else s).repeat(2 * k, 1)
        args = (xs, other) if wrt == "state" else (other, xs)
        out = self.mean_step(*args).reshape(2, k, len(x), -1)
        return ((out[0] - out[1]) / (2 * h[:, None, None])).permute(1, 2, 0)


def _signed(step: torch.Tensor, mirror: Mirror, scale: torch.Tensor) -> torch.Tensor:
    """A step ``[..., D]`` in units of ``scale`` mirrored: the signed permutation acts on
    the step in the state's own units."""
    return mirror.apply_state_delta(step * scale) / scale


def _residual(f: _Models, s, a, base_step, mirror: Mirror) -> torch.Tensor:
    """``f(M s, A a) - M f(s, a)`` as steps: ``step(M s, A a) - S step(s, a)``, ``[N, D]``."""
    return f.mean_step(mirror.apply_state(s), mirror.apply_action(a)) - _signed(
        base_step, mirror, f.scale
    )


def _fit(f: _Models, s, a, base_step, b_base, perm, sign, middle, sigma, a_sigma, steps):
    """The candidate's centre and action map, from the models (see :func:`discover_mirrors`):
    returns the mirror and the action map's distance to its signed permutation."""
    d, k = len(perm), a.shape[-1]
    moved = [i for i in range(d) if perm[i] != i or sign[i] < 0]
    flip = torch.zeros(d, d, dtype=s.dtype)
    flip[range(d), perm] = torch.tensor(sign, dtype=s.dtype)
    dcentre = (torch.eye(d, dtype=s.dtype) - flip)[:, moved]  # d(M_c s)/dc on the moved
    centre = torch.zeros(d, dtype=s.dtype)
    centre[moved] = middle[moved]
    action_map = (list(range(k)), [1.0] * k)

    def make(centre, action_map) -> Mirror:
        return Mirror(
            state_perm=tuple(perm),
            state_sign=tuple(sign),
            centre=tuple(centre.tolist()),
            action_perm=tuple(action_map[0]),
            action_sign=tuple(action_map[1]),
        )

    def solve_action(mirror: Mirror):
        if k == 0:
            return ([], []), 0.0
        ms, ma = mirror.apply_state(s), mirror.apply_action(a)
        b_m = f.jacobian(ms, ma, "action", _FD_STEP * a_sigma)
        rhs = _signed(b_base.transpose(1, 2), mirror, f.scale).transpose(1, 2)
        solved = torch.linalg.lstsq(b_m.reshape(-1, k), rhs.reshape(-1, k)).solution
        p, sg, dist = _nearest_signed_permutation(solved)
        return (p, sg), dist

    mirror = make(centre, action_map)
    action_map, dist = solve_action(mirror)
    mirror = make(centre, action_map)
    loss = _residual(f, s, a, base_step, mirror).pow(2).mean()
    for _ in range(steps):
        ms, ma = mirror.apply_state(s), mirror.apply_action(a)
        r = _residual(f, s, a, base_step, mirror)
        jac = f.jacobian(ms, ma, "state", _FD_STEP * sigma)
        grad = (jac @ dcentre) * sigma[moved]  # per standard deviation of each centre
        # The pseudo-inverse leaves alone the directions the error does not depend on.
        delta = -torch.linalg.pinv(grad.reshape(-1, len(moved)), rtol=0.05) @ r.reshape(-1)
        trial = centre.clone()
        trial[moved] += delta * sigma[moved]
        candidate = make(trial, action_map)
        trial_loss = _residual(f, s, a, base_step, candidate).pow(2).mean()
        if not trial_loss < loss:
            break
        centre, mirror, loss = trial, candidate, trial_loss
    action_map, dist = solve_action(mirror)
    return make(centre, action_map), dist


def _nearest_signed_permutation(a: torch.Tensor) -> tuple[list[int], list[float], float]:
    """The signed permutation ``P`` (``P[j, perm[j]] = sign[j]``) nearest to ``a`` and the
    largest entry of ``|a - P|``; every permutation tried up to 7 actions, greedy beyond."""
    m = len(a)
    mag = a.abs()
    if m <= 7:
        perm = max(
            itertools.permutations(range(m)),
            key=lambda p: float(sum(mag[j, p[j]] for j in range(m))),
        )
    else:
        perm, free = [0] * m, set(range(m))
        for j in mag.amax(1).argsort(descending=True).tolist():
            perm[j] = max(free, key=lambda i: float(mag[j, i]))
            free.remove(perm[j])
    perm = list(perm)
    sign = [1.0 if a[j, perm[j]] >= 0 else -1.0 for j in range(m)]
    p = torch.zeros_like(a)
    for j in range(m):
        p[j, perm[j]] = sign[j]
    return perm, sign, float((a - p).abs().max()) if m else 0.0


def _centre_start(states: torch.Tensor) -> torch.Tensor:
    """Where each centre starts: the middle of the data's range, per coordinate, whose
    mirror maps the range onto itself. Not the median: where the data rest at one state
    (Point Mass at its goal), the median is that state, and the mirror about it refuted
    mirrors the middle of the range passes (docs/design-notes.md, "Which coordinates mirror
    together, and where a mirror's centre starts")."""
    return (states.amax(0) + states.amin(0)) / 2
