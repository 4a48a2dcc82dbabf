"""Bayes limit of the workspace task's mapper: how much of the C-space does the image determine?

    python -m arm_idp.bench limit                           # 100 scenes, n 18 36
    python -m arm_idp.bench limit --scenes 300 --thin 100 --json /tmp/limit.json

The binary image does not pin the obstacles down: every set of polygons that rasterises to the
same pixels is as consistent with it as the true one, and their C-spaces differ near the cells'
boundaries. This bench samples those polygons and scores the best any mapper could do.

Scenes are fresh draws of the generator (`scene.sample_scene_slots`, seeds from --seed, kept when
the C-space at the smallest n has an occupied cell, as every stored scene has). Per scene a
Metropolis chain starts at the true polygons and moves one vertex at a time by a Gaussian step of
--step pixels. A move is accepted iff (a) the image is unchanged, (b) it stays in the generator's
support (radius in `vertex_radius_fraction` x slot size, the angular order around the slot centre
kept) and (c) with probability min(1, r_old / r_new): the prior is uniform in (angle, radius), a
density 1/r in the plane. After every --thin sweeps one draw is labelled with `cspace.sweep`. With
p = P(occupied | image) per cell (the mean over draws), the best pooled IoU is approximated by the
rule "occupied iff p >= t" scored in expectation against the draws,
IoU = sum(pred * p) / sum(pred + p - pred * p), maximised over t.

The scenes are the generator's fresh draws rendered with the analytic raster
(`render.raster_workspace`, which `Raster` reproduces), not the test split's stored MuJoCo images.

Read the figure as an upper bound: the chain knows each obstacle's slot and vertex count, which a
mapper does not; its support test keeps the angle order from each polygon's first vertex, so no
vertex crosses its slot's +x ray (the generator's polygons may straddle it: a narrower posterior,
so a higher limit); and it is exact only once the chain has mixed (raise --thin until the figure stops
falling; a chain that has not mixed stays near the true polygons and reports too high a limit).
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from arm_idp.bench import parse_config, write_json
from arm_idp.config import check_output, git_commit, to_dict
from arm_idp.world import cspace
from arm_idp.world.expert import MIN_BINS
from arm_idp.world.scene import (
    IMAGE_SIZE,
    Scene,
    SceneConfig,
    Slot,
    pixel_centers,
    sample_scene_slots,
)

_THRESHOLDS = np.round(np.arange(0.05, 1.0, 0.05), 2)  # the rule's t, scanned
_PAD = 3  # px: room around a moved polygon's box in which the image is compared


@dataclass(frozen=True)
class LimitConfig:
    """What to sample."""

    scenes: int = field(default=100, metadata={"help": "scenes (with an occupied cell)"})
    draws: int = field(default=20, metadata={"help": "polygon draws per scene"})
    thin: int = field(default=40, metadata={"help": "chain sweeps (each vertex once) per draw"})
    step: float = field(default=0.4, metadata={"help": "Gaussian vertex step, pixels"})
    bins: tuple[int, ...] = field(default=(18, 36), metadata={"help": "C-space sizes n"})
    label: str = field(default="swept", metadata={"help": f"label mode {cspace.LABELS}"})
    image_size: int = field(default=IMAGE_SIZE, metadata={"help": "image side S"})
    seed: int = field(default=0, metadata={"help": "seed of the scenes and the chains"})


class Raster:
    """The image convention of `render.raster_workspace` (a pixel is 1 iff its centre lies in the
    closed nonzero-winding region of a loop), evaluated on a block of pixels at a time."""

    def __init__(self, size: int):
        xs, ys = pixel_centers(size)
        self.size, self.xs, self.ys = size, xs, ys
        self.px = xs[1] - xs[0]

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
    """Polygon sets that rasterise to `scene`'s image, drawn from the prior restricted to it.

    `slots` None: a uniform prior in the plane and no support test, for polygons fitted to an
    image (which have no slots; experiments/probes/polygon_fit.py).

    Returns:
        (draws vertex-loop lists, the chain's acceptance rate).
    """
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


def run(cfg: LimitConfig, progress: bool = True) -> list[dict[str, Any]]:
    rng = np.random.default_rng(cfg.seed)
    raster = Raster(cfg.image_size)
    probs: dict[int, list[np.ndarray]] = {n: [] for n in cfg.bins}
    rates, varies = [], {n: [0, 0] for n in cfg.bins}
    draw, t0 = 0, time.time()
    while len(rates) < cfg.scenes:
        scene, slots = sample_scene_slots(np.random.default_rng([cfg.seed, draw]), SceneConfig())
        draw += 1
        if not cspace.sweep(scene, min(cfg.bins), cfg.label).any():
            continue
        draws, rate = sample_consistent(scene, slots, raster, rng, cfg.draws, cfg.thin, cfg.step)
        rates.append(rate)
        for n in cfg.bins:
            occ = np.stack([cspace.sweep(Scene(d, scene.config), n, cfg.label) for d in draws])
            p = occ.mean(0)
            probs[n].append(p.ravel())
            varies[n][0] += int(((p > 0) & (p < 1)).sum())
            varies[n][1] += int((p > 0).sum())
        if progress and len(rates) % 10 == 0:
            print(f"  {len(rates)}/{cfg.scenes} scenes, {time.time() - t0:.0f} s", flush=True)
    rows = []
    for n in cfg.bins:
        iou, t = bayes_iou(np.concatenate(probs[n]))
        rows.append({"bins": n, "label": cfg.label, "scenes": cfg.scenes, "draws": cfg.draws,
                     "thin": cfg.thin, "bayes_iou": iou, "threshold": t,
                     "varying_share": varies[n][0] / max(varies[n][1], 1),
                     "acceptance": float(np.mean(rates))})
    return rows


def _parse_args(argv: list[str] | None) -> tuple[LimitConfig, argparse.ArgumentParser, str | None]:
    cfg, parser, args = parse_config("python -m arm_idp.bench limit", __doc__, LimitConfig, argv)
    for name in ("scenes", "draws", "thin", "image_size"):
        if getattr(cfg, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    if not cfg.step > 0 or not math.isfinite(cfg.step):
        parser.error(f"--step must be a positive number of pixels, got {cfg.step}")
    if not cfg.bins or any(n < MIN_BINS for n in cfg.bins):
        parser.error(f"bins must be >= {MIN_BINS}, got {list(cfg.bins)}")
    if cfg.label not in cspace.LABELS:
        parser.error(f"unknown label {cfg.label!r}; choose from {list(cspace.LABELS)}")
    if args.json:
        check_output(parser, args.json, force=True, flag="--json")
    return cfg, parser, args.json


def main(argv: list[str] | None = None) -> int:
    cfg, parser, json_path = _parse_args(argv)
    print(f"Bayes limit of pooled mapper IoU from a {cfg.image_size}x{cfg.image_size} image: "
          f"{cfg.scenes} scenes x {cfg.draws} draws, {cfg.thin} sweeps apart, label {cfg.label}")
    rows = run(cfg)
    print("| n | Bayes IoU limit | threshold t | occupied-possible cells whose label varies | "
          "acceptance |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['bins']} | {r['bayes_iou']:.4f} | {r['threshold']:.2f} | "
              f"{100 * r['varying_share']:.1f} % | {r['acceptance']:.2f} |")
    if json_path:
        return write_json(parser, json_path, {"config": to_dict(cfg), "commit": git_commit(),
                                              "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
