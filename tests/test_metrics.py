"""Metrics against hand-made policies and a brute-force per-cell rollout (docs/spec.md §4)."""

import collections

import numpy as np
import pytest
import torch

from arm_idp.nets import metrics
from arm_idp.nets.metrics import (
    action_set_loss,
    mapper_metrics,
    policy_metrics,
    success_optimal,
    torus_bfs,
)
from arm_idp.world import expert
from arm_idp.world.policy import ACTION_DELTAS, rollout

N, W, S, E = range(4)


def _bfs_reference(occ, goal):
    """Plain queue BFS on the torus (independent of the vectorised one)."""
    n = occ.shape[0]
    dist = -np.ones((n, n), dtype=np.int64)
    if occ[goal]:
        return dist
    dist[goal] = 0
    queue = collections.deque([goal])
    while queue:
        i, j = queue.popleft()
        for di, dj in ((-1, 0), (0, -1), (1, 0), (0, 1)):
            c = ((i + di) % n, (j + dj) % n)
            if not occ[c] and dist[c] < 0:
                dist[c] = dist[i, j] + 1
                queue.append(c)
    return dist


def _brute_force(actions, occ, goal):
    """Per-cell step-by-step walk, n² steps, blocked moves stay."""
    n = occ.shape[0]
    dist = _bfs_reference(occ, goal)
    succ = opt = total = 0
    for i in range(n):
        for j in range(n):
            if dist[i, j] <= 0:
                continue
            total += 1
            c, steps, hit = (i, j), 0, None
            for steps in range(1, n * n + 1):
                di, dj = ((-1, 0), (0, -1), (1, 0), (0, 1))[actions[c]]
                nxt = ((c[0] + di) % n, (c[1] + dj) % n)
                if not occ[nxt]:
                    c = nxt
                if c == goal:
                    hit = steps
                    break
            succ += hit is not None
            opt += hit == dist[i, j]
    return succ / total, opt / total


def _expert_policy(occ, goal):
    """Greedy action towards smaller BFS distance (first optimal action)."""
    n = occ.shape[0]
    dist = _bfs_reference(occ, goal)
    acts = np.zeros((n, n), dtype=np.int64)
    for i in range(n):
        for j in range(n):
            for a, (di, dj) in enumerate(ACTION_DELTAS):
                c = ((i + di) % n, (j + dj) % n)
                if dist[i, j] > 0 and dist[c] == dist[i, j] - 1:
                    acts[i, j] = a
                    break
    return acts


def test_action_table_matches_expert():
    np.testing.assert_array_equal(np.asarray(ACTION_DELTAS), expert.ACTION_DELTAS)
    assert ACTION_DELTAS == ((-1, 0), (0, -1), (1, 0), (0, 1))  # docs/spec.md §4: N, W, S, E


def test_neighbours_and_bfs_are_the_experts(monkeypatch):
    """metrics holds no BFS or neighbour table of its own: it batches expert's."""
    np.testing.assert_array_equal(metrics.neighbour_table(5).numpy(), expert.neighbour_table(5))
    calls = []
    real = expert.distances
    monkeypatch.setattr(expert, "distances", lambda occ, goal: calls.append(1) or real(occ, goal))
    occ = np.zeros((3, 5, 5), np.uint8)
    occ[1, 0, 0] = 1  # an occupied goal: all −1, expert not asked
    d = torus_bfs(occ, np.zeros((3, 2), int))
    assert len(calls) == 2 and (d[1] == -1).all() and d.dtype == torch.int64


def test_torus_bfs_matches_reference_and_wraps():
    rng = np.random.default_rng(0)
    occ = (rng.random((6, 7, 7)) < 0.3).astype(np.uint8)
    goals = np.array([[0, 0], [6, 6], [3, 0], [0, 3], [2, 5], [5, 1]])
    occ[np.arange(6), goals[:, 0], goals[:, 1]] = 0
    d = torus_bfs(occ, goals).numpy()
    for b in range(6):
        np.testing.assert_array_equal(d[b], _bfs_reference(occ[b], tuple(goals[b])))
    # wrap-around: on an empty 5x5 torus the corner is one step from the opposite corner row
    d = torus_bfs(np.zeros((1, 5, 5)), np.array([[0, 0]]))[0]
    assert d[4, 0] == 1 and d[0, 4] == 1 and d[4, 4] == 2 and d.max() == 4


