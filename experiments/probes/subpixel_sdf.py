"""Probe (not part of the package): how much a learned sub-pixel stage would lift the kinematic
mapper's IoU, measured without building it.

    MUJOCO_GL=egl python experiments/probes/subpixel_sdf.py --train 3000 --val 500 --epochs 6

The kinematic lift (arm_idp/nets/mapper/kinematic.py) knows, for every cell and link, each pixel's
distance d (px) to the inflated links the swept label checks. Given a signed distance s (px) from
each pixel centre to the obstacles, "min over the cell's pixels of d + s <= tau" decides the cell.
This script scores that rule's pooled IoU on validation scenes for three s:

1. exact: the polygons' own signed distance, from the stored vertices (what the raster hides);
2. raster: +-0.5 px from the binary image alone;
3. cnn: a small dilated residual CNN regressing s from the image, trained on random crops of
   training images against the exact s near the edges (the stored vertices are the supervision).

With --near R the same CNN is trained as a classifier instead, of "the polygons pass within R px
of this free pixel centre", and scored on the hidden cells below.

With --run RUN (a workspace run at --bins) the rule's maps also go to that run's planner: %success
on the same first --val validation scenes (of --data) for the exact and the cnn lift rules,
softened as sigmoid(-(r - tau) / 0.2 px) (the mapper's reach loss), beside the run's own mapper.
`--save FILE` keeps the trained net, `--load FILE` scores a kept one without training.

tau is the best of a scan (reported). Each line also gives the rule's recall on the occupied cells
the raster hides: no obstacle pixel centre within RINGS[-1] px of the cell's inflated links, so
every lift feature reads "clear" (mostly sharp tips passing between pixel centres; they are few of
the occupied cells but many of the cells where a workspace plan collides, docs/studies/image-limit.md).
Compare with `python -m arm_idp.bench limit` (the Bayes limit of any mapper) and the trained
kinematic mapper's IoU in the README.
"""
from __future__ import annotations

import argparse
import os
import pickle
import time

import _workspace
import h5py
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from arm_idp import runs
from arm_idp.world.posterior import Raster
from arm_idp.dataset import ArmDataset, DatasetError
from arm_idp.nets.mapper.kinematic import REACH_TAU, RINGS, sweep_pixels
from arm_idp.world.scene import IMAGE_SIZE, Scene, signed_distance_px

CAP = 4.0  # px: signed distances are clipped here (the lift looks 2 px past a sweep)
TAUS = np.round(np.arange(-1.0, 1.01, 0.1), 2)


def exact_sdf(scene: Scene, raster: Raster) -> np.ndarray:
    """(S, S) float32 signed distance in px from pixel centres to the obstacles' edges (negative
    inside), clipped to +-CAP."""
    return signed_distance_px(scene.obstacles, raster.image(scene.obstacles), CAP)


def read_scenes(path: str, split: str, count: int) -> list[Scene]:
    """The first `count` scenes of a split, rebuilt from their stored polygons."""
    with h5py.File(path, "r") as f:
        g = f[split]
        return [Scene.from_padded(o, n)
                for o, n in zip(g["obstacles"][:count], g["n_obstacles"][:count])]


def load(path: str, split: str, count: int, bins: int) -> tuple[torch.Tensor, ...]:
    raster = Raster(IMAGE_SIZE)
    with h5py.File(path, "r") as f:
        g = f[split]
        images = torch.from_numpy(g["workspace"][:count].astype(np.float32))
        occupancy = torch.from_numpy(g[f"{bins}/occupancy"][:count])
    sdf = np.stack([exact_sdf(scene, raster) for scene in read_scenes(path, split, count)])
    return images, torch.from_numpy(sdf), occupancy


def lift_min(s: torch.Tensor, bins: int) -> torch.Tensor:
    """(B, S, S) signed distance px -> (B, n, n) min over each cell's links and pixels of d + s."""
    idx1, d1, idx2, d2 = (torch.from_numpy(a) for a in sweep_pixels(bins, "swept", s.shape[-1]))
    flat = s.flatten(1)
    link1 = (d1.float()[None] + flat[:, idx1]).amin(-1)  # (B, n): by θ1 row
    link2 = (d2.float()[None] + flat[:, idx2]).amin(-1).view(-1, bins, bins)
    return torch.minimum(link1[:, :, None], link2)


