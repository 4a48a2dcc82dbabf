"""Probe (not part of the package): what a finer workspace image would be worth to a workspace
run's planner, with no mapper trained.

    MUJOCO_GL=egl python experiments/probes/image_size.py --run results/workspace/i32-ws36-b7sdf-e4 \
        --split val --limit 500 --sizes 96 192

For each S of --sizes, the stored polygons are rasterised at S x S (bench limit's `Raster`, the
render convention: a pixel is 1 iff its centre is inside) and decided by the kinematic lift's
rule alone: occupied iff min over a cell's links and pixels of d + s <= tau (d: the pixel's
distance in S's pixels to the inflated links, `sweep_pixels` at S), softened as the reach loss
reads it, sigmoid(-(r - tau) / 0.2 px), with tau the best pooled IoU of a scan on these scenes.
Two s per size: the raster's (0 on an obstacle pixel, far elsewhere, so the rule reads "an obstacle
pixel centre lies within tau px of the links": the lift's ring features, what a mapper has before
it learns anything) and the polygons' exact signed distance (what no raster shows). The run's own
mapper on the stored image is the row to beat. The probe asks whether the issue's 97 % needs a
finer image rather than a better mapper: the raster rule is what a mapper at S starts from, the
exact rule what it could reach.
"""
from __future__ import annotations

import _workspace
import numpy as np
import torch
from subpixel_sdf import CAP, best_iou, lift_min, read_scenes

from arm_idp.world.posterior import Raster
from arm_idp.nets.mapper.kinematic import REACH_TAU
from arm_idp.world.scene import signed_distance_px


def main() -> None:
    parser = _workspace.parser(__doc__, limit=500, batch=64)
    parser.add_argument("--sizes", type=int, nargs="+", default=[96, 192],
                        help="image sides, px (the stored images are 96)")
    args = parser.parse_args()
    if min(args.sizes) < 16:
        parser.error(f"--sizes takes image sides of at least 16 px, got {args.sizes}")
    run, ds = _workspace.load(parser, args)
    count = min(args.limit, len(ds))
    loops = [scene.obstacles for scene in read_scenes(run.config["data"], args.split, count)]
    occupancy = torch.stack([ds[i]["occupancy"][0] for i in range(count)])
    reach = {}  # (size, s) -> (count, n, n) the lift's min of d + s
    for size in args.sizes:
        raster = Raster(size)
        images = [raster.image(scene) for scene in loops]
        signed = {"raster": np.stack([np.where(im, 0.0, CAP).astype(np.float32) for im in images]),
                  "exact": np.stack([signed_distance_px(scene, im, CAP)
                                     for scene, im in zip(loops, images)])}
        for name, s in signed.items():
            reach[size, name] = torch.cat([lift_min(torch.from_numpy(s[k:k + 50]), run.bins)
                                           for k in range(0, count, 50)])
        print(f"{size} px rasterised and lifted", flush=True)
    taus = {key: best_iou(r, occupancy)[1] for key, r in reach.items()}
    names = [f"{size} px, {name} s, lift rule (tau {taus[size, name]:g} px)"
             for size, name in reach]
    scores = _workspace.MapScores([*names, "the run's mapper (96 px)"])
    with torch.no_grad():
        for batch in _workspace.loader(ds, args):
            i = batch["index"]
            rules = [(r[i][:, None] - taus[key]) / -REACH_TAU for key, r in reach.items()]
            scores.add(run, batch, [*rules, run.mapper(batch["workspace"])])
    print(f"{args.run}, {args.split}, {scores.scenes} scenes, K {run.planner.config.get('k')}")
    print(scores.table())


if __name__ == "__main__":
    main()
