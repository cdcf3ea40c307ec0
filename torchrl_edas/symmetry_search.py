"""Discovery of mirror symmetries: which signed permutations of the state does the model allow?

:func:`discover_mirrors` proposes mirrors of the state from a fitted dynamics model (or an
ensemble), finds for each its centre and the action map under which the model is
equivariant, ``f(M s, A a) = M f(s, a)``, and certifies each on held-out transitions with
the share test of :func:`~torchrl_edas.certify_bounds`. What it found, what it rejected and
the evidence come back as a :class:`MirrorReport`.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Mapping, Sequence

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from torchrl.data import ReplayBuffer

from torchrl_edas.certify import refuting_samples, share_bound
from torchrl_edas.data import flatten, transitions, unflatten
from torchrl_edas.mirror import Mirror
from torchrl_edas.symmetry_candidates import (
    _FD_STEP,
    _candidates,
    _centre_start,
    _check_groups,
    _fit,
    _Models,
    _name,
    _residual,
    coupled_groups,
    describe_action,
    describe_state,
)
from torchrl_edas.utils import key_str, make_generator
from torchrl_edas.validity import ValidityCheck

__all__ = ["MirrorCandidate", "MirrorReport", "coupled_groups", "discover_mirrors"]


@dataclasses.dataclass
class MirrorCandidate:
    """One tested mirror and its evidence (an entry of :class:`MirrorReport`).

    Attributes:
        name: the candidate, e.g. ``"negate position[0], velocity[0]"``.
        mirror: the state map with the centre found and the action map found.
        action_fit: the largest entry of ``|A - P|``, ``A`` the linear action map the models
            ask for (least squares on their action Jacobians), ``P`` the signed permutation
            nearest to it (the one kept): 0 when a signed permutation is exactly what they ask.
        search_error: the models' equivariance error ``f(M s, P a) - M f(s, a)`` on the
            search states, mean square in units of the step's spread (0: equivariant).
        moved: the largest change the mirror makes to a held-out state, in standard
            deviations of its coordinate (0: it moves nothing there).
        worse, upper: the share of held-out transitions the mirror made worse and its upper
            ``confidence`` bound (the share test of :func:`~torchrl_edas.certify_bounds`).
        unknown, unknown_upper: the share of mirrored transitions on which the models
            disagree beyond the 99% of the held-out data, and its upper bound.
        accepted: whether the mirror passed. reason: why it was accepted or rejected.
    """

    name: str
    mirror: Mirror
    action_fit: float
    search_error: float
    moved: float
    worse: float
    upper: float
    unknown: float
    unknown_upper: float
    accepted: bool
    reason: str


@dataclasses.dataclass
class MirrorReport:
    """Every candidate :func:`discover_mirrors` tested, with its evidence; ``str()`` is a table.

    Attributes:
        candidates: the :class:`MirrorCandidate` s in the order tested.
        groups: the coordinates that mirror together (flat names), as found or given.
        state_names, action_names: the flat coordinates' names.
        confidence, tolerance: the share test's settings.
        samples, search_samples: held-out transitions certified on, and searched on.
        seconds: the search's wall-clock time.
    """

    candidates: list[MirrorCandidate]
    groups: list[list[str]]
    state_names: list[str]
    action_names: list[str]
    confidence: float
    tolerance: float
    samples: int
    search_samples: int
    seconds: float

    @property
    def accepted(self) -> list[MirrorCandidate]:
        """The candidates that passed."""
        return [c for c in self.candidates if c.accepted]

    @property
    def mirrors(self) -> list[Mirror]:
        """The accepted mirrors."""
        return [c.mirror for c in self.accepted]

    def to_dict(self) -> dict:
        """JSON-ready lists and numbers; :meth:`from_dict` is the inverse."""
        return dataclasses.asdict(self)  # a Mirror's fields as tuples, which JSON writes as lists

    @classmethod
    def from_dict(cls, state: Mapping) -> MirrorReport:
        """The report :meth:`to_dict` wrote."""
        missing = {f.name for f in dataclasses.fields(cls)} - set(state)
        if missing:
            raise ValueError(f"a mirror report needs the entries {sorted(missing)}")
        fields = {f.name: state[f.name] for f in dataclasses.fields(cls)}
        fields["candidates"] = [
            MirrorCandidate(**{**c, "mirror": Mirror.from_dict(c["mirror"])})
            for c in state["candidates"]
        ]
        return cls(**fields)

    def __str__(self) -> str:
        rows = [("candidate", "state map", "action map", "worse (upper)", "unknown", "verdict")]
        for c in self.candidates:
            rows.append(
                (
                    c.name,
                    describe_state(c.mirror, self.state_names),
                    describe_action(c.mirror, self.action_names),
                    f"{c.worse:.1%} ({c.upper:.1%})",
                    f"{c.unknown:.1%}",
                    "accepted" if c.accepted else f"rejected: {c.reason}",
                )
            )
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        lines = [" | ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)) for r in rows]
        lines.insert(1, "-+-".join("-" * w for w in widths))
        lines.append(
            f"{len(self.accepted)} of {len(self.candidates)} accepted: a mirror passes when at "
            f"most {0.5 + self.tolerance:.0%} of {self.samples} held-out transitions are worse "
            f"mirrored, at {self.confidence:.0%} one-sided confidence; searched on "
            f"{self.search_samples} in {self.seconds:.1f} s"
        )
        return "\n".join(lines)


def discover_mirrors(
    models: ValidityCheck | Sequence[TensorDictModuleBase] | TensorDictModuleBase,
    data: TensorDictBase | ReplayBuffer,
    *,
    state_keys: Sequence[NestedKey] | None = None,
    action_key: NestedKey | None = None,
    next_key: str = "next",
    groups: Sequence[Sequence[int]] | None = None,
    coupling: float = 0.1,
    confidence: float = 0.95,
    tolerance: float = 0.05,
    search_samples: int = 1024,
    centre_steps: int = 3,
    periods: Mapping[NestedKey, Sequence[float | None]] | None = None,
    generator: torch.Generator | None = None,
    seed: int | None = None,
) -> MirrorReport:
    r"""Finds the mirrors of the state a fitted model allows, with their action maps.

    **Candidates.** The flat state's coordinates are grouped by the models' Jacobian
    (:func:`coupled_groups`, or ``groups`` given): a position moves with the velocity that
    integrates it. Each group is negated alone, each pair of groups together, and each pair
    of equal size swapped with each of the four pairs of signs (a diagonal reflection or a
    quarter turn).

    **Centre and action map, from the models.** On ``search_samples`` held-out states, for
    the state map ``M_c s = c + S (s - c)``: the action map ``A`` solves, in least squares,
    the action Jacobians' equivariance ``B(M_c s) A = S B(s)`` and is rounded to the nearest
    signed permutation; the centre starts at the middle of the data's range and takes
    Gauss-Newton steps (``centre_steps``) on the equivariance error ``f(M_c s, A a) - M_c
    f(s, a)``, a pseudo-inverse leaving the coordinates the error does not depend on where
    they are (a translation-invariant position keeps the middle, whose mirror maps the
    data's range onto itself; a velocity goes to 0, which its position's integration
    demands).

    **Certificate.** On the other held-out transitions, transition ``i`` is *worse* mirrored
    when ``e_i(M) - v_i(M) > e_i - v_i`` (``e``: the error of the models' mean prediction
    against the mirrored next state ``M s'_i``, ``v``: their disagreement;
    :meth:`ValidityCheck.statistics`), and a mirror is accepted when the upper
    ``confidence`` bound of the worse share is at most ``0.5 + tolerance``, the test
    :func:`~torchrl_edas.certify_bounds` runs on widths. It is rejected if it moves no
    held-out state (nothing tested), and, though not refuted, if more than ``0.01 +
    tolerance`` of the mirrored transitions (upper bound) fall where the models disagree
    beyond the 99% quantile of the held-out data: the models do not know what happens
    there, so their agreement elsewhere is no evidence.

    Args:
        models: fitted dynamics models (two or more: their disagreement excuses what they
            cannot know), one model, or a :class:`ValidityCheck` (its models, state keys and
            periods; a check of its own is calibrated on ``data``, the one given left as it is).
        data: held-out transitions ``[N]`` (not those the models were fitted on) with the
            state keys, the action and ``(next_key, k)``.

    Keyword Args:
        state_keys, action_key: default: the first model's (a :class:`DynamicsModel`'s).
            The models read the state keys and the action only.
        next_key: where next states live.
        groups: flat coordinate indices that mirror together, a partition of the state;
            ``None``: from the models' Jacobian.
        coupling: the link threshold of :func:`coupled_groups`.
        confidence, tolerance: of each candidate's share test.
        search_samples: held-out transitions used for the search, at most half of them
            (the rest certify).
        centre_steps: Gauss-Newton steps of the centre.
        periods: angles' periods, as for :class:`ValidityCheck`.
        generator, seed: for the split between search and certificate.

    Returns:
        a :class:`MirrorReport`; ``report.mirrors`` are the accepted mirrors.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> g = torch.Generator().manual_seed(0)
        >>> x, v, a = (torch.rand(2000, 1, generator=g) * 2 - 1 for _ in range(3))
        >>> def step(x, v, a):  # a damped mass: mirror x and v about 0, the push flips
        ...     return x + 0.1 * v, v + 0.1 * (a - v)
        >>> nx, nv = step(x, v, a)
        >>> noise = 1e-4 * torch.randn(2000, 2, generator=g)
        >>> data = TensorDict({"x": x, "v": v, "action": a,
        ...                    "next": {"x": nx + noise[:, :1], "v": nv + noise[:, 1:]}}, [2000])
        >>> model = TensorDictModule(step, ["x", "v", "action"], [("next", "x"), ("next", "v")])
        >>> report = discover_mirrors([model, model], data, state_keys=["x", "v"], seed=0)
        >>> [(c.name, c.accepted) for c in report.candidates]
        [('negate x[0], v[0]', True)]
        >>> report.mirrors[0].action_sign
        (-1.0,)
    """
    start = time.perf_counter()
    models, state_keys, action_key, periods = _resolve(models, state_keys, action_key, periods)
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if not 0 < tolerance < 0.5:
        raise ValueError(f"tolerance must be in (0, 0.5), got {tolerance}")
    for name, value, least in (
        ("search_samples", search_samples, 1),
        ("centre_steps", centre_steps, 0),
    ):
        if not isinstance(value, int) or value < least:
            raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
    if not 0 < coupling < 1:
        raise ValueError(f"coupling must be in (0, 1), got {coupling}")
    if len(models) == 1:
        warnings.warn(
            "discover_mirrors got 1 dynamics model: one model has no disagreement, so a mirror "
            "into states it never saw is judged on its extrapolation alone; give two or more",
            UserWarning,
            stacklevel=2,
        )
    next_keys = [unravel_key((next_key, k)) for k in state_keys]
    inputs = [unravel_key(k) for m in models for k in m.in_keys]
    data = transitions(data, list(dict.fromkeys([*inputs, *state_keys, action_key, *next_keys])))
    n = data.batch_size[0]
    action = data.get(action_key)
    if action.ndim != 2:
        raise ValueError(
            f"data[{key_str(action_key)!r}] must have shape [N, a], got {tuple(action.shape)}"
        )
    n_search = min(search_samples, n // 2)
    needed = refuting_samples(confidence, tolerance)
    if n - n_search < max(needed, 2):
        raise ValueError(
            f"discover_mirrors got {n} held-out transitions; after {n_search} for the search, "
            f"{n - n_search} are left to certify, fewer than the {max(needed, 2)} a share "
            f"test at {confidence:.0%} confidence needs"
        )
    gen = make_generator(generator, seed)
    order = torch.randperm(n, generator=gen)
    search, cert = data[order[:n_search]], data[order[n_search:]]
    check = ValidityCheck(models, state_keys=state_keys, next_key=next_key, periods=periods)
    check.calibrate(cert)

    shapes = [data.get(k).shape[1:] for k in state_keys]
    names = _flat_names(state_keys, shapes)
    action_names = [f"{key_str(action_key)}[{j}]" for j in range(action.shape[1])]
    s_all = flatten([data.get(k) for k in state_keys], (n,))
    d, dtype = s_all.shape[-1], s_all.dtype
    f = _Models(models, check, state_keys, action_key, shapes, s_all)
    sigma = s_all.std(0).clamp_min(1e-12)
    middle = _centre_start(s_all)
    s = flatten([search.get(k) for k in state_keys], (n_search,))
    a = search.get(action_key).to(dtype)
    a_sigma = a.std(0).clamp_min(1e-12)

    base_step = f.mean_step(s, a)
    b_base = f.jacobian(s, a, "action", _FD_STEP * a_sigma)
    if groups is None:
        jac = f.jacobian(s, a, "state", _FD_STEP * sigma).abs().mean(0) * sigma
        groups = coupled_groups(jac, coupling, action_jacobian=b_base.abs().mean(0) * a_sigma)
    else:
        groups = _check_groups(groups, d)

    s_cert = flatten([cert.get(k) for k in state_keys], (len(cert),))
    z = torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(confidence)).item()
    base_error, base_spread = check.statistics(cert, torch.zeros_like(s_cert))
    zeros = torch.zeros_like(s_cert)
    out = []
    for g, h, perm, sign in _candidates(groups, d):
        mirror, action_fit = _fit(
            f, s, a, base_step, b_base, perm, sign, middle, sigma, a_sigma, centre_steps
        )
        mirrored = cert.clone(False)
        m_state = mirror.apply_state(s_cert)
        m_next = mirror.apply_state(flatten([cert.get(k) for k in next_keys], (len(cert),)))
        for keys, value in ((state_keys, m_state), (next_keys, m_next)):
            for key, v in zip(keys, unflatten(value, shapes), strict=True):
                mirrored.set(key, v)
        mirrored.set(action_key, mirror.apply_action(cert.get(action_key)))
        moved = float(((m_state - s_cert).abs() / sigma).amax())
        error, spread = check.statistics(mirrored, zeros)
        change = (error - spread) - (base_error - base_spread)
        worse, upper = share_bound((change > 0).double() + 0.5 * (change == 0).double(), z)
        unknown, unknown_upper = share_bound(spread > check.max_disagreement, z)
        accepted, reason = _verdict(
            moved, worse, upper, unknown, unknown_upper, tolerance, check.quantile
        )
        residual = _residual(f, s, a, base_step, mirror)
        out.append(
            MirrorCandidate(
                name=_name(g, h, perm, sign, names),
                mirror=mirror,
                action_fit=action_fit,
                search_error=float(residual.pow(2).mean()),
                moved=moved,
                worse=worse,
                upper=upper,
                unknown=unknown,
                unknown_upper=unknown_upper,
                accepted=accepted,
                reason=reason,
            )
        )
    return MirrorReport(
        candidates=out,
        groups=[[names[i] for i in g] for g in groups],
        state_names=names,
        action_names=action_names,
        confidence=confidence,
        tolerance=tolerance,
        samples=len(cert),
        search_samples=n_search,
        seconds=time.perf_counter() - start,
    )


def _resolve(models, state_keys, action_key, periods):
    """The models as a list, their state keys, action key and periods, checked."""
    if isinstance(models, ValidityCheck):
        periods = periods if periods is not None else models.periods_by_key
        state_keys = state_keys if state_keys is not None else models.state_keys
        models = list(models.models)
    elif isinstance(models, TensorDictModuleBase):
        models = [models]
    else:
        models = list(models)
    if not models or not all(isinstance(m, TensorDictModuleBase) for m in models):
        raise TypeError(
            "models must be TensorDictModules (dynamics models) or a ValidityCheck, got "
            f"{[type(m).__name__ for m in models]}"
        )
    if state_keys is None:
        state_keys = getattr(models[0], "state_keys", None)
        if state_keys is None:
            raise ValueError(
                f"state_keys is needed: model 0 ({type(models[0]).__name__}) does not say its own"
            )
    if action_key is None:
        action_key = getattr(models[0], "action_key", "action")
    return models, [unravel_key(k) for k in state_keys], unravel_key(action_key), periods


def _verdict(moved, worse, upper, unknown, unknown_upper, tolerance, quantile):
    """``(accepted, reason)``: see :func:`discover_mirrors`, "Certificate"."""
    allowed = 1 - quantile + tolerance
    if moved < 1e-6:
        return False, "moves no held-out state: nothing to test"
    if upper > 0.5 + tolerance:
        return False, f"refuted: {worse:.1%} worse (upper {upper:.1%} > {0.5 + tolerance:.0%})"
    if unknown_upper > allowed:
        return False, (
            f"unsupported: the models disagree beyond the data's {quantile:.0%} on "
            f"{unknown:.1%} of the mirrored transitions (upper {unknown_upper:.1%} > "
            f"{allowed:.0%})"
        )
    return True, f"{worse:.1%} worse (upper {upper:.1%})"


def _flat_names(keys, shapes) -> list[str]:
    names = []
    for key, shape in zip(keys, shapes, strict=True):
        names += [f"{key_str(key)}[{i}]" for i in range(math.prod(shape))]
    return names
