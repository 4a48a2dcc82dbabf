"""Probe (not part of the package): how far the kinematic mapper's sub-pixel stage gets, alone,
when trained on the lift's own decision (train --reach-weight) rather than on the distance.

    MUJOCO_GL=egl python experiments/probes/reach_loss.py --bins 36 --steps 1000 --depth 2

The stage (`SignedDistance`, width W, depth D) estimates each pixel's signed distance s; the lift's
reach channel r is the smaller of the two links' min over a cell's pixels of d + s, and "r <= t"
decides the cell. The stage trains on `reach_loss` (the BCE of sigmoid(-r / REACH_TAU)) against the
labels, on batches of 16 training images; every 250 steps the pooled IoU of "r <= t" on the first
--val validation scenes is printed for a few t. Compare with subpixel_sdf.py (the exact s, and s
regressed on the polygons' distance) and with a trained mapper's IoU.
"""
from __future__ import annotations

import argparse
import math
import time

import torch
from torch.utils.data import DataLoader, Subset

from arm_idp.dataset import ArmDataset
from arm_idp.nets.mapper.kinematic import (
    KinematicConfig,
    KinematicLift,
    SignedDistance,
    reach_channel,
    reach_loss,
)

THRESHOLDS = (-0.2, -0.1, 0.0, 0.1, 0.2)  # px


def load(path: str, split: str, bins: int, count: int) -> dict[str, torch.Tensor]:
    ds = ArmDataset(path, split, bins, with_image=True)
    return next(iter(DataLoader(Subset(ds, range(min(count, len(ds)))), batch_size=count)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/arm2dof.h5")
    ap.add_argument("--bins", type=int, default=36)
    ap.add_argument("--train", type=int, default=3000, help="training images")
    ap.add_argument("--val", type=int, default=200, help="validation scenes scored")
    ap.add_argument("--steps", type=int, default=1000, help="batches of 16 (cosine from 2e-3)")
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--depth", type=int, default=2, help="as --mapper-opt subpixel_depth")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    t0 = time.time()
    train, val = load(args.data, "train", args.bins, args.train), load(args.data, "val", args.bins,
                                                                         args.val)
    lift = KinematicLift(args.bins, KinematicConfig(subpixel=args.width))
    net = SignedDistance(args.width, args.depth)
    opt = torch.optim.Adam(net.parameters(), 2e-3)
    g = torch.Generator().manual_seed(args.seed)

    def score() -> dict[float, float]:
        hits = {t: [0, 0] for t in THRESHOLDS}
        with torch.no_grad():
            for i in range(0, len(val["workspace"]), 50):
                image, occ = val["workspace"][i:i + 50], val["occupancy"][i:i + 50] > 0.5
                r = reach_channel(lift(image, net(image)))
                for t in THRESHOLDS:
                    hits[t][0] += int(((r <= t) & occ).sum())
                    hits[t][1] += int(((r <= t) | occ).sum())
        return {t: round(a / b, 4) for t, (a, b) in hits.items()}

    for step in range(args.steps + 1):
        if step % 250 == 0 or step == args.steps:
            print(f"step {step} ({time.time() - t0:.0f} s): IoU of r <= t {score()}", flush=True)
        if step == args.steps:
            break
        for group in opt.param_groups:
            group["lr"] = 2e-3 * 0.5 * (1 + math.cos(math.pi * step / args.steps))
        batch = torch.randint(0, len(train["workspace"]), (16,), generator=g)
        image = train["workspace"][batch]
        loss = reach_loss(reach_channel(lift(image, net(image))), train["occupancy"][batch])
        opt.zero_grad()
        loss.backward()
        opt.step()


if __name__ == "__main__":
    main()
