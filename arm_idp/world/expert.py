"""Expert labels on the C-space torus: BFS distances, optimal-action masks, start/goal (docs/spec.md §4).

Everything here is numpy only (no torch, no geometry), so the dataset writer, the merge step and
the metrics can all relabel a stored occupancy grid without touching a scene.

Conventions (docs/spec.md §3, §4): occupancy is (n, n), 1 = occupied, axis 0 = θ1, axis 1 = θ2, index n ≡ 0.
Action a moves by ACTION_DELTAS[a] (mod n): 0 = N (θ1 − 1), 1 = W (θ2 − 1), 2 = S (θ1 + 1),
3 = E (θ2 + 1).
"""
from __future__ import annotations

import functools

import numpy as np

ACTIONS = ("N", "W", "S", "E")
ACTION_DELTAS = np.array([(-1, 0), (0, -1), (1, 0), (0, 1)], dtype=np.int64)

MIN_BINS = 4  # smallest grid any stage accepts (one home: gen, cspace, planners, replay)
UNREACHABLE = -1  # dist value of occupied and unreachable cells (docs/spec.md §4)
_OCCUPIED_MARK = -2  # internal: occupied cells, so one "== UNREACHABLE" test finds unvisited free cells


class NoStartGoalError(ValueError):
    """The C-space has no free cell with a reachable free partner, so no (start, goal) exists."""


@functools.lru_cache(maxsize=16)
def neighbour_table(n: int) -> np.ndarray:
    """Returns (4, n*n) int64: flat index of the cell each action leads to, from every flat cell."""
    idx = np.arange(n * n).reshape(n, n)
    # np.roll(x, -d)[i] == x[i + d], so the rolled index grid holds the neighbour at offset d.
    table = np.stack([np.roll(idx, shift=(-di, -dj), axis=(0, 1)).ravel() for di, dj in ACTION_DELTAS])
    table.setflags(write=False)
    return table


def _check_occupancy(occupancy: np.ndarray) -> np.ndarray:
    occupancy = np.asarray(occupancy)
    if occupancy.ndim != 2 or occupancy.shape[0] != occupancy.shape[1]:
        raise ValueError(f"occupancy must be a square (n, n) grid, got shape {occupancy.shape}")
    return occupancy


def distances(occupancy: np.ndarray, goal) -> np.ndarray:
    """BFS steps from every cell to `goal` over free cells on the torus (unit cost).

    Vectorised frontier expansion: each BFS layer gathers the 4 neighbours of the whole frontier
    through a precomputed index table, so the Python loop runs once per distance value, not per cell.

    Args:
        occupancy: (n, n) array, nonzero = occupied, axis 0 = θ1.
        goal: (i, j) cell indices of a free cell.

    Returns:
        (n, n) int16: steps to the goal, UNREACHABLE (−1) for occupied or unreachable cells.
    """
    occupancy = _check_occupancy(occupancy)
    n = occupancy.shape[0]
    gi, gj = (int(x) for x in goal)
    if not (0 <= gi < n and 0 <= gj < n):
        raise ValueError(f"goal {(gi, gj)} outside the {n}x{n} grid")
    if occupancy[gi, gj]:
        raise ValueError(f"goal {(gi, gj)} is an occupied cell")
    table = neighbour_table(n)
    dist = np.where(occupancy.ravel() != 0, _OCCUPIED_MARK, UNREACHABLE).astype(np.int16)
    frontier = np.array([gi * n + gj])
    dist[frontier] = 0
    step = 0
    while frontier.size:
        step += 1
        cand = table[:, frontier].ravel()
        cand = cand[dist[cand] == UNREACHABLE]  # free and not yet visited
        dist[cand] = step  # duplicates in cand write the same value
        frontier = np.unique(cand)
    dist[dist == _OCCUPIED_MARK] = UNREACHABLE
    return dist.reshape(n, n)


