"""Bayes limit of the workspace task's mapper: how much of the C-space does the image determine?

    python -m arm_idp.bench limit                           # 100 scenes, n 18 36
    python -m arm_idp.bench limit --scenes 300 --thin 100 --json /tmp/limit.json

The binary image does not pin the obstacles down: every set of polygons that rasterises to the
same pixels is as consistent with it as the true one, and their C-spaces differ near the cells'
boundaries. This bench samples those polygons and scores the best any mapper could do.

Scenes are fresh draws of the generator (`scene.sample_scene_slots`, seeds from --seed, kept when
the C-space at the smallest n has an occupied cell, as every stored scene has), rendered with the
analytic raster (`render.raster_workspace`, which `world.posterior.Raster` reproduces), not the
test split's stored MuJoCo images. Per scene a Metropolis chain starts at the true polygons and
moves one vertex at a time by a Gaussian step of --step pixels. A move is accepted iff (a) the
image is unchanged, (b) it stays in the generator's support (radius in `vertex_radius_fraction` x
slot size, the angular order around the slot centre kept) and (c) with probability
min(1, r_old / r_new): the prior is uniform in (angle, radius), a density 1/r in the plane. After
every --thin sweeps one draw is labelled with `cspace.sweep`. With p = P(occupied | image) per
cell (the mean over draws), the best pooled IoU is approximated by the rule "occupied iff p >= t"
scored in expectation against the draws, IoU = sum(pred * p) / sum(pred + p - pred * p),
maximised over t.

Read the figure as an upper bound: the chain knows each obstacle's slot and vertex count, which a
mapper does not; its support test keeps the angle order from each polygon's first vertex, so no
vertex crosses its slot's +x ray (the generator's polygons may straddle it: a narrower posterior,
so a higher limit); and it is exact only once the chain has mixed (raise --thin until the figure
stops falling; a chain that has not mixed stays near the true polygons and reports too high a
limit).
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from arm_idp.bench import parse_config, write_json
from arm_idp.config import git_commit, to_dict
from arm_idp.world import cspace
from arm_idp.world.expert import MIN_BINS
from arm_idp.world.posterior import Raster, bayes_iou, sample_consistent
from arm_idp.world.scene import IMAGE_SIZE, Scene, SceneConfig, sample_scene_slots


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


def _check(cfg: LimitConfig, parser: argparse.ArgumentParser) -> None:
    for name in ("scenes", "draws", "thin", "image_size"):
        if getattr(cfg, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    if not cfg.step > 0 or not math.isfinite(cfg.step):
        parser.error(f"--step must be a positive number of pixels, got {cfg.step}")
    if not cfg.bins or any(n < MIN_BINS for n in cfg.bins):
        parser.error(f"bins must be >= {MIN_BINS}, got {list(cfg.bins)}")
    if cfg.label not in cspace.LABELS:
        parser.error(f"unknown label {cfg.label!r}; choose from {list(cspace.LABELS)}")


def main(argv: list[str] | None = None) -> int:
    cfg, parser, args = parse_config("python -m arm_idp.bench limit", __doc__, LimitConfig, argv,
                                     check=_check)
    print(f"Bayes limit of pooled mapper IoU from a {cfg.image_size}x{cfg.image_size} image: "
          f"{cfg.scenes} scenes x {cfg.draws} draws, {cfg.thin} sweeps apart, label {cfg.label}")
    rows = run(cfg)
    print("| n | Bayes IoU limit | threshold t | occupied-possible cells whose label varies | "
          "acceptance |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['bins']} | {r['bayes_iou']:.4f} | {r['threshold']:.2f} | "
              f"{100 * r['varying_share']:.1f} % | {r['acceptance']:.2f} |")
    return write_json(parser, args.json, {"config": to_dict(cfg), "commit": git_commit(),
                                          "rows": rows})
