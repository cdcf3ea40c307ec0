"""Bounds you can trust: certify, per dimension and jointly, the widths the data supports.

Under Eq. 2 a dimension that is not a symmetry still keeps a width where the growth of its
equivariance error balances the entropy's pull (about ``sqrt(lambda_e)`` in the data's
units). :func:`certify_bounds` asks held-out transitions instead: at which width does the
translated error stay within the noise of the untranslated one?
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping, Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import ReplayBuffer

from torchrl_edas.bounds import TranslationBounds, uniform_offsets
from torchrl_edas.data import transitions
from torchrl_edas.utils import check_positive, key_str, make_generator
from torchrl_edas.validity import ValidityCheck

__all__ = ["ROBUST_EFFECT", "Certificate", "certify_bounds", "refuting_samples"]

ROBUST_EFFECT = 0.5
"""The ``effect`` of :func:`certify_bounds` for models that are not equivariant where the
physics is: a width the share test refutes still passes when the translated mean error is at
most this much above the untranslated one (in units of the latter, at the test's confidence)
and at most ``0.5 + 2 * tolerance`` of the transitions are worse. Not the default (``0``, the
share test alone): it widens dimensions that are no symmetry 1.4 to 3 times (Reacher's wrist
from 0.3% to 1.3% of its range, where the simulator changes 92.5% of the transitions);
docs/design-notes.md, "A certificate robust to models that are not equivariant"."""


@dataclasses.dataclass
class Certificate:
    """The certified bounds and the evidence for them (what :func:`certify_bounds` returns).

    Attributes:
        bounds: the certified :class:`TranslationBounds`, each learned interval scaled
            toward 0 by its dimension's certified factor, then all by the joint factor.
        learned: the bounds that were certified.
        dims: per flat state dimension, ``{"name", "scale", "decided", "tests"}``: the
            certified factor, what decided it (one line: the refuting and the passing test,
            and whether the joint test cut it further), and every test run on it, largest
            width first, each ``{"scale", "width", "worse", "upper", "effect",
            "effect_upper", "passed", "by"}`` (``worse``: the share of transitions the
            translation made worse, ties half; ``upper``: its upper confidence bound;
            ``effect``: the mean change of the error in units of ``floor``, and its upper
            bound; ``by``: the rule that decided, ``"share"``, ``"effect"`` or ``"refuted"``).
        joint: the joint tests, each with the factor applied to every dimension at once.
        confidence, tolerance, samples: the test's settings and the transitions it used.
        effect, floor: the effect size that passes a width the share test refutes, and the
            noise floor it is measured in (the mean untranslated error).
    """

    bounds: TranslationBounds
    learned: TranslationBounds
    dims: list[dict]
    joint: list[dict]
    confidence: float
    tolerance: float
    samples: int
    effect: float = 0.0
    floor: float = 0.0

    def report(self) -> str:
        """One line per dimension: certified and learned width, and what decided it."""
        width = self.bounds.flat()[1] - self.bounds.flat()[0]
        lines = []
        for d, dim in enumerate(self.dims):
            learned = dim["tests"][0]["width"]
            decided = dim.get("decided") or _decided(dim["tests"], 1.0)
            lines.append(
                f"{dim['name']}: certified width {width[d].item():.3g} of the learned "
                f"{learned:.3g} ({decided})"
            )
        last = self.joint[-1]
        lines.append(
            f"jointly: factor {last['scale']:.3g}, {_share(last)}; a width passes when at most "
            f"{0.5 + self.tolerance:.0%} are worse at {self.confidence:.0%} one-sided "
            f"confidence, or at most {0.5 + 2 * self.tolerance:.0%} with the mean error at "
            f"most {self.effect:g} x the floor {self.floor:.3g} above the untranslated; on "
            f"{self.samples} held-out transitions"
        )
        return "\n".join(lines)

    @classmethod
    def from_dict(cls, state: Mapping) -> Certificate:
        """The certificate :meth:`to_dict` wrote (bounds rebuilt as ``TranslationBounds``)."""
        required = {f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING}
        missing = required - set(state)
        if missing:
            raise ValueError(
                f"a certificate needs the entries {sorted(missing)}, got {sorted(state)}"
            )
        fields = {f.name: state[f.name] for f in dataclasses.fields(cls) if f.name in state}
        fields["bounds"] = TranslationBounds.from_dict(state["bounds"])
        fields["learned"] = TranslationBounds.from_dict(state["learned"])
        return cls(**fields)

    def to_dict(self) -> dict:
        """The certificate as JSON-ready lists and numbers."""
        return {
            "bounds": self.bounds.to_dict(),
            "learned": self.learned.to_dict(),
            "dims": self.dims,
            "joint": self.joint,
            "confidence": self.confidence,
            "tolerance": self.tolerance,
            "samples": self.samples,
            "effect": self.effect,
            "floor": self.floor,
        }


def certify_bounds(
    bounds: TranslationBounds,
    data: TensorDictBase | ReplayBuffer,
    models: ValidityCheck | Sequence[TensorDictModuleBase] | TensorDictModuleBase,
    *,
    confidence: float = 0.95,
    tolerance: float = 0.05,
    effect: float = 0.0,
    steps: int = 20,
    next_key: str = "next",
    periods: Mapping[NestedKey, Sequence[float | None]] | None = None,
    generator: torch.Generator | None = None,
    seed: int | None = None,
) -> Certificate:
    r"""Shrinks each dimension's learned interval to the widest one held-out data support.

    **The statistic.** For held-out transition ``i`` translated by ``u_i`` (drawn from the
    interval under test), let ``e_i(u)`` be the error of the models' mean prediction
    against ``s'_i + u_i`` and ``v_i(u)`` their disagreement there
    (:meth:`ValidityCheck.statistics`). If the physics is symmetric, translating changes
    the error only by what the models do not know at ``s + u``, which their disagreement
    measures, and as often for the better as for the worse; if it is not, the error grows
    beyond that, systematically. So transition ``i`` is **worse** translated when

    .. math:: e_i(u_i) - v_i(u_i) > e_i(0) - v_i(0),

    and a width **passes** when the upper ``confidence`` bound of the share of worse
    transitions (normal approximation, one-sided; ties count half) is at most
    ``0.5 + tolerance``. A share, not a mean: the models' errors are heavy-tailed (a few
    transitions carry most of it), and the share of transitions the translation harms
    follows the physics, not those few. It refutes a width when the models are confidently
    wrong there; where they cannot tell (their disagreement grows with their error) it
    does not refute. One model alone has no disagreement, so every extrapolation counts
    against the width: give two or more.

    **Per dimension, then jointly.** Dimension ``d`` alone is translated (the others stay)
    by offsets drawn from its learned interval scaled by ``2^(-k/2)``, ``k = 0, 1, ...,
    steps``; the widest passing one is kept, none passing keeps ``[0, 0]``. Then every
    dimension at its certified width is translated at once; while that joint test fails,
    the dimensions that were cut are scaled down together by the same factors (those whose
    learned width passed alone stay: the joint harm is the sum of the cut ones' small harms
    at the edge of their own tests), and if it still fails with them at 0, all dimensions.
    Each test runs at ``confidence`` on its own (the scan is sequential: the first passing
    width from the top is kept).

    **The effect size** (``effect``). Models fitted to data are at their best at the data's
    states: any move away, along a symmetry too, makes their error a little worse on a small
    majority of transitions, and a share test with enough transitions reads that as
    asymmetry (a cart's position on a rail cut to a few % of its range, though the physics
    moves under 1% of the transitions). A physics that is not symmetric makes nearly every
    transition worse (the share climbs steeply with the width) *and* by an amount comparable
    to the models' own error. So a width the share test refutes still passes when the upper
    ``confidence`` bound of the mean change is at most ``effect`` times the noise floor, the
    mean untranslated error ``e_i(0)``, and the share's upper bound stays at most ``0.5 +
    2 * tolerance`` (the guard). ``effect=0`` is the share test alone. Each test records
    which rule decided it (``"by"``: ``"share"``, ``"effect"`` or ``"refuted"``).

    Args:
        bounds: the learned bounds.
        data: held-out transitions ``[N]`` (not those the models were fitted on), with the
            bounds' state keys, the models' other inputs and ``(next_key, k)``.
        models: a :class:`ValidityCheck` (its models are used) or dynamics models. Two or
            more let the disagreement excuse what they cannot know.

    Keyword Args:
        confidence: of each one-sided test, in ``(0, 1)``.
        tolerance: how far above one half the share of worse transitions may be.
        effect: the largest mean growth of the error, in units of the mean untranslated
            error, that passes a width the share test alone refutes (``>= 0``; default 0:
            the share test alone; :data:`ROBUST_EFFECT` for models that are not equivariant
            where the physics is).
        steps: the scan's length (the smallest width tried is ``2^(-steps/2)`` of the learned).
        next_key: where next states live.
        periods: angles' periods, as for :class:`ValidityCheck` (taken from ``models``
            when it is one).
        generator, seed: for the offsets' draws.

    Returns:
        a :class:`Certificate`; ``certificate.bounds`` are the certified bounds.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_edas import DynamicsModel
        >>> g = torch.Generator().manual_seed(0)
        >>> x, v, a = (torch.rand(3000, 1, generator=g) * 2 - 1 for _ in range(3))
        >>> data = TensorDict({"x": x, "v": v, "action": a,
        ...                    "next": {"x": x + 0.1 * v, "v": 0.9 * v + 0.1 * a}}, [3000])
        >>> models = []
        >>> for seed in range(2):
        ...     models.append(DynamicsModel(state_keys=["x", "v"], num_cells=(32,)))
        ...     _ = models[-1].fit(data[:2000], steps=600, seed=seed, progress=False)
        >>> learned = TranslationBounds({"x": ([-0.5], [0.5]), "v": ([-0.5], [0.5])})
        >>> cert = certify_bounds(learned, data[2000:], models, seed=0)
        >>> cert.bounds.width["x"].item(), cert.bounds.width["v"].item() < 0.1
        (1.0, True)
    """
    if not isinstance(bounds, TranslationBounds):
        raise TypeError(f"bounds must be a TranslationBounds, got {type(bounds)}")
    if isinstance(models, ValidityCheck):
        periods = periods if periods is not None else models.periods_by_key
        models = list(models.models)
    elif isinstance(models, TensorDictModuleBase):
        models = [models]
    else:
        models = list(models)
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    check_positive(tolerance=tolerance, steps=steps)
    if not (isinstance(effect, (int, float)) and 0 <= effect < math.inf):
        raise ValueError(f"effect must be a finite number >= 0, got {effect!r}")
    if len(models) == 1:
        warnings.warn(
            "certify_bounds got 1 dynamics model: one model has no disagreement to excuse what "
            "it cannot know, so every extrapolation counts against a width and the certified "
            "bounds come out narrower than the data support; give two or more (an ensemble "
            "fitted with different seeds)",
            UserWarning,
            stacklevel=2,
        )
    keys = bounds.keys
    # A check of its own, calibrated on the held-out data: the caller's is left as it is.
    check = ValidityCheck(models, state_keys=keys, next_key=next_key, periods=periods)
    data = transitions(data, check.in_keys)
    n = data.batch_size[0]
    if n < 2:
        raise ValueError(f"need at least 2 held-out transitions, got {n}")
    needed, share = refuting_samples(confidence, tolerance), 0.5 + tolerance
    if n < needed:
        warnings.warn(
            f"certify_bounds got {n} held-out transitions, too few to refute any width: at "
            f"the tolerated share of {share:.0%} worse, all {n} come out worse with "
            f"probability {share:g}^{n} = {share**n:.1%}, above the {1 - confidence:.0%} a "
            f"refutation at {confidence:.0%} confidence allows, so no outcome is evidence "
            f"against a width; give at least {needed}",
            UserWarning,
            stacklevel=2,
        )
    check.calibrate(data)
    z = torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(confidence)).item()
    gen = make_generator(generator, seed)
    low, high = bounds.flat()
    like = data.get(keys[0])
    low, high = low.to(like.dtype), high.to(like.dtype)
    base_error, base_spread = check.statistics(data, torch.zeros(n, len(low), dtype=like.dtype))
    names = _dim_names(bounds)
    # The noise floor: the models' mean untranslated error, what they do not resolve where
    # nothing moved; the effect is the mean change against it. Not the error less the
    # disagreement: models can disagree by more than their mean errs, and a floor <= 0 would
    # flip the rule.
    floor = base_error.double().mean().clamp_min(torch.finfo(torch.float64).tiny).item()

    def test(scale: torch.Tensor) -> dict:
        error, spread = check.statistics(data, uniform_offsets(low * scale, high * scale, n, gen))
        change = ((error - spread) - (base_error - base_spread)).double()
        worse, upper = share_bound((change > 0).double() + 0.5 * (change == 0).double(), z)
        # The mean change's upper bound (normal, one-sided), in units of the floor.
        mean = change.mean().item() / floor
        mean_upper = mean + z * change.std().item() / math.sqrt(n) / floor
        if upper <= 0.5 + tolerance:
            decided = "share"
        elif effect > 0 and upper <= 0.5 + 2 * tolerance and mean_upper <= effect:
            decided = "effect"
        else:
            decided = "refuted"
        return {"worse": worse, "upper": upper, "effect": mean, "effect_upper": mean_upper,
                "passed": decided != "refuted", "by": decided}  # fmt: skip

    factors = [2 ** (-k / 2) for k in range(steps + 1)]
    dims, certified = [], torch.zeros_like(low)
    for d in range(len(low)):
        tests = []
        for factor in factors:
            scale = torch.zeros_like(low)
            scale[d] = factor
            result = test(scale)
            width = factor * (high[d] - low[d]).item()
            tests.append({"scale": factor, "width": width, **result})
            if result["passed"]:
                certified[d] = factor
                break
        dims.append({"name": names[d], "scale": certified[d].item(), "tests": tests})
    # Jointly, the small harms of the dimensions held at the edge of their own test add up;
    # a dimension whose learned width passed alone is not to blame for them. So the joint scan
    # first scales the cut dimensions only ("cut"), and all of them ("all") only if that fails
    # with the cut ones at 0.
    kept = torch.tensor([dim["tests"][0]["passed"] for dim in dims])
    joint, factor_by_dim = [], torch.zeros_like(low)
    for group in ("cut", "all") if kept.any() and not kept.all() else ("all",):
        for factor in [*factors, 0.0]:
            factor_by_dim = torch.full_like(low, factor)
            if group == "cut":
                factor_by_dim[kept] = 1.0
            result = test(certified * factor_by_dim)
            joint.append({"scale": factor, "scaled": group, **result})
            if result["passed"]:
                break
        if joint[-1]["passed"]:
            break
    if not joint[-1]["passed"]:
        factor_by_dim = torch.zeros_like(low)
    scale = certified * factor_by_dim
    for d, dim in enumerate(dims):
        dim["decided"] = _decided(dim["tests"], factor_by_dim[d].item())
    out = TranslationBounds.from_flat(low * scale, high * scale, keys=keys, shapes=bounds.shapes)
    return Certificate(
        bounds=out.to(bounds.dtype),
        learned=bounds,
        dims=dims,
        joint=joint,
        confidence=confidence,
        tolerance=tolerance,
        samples=n,
        effect=float(effect),
        floor=floor,
    )


def share_bound(flags: torch.Tensor, z: float) -> tuple[float, float]:
    """The share of ``flags`` (1, 0, or 0.5 for a tie, one per transition) and its upper
    one-sided bound at the normal quantile ``z`` (the variance floored at that of 0.25 / n,
    so a share of 0 or 1 still has a bound): the statistic of :func:`certify_bounds` and of
    :func:`~torchrl_edas.symmetry_search.discover_mirrors`.

    Examples:
        >>> share, upper = share_bound(torch.tensor([1.0, 0.0, 0.5, 0.5]), 1.645)
        >>> share, round(upper, 3)
        (0.5, 0.911)
    """
    n = len(flags)
    share = flags.double().mean().item()
    return share, share + z * math.sqrt(max(share * (1 - share), 0.25 / n) / n)


def refuting_samples(confidence: float = 0.95, tolerance: float = 0.05) -> int:
    """The fewest held-out transitions that can refute a width at all.

    A width is refuted when more than ``0.5 + tolerance`` of the transitions are worse
    translated, at ``confidence``. With ``n`` transitions the strongest evidence there can be
    is all ``n`` worse, which a tolerated share ``p = 0.5 + tolerance`` still produces with
    probability ``p^n`` (the exact binomial tail); it refutes only if ``p^n <= 1 -
    confidence``, i.e. ``n >= log(1 - confidence) / log(p)``. Below that, no outcome of the
    test is evidence against a width (the normal approximation :func:`certify_bounds` uses
    does not see this: it is not valid there).

    Examples:
        >>> refuting_samples(0.95, 0.05), refuting_samples(0.99, 0.05)
        (6, 8)
    """
    share = 0.5 + tolerance
    if not 0 < share < 1:
        raise ValueError(f"tolerance must be in (0, 0.5), got {tolerance}")
    # The ratio of logs, rounded to 12 digits first: a share whose power lands exactly on
    # 1 - confidence refutes, and must not be pushed one sample up by rounding.
    return math.ceil(round(math.log(1 - confidence) / math.log(share), 12))


def _dim_names(bounds: TranslationBounds) -> list[str]:
    names = []
    for key, shape in zip(bounds.keys, bounds.shapes, strict=True):
        names += [f"{key_str(key)}[{i}]" for i in range(math.prod(shape))]
    return names


def _share(test: dict) -> str:
    effect = ""
    if "effect" in test:
        effect = f", mean error {test['effect']:+.3g} x floor (upper {test['effect_upper']:.3g})"
    by = f", by {test['by']}" if test.get("by") in ("share", "effect") else ""
    return f"{test['worse']:.1%} worse (upper {test['upper']:.1%}{effect}{by})"


def _decided(tests: list[dict], joint: float) -> str:
    """What set a dimension's width: the last refuted test, the kept one, the joint factor."""
    kept = next((t for t in tests if t["passed"]), None)
    failed = [t for t in tests if not t["passed"]]
    why = []
    if kept is not None and kept is tests[0]:
        why.append(f"the learned width passed: {_share(kept)}")
    if failed:
        why.append(f"refuted at width {failed[-1]['width']:.3g}: {_share(failed[-1])}")
    if kept is None:
        why.append("no width passed")
    elif kept is not tests[0]:
        why.append(f"kept width {kept['width']:.3g}: {_share(kept)}")
    if joint < 1 and kept is not None:
        why.append(f"then the joint test scaled it by {joint:.3g}")
    return "; ".join(why)
