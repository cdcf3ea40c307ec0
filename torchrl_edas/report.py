"""What learned bounds say, in words: which dimensions are symmetric, and which goals the
translations can carry the data to (:func:`symmetry_report`)."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from torchrl.data import ReplayBuffer

from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.data import chunks, transitions
from torchrl_edas.goals import goal_source
from torchrl_edas.utils import check_positive, key_str

__all__ = ["symmetry_report"]


def symmetry_report(
    bounds: TranslationBounds,
    data: TensorDictBase | ReplayBuffer,
    *,
    min_fraction: float = 0.1,
    goals: TensorDictBase | Mapping | None = None,
    goal_keys: Mapping | None = None,
    min_reachable: float = 0.5,
) -> str:
    """Per state dimension, the learned width of the bounds against the data's range; and,
    given goals, the share of them the bounds can carry the data to.

    **Reach.** A goal ``g`` mapped to state key ``k`` (``goal_keys``, as for
    :class:`~torchrl_edas.EquivariantAugment`) is *within reach* when, in every one of its
    dimensions ``j``, ``g_j`` lies in ``[min_j + low_j, max_j + high_j]``: the data's range
    of ``k`` moved by the bounds. Per dimension, so an upper bound: a goal out of reach is
    out of reach of every translated state, whatever the data's shape (a goal inside may
    still lie in a gap of the data). A box of goals ``(low, high)`` is given the share of its
    volume within reach. Below ``min_reachable`` a warning names the share: EDAS cannot
    carry the data to the other goals.

    Args:
        bounds: learned (or hand-set) bounds.
        data: the transitions the bounds were learned from.

    Keyword Args:
        min_fraction: a dimension whose width is below this fraction of the data's range is
            reported as not translatable.
        goals: the goals to reach (an evaluation's test goals): a TensorDict or mapping
            ``{goal_key: goals}``, each ``[M, d]`` goals or a box, a tuple ``(low, high)`` of
            ``[d]``.
        goal_keys: ``{goal_key: state_key}`` or ``{goal_key: (state_key, dims)}``.
        min_reachable: the share of goals within reach below which the report warns.

    Returns:
        one line per dimension, e.g. ``position[0]: translatable over 0.62 (data spans
        0.58)`` or ``velocity[1]: not translatable (width 0.002, data spans 0.91)``; then one
        line per goal key, e.g. ``goal: 7 of 10 goals (70%) within reach of position (data
        range + bounds)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_edas import TranslationBounds, symmetry_report
        >>> data = TensorDict({"p": torch.linspace(-0.29, 0.29, 10)[:, None].repeat(1, 2),
        ...                    "v": torch.linspace(-1, 1, 10)[:, None]}, [10])
        >>> bounds = TranslationBounds({"p": ([-0.31, -0.3], [0.31, 0.3]),
        ...                             "v": ([-0.001], [0.001])})
        >>> print(symmetry_report(bounds, data))
        p[0]: translatable over 0.62 in [-0.31, 0.31] (data spans 0.58)
        p[1]: translatable over 0.6 in [-0.3, 0.3] (data spans 0.58)
        v[0]: not translatable (width 0.002, data spans 2)
        >>> goals = {"goal": torch.tensor([[0.5, 0.5], [0.5, 0.9]])}
        >>> print(symmetry_report(bounds, data, goals=goals, goal_keys={"goal": "p"},
        ...                       min_reachable=0.0).splitlines()[-1])
        goal: 1 of 2 goals (50%) within reach of p (data range + bounds)
    """
    check_positive(min_fraction=min_fraction)
    data = transitions(data, bounds.keys)
    lines = []
    lowest, highest = _data_range(data, bounds.keys)
    for key in bounds.keys:
        span = (highest[key] - lowest[key]).flatten().tolist()
        low, high = (b.flatten().tolist() for b in bounds[key])
        if len(span) != len(low):
            raise ValueError(
                f"bounds of {key_str(key)!r} have {len(low)} dimensions, data has {len(span)}"
            )
        for i, (lo, hi, sp) in enumerate(zip(low, high, span, strict=True)):
            name, width = f"{key_str(key)}[{i}]", hi - lo
            if width >= min_fraction * sp and width > 0:
                lines.append(
                    f"{name}: translatable over {width:.3g} in [{lo:.3g}, {hi:.3g}] "
                    f"(data spans {sp:.3g})"
                )
            else:
                lines.append(f"{name}: not translatable (width {width:.3g}, data spans {sp:.3g})")
    if goals is not None:
        lines += _reach_lines(bounds, lowest, highest, goals, goal_keys, min_reachable)
    return "\n".join(lines)


def _data_range(data: TensorDictBase, keys: Sequence[NestedKey]) -> tuple[dict, dict]:
    """Per key, the data's smallest and largest value of each feature, chunk by chunk."""
    highest, lowest = {}, {}
    for part in chunks(data):
        for key in keys:
            values = part.get(key)
            top, bottom = values.amax(0), values.amin(0)
            highest[key] = top if key not in highest else torch.maximum(highest[key], top)
            lowest[key] = bottom if key not in lowest else torch.minimum(lowest[key], bottom)
    return lowest, highest


def _reach_lines(bounds, lowest, highest, goals, goal_keys, min_reachable) -> list[str]:
    if not 0 <= min_reachable <= 1:
        raise ValueError(f"min_reachable must be in [0, 1], got {min_reachable}")
    if not isinstance(goals, (Mapping, TensorDictBase)):
        raise TypeError(f"goals must be a mapping {{goal_key: goals}}, got {type(goals)}")
    mapping = {unravel_key(g): v for g, v in (goal_keys or {}).items()}
    names = (
        list(goals.keys(include_nested=True, leaves_only=True))
        if isinstance(goals, TensorDictBase)
        else list(goals)
    )
    lines = []
    for goal in names:
        value = goals.get(goal) if isinstance(goals, TensorDictBase) else goals[goal]
        goal = unravel_key(goal)
        if goal not in mapping:
            raise KeyError(
                f"goals has {key_str(goal)!r}, which goal_keys does not map to a state key "
                f"(goal_keys maps {sorted(map(key_str, mapping))})"
            )
        state, dims = goal_source(mapping[goal])
        if state not in bounds.keys:
            raise ValueError(
                f"goal_keys maps {key_str(goal)!r} to {key_str(state)!r}, which has no bounds; "
                f"state keys are {[key_str(k) for k in bounds.keys]}"
            )
        dims = slice(None) if dims is None else dims
        low, high = bounds[state]
        reach_low = (lowest[state] + low.to(lowest[state].dtype))[..., dims].double()
        reach_high = (highest[state] + high.to(highest[state].dtype))[..., dims].double()
        box = isinstance(value, tuple)
        parts = [torch.as_tensor(v, dtype=torch.float64) for v in (value if box else [value])]
        if any(p.shape[-1:] != reach_low.shape[-1:] for p in parts) or (
            not box and parts[0].ndim != 2
        ):
            want = (
                f"a box (low, high) of [{reach_low.shape[-1]}]"
                if box
                else (f"[M, {reach_low.shape[-1]}] goals")
            )
            raise ValueError(
                f"goals[{key_str(goal)!r}] must be {want} (the coordinates of "
                f"{key_str(state)!r} it lives in), got {[tuple(p.shape) for p in parts]}"
            )
        where = f"{key_str(state)} (data range + bounds)"
        if box:
            g_low, g_high = parts
            inside = torch.minimum(g_high, reach_high) - torch.maximum(g_low, reach_low)
            size = (g_high - g_low).clamp_min(0)
            share = torch.where(size > 0, inside.clamp_min(0) / size, (inside >= 0).double())
            share = share.prod().item()
            lines.append(f"{key_str(goal)}: {share:.0%} of the goal box within reach of {where}")
            what, verb = "of the goal box", "is"
        else:
            g = parts[0]
            ok = ((g >= reach_low) & (g <= reach_high)).all(-1)
            share = ok.double().mean().item()
            lines.append(
                f"{key_str(goal)}: {int(ok.sum())} of {len(g)} goals ({share:.0%}) within reach "
                f"of {where}"
            )
            what, verb = f"of the goals ({int(ok.sum())} of {len(g)})", "are"
        if share < min_reachable:
            warnings.warn(
                f"symmetry_report: only {share:.0%} {what} of {key_str(goal)!r} {verb} within "
                f"reach of the data translated by the bounds (the range of "
                f"{key_str(state)!r} in the data, moved by [low, high]: "
                f"[{_fmt(reach_low)}] to [{_fmt(reach_high)}]): EDAS cannot carry the data "
                "to the others; collect data nearer them, or expect no gain there",
                UserWarning,
                stacklevel=3,
            )
    return lines


def _fmt(values: torch.Tensor) -> str:
    return ", ".join(f"{v:.3g}" for v in values.flatten().tolist())