def test_expert_policy_is_fully_successful_and_optimal():
    rng = np.random.default_rng(1)
    occ = (rng.random((4, 8, 8)) < 0.25).astype(np.uint8)
    goal = np.array([[1, 1], [7, 0], [4, 4], [0, 7]])
    occ[np.arange(4), goal[:, 0], goal[:, 1]] = 0
    acts = np.stack([_expert_policy(occ[b], tuple(goal[b])) for b in range(4)])
    s, o = success_optimal(acts, occ, goal)
    assert isinstance(s, np.ndarray) and s.shape == (4,)
    np.testing.assert_allclose(s, 1.0)
    np.testing.assert_allclose(o, 1.0)


def test_wraparound_policy_uses_the_seam():
    # 1 x n ring along θ2 (other rows blocked); goal at column 0, every cell moves W (−1).
    n = 6
    occ = np.ones((1, n, n), np.uint8)
    occ[0, 0, :] = 0
    acts = np.full((1, n, n), W)
    s, o = success_optimal(acts, occ, np.array([[0, 0]]))
    assert s[0] == 1.0  # every cell walks W to the goal
    # cells j > n/2 are closer through the seam (E); going W is suboptimal for them
    n_opt = sum(1 for j in range(1, n) if j <= n - j)
    assert o[0] == pytest.approx(n_opt / (n - 1))
    acts_e = np.full((1, n, n), E)  # E from column n-1 wraps to 0 = goal
    s, o = success_optimal(acts_e, occ, np.array([[0, 0]]))
    assert s[0] == 1.0 and o[0] == pytest.approx(
        sum(1 for j in range(1, n) if n - j <= j) / (n - 1)
    )


def test_cycle_and_blocked_moves_fail():
    n = 4
    occ = np.zeros((1, n, n), np.uint8)
    occ[0, 2, 2] = 1
    goal = np.array([[0, 0]])
    acts = np.zeros((1, n, n), np.int64)  # all N: column 0 reaches the goal, others cycle forever
    s, o = success_optimal(acts, occ, goal)
    # reachable cells: 15 free minus goal = 14; column 0 has 3 non-goal cells, all succeed
    assert s[0] == pytest.approx(3 / 14)
    # (1,0) and (2,0) walk N optimally; (3,0) is one S step (through the seam) from the goal
    # but walks N three steps: it succeeds, not optimally
    assert o[0] == pytest.approx(2 / 14)
    # blocked: cell (3,2) moving N into (2,2) stays forever
    acts = np.full((1, n, n), E)
    acts[0, :, 0] = N
    acts[0, 3, 2] = N
    s, _ = success_optimal(acts, occ, goal)
    # (2,1) E and (3,2) N hit the obstacle; (3,1) E enters (3,2) and is stuck there too
    assert s[0] == pytest.approx(11 / 14)
    reached = metrics.follow_policy(acts, occ, goal)["reached"][0].numpy()  # per cell
    stuck = {(2, 1), (3, 2), (3, 1), (2, 2), (0, 0)}  # hit the obstacle, or not a start cell
    assert {tuple(c) for c in np.argwhere(~reached)} == stuck
    path, status = rollout(acts[0], occ[0], (3, 2), (0, 0))
    assert status == "blocked" and path == [(3, 2)]
    path, status = rollout(np.zeros((n, n), int), occ[0], (1, 1), (0, 0))
    assert status == "loop" and path == [(1, 1), (0, 1), (3, 1), (2, 1)]
    path, status = rollout(acts[0], occ[0], (3, 1), (0, 0))
    assert status == "blocked" and path == [(3, 1), (3, 2)]
    path, status = rollout(acts[0], occ[0], (1, 2), (0, 0))
    assert status == "reached" and path == [(1, 2), (1, 3), (1, 0), (0, 0)]  # E wraps 3 -> 0
    path, status = rollout(acts[0], occ[0], (1, 2), (0, 0), max_steps=2)
    assert status == "max_steps" and len(path) == 3


def test_unreachable_pocket_is_excluded():
    n = 6
    occ = np.zeros((1, n, n), np.uint8)
    occ[0, 2, :] = 1
    occ[0, 4, :] = 1  # row 3 is a pocket cut off from rows 5, 0, 1
    goal = np.array([[0, 0]])
    acts = np.full((1, n, n), N)
    acts[0, 0] = W
    acts[0, 5] = S  # through the seam into row 0
    s, o = success_optimal(acts, occ, goal)
    d = torus_bfs(occ, goal)[0]
    assert (d[3] == -1).all()
    assert s[0] == 1.0 and o[0] < 1.0  # pocket cells would fail, but they do not count


