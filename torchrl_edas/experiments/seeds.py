"""One tree of named seeds: every random draw of an experiment is a named child of its seed.

A run has one seed; each thing that draws (the dataset's starts, the held-out data, each
split's evaluation episodes, each cached stage, each training draw) asks for its child by
name, ``Seeds(seed).child("eval/test")``, so no constant is added to a seed anywhere else
and two draws never share a seed by accident.

A child's seed is a hash of the run's seed and the name, except for the names of
:data:`OFFSETS` (which a stage must not take as its name): the datasets, the held-out data
and the evaluation episodes of every run documented in docs/results.md drew from
``seed + offset``, and keeping those values keeps each of those runs reproducible to the
last digit (docs/design-notes-lab.md, "One seed tree").
"""

from __future__ import annotations

import hashlib

import torch

from torchrl_edas.utils import make_generator

__all__ = ["OFFSETS", "Seeds"]

OFFSETS: dict[str, int] = {
    "data/goals": 0,
    "data/policy": 1,
    "data/starts": 1,
    "data/actions": 2,
    "data/noise": 2,
    "eval/goals/train": 0,
    "eval/goals/test": 1,
    "eval/train": 10,
    "eval/test": 11,
    "held_out": 1000,
}
"""The children whose seed is ``seed + offset`` (what they have always drawn from)."""


class Seeds:
    """The named seeds of one run.

    Args:
        seed: the run's seed (a non-negative int).

    Examples:
        >>> seeds = Seeds(3)
        >>> seeds.child("held_out"), seeds.child("eval/test")
        (1003, 14)
        >>> seeds.child("train") == Seeds(3).child("train") != Seeds(4).child("train")
        True
        >>> Seeds(3).child("train/1") != seeds.child("train")
        True
        >>> Seeds(-1)
        Traceback (most recent call last):
        ...
        ValueError: seed must be a non-negative int, got -1
    """

    def __init__(self, seed: int) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.seed = seed

    def __repr__(self) -> str:
        return f"Seeds({self.seed})"

    def child(self, name: str) -> int:
        """The seed of the draw called ``name`` (a ``/``-separated path such as
        ``"eval/test"`` or ``"train/2"``)."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"a seed's name must be a non-empty string, got {name!r}")
        if name in OFFSETS:
            return self.seed + OFFSETS[name]
        digest = hashlib.sha256(f"{self.seed}/{name}".encode()).hexdigest()
        return int(digest[:15], 16)

    def generator(self, name: str) -> torch.Generator:
        """A CPU ``torch.Generator`` seeded with :meth:`child` of ``name``.

        Examples:
            >>> a, b = Seeds(0).generator("x"), Seeds(0).generator("x")
            >>> torch.equal(torch.rand(2, generator=a), torch.rand(2, generator=b))
            True
        """
        return make_generator(seed=self.child(name))
