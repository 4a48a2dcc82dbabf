"""Bayes limit of the workspace task's mapper: how much of the C-space does the image determine?

    python -m arm_idp.bench limit                           # 100 scenes, n 18 36
    python -m arm_idp.bench limit --scenes 300 --thin 100 --json /tmp/limit.json

The binary image does not pin the obstacles down; this bench samples the polygons that render the
same pixels and scores the best any mapper could do. The method and its caveats:
docs/methods.md ("How far any mapper could go").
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
