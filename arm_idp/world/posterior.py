"""The image's posterior over scenes: polygon sets that rasterise to the same binary image as a
scene (`sample_consistent`, a Metropolis chain over vertex moves), the raster convention they are
tested under (`Raster`, `winding`), and the best pooled IoU any mapper could reach from the
resulting P(occupied | image) (`bayes_iou`). `python -m arm_idp.bench limit` and the probes of
experiments/probes/ build on it (docs/methods.md, the image's limit).
"""
from __future__ import annotations

import math

import numpy as np

from arm_idp.world.scene import Scene, Slot, pixel_centers

_THRESHOLDS = np.round(np.arange(0.05, 1.0, 0.05), 2)  # the rule's t, scanned
_PAD = 3  # px: room around a moved polygon's box in which the image is compared


class Raster:
    """The image convention of `render.raster_workspace` (a pixel is 1 iff its centre lies in the
    closed nonzero-winding region of a loop), evaluated on a block of pixels at a time."""

    def __init__(self, size: int):
        self.size, (self.xs, self.ys) = size, pixel_centers(size)
        self.px = self.xs[1] - self.xs[0]

    def block(self, loop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows and columns of the pixels within _PAD px of `loop`'s bounding box."""
        lo, hi = loop.min(0) - _PAD * self.px, loop.max(0) + _PAD * self.px
        rows = np.flatnonzero((self.ys >= lo[1]) & (self.ys <= hi[1]))
        cols = np.flatnonzero((self.xs >= lo[0]) & (self.xs <= hi[0]))
        return rows, cols

    def loop_mask(self, loop: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(len(rows), len(cols)) bool: pixel centres inside or on `loop`."""
        px, py = np.meshgrid(self.xs[cols], self.ys[rows])
        on_edge = np.zeros(px.shape, bool)
        for a, b in zip(loop, np.roll(loop, -1, 0)):
            cross = (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0])
            # the closed region: a centre on an edge counts, as the raster's >= 0 does
            inside_box = ((np.minimum(a[0], b[0]) <= px) & (px <= np.maximum(a[0], b[0]))
                          & (np.minimum(a[1], b[1]) <= py) & (py <= np.maximum(a[1], b[1])))
            on_edge |= (cross == 0) & inside_box
        return (winding(loop, px, py) != 0) | on_edge

    def image(self, loops: list[np.ndarray]) -> np.ndarray:
        out = np.zeros((self.size, self.size), bool)
        for loop in loops:
            rows, cols = self.block(loop)
            out[np.ix_(rows, cols)] |= self.loop_mask(loop, rows, cols)
        return out


def winding(loop: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Winding number (int64, the shape of x and y) of `loop` (k, 2) around the points (x, y)."""
    w = np.zeros(np.shape(x), np.int64)
    for a, b in zip(loop, np.roll(loop, -1, 0)):
        cross = (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])
        w += (a[1] <= y) & (b[1] > y) & (cross > 0)
        w -= (a[1] > y) & (b[1] <= y) & (cross < 0)
    return w


def in_support(loop: np.ndarray, slot: Slot, fraction: tuple[float, float]) -> bool:
    """Whether the generator could have drawn `loop` in `slot`: radii within fraction x size,
    angles increasing from the first vertex within [0, 2π) (they are sorted draws)."""
    rel = loop - np.asarray(slot.centre)
    r = np.hypot(rel[:, 0], rel[:, 1])
    if (r < fraction[0] * slot.size).any() or (r > fraction[1] * slot.size).any():
        return False
    return bool(np.all(np.diff(np.mod(np.arctan2(rel[:, 1], rel[:, 0]), 2 * math.pi)) > 0))


def sample_consistent(scene: Scene, slots: list[Slot] | None, raster: Raster,
                      rng: np.random.Generator, draws: int, thin: int,
                      step: float) -> tuple[list[list[np.ndarray]], float]:
    """(draws vertex-loop lists, acceptance rate): polygon sets that rasterise to `scene`'s image,
    drawn from the prior restricted to it. `slots` None: a uniform prior in the plane and no
    support test, for polygons fitted to an image (experiments/probes/polygon_fit.py)."""
    loops = [loop.copy() for loop in scene.obstacles]
    image = raster.image(loops)
    fraction = scene.config.vertex_radius_fraction
    out, accepted, proposed = [], 0, 0
    for sweep in range(draws * thin):
        for i, loop in enumerate(loops):
            others = raster.image(loops[:i] + loops[i + 1:])
            for v in range(len(loop)):
                moved = loop.copy()
                moved[v] += rng.normal(0.0, step * raster.px, 2)
                proposed += 1
                if slots is not None:
                    centre = np.asarray(slots[i].centre)
                    ratio = np.hypot(*(loop[v] - centre)) / np.hypot(*(moved[v] - centre))
                    if rng.random() >= ratio or not in_support(moved, slots[i], fraction):
                        continue
                rows, cols = raster.block(np.concatenate([loop, moved]))
                mask = raster.loop_mask(moved, rows, cols) | others[np.ix_(rows, cols)]
                if np.array_equal(mask, image[np.ix_(rows, cols)]):
                    loop[v] = moved[v]
                    accepted += 1
        if (sweep + 1) % thin == 0:
            out.append([loop.copy() for loop in loops])
    return out, accepted / max(proposed, 1)


def bayes_iou(p: np.ndarray) -> tuple[float, float]:
    """(best expected pooled IoU of the rule "occupied iff p >= t", the largest t giving it) for
    P(occupied) `p`."""
    best = (0.0, float(_THRESHOLDS[0]))
    for t in _THRESHOLDS:
        pred = p >= t
        union = (pred + p - pred * p).sum()
        iou = float((pred * p).sum() / union) if union > 0 else 1.0
        best = max(best, (iou, float(t)))
    return best