def test_episode_and_rollout_agree_with_vectorised():
    rng = np.random.default_rng(3)
    n, b = 6, 12
    occ = (rng.random((b, n, n)) < 0.2).astype(np.uint8)
    goal = rng.integers(0, n, (b, 2))
    occ[np.arange(b), goal[:, 0], goal[:, 1]] = 0
    acts = rng.integers(0, 4, (b, n, n))
    d = torus_bfs(occ, goal).numpy()
    starts = []
    for k in range(b):
        cells = np.argwhere(d[k] > 0)
        starts.append(cells[rng.integers(len(cells))] if len(cells) else goal[k])
    starts = np.array(starts)
    m = policy_metrics(acts, occ, goal, start=starts)
    for k in range(b):
        if d[k][tuple(starts[k])] <= 0:
            continue
        path, status = rollout(acts[k], occ[k], starts[k], goal[k])
        assert m["episode_success"][k] == (status == "reached")
        assert m["episode_optimal"][k] == (
            status == "reached" and len(path) - 1 == d[k][tuple(starts[k])]
        )
        for p, q in zip(path, path[1:]):  # one torus move per step
            di, dj = abs(p[0] - q[0]), abs(p[1] - q[1])
            assert min(di, n - di) + min(dj, n - dj) == 1


@pytest.mark.parametrize("n", [5, 8])
def test_brute_force_random_policies(n):
    rng = np.random.default_rng(n)
    b = 10
    occ = (rng.random((b, n, n)) < 0.3).astype(np.uint8)
    goal = rng.integers(0, n, (b, 2))
    occ[np.arange(b), goal[:, 0], goal[:, 1]] = 0
    # random policies, biased towards the expert half the time so success rates spread out
    acts = rng.integers(0, 4, (b, n, n))
    for k in range(b // 2):
        ex = _expert_policy(occ[k], tuple(goal[k]))
        keep = rng.random((n, n)) < 0.8
        acts[k][keep] = ex[keep]
    s, o = success_optimal(torch.as_tensor(acts), torch.as_tensor(occ), torch.as_tensor(goal))
    assert isinstance(s, torch.Tensor)
    for k in range(b):
        if (_bfs_reference(occ[k], tuple(goal[k])) > 0).sum() == 0:
            continue
        rs, ro = _brute_force(acts[k], occ[k], tuple(goal[k]))
        assert float(s[k]) == pytest.approx(rs)
        assert float(o[k]) == pytest.approx(ro)
    assert 0 < float(s.mean()) < 1  # the check is not vacuous


def test_bad_actions_rejected():
    with pytest.raises(ValueError, match="0..3"):
        success_optimal(np.full((1, 4, 4), 4), np.zeros((1, 4, 4)), np.array([[0, 0]]))
    with pytest.raises(ValueError, match="integers"):
        success_optimal(np.zeros((1, 4, 4)), np.zeros((1, 4, 4)), np.array([[0, 0]]))


def test_mapper_metrics():
    occ = torch.zeros(2, 1, 4, 4)
    occ[0, 0, :2] = 1  # 8 occupied cells
    logits = torch.full((2, 1, 4, 4), -3.0)
    logits[0, 0, 0] = 3.0  # 4 predicted, all right
    m = mapper_metrics(logits, occ)
    assert m["accuracy"][0] == pytest.approx(12 / 16) and m["iou"][0] == pytest.approx(0.5)
    assert m["accuracy"][1] == 1.0 and m["iou"][1] == 1.0  # both empty
    assert m["intersection"].tolist() == [4, 0] and m["union"].tolist() == [8, 0]


class _LogitsInImage(torch.nn.Module):
    """A mapper whose 'image' is its own logits (so a test chooses the prediction)."""

    def forward(self, image):
        return image


class _UniformPlanner(torch.nn.Module):
    def forward(self, occupancy, goal_map):
        return torch.zeros(occupancy.shape[0], 4, *occupancy.shape[-2:]), {}


def test_pooled_and_per_scene_iou_over_a_split():
    """Two 4x4 scenes, one batch each, worked out by hand.

    Scene 0: rows 0-1 occupied (8 cells), row 0 predicted (4 cells): ∩ = 4, ∪ = 8, IoU 0.5.
    Scene 1: all free, predicted all free: ∩ = ∪ = 0, IoU 1.0 by convention.
    Per scene: (0.5 + 1.0) / 2 = 0.75. Pooled: (4 + 0) / (8 + 0) = 0.5 — the all-free scene
    no longer flatters the mapper. One batch per scene, so a mean of per-batch ratios (0.75)
    would fail too: the pooled IoU is a ratio of sums over the whole loader.
    """
    from arm_idp import evaluation

    n = 4
    occ = torch.zeros(2, 1, n, n)
    occ[0, 0, :2] = 1
    logits = torch.full((2, 1, n, n), -5.0)
    logits[0, 0, 0] = 5.0
    goal = torch.tensor([[3, 0], [0, 0]])
    dist = torus_bfs(occ, goal)
    batches = [
        {"occupancy": occ[k:k + 1], "workspace": logits[k:k + 1], "goal": goal[k:k + 1],
         "start": goal[k:k + 1], "dist": dist[k:k + 1], "goal_map": torch.zeros(1, 1, n, n),
         "opt_actions": torch.zeros(1, n, n, dtype=torch.int64)}
        for k in range(2)
    ]
    m = evaluation.evaluate_loader(_UniformPlanner(), _LogitsInImage(), batches, torch.device("cpu"),
                             oracle=False)
    assert m["mapper_iou_per_scene"] == pytest.approx(0.75)
    assert m["mapper_iou_pooled"] == pytest.approx(0.5)
    assert m["mapper_accuracy"] == pytest.approx((12 / 16 + 1.0) / 2)
    assert "mapper_iou" not in m  # no unnamed IoU left to be misread
    assert metrics.pooled_iou(0, 0) == 1.0 and metrics.pooled_iou(1, 4) == 0.25


def test_action_set_loss_uses_the_whole_optimal_set():
    opt = torch.zeros(1, 2, 2, dtype=torch.int64)
    dist = torch.tensor([[[0, 1], [-1, 2]]])
    opt[0, 0, 1] = 0b0011  # N and W optimal
    opt[0, 1, 1] = 0b1000  # E optimal
    logits = torch.zeros(1, 4, 2, 2, requires_grad=True)
    loss = action_set_loss(logits, opt, dist)
    # uniform policy: −log(2/4) and −log(1/4), averaged
    assert loss.item() == pytest.approx((np.log(2) + np.log(4)) / 2)
    loss.backward()
    assert torch.isfinite(logits.grad).all()
    assert logits.grad[0, :, 0, 0].abs().sum() == 0 and logits.grad[0, :, 1, 0].abs().sum() == 0
    # pushing mass onto one optimal action of the set lowers the loss to that cell's optimum
    better = torch.zeros(1, 4, 2, 2)
    better[0, 0, 0, 1] = 20.0
    better[0, 3, 1, 1] = 20.0
    assert float(action_set_loss(better, opt, dist)) < 1e-6


def test_the_loss_is_the_mean_over_supervised_cells():
    logits = torch.zeros(1, 4, 1, 3)
    logits[0, 0, 0, 0] = 2.0  # cell 0 puts more mass on N
    opt = torch.tensor([[[1, 1, 2]]])  # optimal: N, N, W
    dist = torch.tensor([[[1, 3, 0]]])  # the goal cell (dist 0) is not supervised
    nll = torch.tensor([-torch.log_softmax(logits[0, :, 0, c], 0)[a] for c, a in ((0, 0), (1, 0))])
    assert float(action_set_loss(logits, opt, dist)) == pytest.approx(float(nll.mean()))


def test_loop_metrics_are_vectorised():
    """No Python loop over cells: the number of torch ops is far below one per (sample, cell).

    Counted with a TorchDispatchMode (deterministic, unlike a wall-clock bound): the BFS costs a
    few ops per layer and the rollout a few per doubling step, whatever B·n² is.
    """
    from torch.utils._python_dispatch import TorchDispatchMode

    class _CountOps(TorchDispatchMode):
        calls = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            _CountOps.calls += 1
            return func(*args, **(kwargs or {}))

    rng = np.random.default_rng(0)
    b, n = 64, 36
    occ = torch.as_tensor(rng.random((b, n, n)) < 0.2)
    goal = torch.as_tensor(rng.integers(0, n, (b, 2)))
    acts = torch.as_tensor(rng.integers(0, 4, (b, n, n)))
    with _CountOps():
        success_optimal(acts, occ, goal)
    assert 0 < _CountOps.calls < b * n * n // 20
    assert metrics.N_ACTIONS == 4