def ring_max(q: torch.Tensor, bins: int, within: float) -> torch.Tensor:
    """(B, S, S) per-pixel values -> (B, n, n) max over the pixels within `within` px of either
    of a cell's inflated links."""
    idx1, d1, idx2, d2 = (torch.from_numpy(a) for a in sweep_pixels(bins, "swept", q.shape[-1]))
    flat = q.flatten(1)
    link1 = torch.where(d1 <= within, flat[:, idx1], 0.0).amax(-1)
    link2 = torch.where(d2 <= within, flat[:, idx2], 0.0).amax(-1).view(-1, bins, bins)
    return torch.maximum(link1[:, :, None], link2)


def hidden_cells(images: torch.Tensor, occupancy: torch.Tensor, bins: int,
                 within: float = RINGS[-1]) -> torch.Tensor:
    """(B, n, n) bool: occupied cells with no obstacle pixel centre (image > 0.5) within `within`
    px (at most RINGS[-1], the pixels the lift lists) of either link's inflated set."""
    if within > RINGS[-1]:
        raise ValueError(f"within must be <= {RINGS[-1]} px (the lift's pixel lists), got {within}")
    return occupancy.bool() & (ring_max((images > 0.5).float(), bins, within) < 0.5)


def report(name: str, reach: torch.Tensor, occupancy: torch.Tensor, hidden: torch.Tensor
           ) -> tuple[str, float]:
    """The rule's line (best IoU, its tau, recall on the hidden cells) and that tau."""
    iou, tau = best_iou(reach, occupancy)
    recall = (reach[hidden] <= tau).float().mean().item()
    return (f"{name} IoU {iou:.4f} (tau {tau:g}); recall on the {int(hidden.sum())} hidden "
            f"occupied cells {recall:.3f}"), tau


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
    correction (receptive field 61 x 61 px: radius 1 for the stem, then dilation + 1 per block;
    the package's `--mapper-opt subpixel=W subpixel_blocks=7` has the same layers)."""

    def __init__(self, width: int = 24, dilations: tuple[int, ...] = (1, 2, 4, 8, 4, 2, 1)):
        super().__init__()
        self.stem = nn.Conv2d(1, width, 3, padding=1)
        self.blocks = nn.Sequential(*[Block(width, d) for d in dilations])
        self.head = nn.Conv2d(width, 1, 1)

    def correction(self, image: torch.Tensor) -> torch.Tensor:
        """(B, S, S) image -> (B, S, S) the head's output (under --near: logits)."""
        x = image[:, None] * 2 - 1
        return self.head(F.relu(self.blocks(self.stem(x))))[:, 0]

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return 0.5 - image + self.correction(image)


def report_near(q: torch.Tensor, images: torch.Tensor, sdf: torch.Tensor, occupancy: torch.Tensor,
                hidden: torch.Tensor, radius: float, bins: int) -> None:
    """--near: how well q = P(the polygons pass within `radius` px of a free pixel centre), max
    over a cell's pixels, tells the hidden cells from the free cells with no obstacle pixel
    centre within RINGS[-1] px (the ones the lift cannot tell them from); q's calibration."""
    q = torch.where(images > 0.5, 1.0, q)
    unseen_free = ~occupancy.bool() & (ring_max(images, bins, RINGS[-1]) < 0.5)
    print(f"{int(hidden.sum())} hidden occupied cells, {int(unseen_free.sum())} unseen free ones")
    for within in (0.0, 0.5, 1.0):
        m = ring_max(q, bins, within)
        for level in (0.1, 0.3, 0.5):
            print(f"max q within {within:g} px >= {level:g}: hidden recall "
                  f"{(m[hidden] >= level).float().mean():.3f}, unseen free cells flagged "
                  f"{int((m[unseen_free] >= level).sum())}")
    free_near = (images < 0.5) & (sdf < CAP)
    truth, pq = (sdf <= radius)[free_near].float(), q[free_near]
    for lo, hi in ((0, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 1.01)):
        m = (pq >= lo) & (pq < hi)
        print(f"free pixels near an obstacle with q in [{lo:g}, {hi:g}): {int(m.sum())}, "
              f"true rate {truth[m].mean():.3f}")


def score_planner(run: runs.Run, path: str, rules: dict[str, tuple[torch.Tensor, float]]) -> str:
    """--run: the run's planner on the first validation scenes of `path`, fed each soft lift-rule
    map of `rules` (name -> (reach (count, n, n) of those scenes, its tau)), and the run's mapper;
    MapScores' table."""
    count = len(next(iter(rules.values()))[0])
    ds = ArmDataset(path, "val", run.bins, with_image=True)
    scores = _workspace.MapScores([*rules, "the run's mapper"])
    batches = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, range(count)), batch_size=64)
    with torch.no_grad():
        for batch in batches:
            i = batch["index"]
            maps = [(reach[i][:, None] - tau) / -REACH_TAU for reach, tau in rules.values()]
            scores.add(run, batch, [*maps, run.mapper(batch["workspace"])])
    return scores.table()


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
    ap.add_argument("--near", type=float, metavar="R",
                    help="train a classifier instead: P(the polygons pass within R px of a free "
                         "pixel centre), BCE on the free pixels near an obstacle; report how "
                         "well it finds the hidden cells")
    ap.add_argument("--run", help="a workspace run at --bins whose planner scores the rule's maps")
    ap.add_argument("--save", metavar="FILE", help="keep the trained net's weights here")
    ap.add_argument("--load", metavar="FILE", help="score a net kept by --save (no training)")
    args = ap.parse_args()
    if args.near is not None and (args.run or args.save or args.load):
        ap.error("--near trains a classifier: --run, --save and --load take the regressor")
    if args.save and not os.path.isdir(os.path.dirname(args.save) or "."):
        ap.error(f"--save {args.save}: no such folder")  # before training, not after
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    t0 = time.time()
    try:  # one line for a missing or foreign file, or bins it lacks
        val_images, val_sdf, val_occ = load(args.data, "val", args.val, args.bins)
        if not args.load:
            images, sdf, _ = load(args.data, "train", args.train, args.bins)
    except (OSError, KeyError) as e:
        ap.error(f"--data {args.data}: {e}")
    run = None
    if args.run:
        try:
            run = runs.load_run(args.run, "cpu")
        except runs.RunError as e:
            ap.error(str(e))
        if run.mapper is None or run.bins != args.bins:
            ap.error(f"--run {args.run}: needs a workspace run at --bins {args.bins}")
    hidden = hidden_cells(val_images, val_occ, args.bins)
    print(f"{int(hidden.sum())} of {int(val_occ.sum())} occupied cells hidden from the lift")
    exact = lift_min(val_sdf, args.bins)
    line, exact_tau = report("exact s: ", exact, val_occ, hidden)
    print(line)
    print(report("raster s:", lift_min(0.5 - val_images, args.bins), val_occ, hidden)[0])
    net = SubpixelSDF(args.width)
    steps = 0 if args.load else args.epochs * args.train // 16
    if args.load:
        try:
            net.load_state_dict(torch.load(args.load, weights_only=True))
        except (OSError, RuntimeError, pickle.UnpicklingError) as e:
            reason = e.strerror if isinstance(e, OSError) else type(e).__name__
            ap.error(f"--load {args.load}: not a net this probe saved at --width {args.width} "
                     f"({reason})")
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 2e-3, total_steps=max(steps, 1))
    g = torch.Generator().manual_seed(args.seed)
    side = val_images.shape[-1]
    for step in range(steps):
        batch = torch.randint(0, args.train, (16,), generator=g)
        r, c = torch.randint(0, side - args.crop, (2,), generator=g).tolist()
        window = (batch, slice(r, r + args.crop), slice(c, c + args.crop))
        target, image = sdf[window], images[window]
        if args.near is None:
            near = (target.abs() < 3).float()  # only the edges matter to the lift
            loss = F.smooth_l1_loss(net(image), target, reduction="none", beta=0.2)
        else:  # only free pixels near an obstacle pose the question
            near = ((image < 0.5) & (target < CAP)).float()
            loss = F.binary_cross_entropy_with_logits(net.correction(image),
                                                      (target <= args.near).float(),
                                                      reduction="none")
        loss = (loss * near).sum() / near.sum().clamp(min=1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 200 == 0:
            print(f"step {step}/{steps} loss {loss.item():.4f} {time.time() - t0:.0f} s", flush=True)
    with torch.no_grad():
        chunks = [val_images[k:k + 50] for k in range(0, args.val, 50)]
        if args.near is not None:
            q = torch.cat([torch.sigmoid(net.correction(c)) for c in chunks])
            report_near(q, val_images, val_sdf, val_occ, hidden, args.near, args.bins)
            return
        pred = torch.cat([net(c) for c in chunks])
    if args.save:
        torch.save(net.state_dict(), args.save)
    err = (pred - val_sdf)[val_sdf.abs() < 2].abs()
    cnn = lift_min(pred, args.bins)
    line, cnn_tau = report("cnn s:   ", cnn, val_occ, hidden)
    print(line + f"; |error| near edges mean {err.mean():.3f} px, 99th percentile "
          f"{err.quantile(0.99):.3f} px")
    if run is not None:
        try:
            print(score_planner(run, args.data, {"exact s, lift rule": (exact, exact_tau),
                                                 "cnn s, lift rule": (cnn, cnn_tau)}))
        except DatasetError as e:
            ap.error(str(e))


if __name__ == "__main__":
    main()
