"""The hypercube of translation offsets U[low, high] that EDAS learns and augments with."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key

from torchrl_edas.data import flatten, unflatten
from torchrl_edas.utils import key_str

__all__ = ["TranslationBounds", "uniform_offsets"]

_FORMAT_VERSION = 1


def uniform_offsets(
    low: torch.Tensor, high: torch.Tensor, n: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``n`` offsets ``u ~ U[low, high]``, independent per row and dimension: ``[n, D]``.

    The one draw of EDAS: the bound learner (reparameterized, so ``u`` is differentiable in
    ``low`` and ``high``), :class:`~torchrl_edas.EquivariantAugment` and
    :meth:`TranslationBounds.sample` all call it. ``low`` and ``high`` are flat ``[D]``; the
    offsets are drawn from ``generator`` on its device (or on ``low``'s device without one),
    in ``low``'s dtype.
    ``torch.lerp`` computes ``high - (high - low) * (1 - eps)`` for ``eps >= 0.5``, so an
    offset never rounds past ``high`` (``low + (high - low) * eps`` can, by one ulp).

    Examples:
        >>> u = uniform_offsets(torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 0.0]), 500,
        ...                     torch.Generator().manual_seed(0))
        >>> u.shape, bool(u[:, 0].abs().le(1).all()), bool((u[:, 1] == 0).all())
        (torch.Size([500, 2]), True, True)
    """
    device = generator.device if generator is not None else low.device
    eps = torch.rand(n, low.shape[-1], generator=generator, device=device, dtype=low.dtype)
    if low.device != eps.device:
        low, high = low.to(eps.device), high.to(eps.device)
    return torch.lerp(low, high, eps)


def _dim_str(key: NestedKey, index: Sequence[int]) -> str:
    return f"{key_str(key)}[{', '.join(str(int(i)) for i in index)}]"


def _first(mask: torch.Tensor) -> tuple[int, ...]:
    """The index of the first True entry (``()`` for a 0-d mask)."""
    return tuple(torch.nonzero(mask)[0].tolist())


def _as_tensordict(value, name: str) -> TensorDictBase:
    if isinstance(value, TensorDictBase):
        return value
    if isinstance(value, Mapping):
        td = TensorDict({}, batch_size=[])
        for key, leaf in value.items():
            try:
                leaf = torch.as_tensor(leaf)
            except (TypeError, ValueError, RuntimeError):
                raise TypeError(
                    f"{name}[{key_str(key)!r}] must be a number, a sequence of numbers or a "
                    f"tensor, got {type(leaf).__name__} {leaf!r}"
                ) from None
            td.set(unravel_key(key), leaf)
        return td
    raise TypeError(f"{name} must be a TensorDict or a mapping of key -> tensor, got {type(value)}")


def _looks_like_to_dict(bounds: Mapping) -> bool:
    """``{"low": {...}, "high": {...}}``: what :meth:`TranslationBounds.to_dict` writes."""
    return set(bounds) == {"low", "high"} and all(isinstance(v, Mapping) for v in bounds.values())


