"""Policy and mapper metrics on the C-space torus (docs/spec.md §4, §8): %success, %optimal, IoU.

Everything is vectorised over the batch and over the cells: the greedy policy is a map
T: cell -> next cell on the true C-space (a move into an occupied cell leaves the state
unchanged, the goal is absorbing), and T^m is built by repeated squaring, so the cost is
O(log n²) gathers instead of n² steps per start cell. Because every move changes one index by
one, no cell reaches the goal in fewer than `dist` steps; "reached in exactly `dist` steps" is
therefore "T^dist(c) = goal", and "reaches at all within n² steps" is "T^(2^L)(c) = goal" for
any 2^L ≥ n² (a deterministic walk on n² states that has not reached the goal by then never does).

Action order is docs/spec.md §4's: 0 = N (θ1 index −1), 1 = W (θ2 −1), 2 = S (θ1 +1), 3 = E (θ2 +1).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from arm_idp.world import expert
from arm_idp.world.policy import N_ACTIONS, OCCUPIED_THRESHOLD


def _as_tensor(x: Any, dtype: torch.dtype | None = None,
               device: torch.device | None = None) -> Tensor:
    t = x.detach() if isinstance(x, Tensor) else torch.as_tensor(np.asarray(x))
    return t.to(device=device, dtype=dtype)


def _squeeze_channel(t: Tensor, name: str) -> Tensor:
    """(B, 1, n, n) -> (B, n, n); (B, n, n) unchanged; anything else is an error."""
    if t.dim() == 4 and t.shape[1] == 1:
        t = t[:, 0]
    if t.dim() != 3 or t.shape[1] != t.shape[2]:
        raise ValueError(f"{name} must have shape (B, n, n) or (B, 1, n, n), got {tuple(t.shape)}")
    return t


def neighbour_table(n: int, device: torch.device | None = None) -> Tensor:
    """Returns (4, n*n) int64 `expert.neighbour_table(n)` (the one home) as a tensor on `device`."""
    return torch.tensor(expert.neighbour_table(n), dtype=torch.int64, device=device)


def torus_bfs(occupancy: Any, goal: Any) -> Tensor:
    """`expert.distances` (the one BFS) over a batch: occupancy (B, n, n) or (B, 1, n, n), 1 =
    occupied, goal (B, 2) -> (B, n, n) int64 steps to the goal on the occupancy's device, −1 for
    occupied or unreachable cells (an occupied goal gives all −1)."""
    occ = _squeeze_channel(_as_tensor(occupancy), "occupancy") > OCCUPIED_THRESHOLD
    g = _as_tensor(goal, torch.int64).reshape(-1, 2).cpu().numpy()
    dist = np.full(occ.shape, expert.UNREACHABLE, dtype=np.int64)
    for k, (grid, cell) in enumerate(zip(occ.cpu().numpy(), g)):
        if not grid[tuple(cell)]:
            dist[k] = expert.distances(grid, cell)
    return torch.from_numpy(dist).to(occ.device)


def _transition(actions: Tensor, occ: Tensor, flat_goal: Tensor) -> Tensor:
    """Greedy-policy map T (B, n*n) on the true C-space; blocked moves stay, the goal absorbs."""
    b, n, _ = actions.shape
    nbr = neighbour_table(n, actions.device)  # (4, N)
    a = actions.reshape(b, n * n)
    here = torch.arange(n * n, device=actions.device).expand(b, -1)
    nxt = nbr[a, here]  # (B, N): where each cell's action leads
    blocked = occ.reshape(b, n * n).gather(1, nxt)
    nxt = torch.where(blocked, here, nxt)
    nxt[torch.arange(b), flat_goal] = flat_goal
    return nxt


def _check_actions(actions: Tensor) -> Tensor:
    what = f"actions must be integers in 0..{N_ACTIONS - 1}"
    if actions.dtype.is_floating_point or actions.dtype == torch.bool:
        raise ValueError(f"{what}, got dtype {actions.dtype}")
    actions = actions.to(torch.int64)
    if actions.numel() and (int(actions.min()) < 0 or int(actions.max()) >= N_ACTIONS):
        raise ValueError(f"{what}, got range {int(actions.min())}..{int(actions.max())}")
    return actions


def policy_metrics(
    actions: Any, occupancy: Any, goal: Any, start: Any | None = None, dist: Any | None = None
) -> dict[str, Tensor]:
    """All policy metrics of docs/spec.md §4 for a batch of greedy policies.

    actions (B, n, n) int argmax actions; occupancy the TRUE C-space (B, n, n) or (B, 1, n, n);
    goal and the optional stored `start` (B, 2) cells; `dist` BFS distances, computed when absent.
    Returns (B,) float32 tensors "success", "optimal" (fractions over free cells reachable from
    the goal, goal excluded; 1.0 when there are none) and, with `start`, "episode_success",
    "episode_optimal" (0/1).
    """
    cells = follow_policy(actions, occupancy, goal, dist)
    b, n = cells["dist"].shape[:2]
    count = (cells["dist"] > 0).sum((1, 2))
    denom, empty = count.clamp(min=1).to(torch.float32), count == 0
    out = {key: torch.where(empty, 1.0, cells[per_cell].sum((1, 2)) / denom).float()
           for key, per_cell in (("success", "reached"), ("optimal", "optimal"))}
    if start is not None:
        s = _as_tensor(start, torch.int64, cells["end"].device).reshape(b, 2)
        flat_start = (s[:, 0] * n + s[:, 1])[:, None]
        goal_col = cells["flat_goal"][:, None]
        for key, at in (("episode_success", "end"), ("episode_optimal", "at_dist")):
            out[key] = (cells[at].gather(1, flat_start) == goal_col)[:, 0].float()
    return out


def follow_policy(actions: Any, occupancy: Any, goal: Any, dist: Any | None = None
                  ) -> dict[str, Tensor]:
    """Where the greedy policies lead from every cell (docs/spec.md §4), per cell.

    Returns:
        dict: "reached" and "optimal" (B, n, n) bool (the cell's path ends at the goal; it is
        there after exactly its BFS distance; False at the goal, occupied and unreachable
        cells), "dist" (B, n, n) int64 BFS distance (−1 unreachable), and for `policy_metrics`
        "end" / "at_dist" (B, n²) the flat cell after n² and after dist steps, "flat_goal" (B,).
    """
    a = _check_actions(_squeeze_channel(_as_tensor(actions), "actions"))
    occ = _squeeze_channel(_as_tensor(occupancy, device=a.device), "occupancy") > OCCUPIED_THRESHOLD
    if occ.shape != a.shape:
        raise ValueError(f"actions {tuple(a.shape)} and occupancy {tuple(occ.shape)} differ")
    b, n, _ = a.shape
    g = _as_tensor(goal, torch.int64, a.device).reshape(b, 2)
    flat_goal = g[:, 0] * n + g[:, 1]
    d = torus_bfs(occ, g) if dist is None else _as_tensor(dist, torch.int64, a.device)
    d = d.reshape(b, n * n)
    jump = _transition(a, occ, flat_goal)  # T^(2^k), k = 0 first
    pos_at_dist = torch.arange(n * n, device=a.device).repeat(b, 1)  # T^dist(c), bit by bit
    remaining = d.clamp(min=0)
    n_bits = max(1, int(n * n - 1).bit_length())  # 2^n_bits >= n² > max dist
    for _ in range(n_bits):
        pos_at_dist = torch.where((remaining & 1).bool(), jump.gather(1, pos_at_dist), pos_at_dist)
        remaining = remaining >> 1
        jump = jump.gather(1, jump)  # T^(2^(k+1))
    # jump is now T^(2^n_bits), at least n² steps
    goal_col = flat_goal[:, None]
    mask = d > 0
    return {"reached": ((jump == goal_col) & mask).reshape(b, n, n),
            "optimal": ((pos_at_dist == goal_col) & mask).reshape(b, n, n),
            "dist": d.reshape(b, n, n), "end": jump, "at_dist": pos_at_dist,
            "flat_goal": flat_goal}


def success_optimal(actions: Any, occupancy: Any, goal: Any) -> tuple[Any, Any]:
    """`policy_metrics`' (success (B,), optimal (B,)) float32 fractions in [0, 1]: numpy arrays
    when `actions` is numpy, else tensors on its device (no reachable start cell: 1.0)."""
    m = policy_metrics(actions, occupancy, goal)
    if isinstance(actions, Tensor):
        return m["success"], m["optimal"]
    return m["success"].numpy(), m["optimal"].numpy()


def mapper_metrics(logits: Any, occupancy: Any) -> dict[str, Tensor]:
    """C-space accuracy and occupied-cell IoU of mapper logits (threshold p = 0.5) against the
    true occupancy, both (B, 1, n, n) or (B, n, n): (B,) float32 "accuracy", "iou" (per scene; 1.0
    when both are empty), "intersection" and "union" (cell counts, for `pooled_iou`)."""
    z = _squeeze_channel(_as_tensor(logits, torch.float32), "logits")
    occ = _squeeze_channel(_as_tensor(occupancy, device=z.device), "occupancy") > OCCUPIED_THRESHOLD
    pred = z > 0  # sigmoid(z) > 0.5
    acc = (pred == occ).float().mean((1, 2))
    inter = (pred & occ).sum((1, 2)).float()
    union = (pred | occ).sum((1, 2)).float()
    iou = torch.where(union > 0, inter / union.clamp(min=1), 1.0)
    return {"accuracy": acc, "iou": iou, "intersection": inter, "union": union}


def pooled_iou(intersection: float, union: float) -> float:
    """IoU pooled over a split (1.0 with no occupied cell, predicted or true). Unlike the per-
    scene mean, an all-free scene predicted all free adds nothing (it cannot flatter a mapper)."""
    return float(intersection) / float(union) if union > 0 else 1.0


def action_set_loss(logits: Tensor, opt_actions: Tensor, dist: Tensor) -> Tensor:
    """Planner loss of docs/spec.md §4: −log of the softmax mass of logits (B, 4, n, n) on the
    optimal-action set (opt_actions (B, n, n) bitmask), averaged over the batch's cells with
    dist > 0; 0 with a gradient path when the batch has no supervised cell."""
    bits = torch.tensor([1 << a for a in range(N_ACTIONS)], device=logits.device)
    is_opt = (opt_actions.long()[:, None] & bits[None, :, None, None]) > 0  # (B, 4, n, n)
    has_opt = is_opt.any(1)  # (B, n, n)
    # cells without an optimal action are not supervised; keep every action there so the
    # logsumexp stays finite (an all −inf row gives NaN gradients even when masked out later)
    keep = is_opt | ~has_opt[:, None]
    masked = torch.log_softmax(logits, dim=1).masked_fill(~keep, float("-inf"))
    nll = -torch.logsumexp(masked, dim=1)  # (B, n, n)
    mask = (dist > 0) & has_opt
    if not bool(mask.any()):
        return logits.sum() * 0.0
    return nll[mask].mean()
