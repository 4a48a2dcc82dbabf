"""Greedy policies on the C-space torus, numpy only: one episode's rollout (docs/spec.md §4).

Torch-free so that `arm_idp.motion` can roll a plan out without the learning stack
(`arm_idp.nets.metrics` scores whole batches with torch). Action order: `arm_idp.world.expert`.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from arm_idp.world.expert import ACTION_DELTAS as _EXPERT_DELTAS
from arm_idp.world.expert import ACTIONS

ACTION_DELTAS: tuple[tuple[int, int], ...] = tuple((int(di), int(dj)) for di, dj in _EXPERT_DELTAS)
N_ACTIONS = len(ACTIONS)
OCCUPIED_THRESHOLD = 0.5  # a cell whose occupancy (or mapper probability) exceeds this is occupied


def as_numpy(x: Any) -> np.ndarray:
    """A numpy view of an array-like; a torch tensor (without importing torch) is moved to host."""
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def rollout(
    actions: Any, occupancy: Any, start: Any, goal: Any, max_steps: int | None = None
) -> tuple[list[tuple[int, int]], str]:
    """Follows the greedy policy `actions` ((n, n) in 0..3, numpy or torch) from the free cell
    `start` on the true C-space `occupancy` (1 = occupied) for at most max_steps (default n²).

    Returns (path, status): the visited cells (i, j), start first; status "reached", "blocked"
    (the next move enters an occupied cell, so the state never changes again; that cell is not
    in the path), "loop" (the next cell was already visited) or "max_steps".
    """
    a = as_numpy(actions)
    occ = as_numpy(occupancy) > OCCUPIED_THRESHOLD
    n = a.shape[0]
    if a.shape != (n, n) or occ.shape != (n, n):
        raise ValueError(f"actions and occupancy must be (n, n), got {a.shape} and {occ.shape}")
    cell = (int(start[0]), int(start[1]))
    target = (int(goal[0]), int(goal[1]))
    if not (0 <= cell[0] < n and 0 <= cell[1] < n and 0 <= target[0] < n and 0 <= target[1] < n):
        raise ValueError(f"start {cell} and goal {target} must lie in the {n}x{n} grid")
    if occ[cell]:
        raise ValueError(f"start {cell} is an occupied cell")
    limit = n * n if max_steps is None else int(max_steps)
    path, seen = [cell], {cell}
    for _ in range(limit):
        if cell == target:
            return path, "reached"
        action = int(a[cell])
        if not 0 <= action < N_ACTIONS:
            raise ValueError(f"action {action} at {cell} is not in 0..{N_ACTIONS - 1}")
        di, dj = ACTION_DELTAS[action]
        nxt = ((cell[0] + di) % n, (cell[1] + dj) % n)
        if occ[nxt]:
            return path, "blocked"
        if nxt in seen:
            return path, "loop"
        path.append(nxt)
        seen.add(nxt)
        cell = nxt
    return path, ("reached" if cell == target else "max_steps")
