"""C-space cell paths -> joint motion: unwrapped waypoints, dense samples, policy rollout."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arm_idp.world import expert
from arm_idp.world.expert import expert_actions  # noqa: F401  (one home, re-exported for motion)
from arm_idp.world.policy import rollout

_TWO_PI = 2.0 * np.pi


def unwrap_path(path: np.ndarray, bins: int) -> np.ndarray:
    """(T, 2) float64 rad joint waypoints at the centres of the cells `path` (T, 2), each step ±Δ
    (2π/bins) on one joint, the seam crossed the short way: row 0 is the start cell's centre in
    [0, 2π), later rows may leave it so the motion is continuous. ValueError: a step that is not
    one ±1 move of one joint (mod n)."""
    path = np.asarray(path, dtype=np.int64).reshape(-1, 2)
    delta = _TWO_PI / bins
    steps = (np.diff(path, axis=0) + bins // 2) % bins - bins // 2  # (T-1, 2) in [-n/2, n/2)
    bad = np.flatnonzero(np.abs(steps).sum(axis=1) > 1)
    if bad.size:
        k = bad[0]
        raise ValueError(f"path step {k} {path[k].tolist()} -> {path[k + 1].tolist()}"
                         f" is not a move to a neighbouring cell on the {bins}-bin torus")
    start = (path[0] % bins + 0.5) * delta
    return start + delta * np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])


def interpolate(waypoints: np.ndarray, substeps: int, profile: str = "linear") -> np.ndarray:
    """((T-1)·substeps + 1, 2) float64 rad joint samples between waypoints (T, 2), every waypoint
    hit. profile "linear" (even spacing) or "min-jerk" (10s³−15s⁴+6s⁵: zero velocity and
    acceleration at every waypoint, the dynamic reference)."""
    shapes = {"linear": lambda s: s, "min-jerk": lambda s: s ** 3 * (10 - 15 * s + 6 * s ** 2)}
    if profile not in shapes:
        raise ValueError(f"unknown profile {profile!r}; choose from {sorted(shapes)}")
    waypoints = np.asarray(waypoints, dtype=np.float64)
    s = shapes[profile](np.arange(substeps) / substeps)[None, :, None]  # (1, S, 1)
    segments = waypoints[:-1, None] + s * np.diff(waypoints, axis=0)[:, None]  # (T-1, S, 2)
    return np.concatenate([segments.reshape(-1, 2), waypoints[-1:]])


def min_jerk_reference(waypoints: np.ndarray, samples: int) -> tuple[np.ndarray, ...]:
    """Min-jerk reference between waypoints (T, 2) rad, `samples` per segment of unit time:
    (q, dq, ddq), each ((T-1)·samples + 1, 2) float64 in rad, rad per segment time and rad per
    segment time² (divide by step_time and step_time² for SI units)."""
    u = np.arange(samples) / samples  # (S,)
    diff = np.diff(waypoints, axis=0)[:, None]  # (T-1, 1, 2)
    rates = (30 * u ** 2 * (1 - u) ** 2, 60 * u * (1 - u) * (1 - 2 * u))  # ds/du, d²s/du²
    derivatives = [np.concatenate([(r[None, :, None] * diff).reshape(-1, 2), np.zeros((1, 2))])
                   for r in rates]
    return (interpolate(waypoints, samples, "min-jerk"), *derivatives)


@dataclass
class Plan:
    """A rolled-out policy: the visited cells and what happened."""

    cells: np.ndarray               # (T, 2) int64 visited cells, start first
    status: str                     # arm_idp.world.policy.rollout's status string
    reached_goal: bool              # the last visited cell is the goal
    blocked_cell: tuple[int, int] | None   # occupied cell the final action tried to enter
    goal: tuple[int, int]

    def executed_cells(self, attempt_blocked: bool) -> np.ndarray:
        """(T or T+1, 2) cells to execute: the path, plus the blocked move when asked for."""
        if attempt_blocked and self.blocked_cell is not None:
            return np.concatenate([self.cells, np.asarray([self.blocked_cell])])
        return self.cells


def plan_path(actions: np.ndarray, occupancy: np.ndarray, start: np.ndarray,
              goal: np.ndarray) -> Plan:
    """Greedy rollout (`policy.rollout`) of the (n, n) policy `actions` (0..3 = N, W, S, E,
    docs/spec.md §4) on `occupancy` from start to goal, with the blocked move, if any."""
    actions = np.asarray(actions, dtype=np.int64)
    occupancy = np.asarray(occupancy, dtype=np.uint8)
    start, goal = np.asarray(start, dtype=np.int64), np.asarray(goal, dtype=np.int64)
    cells, status = rollout(actions, occupancy, start, goal)
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    last = cells[-1]
    reached = bool(np.array_equal(last, goal))
    blocked = None
    if not reached:
        target = (last + expert.ACTION_DELTAS[actions[tuple(last)]]) % occupancy.shape[0]
        if occupancy[tuple(target)]:
            blocked = (int(target[0]), int(target[1]))
    return Plan(cells, str(status), reached, blocked, (int(goal[0]), int(goal[1])))
