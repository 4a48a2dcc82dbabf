"""Probe (not part of the package): how much a learned sub-pixel stage would lift the kinematic
mapper's IoU, measured without building it.

    MUJOCO_GL=egl python experiments/probes/subpixel_sdf.py --train 3000 --val 500 --epochs 6

The kinematic lift (arm_idp/mapper/kinematic.py) knows, for every cell and link, each pixel's
distance d (px) to the inflated links the swept label checks. Given a signed distance s (px) from
each pixel centre to the obstacles, "min over the cell's pixels of d + s <= tau" decides the cell.
This script scores that rule's pooled IoU on validation scenes for three s:

1. exact: the polygons' own signed distance, from the stored vertices (what the raster hides);
2. raster: +-0.5 px from the binary image alone;
3. cnn: a small dilated residual CNN regressing s from the image, trained on random crops of
   training images against the exact s near the edges (the stored vertices are the supervision).

tau is the best of a scan (reported). Compare with `python -m arm_idp.bench limit` (the Bayes
limit of any mapper) and the trained kinematic mapper's IoU in the README.
"""
from __future__ import annotations

import argparse
import time

import h5py
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from arm_idp.bench.limit import Raster
from arm_idp.mapper.kinematic import sweep_pixels
from arm_idp.scene import IMAGE_SIZE, Scene, signed_distance_px

CAP = 4.0  # px: signed distances are clipped here (the lift looks 2 px past a sweep)
TAUS = np.round(np.arange(-1.0, 1.01, 0.1), 2)


def exact_sdf(scene: Scene, raster: Raster) -> np.ndarray:
    """(S, S) float32 signed distance in px from pixel centres to the obstacles' edges (negative
    inside), clipped to +-CAP."""
    return signed_distance_px(scene.obstacles, raster.image(scene.obstacles), CAP)


def load(path: str, split: str, count: int, bins: int) -> tuple[torch.Tensor, ...]:
    raster = Raster(IMAGE_SIZE)
    with h5py.File(path, "r") as f:
        g = f[split]
        obstacles, counts = g["obstacles"][:count], g["n_obstacles"][:count]
        images = torch.from_numpy(g["workspace"][:count].astype(np.float32))
        occupancy = torch.from_numpy(g[f"{bins}/occupancy"][:count])
    sdf = np.stack([exact_sdf(Scene.from_padded(o, n), raster) for o, n in zip(obstacles, counts)])
    return images, torch.from_numpy(sdf), occupancy


def lift_min(s: torch.Tensor, bins: int) -> torch.Tensor:
    """(B, S, S) signed distance px -> (B, n, n) min over each cell's links and pixels of d + s."""
    idx1, d1, idx2, d2 = (torch.from_numpy(a) for a in sweep_pixels(bins, "swept", s.shape[-1]))
    flat = s.flatten(1)
    link1 = (d1.float()[None] + flat[:, idx1]).amin(-1)  # (B, n): by θ1 row
    link2 = (d2.float()[None] + flat[:, idx2]).amin(-1).view(-1, bins, bins)
    return torch.minimum(link1[:, :, None], link2)


def best_iou(reach: torch.Tensor, occupancy: torch.Tensor) -> tuple[float, float]:
    occ = occupancy.bool()
    scores = []
    for tau in TAUS:
        pred = reach <= tau
        scores.append((((pred & occ).sum() / (pred | occ).sum()).item(), float(tau)))
    return max(scores)


class Block(nn.Module):
    def __init__(self, c: int, dilation: int):
        super().__init__()
        self.a = nn.Conv2d(c, c, 3, padding=dilation, dilation=dilation)
        self.b = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.b(F.relu(self.a(F.relu(x))))


class SubpixelSDF(nn.Module):
    """(B, S, S) binary image -> (B, S, S) signed distance px: the raster's +-0.5 plus a learned
    correction (receptive field 2 x (1+2+4+8+4+2+1) + 1 = 45 px)."""

    def __init__(self, width: int = 24, dilations: tuple[int, ...] = (1, 2, 4, 8, 4, 2, 1)):
        super().__init__()
        self.stem = nn.Conv2d(1, width, 3, padding=1)
        self.blocks = nn.Sequential(*[Block(width, d) for d in dilations])
        self.head = nn.Conv2d(width, 1, 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image[:, None] * 2 - 1
        return (-0.5 * x + self.head(F.relu(self.blocks(self.stem(x)))))[:, 0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/arm2dof.h5")
    ap.add_argument("--bins", type=int, default=18)
    ap.add_argument("--train", type=int, default=3000, help="training images")
    ap.add_argument("--val", type=int, default=500, help="validation images scored")
    ap.add_argument("--epochs", type=int, default=6, help="passes of 16-crop batches")
    ap.add_argument("--crop", type=int, default=40, help="crop side, px")
    ap.add_argument("--width", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    t0 = time.time()
    val_images, val_sdf, val_occ = load(args.data, "val", args.val, args.bins)
    print(f"exact s:  IoU {best_iou(lift_min(val_sdf, args.bins), val_occ)}")
    print(f"raster s: IoU {best_iou(lift_min(0.5 - val_images, args.bins), val_occ)}")
    images, sdf, _ = load(args.data, "train", args.train, args.bins)
    net = SubpixelSDF(args.width)
    steps = args.epochs * args.train // 16
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 2e-3, total_steps=steps)
    g = torch.Generator().manual_seed(args.seed)
    side = images.shape[-1]
    for step in range(steps):
        batch = torch.randint(0, args.train, (16,), generator=g)
        r, c = torch.randint(0, side - args.crop, (2,), generator=g).tolist()
        window = (batch, slice(r, r + args.crop), slice(c, c + args.crop))
        target = sdf[window]
        near = (target.abs() < 3).float()  # only the edges matter to the lift
        loss = (F.smooth_l1_loss(net(images[window]), target, reduction="none", beta=0.2)
                * near).sum() / near.sum().clamp(min=1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 200 == 0:
            print(f"step {step}/{steps} loss {loss.item():.4f} {time.time() - t0:.0f} s", flush=True)
    with torch.no_grad():
        pred = torch.cat([net(val_images[k:k + 50]) for k in range(0, args.val, 50)])
    err = (pred - val_sdf)[val_sdf.abs() < 2].abs()
    print(f"cnn s:    IoU {best_iou(lift_min(pred, args.bins), val_occ)}; |error| near edges "
          f"mean {err.mean():.3f} px, 99th percentile {err.quantile(0.99):.3f} px")


if __name__ == "__main__":
    main()
