"""Shared fixtures: seeded rng, tiny scenes, an independent numpy arm-obstacle checker, and the
tiny dataset and runs of tests/tiny_runs.py."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from tiny_runs import cspace_run, data, no_image_data, readonly_dir, ws_run  # noqa: F401

import arm_idp  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from arm_idp.world.scene import ARM, Scene, SceneConfig, sample_scene

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs one pytest worker per core: two threads each would oversubscribe the cores
    # (torch's intra-op pool collapses under contention), and the CLIs the tests spawn inherit this.
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def tiny_scene() -> Scene:
    """One square obstacle at x in [0.5, 0.7], y in [-0.1, 0.1] (convex, so any fan is right)."""
    square = np.array([[0.5, -0.1], [0.7, -0.1], [0.7, 0.1], [0.5, 0.1]])
    return Scene([square], SceneConfig())


def mirrored_scene(scene: Scene) -> Scene:
    """The scene mirrored in the x axis (y -> -y), each vertex loop reversed to stay
    counter-clockwise."""
    return Scene([poly[::-1] * np.array([1.0, -1.0]) for poly in scene.obstacles], scene.config)


@pytest.fixture(scope="module")
def busy_scenes() -> list[Scene]:
    """Sampled scenes with 4-5 obstacles (the hard cases for sweeps and renders)."""
    scenes, seed = [], 0
    while len(scenes) < 4:
        scene = sample_scene(seed)
        if len(scene.obstacles) >= 4:
            scenes.append(scene)
        seed += 1
    return scenes


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _segments_cross(a, b, c, d) -> np.ndarray:
    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])
    return ((orient(a, b, c) * orient(a, b, d) < 0) & (orient(c, d, a) * orient(c, d, b) < 0))


def _point_in_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, p (..., 2), poly (k, 2)."""
    inside = np.zeros(p.shape[:-1], dtype=bool)
    x, y = p[..., 0], p[..., 1]
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0)):
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < xi)
    return inside


def segment_polygon_distance(a: np.ndarray, b: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance (...,) from segments a->b (..., 2) to a filled polygon (k, 2); 0 if they meet.

    Written from scratch (no fcl, no mujoco) as the independent reference of docs/spec.md §3.
    """
    dist = np.full(a.shape[:-1], np.inf)
    hit = _point_in_polygon(a, poly) | _point_in_polygon(b, poly)
    for c, d in zip(poly, np.roll(poly, -1, axis=0)):
        c_, d_ = np.broadcast_to(c, a.shape), np.broadcast_to(d, a.shape)
        hit |= _segments_cross(a, b, c_, d_)
        dist = np.minimum.reduce([dist, _point_segment_distance(a, c_, d_), _point_segment_distance(b, c_, d_),
                                  _point_segment_distance(c_, a, b), _point_segment_distance(d_, a, b)])
    return np.where(hit, 0.0, dist)


def arm_clearance(scene: Scene, q: np.ndarray) -> np.ndarray:
    """Smallest distance (N,) between either link's axis and any obstacle polygon, minus the radius.

    Negative (or zero) means the arm's capsules touch an obstacle. q: (N, 2) joint angles (rad).
    """
    q = np.asarray(q, dtype=np.float64)
    l1, l2 = ARM.link_lengths
    elbow = l1 * np.stack([np.cos(q[:, 0]), np.sin(q[:, 0])], 1)
    tip = elbow + l2 * np.stack([np.cos(q[:, 0] + q[:, 1]), np.sin(q[:, 0] + q[:, 1])], 1)
    base = np.zeros_like(elbow)
    best = np.full(len(q), np.inf)
    for poly in scene.obstacles:
        best = np.minimum(best, segment_polygon_distance(base, elbow, poly))
        best = np.minimum(best, segment_polygon_distance(elbow, tip, poly))
    return best - ARM.link_radius


def cell_samples(n: int, cells: np.ndarray, per_side: int) -> np.ndarray:
    """Dense configurations inside closed cells: a per_side x per_side lattice including the
    cell's edges and corners. cells (C, 2) int -> (C, per_side**2, 2) float64 radians."""
    delta = 2 * np.pi / n
    u = np.linspace(0.0, 1.0, per_side)
    uu = np.stack(np.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)  # (per_side^2, 2)
    return (cells[:, None, :] + uu[None]) * delta
