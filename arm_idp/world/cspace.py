"""Swept C-space occupancy of the 2-link arm by python-fcl (docs/spec.md §3).

Soundness of label="swept": over a closed cell of half-width h, link 1 moves at most L1*h and
link 2 at most (L1 + 2*L2)*h, so a capsule inflated that much at the centre contains the link
throughout the cell: if it touches nothing, the cell is free; an exact hit at a centre is a real
collision. Cells whose inflated check hits are refined (bisection over θ1 for link 1, a quadtree
over (θ1, θ2) for link 2); one undecided at the finest depth (SweepConfig) is occupied.

The obstacles are one fcl BVHModel of the prisms' side walls. Walls suffice: a capsule in z = 0
meeting a prism crosses a wall or lies inside it, and the latter frees no colliding cell: link 1
contains the base, outside every obstacle (docs/spec.md §2), and a link 2 inside an obstacle puts
the elbow, hence link 1, there too. A bounding-disc test skips cells far from every obstacle. Link
transforms at the (sub-)cell centres are cached per process (_Poses); depth d's centres are the
n*2^d grid's cell centres.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Sequence

import fcl
import numpy as np

from arm_idp.world.expert import MIN_BINS
from arm_idp.world.scene import ARM, ArmConfig, Scene, segment_point_distance

LABELS = ("swept", "center")


@dataclass(frozen=True)
class SweepConfig:
    """Refinement of the swept label: finest inflation targets, which set the search depth."""

    link1_inflation: float = field(
        default=0.006, metadata={"help": "refine link-1 intervals until L1*h <= this (m)"})
    link2_inflation: float = field(
        default=0.014, metadata={"help": "refine link-2 sub-cells until (L1+2*L2)*h <= this (m)"})

    def __post_init__(self) -> None:
        if self.link1_inflation <= 0 or self.link2_inflation <= 0:
            raise ValueError(f"inflation targets must be > 0, got {self}")


def finest_checks(n: int, label: str = "swept", arm: ArmConfig = ARM,
                  cfg: SweepConfig = SweepConfig()) -> tuple[tuple[int, float], tuple[int, float]]:
    """(depth, inflation in m) of the finest check of link 1 and of link 2 at n bins.

    "swept" marks a cell occupied iff the link at some finest sub-cell's centre (2^depth per axis;
    θ1 only for link 1), inflated that much, touches an obstacle; "center" checks the centre only,
    uninflated: ((0, 0.0), (0, 0.0)). The kinematic mapper's lift reproduces this.
    """
    if label not in LABELS:
        raise ValueError(f"unknown label {label!r}; choose from {list(LABELS)}")
    if label == "center":
        return (0, 0.0), (0, 0.0)
    l1, l2 = arm.link_lengths
    h0 = math.pi / _check_bins(n)  # half-width of a cell
    reach1, reach2 = l1 * h0, (l1 + 2 * l2) * h0
    depth1, depth2 = _depth(reach1, cfg.link1_inflation), _depth(reach2, cfg.link2_inflation)
    return (depth1, reach1 / 2**depth1), (depth2, reach2 / 2**depth2)


def cell_centers(n: int) -> np.ndarray:
    """Returns (n,) float64 cell-centre angles (i + 1/2) * 2π/n in radians."""
    _check_bins(n)
    return (np.arange(n) + 0.5) * (2 * math.pi / n)


def sweep(scene: Scene, bins: int, label: str = "swept",
          config: SweepConfig | None = None) -> np.ndarray:
    """C-space occupancy of `scene` (arm ARM): (n, n) uint8, 1 = occupied, axis 0 = θ1.

    Cell (i, j) of n = bins >= 4 covers θ1 in [iΔ, (i+1)Δ], θ2 in [jΔ, (j+1)Δ], Δ = 2π/n.
    "swept" (docs/spec.md §3): a cell in which any configuration collides is occupied (free cells
    are sound); a free cell is marked occupied only when `config`'s finest inflation cannot rule a
    contact out (tightness >= 0.9 at 36 bins). "center", the paper's: the cell centre collides.
    """
    _check_bins(bins)
    if label not in LABELS:
        raise ValueError(f"unknown label {label!r}; choose from {list(LABELS)}")
    obstacles = _obstacle_object(scene)
    if obstacles is None:
        return np.zeros((bins, bins), dtype=np.uint8)
    if label == "center":
        return _sweep_center(obstacles, bins, ARM)
    return _sweep_swept(obstacles, _bounding_circles(scene), bins, ARM, config or SweepConfig())


def sweep_grids(scene: Scene, bins: Sequence[int], label: str = "swept",
                config: SweepConfig | None = None) -> dict[int, np.ndarray]:
    """Occupancy at several resolutions: {n: (n, n) uint8} for every n in `bins`, in that order.

    For "swept", a resolution dividing a finer one is the any-pool of the finer grid (docs/spec.md
    §3): sound, one sweep instead of two, and with the default SweepConfig equal to a direct sweep.
    "center" grids are swept directly (coarse centres are not fine ones).
    """
    grids: dict[int, np.ndarray] = {}
    for n in sorted({_check_bins(n) for n in bins}, reverse=True):
        finer = [m for m in grids if m % n == 0] if label == "swept" else []
        grids[n] = pool_any(grids[min(finer)], n) if finer else sweep(scene, n, label, config)
    return {n: grids[n] for n in bins}


def pool_any(occupancy: np.ndarray, n: int) -> np.ndarray:
    """Any-pools an (m, m) grid to (n, n), m a multiple of n (occupied iff any fine cell is)."""
    m = occupancy.shape[0]
    if m % n:
        raise ValueError(f"cannot pool {m} bins to {n}: {n} must divide {m}")
    k = m // n
    return occupancy.reshape(n, k, n, k).max(axis=(1, 3)).astype(np.uint8)


def _check_bins(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < MIN_BINS:
        raise ValueError(f"bins must be an integer >= {MIN_BINS}, got {n!r}")
    return int(n)


# --- fcl objects ------------------------------------------------------------------------------

def _obstacle_object(scene: Scene) -> fcl.CollisionObject | None:
    """The side walls of every obstacle prism as one BVHModel (None without obstacles)."""
    if not scene.obstacles:
        return None
    h = scene.config.half_height
    vertices, faces, offset = [], [], 0
    for i, poly in enumerate(scene.obstacles):
        if _contains_origin(poly):  # walls suffice only with the base outside obstacles
            raise ValueError(f"obstacle {i} covers the arm base; scenes must keep the base free")
        k = len(poly)
        vertices.append(np.vstack([np.hstack([poly, np.full((k, 1), z)]) for z in (-h, h)]))
        e = np.arange(k)
        f = (e + 1) % k
        walls = np.concatenate([np.stack([e, f, k + f], 1), np.stack([e, k + f, k + e], 1)])
        faces.append(offset + walls)
        offset += 2 * k
    vertices, faces = np.vstack(vertices), np.vstack(faces)
    bvh = fcl.BVHModel()
    bvh.beginModel(len(vertices), len(faces))
    bvh.addSubModel(vertices, faces)
    bvh.endModel()
    return fcl.CollisionObject(bvh, fcl.Transform())


def _contains_origin(poly: np.ndarray) -> bool:
    """Whether the closed polygon (k, 2) contains the origin (winding by crossing parity)."""
    x, y = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    in_box = (np.minimum(x, x1) <= 0) & (np.maximum(x, x1) >= 0)
    in_box &= (np.minimum(y, y1) <= 0) & (np.maximum(y, y1) >= 0)
    on_edge = np.any(in_box & (x * y1 - x1 * y == 0))
    crosses = (y > 0) != (y1 > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x + (0 - y) * (x1 - x) / (y1 - y)
    return bool(on_edge or np.count_nonzero(crosses & (x_at > 0)) % 2)


def _bounding_circles(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Per obstacle a disc containing it: centres (m, 2), radii (m,) in metres (broad phase)."""
    centres = np.array([(p.min(0) + p.max(0)) / 2 for p in scene.obstacles])
    radii = np.array([np.linalg.norm(p - c, axis=1).max()
                      for p, c in zip(scene.obstacles, centres)])
    return centres, radii


