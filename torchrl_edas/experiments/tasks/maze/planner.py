"""The maze's planner: all-pairs shortest paths between free cells, by breadth-first search.

The expert (:meth:`~torchrl_edas.experiments.tasks.MazeTask.scripted_action`) steers by these
tables, and the train/test split orders cells by their distance.
"""

from __future__ import annotations

import collections
from typing import NamedTuple

import torch

__all__ = ["CellPlan", "plan_paths"]

# The order of the four moves breaks ties between equally short paths, the same way everywhere.
_MOVES = ((-1, 0), (0, -1), (1, 0), (0, 1))


class CellPlan(NamedTuple):
    """Shortest-path tables over ``C`` free cells, each long ``[C, C]`` indexed ``[cell, goal]``.

    Attributes:
        distance: BFS distance in cells (symmetric; -1 where the goal is unreachable).
        next_cell: the first neighbour one step nearer the goal (the cell itself at the goal and
            where the goal is unreachable).
        run_end: the last cell of the straight run of the path that starts at ``cell``.
    """

    distance: torch.Tensor
    next_cell: torch.Tensor
    run_end: torch.Tensor


def plan_paths(free_cells: torch.Tensor) -> CellPlan:
    """The :class:`CellPlan` of 4-connected free cells ``[C, 2]`` (row, col).

    Ties between equally short paths are broken by the order of the moves: up, left, down,
    right.

    Examples:
        >>> cells = torch.tensor([[0, 0], [0, 1], [0, 2], [1, 2]])  # an L: 0-1-2, then down to 3
        >>> plan = plan_paths(cells)
        >>> plan.distance[0].tolist(), plan.next_cell[0, 3].item(), plan.run_end[0, 3].item()
        ([0, 1, 2, 3], 1, 2)
    """
    cells = [tuple(cell) for cell in torch.as_tensor(free_cells).tolist()]
    index = {cell: i for i, cell in enumerate(cells)}
    neighbours = [
        [index[(r + dr, c + dc)] for dr, dc in _MOVES if (r + dr, c + dc) in index]
        for r, c in cells
    ]
    n = len(cells)
    distance = [[-1] * n for _ in range(n)]  # distance[goal][cell]
    for goal, row in enumerate(distance):
        row[goal] = 0
        queue = collections.deque([goal])
        while queue:
            cell = queue.popleft()
            for other in neighbours[cell]:
                if row[other] < 0:
                    row[other] = row[cell] + 1
                    queue.append(other)
    # next_cell[goal][cell]: the first neighbour one step nearer the goal; the cell itself
    # at the goal and where the goal is unreachable.
    next_cell = [
        [
            next(i for i in neighbours[cell] if row[i] == row[cell] - 1) if row[cell] > 0
            else cell
            for cell in range(n)
        ]
        for row in distance
    ]  # fmt: skip

    def move(a: int, b: int) -> tuple[int, int]:
        return cells[b][0] - cells[a][0], cells[b][1] - cells[a][1]

    def run_end(goal: int, cell: int) -> int:
        end = next_cell[goal][cell]
        if end == cell:
            return cell
        step = move(cell, end)
        while end != goal and move(end, next_cell[goal][end]) == step:
            end = next_cell[goal][end]
        return end

    ends = [[run_end(goal, cell) for cell in range(n)] for goal in range(n)]
    # The graph is undirected: distances are symmetric; the tables index [cell, goal].
    return CellPlan(
        torch.tensor(distance),
        torch.tensor(next_cell).T.contiguous(),
        torch.tensor(ends).T.contiguous(),
    )
