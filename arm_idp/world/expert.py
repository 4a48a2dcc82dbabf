"""Expert labels on the C-space torus: BFS distances, optimal-action masks, start/goal
(docs/spec.md §4), numpy only, so the writer, the merge step and the metrics can relabel a stored
grid without a scene. Occupancy is (n, n), 1 = occupied, axis 0 = θ1, axis 1 = θ2, index n ≡ 0
(docs/spec.md §3); action a moves by ACTION_DELTAS[a] (mod n): 0 = N (θ1 − 1), 1 = W (θ2 − 1),
2 = S (θ1 + 1), 3 = E (θ2 + 1).
"""
from __future__ import annotations

import functools

import numpy as np

ACTIONS = ("N", "W", "S", "E")
ACTION_DELTAS = np.array([(-1, 0), (0, -1), (1, 0), (0, 1)], dtype=np.int64)

MIN_BINS = 4  # smallest grid any stage accepts (one home: gen, cspace, planners, replay)
UNREACHABLE = -1  # dist value of occupied and unreachable cells (docs/spec.md §4)
_OCCUPIED_MARK = -2  # occupied, so one "== UNREACHABLE" test finds the unvisited free cells


class NoStartGoalError(ValueError):
    """The C-space has no free cell with a reachable free partner, so no (start, goal) exists."""


@functools.lru_cache(maxsize=16)
def neighbour_table(n: int) -> np.ndarray:
    """Returns (4, n*n) int64: flat index of the cell each action leads to, from every flat cell."""
    idx = np.arange(n * n).reshape(n, n)
    # np.roll(x, -d)[i] == x[i + d], so the rolled index grid holds the neighbour at offset d
    table = np.stack([np.roll(idx, (-di, -dj), axis=(0, 1)).ravel() for di, dj in ACTION_DELTAS])
    table.setflags(write=False)
    return table


def _check_occupancy(occupancy: np.ndarray) -> np.ndarray:
    occupancy = np.asarray(occupancy)
    if occupancy.ndim != 2 or occupancy.shape[0] != occupancy.shape[1]:
        raise ValueError(f"occupancy must be a square (n, n) grid, got shape {occupancy.shape}")
    return occupancy


def distances(occupancy: np.ndarray, goal) -> np.ndarray:
    """(n, n) int16 BFS steps from every cell to the free cell `goal` (i, j) over the free cells
    (nonzero = occupied) of the torus; UNREACHABLE (−1) for occupied or unreachable cells. Each
    layer gathers the whole frontier's neighbours at once: one Python loop per distance value."""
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
    """(n, n) uint8 bitmask from `distances`' dist: bit a set iff action a leads to a free cell
    with dist one smaller (ties keep several bits); 0 at the goal and occupied/unreachable cells."""
    n, flat = dist.shape[0], dist.ravel()
    mask = np.zeros(n * n, dtype=np.uint8)
    for a, nb in enumerate(flat[neighbour_table(n)]):  # nb: the dist where action a leads
        # nb >= 0 excludes occupied/unreachable neighbours (whose −1 would equal a goal's dist − 1).
        mask |= ((flat > 0) & (nb >= 0) & (nb == flat - 1)).astype(np.uint8) << a
    return mask.reshape(n, n)


def bfs(occupancy: np.ndarray, goal) -> tuple[np.ndarray, np.ndarray]:
    """Expert labels for one free goal cell (docs/spec.md §4): (dist, opt_actions), as
    `distances` and `optimal_actions` give them."""
    dist = distances(occupancy, goal)
    return dist, optimal_actions(dist)


def expert_actions(opt_actions: np.ndarray) -> np.ndarray:
    """Greedy expert policy: (..., n, n) int64, the lowest set bit of each cell of the
    `opt_actions` bitmask (..., n, n) (docs/spec.md §4), 0 where none is set."""
    shifts = np.arange(len(ACTIONS))
    bits = (np.asarray(opt_actions, dtype=np.int64)[..., None] >> shifts) & 1  # (..., n, n, 4)
    return np.where(bits.any(-1), bits.argmax(-1), 0)


def usable_goals(occupancy: np.ndarray) -> np.ndarray:
    """(n, n) bool: free cells with a free neighbour, i.e. the goals for which a start ≠ goal
    exists."""
    occupancy = _check_occupancy(occupancy)
    free = occupancy.ravel() == 0
    return (free & free[neighbour_table(len(occupancy))].any(axis=0)).reshape(occupancy.shape)


def sample_task(occupancy: np.ndarray, rng: np.random.Generator, goal_mask: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(start, goal, dist, opt_actions), start and goal (2,) int64, drawn by docs/spec.md §4.

    The goal is uniform over the free cells with a reachable partner (as redrawing until one has
    would be) within `goal_mask` (n, n) bool when given; the start over the cells reachable from
    the goal, goal excluded: two draws from `rng`. NoStartGoalError: no allowed goal qualifies.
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
