"""BFS expert against a brute-force reference; optimal actions; start/goal sampling (docs/spec.md §4)."""
import numpy as np
import pytest

from arm_idp.world import expert
from arm_idp.world.expert import ACTION_DELTAS, ACTIONS, bfs, sample_start_goal, sample_task


def _reference_dist(occ: np.ndarray, goal) -> np.ndarray:
    """Bellman relaxation with explicit modular neighbours, no shared code with expert.py."""
    n = occ.shape[0]
    big = 10 ** 6
    dist = [[big] * n for _ in range(n)]
    dist[goal[0]][goal[1]] = 0
    changed = True
    while changed:
        changed = False
        for i in range(n):
            for j in range(n):
                if occ[i, j]:
                    continue
                for di, dj in ((-1, 0), (0, -1), (1, 0), (0, 1)):
                    a, b = (i + di) % n, (j + dj) % n
                    if not occ[a, b] and dist[a][b] + 1 < dist[i][j]:
                        dist[i][j] = dist[a][b] + 1
                        changed = True
    out = np.array(dist)
    out[out == big] = -1
    return out


def _reference_opt(occ: np.ndarray, dist: np.ndarray) -> np.ndarray:
    n = occ.shape[0]
    out = np.zeros((n, n), dtype=np.uint8)
    for i in range(n):
        for j in range(n):
            if dist[i, j] <= 0:
                continue
            for a, (di, dj) in enumerate(ACTION_DELTAS):
                ni, nj = (i + di) % n, (j + dj) % n
                if not occ[ni, nj] and dist[ni, nj] == dist[i, j] - 1:
                    out[i, j] |= 1 << a
    return out


def test_action_order_matches_spec():
    assert ACTIONS == ("N", "W", "S", "E")
    np.testing.assert_array_equal(ACTION_DELTAS, [(-1, 0), (0, -1), (1, 0), (0, 1)])


@pytest.mark.parametrize("n, p", [(4, 0.0), (5, 0.3), (6, 0.45), (9, 0.35), (12, 0.5)])
def test_bfs_matches_brute_force(n, p):
    rng = np.random.default_rng(n * 100 + int(p * 10))
    for _ in range(6):
        occ = (rng.random((n, n)) < p).astype(np.uint8)
        free = np.argwhere(occ == 0)
        goal = tuple(free[rng.integers(len(free))])
        dist, opt = bfs(occ, goal)
        ref = _reference_dist(occ, goal)
        assert dist.dtype == np.int16 and opt.dtype == np.uint8
        np.testing.assert_array_equal(dist, ref)
        np.testing.assert_array_equal(opt, _reference_opt(occ, ref))


def test_wraparound_is_the_only_route():
    # A wall on column 2 except nothing: the goal at column 0 reaches column 4 only across the
    # θ2 seam (index n ≡ 0); without wrap-around the right side would be unreachable.
    n = 6
    occ = np.zeros((n, n), np.uint8)
    occ[:, 2] = 1
    dist, opt = bfs(occ, (0, 0))
    assert dist[0, 5] == 1 and dist[0, 3] == 3
    assert opt[0, 5] == 1 << ACTIONS.index("E")  # E from column 5 wraps to column 0
    assert dist[3, 0] == 3  # wraps along θ1 too: rows 0 and 3 are 3 apart both ways
    assert opt[3, 0] == (1 << ACTIONS.index("N")) | (1 << ACTIONS.index("S"))


def test_unreachable_pocket_and_occupied_are_minus_one():
    n = 7
    occ = np.zeros((n, n), np.uint8)
    occ[2:5, 2:5] = 1
    occ[3, 3] = 0  # free pocket enclosed by occupied cells
    dist, opt = bfs(occ, (0, 0))
    assert dist[3, 3] == -1 and opt[3, 3] == 0
    assert (dist[occ == 1] == -1).all() and (opt[occ == 1] == 0).all()
    assert (dist[occ == 0] >= 0).sum() == (occ == 0).sum() - 1


def test_ties_are_kept_all_four_on_open_torus():
    dist, opt = bfs(np.zeros((4, 4), np.uint8), (0, 0))
    assert dist[2, 2] == 4 and opt[2, 2] == 0b1111
    assert opt[0, 0] == 0  # the goal has no optimal move


def test_following_any_optimal_action_reaches_goal_in_dist_steps():
    rng = np.random.default_rng(3)
    occ = (rng.random((10, 10)) < 0.3).astype(np.uint8)
    occ[0, 0] = 0
    dist, opt = bfs(occ, (0, 0))
    for i, j in np.argwhere(dist > 0):
        cell, steps = (i, j), 0
        while dist[cell] > 0:
            a = int(rng.choice([b for b in range(4) if opt[cell] >> b & 1]))
            cell = tuple((np.array(cell) + ACTION_DELTAS[a]) % 10)
            assert occ[cell] == 0
            steps += 1
        assert steps == dist[i, j]


def test_bfs_rejects_occupied_goal():
    occ = np.zeros((4, 4), np.uint8)
    occ[1, 1] = 1
    with pytest.raises(ValueError, match="occupied"):
        bfs(occ, (1, 1))


def test_start_goal_properties_and_uniform_goal():
    n = 6
    occ = np.zeros((n, n), np.uint8)
    occ[:, 3] = 1
    occ[1, 1] = 1
    occ[[2, 4, 3], [4, 4, 5]] = 1  # with column 3, this walls (3, 4) in: a one-cell component
    rng = np.random.default_rng(0)
    goals = []
    for _ in range(600):
        start, goal, dist, opt = sample_task(occ, rng)
        assert occ[tuple(goal)] == 0 and occ[tuple(start)] == 0
        assert not np.array_equal(start, goal)
        assert dist[tuple(start)] > 0  # reachable from the goal
        assert tuple(goal) != (3, 4)  # isolated single cell is never a goal
        goals.append(tuple(goal))
    usable = int(expert.usable_goals(occ).sum())
    assert usable == int((occ == 0).sum()) - 1
    counts = np.array([goals.count(g) for g in set(goals)])
    assert len(counts) == usable  # every usable goal is drawn
    assert counts.max() < 4 * counts.mean()


def test_goal_mask_and_no_pair():
    occ = np.zeros((4, 4), np.uint8)
    mask = np.zeros((4, 4), bool)
    mask[2, 1] = True
    start, goal = sample_start_goal(occ, np.random.default_rng(0), goal_mask=mask)
    assert tuple(goal) == (2, 1)
    checker = (np.indices((4, 4)).sum(0) % 2).astype(np.uint8)  # free cells have no free neighbour
    with pytest.raises(expert.NoStartGoalError):
        sample_start_goal(checker, np.random.default_rng(0))
    with pytest.raises(expert.NoStartGoalError):
        sample_start_goal(np.ones((4, 4), np.uint8), np.random.default_rng(0))


def test_sampling_is_deterministic_per_stream():
    occ = (np.random.default_rng(1).random((8, 8)) < 0.3).astype(np.uint8)
    a = sample_task(occ, np.random.default_rng(np.random.SeedSequence([0, 1, 2])))
    b = sample_task(occ, np.random.default_rng(np.random.SeedSequence([0, 1, 2])))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
