"""Goals and the states they live in: the ``goal_keys`` mapping ``{goal_key: state_key}``
(or ``{goal_key: (state_key, dims)}``) that the transform, the networks and the report read
(:func:`goal_source`), and the check that each goal tracks the coordinates it is mapped to
(:func:`check_goal_keys`)."""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from torchrl.data import ReplayBuffer

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.data import stored
from torchrl_edas.utils import key_str

__all__ = [
    "GOAL_CHECK_ROWS",
    "GOAL_TRACKED_RATIO",
    "GOAL_TRACKING_RATIO",
    "check_goal_keys",
    "goal_source",
]

GOAL_CHECK_MIN_ROWS = 64
"""Fewer transitions than this are not judged by :func:`check_goal_keys`: the 10% quantiles
of a handful of distances are noise (random test data of 8 to 16 rows gave ratios of 0.13)."""
GOAL_CHECK_ROWS = 4096
"""Transitions :func:`check_goal_keys` reads (evenly spaced)."""
GOAL_TRACKING_RATIO = 0.5
"""The tracking ratio (:func:`check_goal_keys`) above which coordinates do not reach a goal."""
GOAL_TRACKED_RATIO = 0.2
"""The tracking ratio at or below which other coordinates clearly reach the goal (a margin
below :data:`GOAL_TRACKING_RATIO`, so that chance closeness in a batch of random values does
not name them: the project's tasks' goals give 0.00 to 0.01 for their own coordinates)."""


def check_sampling(p, generator, goal_keys) -> None:
    """The arguments every augmenting transform takes alike: ``p`` a probability,
    ``generator`` a ``torch.Generator`` or None, ``goal_keys`` a mapping or None; raises
    naming the one at fault.

    Examples:
        >>> check_sampling(0.5, None, {"goal": "position"})
        >>> check_sampling(1.5, None, None)
        Traceback (most recent call last):
        ...
        ValueError: p must be a probability in [0, 1], got 1.5
    """
    if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
        raise ValueError(f"p must be a probability in [0, 1], got {p!r}")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, got {type(generator)}")
    if goal_keys is not None and not isinstance(goal_keys, Mapping):
        raise TypeError(
            "goal_keys must be a mapping {goal_key: state_key}, e.g. {'goal': 'position'}, "
            f"got {type(goal_keys).__name__} {goal_keys!r}"
        )


def goal_source(value) -> tuple[NestedKey, list[int] | slice | None]:
    """One ``goal_keys`` value as ``(state key, dims)``, the coordinates a goal lives in.

    ``"position"`` -> ``("position", None)`` (all of its coordinates);
    ``("observation", [0, 1])`` -> ``("observation", [0, 1])`` (some coordinates of a flat
    state, a list of indices or a ``slice``). A tuple of strings is a nested key.

    Examples:
        >>> goal_source("position"), goal_source(("observation", [0, 1]))
        (('position', None), ('observation', [0, 1]))
        >>> goal_source(("agent", "position"))
        (('agent', 'position'), None)
    """
    if isinstance(value, tuple) and len(value) == 2 and not isinstance(value[1], str):
        return unravel_key(value[0]), value[1]
    return unravel_key(value), None


def checked_goal(goal, value, bounds: TranslationBounds):
    """The checked (state key, dims) of one ``goal_keys`` entry; dims a slice or an index."""
    state, dims = goal_source(value)
    if state not in bounds.keys:
        raise ValueError(
            f"goal_keys maps {key_str(goal)!r} to {key_str(state)!r}, which has no "
            f"bounds; state keys are {[key_str(k) for k in bounds.keys]}"
        )
    if unravel_key(goal) in bounds.keys:
        raise ValueError(f"{key_str(goal)!r} is a state key; it cannot also be a goal key")
    if dims is None:
        return state, None
    shape = bounds.low.get(state).shape
    if len(shape) != 1:
        raise ValueError(
            f"goal_keys[{key_str(goal)!r}] selects dims of {key_str(state)!r}, which needs a "
            f"flat feature shape, not {tuple(shape)}"
        )
    dims = list(range(*dims.indices(shape[0])) if isinstance(dims, slice) else dims)
    if (
        not dims
        or not all(isinstance(d, int) and 0 <= d < shape[0] for d in dims)
        or len(set(dims)) != len(dims)
    ):
        raise ValueError(
            f"goal_keys[{key_str(goal)!r}]: dims {dims!r} must be distinct integers in "
            f"[0, {shape[0]}) of {key_str(state)!r}"
        )
    if dims == list(range(dims[0], dims[-1] + 1)):
        return state, slice(dims[0], dims[-1] + 1)
    return state, torch.tensor(dims)


def dims_count(dims) -> int:
    return dims.stop - dims.start if isinstance(dims, slice) else dims.numel()


def dims_list(dims) -> list[int]:
    return list(range(dims.start, dims.stop)) if isinstance(dims, slice) else dims.tolist()


