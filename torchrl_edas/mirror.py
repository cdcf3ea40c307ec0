"""Mirrors: signed permutations of the state about a centre, with the action's signed permutation.

A :class:`Mirror` acts on the flat state vector of a transform's state keys (their features
concatenated in order, as :meth:`~torchrl_edas.TranslationBounds.flat` lays them out):
``x -> 2c - x`` on some coordinates, swaps of coordinates (a quarter turn of a square arena
is a swap and one sign), and the action by its own signed permutation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Mirror"]


def _perm(name: str, value) -> tuple[int, ...]:
    try:
        perm = tuple(int(i) for i in value)
    except (TypeError, ValueError):
        raise TypeError(f"Mirror: {name} must be a sequence of integers, got {value!r}") from None
    if any(float(v) != p for v, p in zip(value, perm)):
        raise TypeError(f"Mirror: {name} must hold integers, got {list(value)!r}")
    if sorted(perm) != list(range(len(perm))):
        raise ValueError(
            f"Mirror: {name} must be a permutation of 0..{len(perm) - 1}, got {list(perm)}"
        )
    return perm


def _signs(name: str, value, n: int) -> tuple[float, ...]:
    try:
        signs = tuple(float(s) for s in value)
    except (TypeError, ValueError):
        raise TypeError(f"Mirror: {name} must be a sequence of +1/-1, got {value!r}") from None
    if len(signs) != n:
        raise ValueError(f"Mirror: {name} has {len(signs)} entries, its permutation {n}")
    bad = [i for i, s in enumerate(signs) if s not in (1.0, -1.0)]
    if bad:
        raise ValueError(f"Mirror: {name}[{bad[0]}] is {signs[bad[0]]}, signs must be +1.0 or -1.0")
    return signs


@dataclass(frozen=True)
class Mirror:
    """A signed permutation of the state about a centre, with the action's signed permutation.

    ``new_state[i] = centre[i] + state_sign[i] * (state[state_perm[i]] - centre[state_perm[i]])``
    and ``new_action[j] = action_sign[j] * action[action_perm[j]]``, on flat vectors: the
    state keys' features concatenated in order (the layout of
    :meth:`~torchrl_edas.TranslationBounds.flat`). A reflection ``x -> 2c - x`` of coordinate
    ``i`` is ``state_perm[i] = i, state_sign[i] = -1``; a swap of ``i`` and ``j`` is
    ``state_perm[i] = j, state_perm[j] = i``. A state difference (``next - state``,
    ``goal - state``) maps by the signed permutation alone, the centre cancelling, and
    distances are kept: a reward that depends on the goal-state distance is unchanged.

    The fields are validated once: each permutation holds ``0..n-1`` once, signs are
    ``+1.0``/``-1.0`` and as many as the permutation's entries, ``centre`` finite and one
    per state coordinate.

    Examples:
        >>> import torch
        >>> from torchrl_edas import Mirror
        >>> m = Mirror(state_perm=(0, 1), state_sign=(-1.0, 1.0), centre=(0.5, 0.0),
        ...            action_perm=(0, 1), action_sign=(-1.0, 1.0))
        >>> m.apply_state(torch.tensor([0.2, 0.3]))
        tensor([0.8000, 0.3000])
        >>> m.apply_action(torch.tensor([1.0, 1.0]))
        tensor([-1.,  1.])
        >>> m.is_involution(), m.then(m).is_identity()
        (True, True)
        >>> Mirror.from_dict(m.to_dict()) == m
        True
    """

    state_perm: tuple[int, ...]
    state_sign: tuple[float, ...]
    centre: tuple[float, ...]
    action_perm: tuple[int, ...]
    action_sign: tuple[float, ...]

    def __post_init__(self) -> None:
        state_perm = _perm("state_perm", self.state_perm)
        n = len(state_perm)
        if n == 0:
            raise ValueError("Mirror: state_perm is empty, a mirror needs a state coordinate")
        action_perm = _perm("action_perm", self.action_perm)
        state_sign = _signs("state_sign", self.state_sign, n)
        action_sign = _signs("action_sign", self.action_sign, len(action_perm))
        try:
            centre = tuple(float(c) for c in self.centre)
        except (TypeError, ValueError):
            raise TypeError(
                f"Mirror: centre must be a sequence of numbers, got {self.centre!r}"
            ) from None
        if len(centre) != n:
            raise ValueError(f"Mirror: centre has {len(centre)} entries, state_perm {n}")
        bad = [i for i, c in enumerate(centre) if not math.isfinite(c)]
        if bad:
            raise ValueError(f"Mirror: centre[{bad[0]}] is {centre[bad[0]]}, it must be finite")
        # Normalized to plain tuples, so that equality, hashing and to_dict do not depend on
        # whether lists, tensors or numpy arrays were passed.
        for name, value in (
            ("state_perm", state_perm),
            ("state_sign", state_sign),
            ("centre", centre),
            ("action_perm", action_perm),
            ("action_sign", action_sign),
        ):
            object.__setattr__(self, name, value)

    @property
    def state_dim(self) -> int:
        """The flat state's size."""
        return len(self.state_perm)

    @property
    def action_dim(self) -> int:
        """The flat action's size."""
        return len(self.action_perm)

    @classmethod
    def identity(cls, state_dim: int, action_dim: int, centre=None) -> Mirror:
        """The mirror that moves nothing (its centre, zeros by default, plays no part).

        Examples:
            >>> import torch
            >>> Mirror.identity(3, 1).apply_state(torch.tensor([1.0, 2.0, 3.0]))
            tensor([1., 2., 3.])
        """
        for name, value in (("state_dim", state_dim), ("action_dim", action_dim)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(
                    f"Mirror.identity: {name} must be a non-negative int, got {value!r}"
                )
        return cls(
            state_perm=tuple(range(state_dim)),
            state_sign=(1.0,) * state_dim,
            centre=(0.0,) * state_dim if centre is None else tuple(centre),
            action_perm=tuple(range(action_dim)),
            action_sign=(1.0,) * action_dim,
        )

    @classmethod
    def reflection(
        cls, state_dim: int, action_dim: int, state_dims, centre, action_dims=()
    ) -> Mirror:
        """``x -> 2c - x`` on ``state_dims`` (``centre`` per state coordinate, or one number),
        the action negated on ``action_dims``.

        Examples:
            >>> import torch
            >>> m = Mirror.reflection(4, 2, state_dims=[0, 2], centre=0.0, action_dims=[0])
            >>> m.apply_state(torch.tensor([1.0, 2.0, 3.0, 4.0]))
            tensor([-1.,  2., -3.,  4.])
        """
        centre = (float(centre),) * state_dim if isinstance(centre, (int, float)) else centre
        flip = set(_index_list("state_dims", state_dims, state_dim))
        act = set(_index_list("action_dims", action_dims, action_dim))
        return cls(
            state_perm=tuple(range(state_dim)),
            state_sign=tuple(-1.0 if i in flip else 1.0 for i in range(state_dim)),
            centre=tuple(centre),
            action_perm=tuple(range(action_dim)),
            action_sign=tuple(-1.0 if j in act else 1.0 for j in range(action_dim)),
        )

    def apply_state(self, x: Tensor) -> Tensor:
        """The mirrored states: ``[..., n] -> [..., n]``, in ``x``'s dtype and on its device."""
        _check_last("apply_state", "state", x, self.state_dim)
        perm, sign, centre = self._state_tensors(x)
        return centre + sign * (x[..., perm] - centre[perm])

    def apply_state_delta(self, dx: Tensor) -> Tensor:
        """A state difference mirrored (``next - state``, ``goal - state``): the signed
        permutation without the centre."""
        _check_last("apply_state_delta", "state difference", dx, self.state_dim)
        perm, sign, _ = self._state_tensors(dx)
        return sign * dx[..., perm]

    def apply_action(self, a: Tensor) -> Tensor:
        """The mirrored actions: ``[..., m] -> [..., m]``."""
        _check_last("apply_action", "action", a, self.action_dim)
        perm = torch.as_tensor(self.action_perm, dtype=torch.long, device=a.device)
        sign = torch.as_tensor(self.action_sign, dtype=a.dtype, device=a.device)
        return sign * a[..., perm]

    def _state_tensors(self, like: Tensor):
        perm = torch.as_tensor(self.state_perm, dtype=torch.long, device=like.device)
        sign = torch.as_tensor(self.state_sign, dtype=like.dtype, device=like.device)
        centre = torch.as_tensor(self.centre, dtype=like.dtype, device=like.device)
        return perm, sign, centre

    def then(self, other: Mirror) -> Mirror:
        """The mirror that applies ``self``, then ``other``.

        Examples:
            >>> flip_x = Mirror.reflection(2, 2, [0], 0.0, [0])
            >>> flip_y = Mirror.reflection(2, 2, [1], 0.0, [1])
            >>> flip_x.then(flip_y).state_sign
            (-1.0, -1.0)
        """
        if not isinstance(other, Mirror):
            raise TypeError(f"Mirror.then takes a Mirror, got {type(other).__name__}")
        if (other.state_dim, other.action_dim) != (self.state_dim, self.action_dim):
            raise ValueError(
                f"Mirror.then: a mirror of {other.state_dim} state / {other.action_dim} action "
                f"coordinates after one of {self.state_dim} / {self.action_dim}"
            )
        # other(self(x))[i] = c2[i] + s2[i] (self(x)[p2[i]] - c2[p2[i]]), and self(x)[k] =
        # c1[k] + s1[k] (x[p1[k]] - c1[p1[k]]): an affine signed permutation whose centre
        # is any fixed point; written with a translation term instead, as centres differ.
        p1, s1, c1 = self.state_perm, self.state_sign, self.centre
        p2, s2, c2 = other.state_perm, other.state_sign, other.centre
        perm = tuple(p1[p2[i]] for i in range(self.state_dim))
        sign = tuple(s2[i] * s1[p2[i]] for i in range(self.state_dim))
        # offset b[i] of new[i] = sign[i] * x[perm[i]] + b[i]
        b = [
            c2[i] + s2[i] * (c1[p2[i]] - s1[p2[i]] * c1[p1[p2[i]]] - c2[p2[i]])
            for i in range(self.state_dim)
        ]
        centre = _centre_of(perm, sign, b, default=c1)
        q1, r1, q2, r2 = self.action_perm, self.action_sign, other.action_perm, other.action_sign
        return Mirror(
            state_perm=perm,
            state_sign=sign,
            centre=centre,
            action_perm=tuple(q1[q2[j]] for j in range(self.action_dim)),
            action_sign=tuple(r2[j] * r1[q2[j]] for j in range(self.action_dim)),
        )

    def inverse(self) -> Mirror:
        """The mirror that undoes this one (itself for a reflection or a swap)."""
        n, m = self.state_dim, self.action_dim
        inv = [0] * n
        for i, p in enumerate(self.state_perm):
            inv[p] = i
        ainv = [0] * m
        for j, q in enumerate(self.action_perm):
            ainv[q] = j
        # x[k] = c[k] + s[inv[k]] (y[inv[k]] - c[inv[k]]) with k = perm[inv[k]].
        return Mirror(
            state_perm=tuple(inv),
            state_sign=tuple(self.state_sign[inv[k]] for k in range(n)),
            centre=self.centre,
            action_perm=tuple(ainv),
            action_sign=tuple(self.action_sign[ainv[j]] for j in range(m)),
        )

    def is_identity(self, atol: float = 1e-9) -> bool:
        """Whether the mirror moves no state and no action (a centre plays no part then)."""
        return (
            self.state_perm == tuple(range(self.state_dim))
            and all(s == 1.0 for s in self.state_sign)
            and self.action_perm == tuple(range(self.action_dim))
            and all(s == 1.0 for s in self.action_sign)
        )

    def is_involution(self) -> bool:
        """Whether applying the mirror twice moves nothing (reflections and swaps do; a
        quarter turn does not)."""
        return self.then(self).is_identity()

    def to_dict(self) -> dict:
        """Plain lists, for JSON; :meth:`from_dict` is the inverse."""
        return {
            "state_perm": list(self.state_perm),
            "state_sign": list(self.state_sign),
            "centre": list(self.centre),
            "action_perm": list(self.action_perm),
            "action_sign": list(self.action_sign),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> Mirror:
        """The mirror :meth:`to_dict` wrote; a missing or unknown field is an error."""
        if not isinstance(d, Mapping):
            raise TypeError(f"Mirror.from_dict takes a mapping, got {type(d).__name__}")
        fields = {"state_perm", "state_sign", "centre", "action_perm", "action_sign"}
        missing, extra = sorted(fields - set(d)), sorted(set(d) - fields)
        if missing or extra:
            raise ValueError(f"Mirror.from_dict: missing fields {missing}, unknown fields {extra}")
        return cls(**{k: tuple(d[k]) for k in fields})


def _centre_of(perm, sign, b, default) -> tuple[float, ...]:
    """A centre ``c`` with ``c[i] - sign[i] c[perm[i]] = b[i]``, solved cycle by cycle.

    Along a cycle ``i0 -> perm[i0] -> ...`` each equation gives ``c[i]`` from the next
    entry; a cycle whose signs multiply to ``-1`` has one solution, one whose signs multiply
    to ``+1`` leaves its first entry free (``default``'s) and needs the ``b``'s to sum to
    zero along it: otherwise the composition translates (two reflections about different
    centres do), and a translation is no mirror.
    """
    n = len(perm)
    c = [0.0] * n
    seen = [False] * n
    for start in range(n):
        if seen[start]:
            continue
        cycle = [start]
        seen[start] = True
        while not seen[perm[cycle[-1]]]:
            cycle.append(perm[cycle[-1]])
            seen[cycle[-1]] = True
        # c[cycle[k]] = b[cycle[k]] + sign[cycle[k]] c[cycle[k+1]]: c[start] = A + S c[start].
        acc, prod = 0.0, 1.0
        for i in cycle:
            acc += prod * b[i]
            prod *= sign[i]
        if prod == -1.0:
            c[start] = acc / 2.0
        elif abs(acc) > 1e-9 * (1.0 + sum(abs(b[i]) for i in cycle)):
            raise ValueError(
                f"Mirror.then: the composition translates coordinate {start} by {acc:.6g} "
                "(mirrors about different centres), it is no mirror"
            )
        else:
            c[start] = default[start]
        for k in range(len(cycle) - 1, 0, -1):
            i = cycle[k]
            nxt = cycle[(k + 1) % len(cycle)]
            c[i] = b[i] + sign[i] * c[nxt]
    return tuple(c)


def _index_list(name: str, dims, n: int) -> list[int]:
    dims = [int(i) for i in dims]
    bad = [i for i in dims if not 0 <= i < n]
    if bad:
        raise ValueError(f"Mirror: {name} holds {bad[0]}, outside 0..{n - 1}")
    return dims


def _check_last(method: str, what: str, x: Tensor, n: int) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"Mirror.{method} takes a tensor, got {type(x).__name__}")
    if x.ndim == 0 or x.shape[-1] != n:
        raise ValueError(
            f"Mirror.{method}: the {what} has shape {tuple(x.shape)}, expected [..., {n}]"
        )
