"""Swept C-space occupancy of the 2-link arm by python-fcl (SPEC §3).

Soundness of label="swept". For a closed cell (or sub-cell) of half-width h around a centre
configuration, every point of link 1 stays within L1*h of its place at the centre, and every point of
link 2 within (L1 + 2*L2)*h (both angles move; |e(a) - e(b)| <= |a - b|). So a capsule inflated by
that residual, placed at the centre, contains the link at every configuration of the cell: if it
touches nothing, the whole cell is free. An exact (uninflated) hit at a centre is a real collision.
The search refines cells whose inflated check hits (bisection for link 1, which depends on θ1 only;
a quadtree for link 2), and a cell still undecided at the finest depth is marked occupied.

The obstacles are one fcl BVHModel of all prism surface triangles, so each query is one call. A
surface mesh misses a capsule lying wholly inside a prism; that cannot turn a colliding cell free:
link 1 (even inflated) always contains the base, which is outside every obstacle (SPEC §2 keeps the
disc of radius clear_radius free), so if it meets an obstacle it crosses its surface; and if link 2
at some configuration lies wholly inside an obstacle, so does the elbow, hence link 1 collides at
that configuration and the link-1 pass has already marked the cell occupied.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import fcl
import numpy as np

from arm_idp.scene import ARM, ArmConfig, Scene

LABELS = ("swept", "center")
MIN_BINS = 4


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


def cell_centers(n: int) -> np.ndarray:
    """Returns (n,) float64 cell-centre angles (i + 1/2) * 2π/n in radians."""
    _check_bins(n)
    return (np.arange(n) + 0.5) * (2 * math.pi / n)


def sweep(scene: Scene, bins: int, label: str = "swept",
          config: SweepConfig | None = None) -> np.ndarray:
    """C-space occupancy of `scene` on an n x n torus grid.

    Args:
        scene: the obstacles (the arm is scene.ARM).
        bins: n >= 4; cell (i, j) covers θ1 in [iΔ, (i+1)Δ], θ2 in [jΔ, (j+1)Δ], Δ = 2π/n.
        label: "swept" (occupied iff some configuration of the closed cell collides; sound, SPEC §3)
            or "center" (the paper's: occupied iff the cell-centre configuration collides).
        config: refinement depth of "swept" (default SweepConfig()).

    Returns:
        (n, n) uint8, 1 = occupied, axis 0 = θ1, axis 1 = θ2.
    """
    _check_bins(bins)
    if label not in LABELS:
        raise ValueError(f"unknown label {label!r}; choose from {list(LABELS)}")
    cfg = config if config is not None else SweepConfig()
    obstacles = _obstacle_object(scene)
    if obstacles is None:
        return np.zeros((bins, bins), dtype=np.uint8)
    if label == "center":
        return _sweep_center(obstacles, bins, ARM)
    return _sweep_swept(obstacles, bins, ARM, cfg)


def sweep_grids(scene: Scene, bins: Sequence[int], label: str = "swept",
                config: SweepConfig | None = None) -> dict[int, np.ndarray]:
    """Occupancy at several resolutions: {n: (n, n) uint8}.

    For "swept", a resolution that divides a finer requested one is the any-pool of the finer grid
    (an 18-bin cell is exactly four 36-bin cells, SPEC §3): sound, and tighter than a direct
    coarse sweep. "center" grids are always swept directly (coarse centres are not fine centres).
    """
    wanted = sorted({int(_check_bins(n)) for n in bins}, reverse=True)
    grids: dict[int, np.ndarray] = {}
    for n in wanted:
        finer = [m for m in grids if m % n == 0] if label == "swept" else []
        if finer:
            grids[n] = pool_any(grids[min(finer)], n)
        else:
            grids[n] = sweep(scene, n, label, config)
    return {n: grids[n] for n in bins}


def pool_any(occupancy: np.ndarray, n: int) -> np.ndarray:
    """Any-pools an (m, m) grid to (n, n), m a multiple of n: a coarse cell is occupied iff any
    of its (m/n)^2 fine cells is."""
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
    """All prism triangles of the scene as one BVHModel (None when there are no obstacles)."""
    meshes = [m for prisms in scene.prism_meshes() for m in prisms]
    if not meshes:
        return None
    vertices = np.vstack([m.vertices for m in meshes])
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    faces = np.vstack([m.faces + o for m, o in zip(meshes, offsets)])
    bvh = fcl.BVHModel()
    bvh.beginModel(len(vertices), len(faces))
    bvh.addSubModel(vertices, faces)
    bvh.endModel()
    return fcl.CollisionObject(bvh, fcl.Transform())


def _link_transform(angle: float, base: tuple[float, float], length: float) -> fcl.Transform:
    """Pose of an fcl capsule (axis local z, centred) lying from `base` along `angle` in z = 0."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[0.0, s, c], [0.0, -c, s], [1.0, 0.0, 0.0]])  # columns x', y', z' = (c, s, 0)
    centre = np.array([base[0] + 0.5 * length * c, base[1] + 0.5 * length * s, 0.0])
    return fcl.Transform(rot, centre)


class _Poses:
    """Link transforms at the cell centres of an m-bin grid, created lazily, kept per process.

    They are the same for every scene, and an fcl.Transform costs microseconds to build.
    """

    _cache: dict[tuple[int, ArmConfig], "_Poses"] = {}

    def __init__(self, m: int, arm: ArmConfig):
        self.m, self.arm = m, arm
        self.centres = (np.arange(m) + 0.5) * (2 * math.pi / m)
        self.link1 = [_link_transform(a, (0.0, 0.0), arm.link_lengths[0]) for a in self.centres]
        self._link2: dict[tuple[int, int], fcl.Transform] = {}

    @classmethod
    def get(cls, m: int, arm: ArmConfig) -> "_Poses":
        key = (m, arm)
        if key not in cls._cache:
            cls._cache[key] = cls(m, arm)
        return cls._cache[key]

    def link2(self, a: int, b: int) -> fcl.Transform:
        tf = self._link2.get((a, b))
        if tf is None:
            l1, l2 = self.arm.link_lengths
            t1 = self.centres[a]
            tf = _link_transform(t1 + self.centres[b], (l1 * math.cos(t1), l1 * math.sin(t1)), l2)
            self._link2[(a, b)] = tf
        return tf


_CAPSULES: dict[tuple[float, float], fcl.CollisionObject] = {}


def _capsule(radius: float, length: float) -> fcl.CollisionObject:
    key = (radius, length)
    if key not in _CAPSULES:
        _CAPSULES[key] = fcl.CollisionObject(fcl.Capsule(radius, length), fcl.Transform())
    return _CAPSULES[key]


_REQUEST = fcl.CollisionRequest()


def _hits(capsule: fcl.CollisionObject, tf: fcl.Transform, obstacles: fcl.CollisionObject) -> bool:
    capsule.setTransform(tf)
    return fcl.collide(capsule, obstacles, _REQUEST, fcl.CollisionResult()) > 0


# --- labels -----------------------------------------------------------------------------------

def _sweep_center(obstacles: fcl.CollisionObject, n: int, arm: ArmConfig) -> np.ndarray:
    poses = _Poses.get(n, arm)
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


def _depth(reach: float, half_width: float, target: float) -> int:
    """Smallest d with reach * half_width / 2^d <= target."""
    return max(0, math.ceil(math.log2(reach * half_width / target)))


def _sweep_swept(obstacles: fcl.CollisionObject, n: int, arm: ArmConfig,
                 cfg: SweepConfig) -> np.ndarray:
    l1, l2 = arm.link_lengths
    r = arm.link_radius
    h0 = math.pi / n  # half-width of a cell
    reach1, reach2 = l1, l1 + 2 * l2
    depth1 = _depth(reach1, h0, cfg.link1_inflation)
    depth2 = _depth(reach2, h0, cfg.link2_inflation)
    exact1, exact2 = _capsule(r, l1), _capsule(r, l2)
    infl1 = [_capsule(r + reach1 * h0 / 2 ** d, l1) for d in range(depth1 + 1)]
    infl2 = [_capsule(r + reach2 * h0 / 2 ** d, l2) for d in range(depth2 + 1)]
    poses1 = [_Poses.get(n * 2 ** d, arm) for d in range(depth1 + 1)]
    poses2 = [_Poses.get(n * 2 ** d, arm) for d in range(depth2 + 1)]

    occ = np.zeros((n, n), dtype=np.uint8)
    for i in range(n):
        # link 1: 1-D bisection over θ1 (the row's link-1 contact decides the whole row)
        stack = [(0, i)]
        while stack:
            d, a = stack.pop()
            tf = poses1[d].link1[a]
            if not _hits(infl1[d], tf, obstacles):
                continue
            if d == depth1 or _hits(exact1, tf, obstacles):
                occ[i] = 1
                break
            stack.extend((d + 1, 2 * a + k) for k in (0, 1))
        if occ[i, 0]:
            continue
        # link 2: quadtree over (θ1, θ2) per cell
        for j in range(n):
            stack = [(0, i, j)]
            while stack:
                d, a, b = stack.pop()
                tf = poses2[d].link2(a, b)
                if not _hits(infl2[d], tf, obstacles):
                    continue
                if d == depth2 or _hits(exact2, tf, obstacles):
                    occ[i, j] = 1
                    break
                stack.extend((d + 1, 2 * a + p, 2 * b + q) for p in (0, 1) for q in (0, 1))
    return occ
