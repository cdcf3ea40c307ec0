"""What an evaluator makes of its episodes: two named successes and the normalized return.

Every task's evaluator (:class:`~torchrl_edas.experiments.evaluation.Evaluator`, the
protocol) records, per episode, its return and whether the goal was reached, and hands them
to :func:`summarize_episodes`. Success has two definitions, each under its own name:

- ``success_final``: the last state is within the task's success radius of the goal;
- ``success_any``: some state of the episode is (the goal was reached, at least once).

An evaluator's headline ``success`` is one of the two, the one its benchmark scores (its
``success_definition``, a key of :data:`SUCCESS_DEFINITIONS`).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict

__all__ = ["SUCCESS_DEFINITIONS", "summarize_episodes"]

SUCCESS_DEFINITIONS = {"final": "success_final", "any": "success_any"}
"""``{success_definition: the per-episode entry it names}``."""


def summarize_episodes(
    run: Mapping[str, torch.Tensor], reference_return: torch.Tensor, *, success: str
) -> dict:
    """An evaluator's result from its episodes and a reference's returns on the same ones.

    Args:
        run: per-episode ``[B]`` entries: ``return``, ``success_final``, ``success_any``
            (bool) and any others (e.g. ``final_distance``), which are kept.
        reference_return: ``[B]``, the return of the task's reference controller on the
            same episodes.

    Keyword Args:
        success: ``"final"`` or ``"any"``, which of the two is the headline ``success``.

    Returns:
        ``{"success_rate", "success_final_rate", "success_any_rate", "normalized_return",
        "episodes"}``: the rates of the headline success and of each definition, the mean
        of ``min(1, return / reference_return)``, and ``episodes``, a TensorDict ``[B]`` of
        ``run``'s entries plus ``success`` (the headline), ``reference_return`` and
        ``normalized_return``.

    Examples:
        >>> run = {"return": torch.tensor([1.0, 3.0]),
        ...        "success_final": torch.tensor([False, False]),
        ...        "success_any": torch.tensor([True, False])}
        >>> out = summarize_episodes(run, torch.tensor([2.0, 2.0]), success="any")
        >>> out["success_rate"], out["success_final_rate"], out["normalized_return"]
        (0.5, 0.0, 0.75)
    """
    if success not in SUCCESS_DEFINITIONS:
        raise ValueError(f"success must be one of {list(SUCCESS_DEFINITIONS)}, got {success!r}")
    missing = {"return", *SUCCESS_DEFINITIONS.values()} - set(run)
    if missing:
        raise ValueError(f"run lacks {sorted(missing)}")
    normalized = (run["return"] / reference_return).clamp(max=1.0)
    episodes = TensorDict(
        {
            **run,
            "success": run[SUCCESS_DEFINITIONS[success]].clone(),
            "reference_return": reference_return,
            "normalized_return": normalized,
        },
        batch_size=[len(normalized)],
    )
    rates = {
        f"{name}_rate": episodes[name].double().mean().item()
        for name in ("success", *SUCCESS_DEFINITIONS.values())
    }
    return {**rates, "normalized_return": normalized.mean().item(), "episodes": episodes}