class TranslationBounds:
    """Per-dimension bounds ``low <= u <= high`` of the uniform distribution of translation offsets.

    One pair of bounds per dimension of every state key. A dimension whose width
    ``high - low`` is zero is never translated: EDAS learns such zero widths for the
    dimensions in which the dynamics are not translation-equivariant (velocities of a point
    mass, for instance).

    Args:
        bounds: a mapping ``{state_key: (low, high)}``, each bound a number or a sequence
            (or tensor) with the feature shape of that key. Nested keys are tuples.

    Keyword Args:
        low: alternatively, a TensorDict (or mapping) of lower bounds, with ``batch_size=[]``.
        high: the matching TensorDict of upper bounds (same keys and shapes as ``low``).

    Validation happens here, once: ``low`` and ``high`` must hold the same keys with the
    same shapes, a floating dtype, finite values and ``low <= high``; the error names the
    key and the dimension at fault.

    Examples:
        >>> import torch
        >>> from torchrl_edas import TranslationBounds
        >>> bounds = TranslationBounds(
        ...     {"position": ([-0.3, -0.3], [0.3, 0.3]), "velocity": ([0.0, 0.0], [0.0, 0.0])}
        ... )
        >>> bounds.width["position"]
        tensor([0.6000, 0.6000])
        >>> u = bounds.sample((5,), generator=torch.Generator().manual_seed(0))
        >>> u["position"].shape, bool((u["velocity"] == 0).all())
        (torch.Size([5, 2]), True)
        >>> print(bounds)
        TranslationBounds(
          key       dim     low    high   width
          position    0  -0.300   0.300   0.600
          position    1  -0.300   0.300   0.600
          velocity    0   0.000   0.000   0.000
          velocity    1   0.000   0.000   0.000
        )
    """

    def __init__(
        self,
        bounds: Mapping[NestedKey, tuple] | None = None,
        *,
        low: TensorDictBase | Mapping | None = None,
        high: TensorDictBase | Mapping | None = None,
    ) -> None:
        if bounds is not None:
            if low is not None or high is not None:
                raise ValueError("Pass either `bounds` or `low=`/`high=`, not both.")
            if not isinstance(bounds, Mapping) or not bounds:
                raise ValueError(
                    "`bounds` must be a non-empty mapping {state_key: (low, high)}, "
                    f"got {bounds!r}"
                )
            if _looks_like_to_dict(bounds):
                raise TypeError(
                    "TranslationBounds(bounds) takes {state_key: (low, high)}, but got "
                    "{'low': {...}, 'high': {...}}, the layout of to_dict(): rebuild it with "
                    "TranslationBounds.from_dict(...)"
                )
            low, high = {}, {}
            for key, pair in bounds.items():
                if isinstance(pair, (torch.Tensor, Mapping, str)) or len(pair) != 2:
                    raise ValueError(
                        f"bounds[{key_str(key)!r}] must be a pair (low, high), got {pair!r}"
                    )
                low[key], high[key] = pair
        elif low is None or high is None:
            raise ValueError("TranslationBounds needs `bounds` or both `low=` and `high=`.")
        low = _as_tensordict(low, "low")
        high = _as_tensordict(high, "high")
        self._check(low, high)
        self._low = low.detach().clone()
        self._high = high.detach().clone()

    @staticmethod
    def _check(low: TensorDictBase, high: TensorDictBase) -> None:
        if low.batch_size != torch.Size([]) or high.batch_size != torch.Size([]):
            raise ValueError(
                f"low and high must have batch_size=[], got {low.batch_size} and {high.batch_size}"
            )
        low_keys = set(low.keys(include_nested=True, leaves_only=True))
        high_keys = set(high.keys(include_nested=True, leaves_only=True))
        if not low_keys:
            raise ValueError("TranslationBounds needs at least one state key.")
        if low_keys != high_keys:
            only_low = sorted(key_str(k) for k in low_keys - high_keys)
            only_high = sorted(key_str(k) for k in high_keys - low_keys)
            raise ValueError(
                f"low and high must hold the same keys: only in low {only_low}, "
                f"only in high {only_high}"
            )
        for key in low_keys:
            lo, hi = low.get(key), high.get(key)
            name = key_str(key)
            if lo.shape != hi.shape:
                raise ValueError(
                    f"low[{name!r}] has shape {tuple(lo.shape)} but high[{name!r}] has "
                    f"shape {tuple(hi.shape)}"
                )
            if lo.dtype != hi.dtype:
                raise ValueError(f"low[{name!r}] is {lo.dtype} but high[{name!r}] is {hi.dtype}")
            if not lo.is_floating_point():
                raise TypeError(
                    f"bounds of {name!r} must have a floating dtype, got {lo.dtype} "
                    "(write 0.0, not 0, or pass float tensors)"
                )
            for which, value in (("low", lo), ("high", hi)):
                bad = ~torch.isfinite(value)
                if bad.any():
                    at = _first(bad)
                    raise ValueError(
                        f"{which} of {_dim_str(key, at)} is {value[at].item()}: "
                        "bounds must be finite"
                    )
            inverted = lo > hi
            if inverted.any():
                at = _first(inverted)
                raise ValueError(
                    f"low > high at {_dim_str(key, at)}: "
                    f"low={lo[at].item():g}, high={hi[at].item():g}"
                )

    @property
    def low(self) -> TensorDictBase:
        """The lower bounds, a TensorDict with one entry per state key."""
        return self._low

    @property
    def high(self) -> TensorDictBase:
        """The upper bounds, a TensorDict with one entry per state key."""
        return self._high

    @property
    def width(self) -> TensorDictBase:
        """``high - low`` per state key and dimension."""
        return self._high - self._low

    @property
    def keys(self) -> list[NestedKey]:
        """The state keys, in a stable (sorted) order."""
        return sorted(self._low.keys(include_nested=True, leaves_only=True), key=key_str)

    @property
    def dtype(self) -> torch.dtype:
        return self._low.get(self.keys[0]).dtype

    @property
    def device(self) -> torch.device:
        return self._low.get(self.keys[0]).device

    def __getitem__(self, key: NestedKey) -> tuple[torch.Tensor, torch.Tensor]:
        """``(low, high)`` of one state key."""
        key = unravel_key(key)
        if key not in self.keys:
            raise KeyError(
                f"{key_str(key)!r} has no bounds; known keys: {[key_str(k) for k in self.keys]}"
            )
        return self._low.get(key), self._high.get(key)

    def entropy(self, floor: float = 1e-8) -> torch.Tensor:
        """Differential entropy of U[low, high]: the sum of ``log(width)`` over every dimension.

        A zero width has entropy ``-inf``; widths are floored at ``floor`` (default ``1e-8``,
        in the state's own units) so that bounds with untranslated dimensions still have a
        finite, comparable entropy. Each zero-width dimension then contributes
        ``log(floor)`` (about -18.4 for the default).

        Examples:
            >>> from torchrl_edas import TranslationBounds
            >>> round(TranslationBounds({"x": ([0.0, 0.0], [1.0, 2.0])}).entropy().item(), 4)
            0.6931
        """
        if not floor > 0:
            raise ValueError(f"floor must be > 0, got {floor}")
        total = torch.zeros((), dtype=self.dtype, device=self.device)
        for key in self.keys:
            w = self._high.get(key) - self._low.get(key)
            total = total + w.clamp_min(floor).log().sum()
        return total

    def sample(
        self,
        batch_shape: Sequence[int] | torch.Size | int,
        generator: torch.Generator | None = None,
    ) -> TensorDictBase:
        """Draws offsets ``u ~ U[low, high]``, independently per element and dimension.

        Args:
            batch_shape: the leading shape of the offsets; each key's offsets have shape
                ``batch_shape + feature_shape``.
            generator: a ``torch.Generator`` on the bounds' device, for reproducible draws.

        Returns:
            a TensorDict with ``batch_size=batch_shape`` and one entry per state key.

        Examples:
            >>> import torch
            >>> from torchrl_edas import TranslationBounds
            >>> b = TranslationBounds({"x": (-1.0, 1.0)})
            >>> u = b.sample(1000, generator=torch.Generator().manual_seed(0))
            >>> bool((u["x"] >= -1).all() and (u["x"] <= 1).all())
            True
        """
        if isinstance(batch_shape, int):
            batch_shape = (batch_shape,)
        batch_shape = torch.Size(batch_shape)
        low, high = self.flat()
        flat = uniform_offsets(low, high, batch_shape.numel(), generator).to(self.device)
        shapes = self.shapes
        parts = unflatten(flat.reshape(*batch_shape, -1), shapes)
        return TensorDict(dict(zip(self.keys, parts)), batch_size=batch_shape, device=self.device)

    @property
    def shapes(self) -> list[torch.Size]:
        """The feature shape of each state key, in the order of :attr:`keys`."""
        return [self._low.get(k).shape for k in self.keys]

    def flat(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(low, high)`` as flat ``[D]`` vectors, the keys in the order of :attr:`keys`.

        Examples:
            >>> b = TranslationBounds({"v": ([0.0], [0.0]), "p": ([-1.0, -2.0], [1.0, 2.0])})
            >>> b.flat()
            (tensor([-1., -2.,  0.]), tensor([1., 2., 0.]))
            >>> TranslationBounds.from_flat(*b.flat(), keys=b.keys, shapes=b.shapes) == b
            True
        """
        return tuple(flatten([td.get(k) for k in self.keys], ()) for td in (self._low, self._high))

    @classmethod
    def from_flat(
        cls,
        low: torch.Tensor,
        high: torch.Tensor,
        *,
        keys: Sequence[NestedKey],
        shapes: Sequence[Sequence[int]],
    ) -> TranslationBounds:
        """The inverse of :meth:`flat`: bounds from flat ``[D]`` vectors and each key's shape."""
        return cls(
            low=dict(zip(keys, unflatten(low, shapes), strict=True)),
            high=dict(zip(keys, unflatten(high, shapes), strict=True)),
        )

    def to(self, *args, **kwargs) -> TranslationBounds:
        """A copy on another device and/or dtype (``torch.Tensor.to`` arguments)."""
        return TranslationBounds(
            low=self._low.apply(lambda x: x.to(*args, **kwargs)),
            high=self._high.apply(lambda x: x.to(*args, **kwargs)),
        )

    def to_dict(self) -> dict[str, dict[str, list]]:
        """``{"low": {key: [...]}, "high": {key: [...]}}`` with plain floats, for JSON.

        Nested keys are joined with ``"."``, which :meth:`from_dict` splits again; a key whose
        own name holds a ``"."`` could not be told from a nested one, and is refused (use
        :meth:`save` for it).

        Examples:
            >>> b = TranslationBounds({("agent", "position"): ([-0.5], [0.5])})
            >>> b.to_dict()
            {'low': {'agent.position': [-0.5]}, 'high': {'agent.position': [0.5]}}
        """
        for key in self.keys:
            parts = (key,) if isinstance(key, str) else key
            if any("." in part for part in parts):
                raise ValueError(
                    f"to_dict joins nested keys with '.', so the key {key!r} would come back "
                    "as another one; save it with TranslationBounds.save instead"
                )
        return {
            name: {key_str(k): td.get(k).tolist() for k in self.keys}
            for name, td in (("low", self._low), ("high", self._high))
        }

    @classmethod
    def from_dict(cls, state: Mapping[str, Mapping[str, Sequence]]) -> TranslationBounds:
        """The bounds :meth:`to_dict` wrote (a JSON document of it, say): the inverse.

        Each key is split at ``"."`` into a nested key, as :meth:`to_dict` joined it; the
        values become tensors of torch's default dtype (float32 unless changed), integers
        included: JSON keeps no dtype (:meth:`save` and :meth:`load` keep it, bit for bit).

        Examples:
            >>> b = TranslationBounds({"position": ([-0.3, -0.3], [0.3, 0.3]),
            ...                        ("agent", "angle"): ([-1.0], [1.0])})
            >>> TranslationBounds.from_dict(b.to_dict()) == b
            True
            >>> TranslationBounds.from_dict(b.to_dict()).keys
            [('agent', 'angle'), 'position']
        """
        if not isinstance(state, Mapping) or not _looks_like_to_dict(state):
            got = sorted(map(str, state)) if isinstance(state, Mapping) else type(state).__name__
            raise ValueError(
                "TranslationBounds.from_dict needs {'low': {key: [...]}, 'high': {key: [...]}} "
                f"(what to_dict writes), got {got}"
            )

        dtype = torch.get_default_dtype()

        def tensors(side: Mapping) -> dict:
            return {
                unravel_key(tuple(str(k).split("."))): torch.as_tensor(v, dtype=dtype)
                for k, v in side.items()
            }

        return cls(low=tensors(state["low"]), high=tensors(state["high"]))

    def save(self, path: str | Path) -> None:
        """Saves the bounds to one file; :meth:`load` restores them bit for bit.

        Examples:
            >>> import tempfile, os, torch
            >>> from torchrl_edas import TranslationBounds
            >>> b = TranslationBounds({"x": ([-0.1, 0.0], [0.2, 0.0])})
            >>> path = os.path.join(tempfile.mkdtemp(), "bounds.pt")
            >>> b.save(path)
            >>> b2 = TranslationBounds.load(path)
            >>> torch.equal(b2.low["x"], b.low["x"]) and torch.equal(b2.high["x"], b.high["x"])
            True
        """
        payload = {
            "format_version": _FORMAT_VERSION,
            "keys": list(self.keys),
            "low": [self._low.get(k).cpu() for k in self.keys],
            "high": [self._high.get(k).cpu() for k in self.keys],
        }
        torch.save(payload, Path(path))

    @classmethod
    def load(
        cls, path: str | Path, map_location: str | torch.device | None = None
    ) -> TranslationBounds:
        """Loads bounds written by :meth:`save`."""
        payload = torch.load(Path(path), map_location=map_location, weights_only=True)
        version = payload.get("format_version") if isinstance(payload, dict) else None
        if version != _FORMAT_VERSION:
            raise ValueError(
                f"{path} is not a TranslationBounds file of format {_FORMAT_VERSION} "
                f"(found format {version!r})"
            )
        keys = [unravel_key(tuple(k) if isinstance(k, list) else k) for k in payload["keys"]]
        return cls(
            low=dict(zip(keys, payload["low"], strict=True)),
            high=dict(zip(keys, payload["high"], strict=True)),
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TranslationBounds) or self.keys != other.keys:
            return False
        return all(
            torch.equal(self._low.get(k), other._low.get(k))
            and torch.equal(self._high.get(k), other._high.get(k))
            for k in self.keys
        )

    __hash__ = None

    def __repr__(self) -> str:
        header = ("key", "dim", "low", "high", "width")
        rows = []
        for key in self.keys:
            lo, hi = self._low.get(key), self._high.get(key)
            for at in itertools.product(*map(range, lo.shape)):
                rows.append(
                    (
                        key_str(key),
                        ",".join(map(str, at)) or "-",
                        *(f"{v[at].item():.3f}" for v in (lo, hi, hi - lo)),
                    )
                )
        name_w = max(len(r[0]) for r in [header, *rows])
        dim_w = max(len(r[1]) for r in [header, *rows])
        num_w = max(len(c) for r in [header, *rows] for c in r[2:])
        lines = [
            "  "
            + "  ".join([r[0].ljust(name_w), r[1].rjust(dim_w), *(c.rjust(num_w) for c in r[2:])])
            for r in [header, *rows]
        ]
        return "TranslationBounds(\n" + "\n".join(lines) + "\n)"

    @property
    def numel(self) -> int:
        """The number of translated coordinates (all dimensions of all keys)."""
        return sum(math.prod(self._low.get(k).shape) for k in self.keys)