def check_goal_keys(data: TensorDictBase | ReplayBuffer, goal_keys: Mapping | None) -> None:
    """Warns when a goal tracks other state coordinates than those ``goal_keys`` maps it to.

    A goal lives in the state it is mapped to (``{"goal": "position"}``, or ``{"goal":
    ("observation", [0, 1])}``): trajectories head for their goals and relabelled goals are
    states reached later, so the states of a transition come nearer its own goal than the
    states of other transitions do. Over at most :data:`GOAL_CHECK_ROWS` evenly spaced (and at
    least :data:`GOAL_CHECK_MIN_ROWS`: fewer are not judged)
    transitions ``i``, with ``d(i, j) = |goal_i - x_j|`` (Euclidean over the goal's
    coordinates), the *tracking ratio* of coordinates ``x`` is the 10% quantile of ``d(i,
    i)`` over that of ``d(i, j)`` for ``j`` half the rows away: near 0 when ``x`` reaches its
    goals, near 1 when it is unrelated to them. It warns, with both ratios, when the mapped
    coordinates' ratio is above :data:`GOAL_TRACKING_RATIO` while other coordinates of the
    same size (another entry, or another window of the mapped entry; not a copy of the goal)
    have one at or below :data:`GOAL_TRACKED_RATIO`: a
    goal mapped to a velocity instead of its position. A goal that tracks nothing (random
    goals never reached) is passed, and so is one that never changes in ``data`` (one goal
    for every transition: its own state and the others' are then the same distance away).

    Args:
        data: transitions ``[N]`` with every goal key and the state keys they map to (a
            TensorDict or a replay buffer's storage).
        goal_keys: ``{goal_key: state_key}`` or ``{goal_key: (state_key, dims)}``; ``None``
            or empty checks nothing.

    Examples:
        >>> import warnings
        >>> from tensordict import TensorDict
        >>> g = torch.Generator().manual_seed(0)
        >>> goal = torch.rand(100, 2, generator=g)
        >>> position = goal + 0.01 * torch.randn(100, 2, generator=g)  # states reach goals
        >>> velocity = torch.rand(100, 2, generator=g)
        >>> data = TensorDict({"position": position, "velocity": velocity, "goal": goal}, [100])
        >>> check_goal_keys(data, {"goal": "position"})  # silent
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     check_goal_keys(data, {"goal": "velocity"})
        >>> print(caught[0].message)  # doctest: +ELLIPSIS
        goal_keys maps 'goal' to 'velocity', but the goal tracks 'position' instead: ...
    """
    if not goal_keys:
        return

    data = stored(data)
    if len(data) < GOAL_CHECK_MIN_ROWS:
        return
    index = torch.linspace(0, len(data) - 1, min(len(data), GOAL_CHECK_ROWS)).long()
    present = set(data.keys(include_nested=True, leaves_only=True))
    goals = {unravel_key(k) for k in goal_keys}

    def rows(key: NestedKey) -> torch.Tensor:
        return data.get(key)[index].double().reshape(len(index), -1)

    for goal, value in goal_keys.items():
        state, dims = goal_source(value)
        missing = [key_str(k) for k in (goal, state) if unravel_key(k) not in present]
        if missing:
            raise KeyError(
                f"goal_keys maps {key_str(goal)!r} to {key_str(state)!r}, but data has no "
                f"entry {missing}"
            )
        g, whole = rows(goal), rows(state)
        s = whole if dims is None else whole[:, dims]
        if g.shape != s.shape:
            raise ValueError(
                f"goal_keys maps {key_str(goal)!r} ({g.shape[-1]} features) to "
                f"{key_str(state)!r} with {s.shape[-1]} features"
            )
        if not bool((g != g[:1]).any()):
            continue  # one goal throughout: nothing to tell its own state from others' by
        mapped = _tracking(g, s)
        if mapped is None or mapped <= GOAL_TRACKING_RATIO:
            continue
        width, candidates = g.shape[-1], {}
        for key in present - goals - {unravel_key(state)}:
            if data.get(key).is_floating_point() and data.get(key)[:1].numel() == width:
                candidates[key_str(key)] = rows(key)
        for i in range(whole.shape[-1] - width + 1):
            candidates[f"{key_str(state)}[{i}:{i + width}]"] = whole[:, i : i + width]
        # A copy of the goal (its ("next", goal), a second name for it) tracks it trivially.
        candidates = {n: x for n, x in candidates.items() if not torch.equal(x, g)}
        ratios = {name: _tracking(g, x) for name, x in candidates.items()}
        tracking = [n for n, r in ratios.items() if r is not None and r <= GOAL_TRACKED_RATIO]
        if not tracking:
            continue  # nothing tracks the goal: random goals, never reached
        # A next state tracks as well as its state: the less nested key is the one to name.
        best = min(tracking, key=lambda name: (name.count("."), ratios[name]))
        where = key_str(state) if dims is None else f"{key_str(state)}{_dims_str(dims)}"
        warnings.warn(
            f"goal_keys maps {key_str(goal)!r} to {where!r}, but the goal tracks {best!r} "
            f"instead: tracking ratio {ratios[best]:.2f} against {mapped:.2f} for {where!r} "
            f"(the 10% quantile of the distance from a goal to its own transition's "
            f"coordinates over that to another transition's; above {GOAL_TRACKING_RATIO} "
            "they do not reach their goals); map each goal to the state coordinates it is a "
            "value of (a position, not a velocity)",
            UserWarning,
            stacklevel=2,
        )


def _tracking(goal: torch.Tensor, x: torch.Tensor) -> float | None:
    """The tracking ratio of :func:`check_goal_keys` (None where it is 0 / 0)."""
    own = (goal - x).norm(dim=-1).quantile(0.1).item()
    other = (goal - x.roll(len(x) // 2, 0)).norm(dim=-1).quantile(0.1).item()
    return own / other if other > 0 else None


def _dims_str(dims) -> str:
    if isinstance(dims, slice):
        return f"[{dims.start or ''}:{'' if dims.stop is None else dims.stop}]"
    return str(list(dims))
