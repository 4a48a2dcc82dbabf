"""Greedy policies on the C-space torus, numpy only: one episode's rollout (docs/spec.md §4).

Torch-free so that the motion stage (`arm_idp.motion`) can roll a plan out without the learning
stack; `arm_idp.nets.metrics` scores whole batches of policies with torch, `rollout` follows one.
Action order is docs/spec.md §4's, from its one home `arm_idp.world.expert`: 0 = N (θ1 index
−1), 1 = W (θ2 −1), 2 = S (θ1 +1), 3 = E (θ2 +1).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from arm_idp.world.expert import ACTION_DELTAS as _EXPERT_DELTAS
from arm_idp.world.expert import ACTIONS

ACTION_DELTAS: tuple[tuple[int, int], ...] = tuple((int(di), int(dj)) for di, dj in _EXPERT_DELTAS)
N_ACTIONS = len(ACTIONS)
ROLLOUT_STATUSES = ("reached", "blocked", "loop", "max_steps")
OCCUPIED_THRESHOLD = 0.5  # a cell whose occupancy (or mapper probability) exceeds this is occupied


def _numpy(x: Any) -> np.ndarray:
    """A numpy view of an array-like; a torch tensor is detached and moved to the host."""
    if hasattr(x, "detach"):  # a torch tensor, without importing torch here
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def rollout(
    actions: Any, occupancy: Any, start: Any, goal: Any, max_steps: int | None = None
) -> tuple[list[tuple[int, int]], str]:
    """Follows one greedy policy from `start` on the true C-space (one episode).

    Args:
        actions: (n, n) int in 0..3, docs/spec.md §4 order; numpy or torch.
        occupancy: (n, n) true C-space, 1 = occupied.
        start, goal: (i, j) cells; start must be free.
        max_steps: step limit (default n²).

    Returns:
        (path, status): path is the list of visited cells (i, j), start first, each step one move;
        status is "reached" (path ends at the goal), "blocked" (the policy moves into an occupied
        cell, so the state never changes again; path ends at the cell where it is stuck, the
        occupied cell is not in it), "loop" (the next cell was
        already visited; path ends before the repeat) or "max_steps".
    """
    a = _numpy(actions)
    occ = _numpy(occupancy) > OCCUPIED_THRESHOLD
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
