"""Label check against MuJoCo itself, on the scenes a dataset file stores.

    python -m arm_idp.bench labels --data data/arm2dof.h5            # 30 test scenes, 200 images
    python -m arm_idp.bench labels --data d.h5 --split val --scenes 100 --json /tmp/labels.json

For each stored scene, loaded from its MJCF string in plain MuJoCo:
  - soundness: a per_side x per_side lattice of configurations in every free cell of every stored
    grid (edges and corners included) must give no arm-obstacle contact;
  - the probe can fail: the same lattice in the free cells of centre labels (swept afresh);
  - tightness at the finest stored resolution: the share of occupied cells in which some point of
    a 9x9 lattice touches an obstacle;
  - swept-only cells: the share of cells there that swept labels mark and centre labels leave free;
and, over `--images` scenes, the stored MuJoCo image against the analytic raster: IoU per image
(min), pooled, and the most pixels one image disagrees on.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import mujoco
import numpy as np
from tqdm import tqdm

from arm_idp import config as config_lib
from arm_idp.bench import write_json
from arm_idp.datafile.format import SPLITS, DatasetError, open_checked, read_item
from arm_idp.dataset import read_scene
from arm_idp.world import cspace, render

_TIGHTNESS_PER_SIDE = 9


def cell_lattice(n: int, cells: np.ndarray, per_side: int) -> np.ndarray:
    """(C, per_side², 2) configurations on a lattice over each closed cell (edges included)."""
    u = np.linspace(0.0, 1.0, per_side)
    uu = np.stack(np.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)
    return (cells[:, None, :] + uu[None]) * (2 * np.pi / n)


class ContactProbe:
    """Arm-obstacle contact flags of plain MuJoCo on one scene's MJCF string."""

    def __init__(self, mjcf: str):
        self.model = mujoco.MjModel.from_xml_string(mjcf)
        self.data = mujoco.MjData(self.model)

    def touches(self, q: np.ndarray, stop_at_first: bool = False) -> np.ndarray:
        """q (N, 2) -> (N,) bool: MuJoCo reports a contact (only arm-obstacle pairs collide)."""
        out = np.zeros(len(q), dtype=bool)
        for k, x in enumerate(q):
            self.data.qpos[:] = x
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_collision(self.model, self.data)
            out[k] = self.data.ncon > 0
            if out[k] and stop_at_first:
                break
        return out


def check(path: Path, split: str, scenes: int, images: int, per_side: int, progress: bool) -> dict:
    with open_checked(path) as f:
        bins = sorted(int(n) for n in f.attrs["bins"])
        label = f.attrs["label"]
        size = f[split]["n_obstacles"].shape[0]
        scenes, images = min(scenes, size), min(images, size)
        # read_item: a damaged chunk is one line naming the split and the samples
        grids = {n: read_item(path, split, f"{n}/occupancy", f[f"{split}/{n}/occupancy"],
                              slice(0, scenes)) for n in bins}
        stored_images = read_item(path, split, "workspace", f[f"{split}/workspace"],
                                  slice(0, images))
    out = {"data": str(path), "split": split, "label": label, "scenes": scenes, "bins": bins,
           "per_side": per_side, "free_samples": 0, "free_contacts": 0, "center_free_samples": 0,
           "center_free_contacts": 0, "occupied_cells": 0, "occupied_touched": 0,
           "swept_only_cells": 0, "cells": 0}
    fine = bins[-1]
    for i in tqdm(range(scenes), desc="scenes", unit="scene",
                  disable=not config_lib.show_progress(progress)):
        scene, mjcf = read_scene(path, split, i)
        probe = ContactProbe(mjcf)
        center = cspace.sweep(scene, fine, "center")
        for key, n, grid in [*(("free", n, grids[n][i]) for n in bins),
                             ("center_free", fine, center)]:
            q = cell_lattice(n, np.argwhere(grid == 0), per_side).reshape(-1, 2)
            out[f"{key}_samples"] += len(q)
            out[f"{key}_contacts"] += int(probe.touches(q).sum())
        occupied = np.argwhere(grids[fine][i] == 1)
        for cell in cell_lattice(fine, occupied, _TIGHTNESS_PER_SIDE):
            out["occupied_touched"] += bool(probe.touches(cell, stop_at_first=True).any())
        out["occupied_cells"] += len(occupied)
        out["swept_only_cells"] += int(((grids[fine][i] == 1) & (center == 0)).sum())
        out["cells"] += fine * fine
    ious, both, either, worst = [], 0, 0, 0
    for i in range(images):
        raster = render.raster_workspace(read_scene(path, split, i)[0], stored_images.shape[-1])
        union = int(np.logical_or(raster, stored_images[i]).sum())
        inter = int(np.logical_and(raster, stored_images[i]).sum())
        ious.append(inter / union if union else 1.0)
        both, either, worst = both + inter, either + union, max(worst, union - inter)
    out["image_iou_min"] = float(min(ious)) if ious else float("nan")
    out["image_iou_pooled"] = both / either if either else float("nan")
    out["image_pixels_differing_max"] = worst  # a small obstacle makes one edge pixel a big share
    out["images"] = images
    return out


def main(argv: list[str] | None = None) -> int:
    parser = config_lib.OneLineParser(prog="python -m arm_idp.bench labels", description=__doc__,
                                      formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("data/arm2dof.h5"),
                        help="dataset file (default: data/arm2dof.h5)")
    parser.add_argument("--split", choices=SPLITS, default="test",
                        help="split read (default: test)")
    parser.add_argument("--scenes", type=int, default=30, help="scenes probed (default: 30)")
    parser.add_argument("--images", type=int, default=200, help="images compared (default: 200)")
    parser.add_argument("--per-side", type=int, default=6,
                        help="lattice points per cell side in free cells (default: 6)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.scenes < 0 or args.images < 0 or args.per_side < 2:
        parser.error("need --scenes >= 0, --images >= 0 and --per-side >= 2")
    if args.json:  # before the work
        config_lib.check_output(parser, args.json, force=True, flag="--json")
    try:
        r = check(args.data, args.split, args.scenes, args.images, args.per_side,
                  not args.no_progress)
    except DatasetError as err:
        parser.error(str(err))
    tight = r["occupied_touched"] / max(r["occupied_cells"], 1)
    print(f"arm_idp label check: {r['data']} {r['split']}, {r['scenes']} scenes, "
          f"{r['label']} labels, bins {r['bins']}, {r['per_side']}x{r['per_side']} per free cell")
    print(f"{'check':<44} {'samples / cells':>16} {'result':>12}")
    print(f"{'MuJoCo contacts in free cells':<44} {r['free_samples']:>16,} "
          f"{r['free_contacts']:>12,}")
    print(f"{'  same probe, centre-label free cells':<44} {r['center_free_samples']:>16,} "
          f"{r['center_free_contacts']:>12,}")
    print(f"{'tightness at ' + str(r['bins'][-1]) + ' bins (occupied, touched)':<44} "
          f"{r['occupied_cells']:>16,} {tight:>12.3f}")
    print(f"{'cells swept marks and centre leaves free':<44} {r['cells']:>16,} "
          f"{r['swept_only_cells'] / max(r['cells'], 1):>12.3f}")
    print(f"{'image vs raster IoU (min, pooled; max px off)':<44} {r['images']:>16,} "
          f"{r['image_iou_min']:.3f} {r['image_iou_pooled']:.4f} {r['image_pixels_differing_max']}")
    return write_json(parser, args.json, r)
