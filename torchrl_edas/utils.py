"""Small helpers every step of the library shares: key names, generators, checks, dtypes."""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key

__all__ = ["check_positive", "floating_as", "key_str", "make_generator"]


def key_str(key: NestedKey) -> str:
    """Writes a (possibly nested) key the way people read it: ``"a"`` or ``"a.b"``.

    Examples:
        >>> key_str(("next", "position")), key_str("goal")
        ('next.position', 'goal')
    """
    key = unravel_key(key)
    return key if isinstance(key, str) else ".".join(key)


def make_generator(
    generator: torch.Generator | None = None, seed: int | None = None
) -> torch.Generator:
    """The generator to draw with: the one given, a CPU one seeded with ``seed``, or a fresh one.

    Examples:
        >>> a, b = make_generator(seed=0), make_generator(seed=0)
        >>> torch.equal(torch.rand(2, generator=a), torch.rand(2, generator=b))
        True
        >>> make_generator(a) is a
        True
    """
    if generator is not None and seed is not None:
        raise ValueError("pass either generator= or seed=, not both")
    if generator is not None:
        if not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator)}")
        return generator
    gen = torch.Generator()
    gen.manual_seed(seed) if seed is not None else gen.seed()
    return gen


def check_positive(**values: float) -> None:
    """Raises a ValueError naming the first hyperparameter that is not > 0.

    Examples:
        >>> check_positive(steps=10, lr=0.0)
        Traceback (most recent call last):
        ...
        ValueError: lr must be > 0, got 0.0
    """
    for name, value in values.items():
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value}")


def floating_as(td: TensorDictBase, dtype: torch.dtype) -> TensorDictBase:
    """``td`` with its floating-point entries cast to ``dtype`` (others, flags and ids, kept).

    Networks are float32 and dm_control data float64: losses cast batches once, at the edge.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"x": torch.zeros(2, dtype=torch.float64),
        ...                  "done": torch.zeros(2, dtype=torch.bool)}, [2])
        >>> out = floating_as(td, torch.float32)
        >>> out["x"].dtype, out["done"].dtype
        (torch.float32, torch.bool)
    """
    return td.apply(lambda x: x.to(dtype) if x.is_floating_point() else x)