def _may_hit(a: np.ndarray, b: np.ndarray, radius: float,
             circles: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Broad phase: False where the capsule a->b (..., 2) of `radius` misses every bounding disc."""
    out = np.zeros(a.shape[:-1], dtype=bool)
    for c, r in zip(*circles):
        out |= segment_point_distance(a, b, c) <= r + radius
    return out


def _link_transform(angle: float, base: tuple[float, float], length: float) -> fcl.Transform:
    """Pose of an fcl capsule (axis local z, centred) lying from `base` along `angle` in z = 0."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[0.0, s, c], [0.0, -c, s], [1.0, 0.0, 0.0]])  # columns x', y', z' = (c, s, 0)
    centre = np.array([base[0] + 0.5 * length * c, base[1] + 0.5 * length * s, 0.0])
    return fcl.Transform(rot, centre)


class _Poses:
    """Link transforms at the sub-cell centres of an m1 x m2 grid (θ1 x θ2), built lazily and
    kept per process: they are the same for every scene, and an fcl.Transform costs microseconds."""

    def __init__(self, m1: int, m2: int, arm: ArmConfig):
        self.arm = arm
        self.t1, self.t2 = cell_centers(m1), cell_centers(m2)
        self.link1 = [_link_transform(a, (0.0, 0.0), arm.link_lengths[0]) for a in self.t1]
        self.link2_table: list[list[fcl.Transform | None]] = [[None] * m2 for _ in range(m1)]

    @classmethod
    @functools.lru_cache(maxsize=None)
    def get(cls, m1: int, m2: int, arm: ArmConfig) -> "_Poses":
        return cls(m1, m2, arm)

    def link2(self, a: int, b: int) -> fcl.Transform:
        row = self.link2_table[a]
        if row[b] is None:
            (l1, l2), t1 = self.arm.link_lengths, self.t1[a]
            row[b] = _link_transform(t1 + self.t2[b], (l1 * math.cos(t1), l1 * math.sin(t1)), l2)
        return row[b]


@functools.lru_cache(maxsize=None)
def _capsule(radius: float, length: float) -> fcl.CollisionObject:
    return fcl.CollisionObject(fcl.Capsule(radius, length), fcl.Transform())


_REQUEST = fcl.CollisionRequest()


def _hits(capsule: fcl.CollisionObject, tf: fcl.Transform, obstacles: fcl.CollisionObject) -> bool:
    capsule.setTransform(tf)
    return fcl.collide(capsule, obstacles, _REQUEST, fcl.CollisionResult()) > 0


# --- labels -----------------------------------------------------------------------------------

def _sweep_center(obstacles: fcl.CollisionObject, n: int, arm: ArmConfig) -> np.ndarray:
    poses = _Poses.get(n, n, arm)
    l1, l2 = arm.link_lengths
    cap1, cap2 = _capsule(arm.link_radius, l1), _capsule(arm.link_radius, l2)
    occ = np.zeros((n, n), dtype=np.uint8)
    for i in range(n):
        if _hits(cap1, poses.link1[i], obstacles):
            occ[i] = 1
            continue
        for j in range(n):
            occ[i, j] = _hits(cap2, poses.link2(i, j), obstacles)
    return occ


def _sweep_swept(obstacles: fcl.CollisionObject, circles: tuple[np.ndarray, np.ndarray], n: int,
                 arm: ArmConfig, cfg: SweepConfig) -> np.ndarray:
    (l1, l2), r = arm.link_lengths, arm.link_radius
    h0 = math.pi / n  # half-width of a cell
    (depth1, _), (depth2, _) = finest_checks(n, "swept", arm, cfg)
    exact1, exact2 = _capsule(r, l1), _capsule(r, l2)
    infl1 = [_capsule(r + l1 * h0 / 2 ** d, l1) for d in range(depth1 + 1)]
    infl2 = [_capsule(r + (l1 + 2 * l2) * h0 / 2 ** d, l2) for d in range(depth2 + 1)]
    poses1 = [_Poses.get(n * 2 ** d, n, arm).link1 for d in range(depth1 + 1)]
    poses2 = [_Poses.get(n * 2 ** d, n * 2 ** d, arm) for d in range(depth2 + 1)]
    tables = [p.link2_table for p in poses2]  # [a][b] -> Transform, None until built

    # broad phase, vectorised over the top level: cells whose inflated links miss every disc
    centres = cell_centers(n)
    elbow = l1 * np.stack([np.cos(centres), np.sin(centres)], 1)  # (n, 2)
    row_may = _may_hit(np.zeros_like(elbow), elbow, r + l1 * h0, circles)  # (n,)
    phi = centres[:, None] + centres[None, :]  # (n, n) absolute angle of link 2
    tip = elbow[:, None, :] + l2 * np.stack([np.cos(phi), np.sin(phi)], -1)  # (n, n, 2)
    cell_may = _may_hit(np.broadcast_to(elbow[:, None, :], tip.shape), tip,
                        r + (l1 + 2 * l2) * h0, circles)  # (n, n)

    collide, result, request = fcl.collide, fcl.CollisionResult, _REQUEST
    occ = np.zeros((n, n), dtype=np.uint8)
    for i in range(n):
        # link 1: 1-D bisection over θ1 (the row's link-1 contact decides the whole row)
        stack = [(0, i)] if row_may[i] else []
        while stack:
            d, a = stack.pop()
            tf = poses1[d][a]
            infl1[d].setTransform(tf)
            if not collide(infl1[d], obstacles, request, result()):
                continue
            exact1.setTransform(tf)
            if d == depth1 or collide(exact1, obstacles, request, result()):
                occ[i] = 1
                break
            stack += [(d + 1, 2 * a), (d + 1, 2 * a + 1)]
        if occ[i, 0]:
            continue
        # link 2: quadtree over (θ1, θ2) per cell. An exact check only at the cell centre (deeper
        # exact checks cost more queries than they save, measured); below, inflated checks alone
        for j in np.flatnonzero(cell_may[i]).tolist():
            tf = poses2[0].link2(i, j)
            infl2[0].setTransform(tf)
            if not collide(infl2[0], obstacles, request, result()):
                continue
            exact2.setTransform(tf)
            if depth2 == 0 or collide(exact2, obstacles, request, result()):
                occ[i, j] = 1
                continue
            stack = [(1, 2 * i + p, 2 * j + q) for p in (0, 1) for q in (0, 1)]
            while stack:
                d, a, b = stack.pop()
                infl2[d].setTransform(tables[d][a][b] or poses2[d].link2(a, b))
                if not collide(infl2[d], obstacles, request, result()):
                    continue
                if d == depth2:
                    occ[i, j] = 1
                    break
                stack.extend((d + 1, 2 * a + p, 2 * b + q) for q in (0, 1) for p in (0, 1))
    return occ


def _depth(reach: float, target: float) -> int:
    """Smallest d >= 0 with reach / 2^d <= target."""
    return max(0, math.ceil(math.log2(reach / target)))