def optimal_actions(dist: np.ndarray) -> np.ndarray:
    """Bitmask of optimal actions: bit a set iff action a leads to a free cell with dist one smaller.

    Args:
        dist: (n, n) int distances from `distances` (−1 = occupied or unreachable).

    Returns:
        (n, n) uint8; 0 at the goal, occupied and unreachable cells. Ties are kept (several bits).
    """
    n = dist.shape[0]
    flat = dist.ravel()
    table = neighbour_table(n)
    mask = np.zeros(n * n, dtype=np.uint8)
    for a in range(len(ACTIONS)):
        nb = flat[table[a]]
        # nb >= 0 excludes occupied/unreachable neighbours (whose −1 would equal a goal's dist − 1).
        mask |= ((flat > 0) & (nb >= 0) & (nb == flat - 1)).astype(np.uint8) << a
    return mask.reshape(n, n)


def bfs(occupancy: np.ndarray, goal) -> tuple[np.ndarray, np.ndarray]:
    """Expert labels for one goal (docs/spec.md §4).

    Args:
        occupancy: (n, n) array, nonzero = occupied, axis 0 = θ1.
        goal: (i, j) indices of a free cell.

    Returns:
        dist: (n, n) int16, BFS steps to the goal, −1 for occupied or unreachable cells.
        opt_actions: (n, n) uint8 bitmask, bit a (ACTIONS order N, W, S, E) set iff action a is
            optimal; ties kept.
    """
    dist = distances(occupancy, goal)
    return dist, optimal_actions(dist)


def expert_actions(opt_actions: np.ndarray) -> np.ndarray:
    """Greedy expert policy: the lowest optimal action bit of every cell (0 where none).

    Args:
        opt_actions: (..., n, n) uint8 bitmask of optimal actions (docs/spec.md §4).
    Returns:
        (..., n, n) int64 action indices in 0..3.
    """
    shifts = np.arange(len(ACTIONS))
    bits = (np.asarray(opt_actions, dtype=np.int64)[..., None] >> shifts) & 1  # (..., n, n, 4)
    return np.where(bits.any(-1), bits.argmax(-1), 0)


def usable_goals(occupancy: np.ndarray) -> np.ndarray:
    """Returns (n, n) bool: free cells with at least one free neighbour (a reachable partner exists).

    A free cell has a reachable partner iff one of its 4 neighbours is free, so these are exactly
    the goals for which a start ≠ goal exists.
    """
    occupancy = _check_occupancy(occupancy)
    n = occupancy.shape[0]
    free = occupancy.ravel() == 0
    has_free_nb = free[neighbour_table(n)].any(axis=0)
    return (free & has_free_nb).reshape(n, n)


def sample_task(occupancy: np.ndarray, rng: np.random.Generator, goal_mask: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Draws a goal and a start (docs/spec.md §4) and labels them: (start, goal, dist, opt_actions).

    The goal is uniform over free cells that have a reachable partner (a goal alone in its
    component has no legal start, so such cells are left out rather than redrawn in a loop,
    which gives the same distribution as redrawing until a partner exists); the start is uniform
    over the cells reachable from the goal, goal excluded. Exactly two draws from `rng`.

    Args:
        occupancy: (n, n) array, nonzero = occupied.
        rng: numpy Generator, the scene's own stream.
        goal_mask: optional (n, n) bool restricting the goal cells (the dataset's split partition
            of all-free C-spaces); None = every cell.

    Returns:
        start, goal: (2,) int64 cell indices (i, j); dist: (n, n) int16; opt_actions: (n, n) uint8.

    Raises:
        NoStartGoalError: no allowed goal has a reachable partner (e.g. every cell occupied).
    """
    occupancy = _check_occupancy(occupancy)
    n = occupancy.shape[0]
    cand = usable_goals(occupancy)
    if goal_mask is not None:
        cand &= np.asarray(goal_mask, dtype=bool)
    cells = np.flatnonzero(cand)
    if cells.size == 0:
        raise NoStartGoalError(f"no free cell with a reachable partner in this {n}x{n} C-space")
    goal = np.array(divmod(int(rng.choice(cells)), n), dtype=np.int64)
    dist = distances(occupancy, goal)
    start = np.array(divmod(int(rng.choice(np.flatnonzero(dist.ravel() > 0))), n), dtype=np.int64)
    return start, goal, dist, optimal_actions(dist)


def sample_start_goal(occupancy: np.ndarray, rng: np.random.Generator,
                      goal_mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Returns (start (2,), goal (2,)) int64 as drawn by `sample_task` (docs/spec.md §4)."""
    start, goal, _, _ = sample_task(occupancy, rng, goal_mask)
    return start, goal
