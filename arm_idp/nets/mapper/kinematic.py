"""`unet` (ours; `kinematic` before it became the default): a differentiable kinematic lift of
the image into C-space, then a circular residual U-Net on the torus (docs/spec.md §8).

The lift reproduces the geometry of the labels. The swept label of docs/spec.md §3 marks a cell occupied iff
some link, placed at the centre of one of the cell's finest sub-cells and inflated by the finest
inflation, touches an obstacle (`cspace.finest_checks`; the centre label: the cell centre,
uninflated). So for every cell and link the lift knows, for every pixel, its distance d (in pixels)
to that set of inflated links: d <= 0 means an obstacle there occupies the cell. The arm's geometry
is read from assets/arm.xml. Distances are computed once per (n, label, S) at construction, exactly
(float64, one segment per fan of sub-cell links: `_fan_distance`), for the pixels with d <= RINGS[-1]
only.

Per link the features are the image's max over the pixels with d <= t, for each ring t in RINGS
(prefix maxima of the pixels sorted by d, so gradients reach the image), and a clearance: the
smallest d of a pixel, weighted by how much it is an obstacle (d + (1 - image)·C, capped at C).
Rings beyond 0 stand for what a raster cannot see: an obstacle pixel means only that its centre is
inside, so the polygon may reach up to ~0.7 px further (measured: the best single ring alone, +0.5
px, has pooled IoU 0.958 at 18 bins; the exact signed distance of the polygons instead of the
raster would give 0.994). Plus sin/cos of θ2 at the cell centre: (B, 2·(len(RINGS)+1) + 2, n, n).
Link 1 depends on θ1 only, so it is lifted once per row. A cell's features depend only on the
pixels within RINGS[-1] of its own sweep (locality). The base is the image centre and the pixel
lists of the rows i + n/4 (and i + n/2) are the pixel-exact rotations of row i's, so rotating the
image by 90° (180°) rolls the features by n/4 (n/2) cells along θ1 exactly (no θ1 channel).

The C-space U-Net learns what the lift cannot see (pixelisation, corners between pixel centres).
Every conv is circular on both axes. Each level downsamples by a strided conv of kernel = stride = f
(f = 3 where 3 divides the side, else 2) that tiles the cells exactly, and the decoder upsamples by
nearest repetition, so the whole mapper commutes with rolls along θ1 by multiples of the product of
the factors: at 18 and 36 bins that is 9, which divides the symmetric rolls (n/2 at 18, n/4 and n/2
at 36); levels stop early where the side would fall below 2.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from arm_idp.nets.mapper.base import KERNEL, MapperConfig, ResBlock, check_image, norm
from arm_idp.world import cspace, scene

RINGS = (-0.5, 0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0)  # px beyond the label's reach (d <= t)
LINK_CHANNELS = len(RINGS) + 1  # ring maxima, then the clearance
LIFT_CHANNELS = 2 * LINK_CHANNELS + 2  # link 1, link 2, then sin θ2, cos θ2
_CLEAR_CAP = RINGS[-1] + 0.5  # px: the clearance of a cell with no obstacle within the rings
_FAR = 1e3  # px: the distance of a padding entry, beyond any clearance
SDF_REACH = _CLEAR_CAP  # px: the sub-pixel stage's loss counts the pixels nearer an edge than this
REACH_TAU = 0.2  # px: the reach loss reads sigmoid(-reach / REACH_TAU) as P(occupied)
_FACTORS = (3, 2)  # C-space downsampling factors, tried in this order at each level
_MIN_SIDE = 2  # a level stops before the C-space side would fall below this


@dataclass(frozen=True)
class KinematicConfig(MapperConfig):
    """The lift and the C-space U-Net of the `unet` mapper; every number lives here."""

    label: str = field(
        default="swept",
        metadata={"help": "label geometry the lift reproduces, as gen --label (train: the file's)"},
    )
    width: int = field(default=32, metadata={"help": "channels of the full-resolution level"})
    levels: int = field(
        default=2, metadata={"help": "strided levels of the C-space U-Net (by 3, else 2)"}
    )
    blocks: int = field(default=2, metadata={"help": "circular residual blocks per level"})
    subpixel: int = field(
        default=0,
        metadata={"help": "channels of a pixel CNN that estimates each pixel's signed distance to "
                          "the obstacles' edges, lifted as one more clearance per link (0: off; "
                          "on, the mapper commutes with the image's quarter turns only "
                          "approximately)"},
    )
    subpixel_depth: int = field(
        default=2,
        metadata={"help": "dilated 3x3 layers of the sub-pixel CNN after its first (dilations 2, "
                          "4, ..., then 1): it reads a pixel's 9 x 9 neighbourhood at 2, 17 x 17 "
                          "at 3, 33 x 33 at 4"},
    )
    subpixel_blocks: int = field(
        default=0,
        metadata={"help": "residual dilated blocks of the sub-pixel CNN instead of its plain "
                          "stack (0: the plain stack of subpixel_depth; k: dilations 1, 2, 4, ... "
                          "up and back down, 7 read a pixel's 61 x 61 neighbourhood)"},
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.label not in cspace.LABELS:
            raise ValueError(f"mapper label must be one of {list(cspace.LABELS)}, got {self.label!r}")
        for name in ("width", "blocks", "subpixel_depth"):
            if getattr(self, name) < 1:
                raise ValueError(f"mapper {name} must be >= 1, got {getattr(self, name)}")
        for name in ("levels", "subpixel", "subpixel_blocks"):
            if getattr(self, name) < 0:
                raise ValueError(f"mapper {name} must be >= 0, got {getattr(self, name)}")
        if self.subpixel_blocks and self.subpixel_depth != 2:
            raise ValueError("mapper subpixel_blocks replaces the plain stack of subpixel_depth: "
                             "give one of them")
        if self.subpixel_blocks and not self.subpixel:
            raise ValueError("mapper subpixel_blocks needs the sub-pixel stage: give subpixel=W")


def _fan_distance(p: np.ndarray, centre: np.ndarray, first: np.ndarray, step: float, count: int,
                  length: float) -> np.ndarray:
    """(K,) distance from points p (K, 2) to the nearest of several fans of segments.

    Fan f: `count` segments of `length` from centre[f] (F, 2) at angles first[f] + k·step. The
    distance to a segment grows with the angle between it and the point (seen from the centre), so
    the nearest segment of a fan is the one at the angle nearest the point's: exact, at the cost of
    one segment per fan and point.
    """
    best = np.full(len(p), np.inf)
    for (cx, cy), a0 in zip(centre, first):
        qx, qy = p[:, 0] - cx, p[:, 1] - cy
        rho = np.hypot(qx, qy)
        off = np.mod(np.arctan2(qy, qx) - a0, 2 * math.pi)  # angle past the fan's first segment
        span = (count - 1) * step
        k = np.where(off <= span, np.round(off / step),
                     np.where(off - span < 2 * math.pi - off, count - 1, 0))
        alpha = np.abs(off - k * step)
        alpha = np.minimum(alpha, 2 * math.pi - alpha)  # in [0, π]
        along = rho * np.cos(alpha)  # projection on the segment's line
        perp = rho * np.sin(alpha)
        d = np.where(along <= 0, rho,
                     np.where(along <= length, perp, np.hypot(along - length, perp)))
        best = np.minimum(best, d)
    return best


def _leaf_angles(i: int, bins: int, depth: int) -> np.ndarray:
    """(2^depth,) centres of cell i's finest sub-cells along one axis, radians."""
    m = 2**depth
    return (i + (np.arange(m) + 0.5) / m) * (2 * math.pi / bins)


def _rotation(size: int, quarter_turns: int) -> np.ndarray:
    """(size²,) flat pixel index each pixel goes to when the picture turns by +90° k times (as
    torch.rot90(k, dims=(-2, -1)): counter-clockwise, row 0 = +y)."""
    idx = np.arange(size * size).reshape(size, size)
    dest = np.empty(size * size, np.int64)
    dest[np.rot90(idx, quarter_turns).ravel()] = np.arange(size * size)
    return dest


@functools.lru_cache(maxsize=8)
def sweep_pixels(bins: int, label: str, size: int) -> tuple[np.ndarray, ...]:
    """For each cell and link, the pixels within RINGS[-1] of the label's inflated links, sorted.

    Returns:
        idx1, dist1 (n, K1): flat pixel indices and distances d in px (d <= 0: an obstacle pixel
            there occupies the row) for link 1, by θ1 row; padding: index 0 at distance inf.
        idx2, dist2 (n·n, K2): the same for link 2, by cell (i, j) row-major.
    """
    arm = scene.arm_xml_config()
    l1, l2 = arm.link_lengths
    (depth1, infl1), (depth2, infl2) = cspace.finest_checks(bins, label, arm)
    px = 2 / size
    xs, ys = scene.pixel_centers(size)
    p = np.stack([c.ravel() for c in np.meshgrid(xs, ys)], 1)  # (S², 2) row-major
    # rows i and i + n/g are the pixel-exact rotation of each other (g = 4 where 4 divides n)
    turns = 4 if bins % 4 == 0 else 2 if bins % 2 == 0 else 1
    base_rows = bins // turns
    cells1, cells2 = [], []
    step1, step2 = 2 * math.pi / bins / 2**depth1, 2 * math.pi / bins / 2**depth2
    for i in range(base_rows):
        # link 1: one fan from the base over row i's θ1 leaves
        t1 = _leaf_angles(i, bins, depth1)
        d = _fan_distance(p, np.zeros((1, 2)), t1[:1], step1, len(t1), l1)
        cells1.append(_sorted_within(np.arange(len(p)), (d - arm.link_radius - infl1) / px))
        # link 2: per θ1 leaf, one fan from the elbow over cell (i, j)'s θ2 leaves
        a = _leaf_angles(i, bins, depth2)
        elbow = l1 * np.stack([np.cos(a), np.sin(a)], 1)
        for j in range(bins):
            first = a + _leaf_angles(j, bins, depth2)[0]  # θ1 + θ2 of each fan's first leaf
            tips = elbow + l2 * np.stack([np.cos(first), np.sin(first)], 1)
            last = first + step2 * (2**depth2 - 1)
            tips_last = elbow + l2 * np.stack([np.cos(last), np.sin(last)], 1)
            ends = np.concatenate([elbow, tips, tips_last])
            # a box around the fans with room to spare (a fan's arc bulges past its end points)
            reach = arm.link_radius + infl2 + (RINGS[-1] + 1) * px + l2 * (1 - math.cos(
                step2 * 2**depth2 / 2))
            box = np.flatnonzero(((p >= ends.min(0) - reach) & (p <= ends.max(0) + reach)).all(1))
            d = _fan_distance(p[box], elbow, first, step2, 2**depth2, l2)
            cells2.append(_sorted_within(box, (d - arm.link_radius - infl2) / px))
    for k in range(1, turns):
        dest = _rotation(size, k * 4 // turns)
        cells1 += [(dest[idx], d) for idx, d in cells1[:base_rows]]
        cells2 += [(dest[idx], d) for idx, d in cells2[: base_rows * bins]]
    return (*_pad(cells1), *_pad(cells2))


def _sorted_within(idx: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keep = d <= RINGS[-1]
    order = np.argsort(d[keep], kind="stable")
    return idx[keep][order], d[keep][order]


def _pad(cells: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    k = max(1, max(len(i) for i, _ in cells))
    idx = np.zeros((len(cells), k), np.int64)
    dist = np.full((len(cells), k), np.inf)
    for c, (i, d) in enumerate(cells):
        idx[c, : len(i)], dist[c, : len(i)] = i, d
    return idx, dist


class KinematicLift(nn.Module):
    """(B, 1, S, S) image -> (B, LIFT_CHANNELS, n, n) features local in C-space (module docstring)."""

    def __init__(self, bins: int, cfg: KinematicConfig):
        super().__init__()
        self.bins = bins
        idx1, dist1, idx2, dist2 = sweep_pixels(bins, cfg.label, cfg.image_size)
        # buffers, not parameters or state: rebuilt from the config
        for name, idx, dist in (("1", idx1, dist1), ("2", idx2, dist2)):
            self.register_buffer(f"idx{name}", torch.from_numpy(idx), persistent=False)
            # position of the last pixel with d <= t in each cell's sorted list, +1 (0: none)
            ends = np.stack([(dist <= t).sum(1) for t in RINGS], 1)
            self.register_buffer(f"ends{name}", torch.from_numpy(ends), persistent=False)
            d = np.minimum(dist, _CLEAR_CAP).astype(np.float32)  # padding: at the cap
            self.register_buffer(f"dist{name}", torch.from_numpy(d), persistent=False)
            raw = np.where(np.isfinite(dist), dist, _FAR).astype(np.float32)  # padding: never a min
            self.register_buffer(f"raw{name}", torch.from_numpy(raw), persistent=False)
        theta = (torch.arange(bins, dtype=torch.float64) + 0.5) * (2 * math.pi / bins)
        t2 = theta.expand(bins, bins)  # (n, n): θ2 varies along columns
        self.register_buffer("angles", torch.stack([t2.sin(), t2.cos()]).float()[None], False)

    @staticmethod
    def link_features(flat: Tensor, idx: Tensor, ends: Tensor, dist: Tensor, raw: Tensor,
                      signed: Tensor | None = None) -> Tensor:
        """(B, S²) image, a link's sorted pixel lists (C, K) -> (B, LINK_CHANNELS, C), plus
        min over the pixels of d + s (the cell's clearance by the signed distance s, (B, S²))
        as one more channel when `signed` is given."""
        v = flat[:, idx]  # (B, C, K), each cell's pixels nearest first
        prefix = F.pad(v.cummax(-1).values, (1, 0))  # (B, C, K+1): max of the first k pixels
        rings = prefix.gather(-1, ends.expand(len(v), -1, -1))  # (B, C, len(RINGS))
        clearance = (dist + (1 - v) * _CLEAR_CAP).amin(-1).clamp(max=_CLEAR_CAP)  # (B, C)
        feats = [rings, clearance[..., None]]
        if signed is not None:  # <= 0: some obstacle edge reaches the cell's inflated links
            reach = (raw + signed[:, idx]).amin(-1).clamp(-_CLEAR_CAP, _CLEAR_CAP)
            feats.append(reach[..., None])
        return torch.cat(feats, -1).transpose(1, 2)

    def forward(self, image: Tensor, signed: Tensor | None = None) -> Tensor:
        """`signed`: optional (B, 1, S, S) signed distance in px (negative inside obstacles)."""
        b, n = image.shape[0], self.bins
        flat = image.flatten(1)
        s = None if signed is None else signed.flatten(1)
        f1 = self.link_features(flat, self.idx1, self.ends1, self.dist1, self.raw1, s)  # (B, L, n)
        f2 = self.link_features(flat, self.idx2, self.ends2, self.dist2, self.raw2, s).view(
            b, -1, n, n)
        return torch.cat(
            [f1[..., None].expand(-1, -1, -1, n), f2, self.angles.expand(b, -1, -1, -1)], 1
        )  # (B, LIFT_CHANNELS, n, n)


def block_dilations(blocks: int) -> list[int]:
    """Dilations of the residual sub-pixel CNN's blocks, doubling up and back down: 7 -> 1, 2, 4,
    8, 4, 2, 1 (each scale seen once on the way in and once on the way out)."""
    up = [2**k for k in range((blocks + 1) // 2)]
    return up + up[: blocks // 2][::-1]


class DilatedBlock(nn.Module):
    """x + conv3(relu(dilated conv3(relu(x)))), zero padding (outside the image is free)."""

    def __init__(self, width: int, dilation: int):
        super().__init__()
        self.wide = nn.Conv2d(width, width, 3, padding=dilation, dilation=dilation)
        self.near = nn.Conv2d(width, width, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.near(F.relu(self.wide(F.relu(x))))


class SignedDistance(nn.Module):
    """(B, 1, S, S) image -> (B, 1, S, S) signed distance in px from each pixel centre to the
    obstacles' edges (negative inside): the raster's +-0.5 px plus a correction read from the
    pixel's neighbourhood, 9 x 9 at the default depth 2 (the run of an edge across nearby pixels
    says where it passes between their centres; a wider one sees both edges of a corner). With
    `blocks` > 0 the correction is a residual dilated CNN instead (`block_dilations`, two 3x3
    convs per block), whose view takes in a star's whole tip. The correction starts at zero, so
    training starts from the raster."""

    def __init__(self, width: int, depth: int = 2, blocks: int = 0):
        super().__init__()
        stem = nn.Conv2d(1, width, 3, padding=1)
        if blocks:
            layers = [stem, *(DilatedBlock(width, d) for d in block_dilations(blocks)), nn.ReLU()]
        else:
            layers = [stem, nn.ReLU()]
            dilations = [2**k for k in range(1, depth)] + [1]  # depth 2: (2, 1), 9 x 9 pixels
            for dilation in dilations:  # zero padding: outside the image is free, as the scene is
                layers += [nn.Conv2d(width, width, 3, padding=dilation, dilation=dilation),
                           nn.ReLU()]
        self.net = nn.Sequential(*layers, nn.Conv2d(width, 1, 1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, image: Tensor) -> Tensor:
        return 0.5 - image + self.net(image)


def signed_distance_loss(signed: Tensor, target: Tensor) -> Tensor:
    """Mean |signed - target| (px) over the pixels whose exact signed distance `target` (as
    `scene.signed_distance_px`, clipped at SDF_REACH) lies within SDF_REACH of an edge: the only
    ones the lift reads (it clamps d + s there); 0 for a batch with no such pixel."""
    near = target.abs() < SDF_REACH
    return ((signed - target).abs() * near).sum() / near.sum().clamp(min=1)


def reach_channel(features: Tensor) -> Tensor:
    """(B, LIFT_CHANNELS + 2, n, n) lifted features with the sub-pixel stage -> (B, 1, n, n) the
    smaller of the two links' reach (each link's last channel): occupied iff <= 0."""
    per_link = LINK_CHANNELS + 1
    return features[:, per_link - 1 : 2 * per_link : per_link].amin(1, keepdim=True)


def reach_loss(reach: Tensor, occupancy: Tensor) -> Tensor:
    """BCE of the lift's own decision, "occupied iff min over the cell's links and pixels of
    d + s <= 0", softened as sigmoid(-reach / REACH_TAU), against the labels (B, 1, n, n). It
    trains the sub-pixel stage on the decision the lift makes with it, where plain regression of
    s saturates (docs/studies/image-limit.md)."""
    return F.binary_cross_entropy_with_logits(-reach / REACH_TAU, occupancy)


def level_factors(bins: int, levels: int) -> list[int]:
    """Downsampling factor of each C-space level: 3 where it divides the side, else 2 (18: [3, 3],
    36: [3, 3], 8: [2, 2]); fewer levels where the side would fall below 2 or neither divides."""
    factors, side = [], bins
    for _ in range(levels):
        f = next((f for f in _FACTORS if side % f == 0 and side // f >= _MIN_SIDE), None)
        if f is None:
            break
        factors.append(f)
        side //= f
    return factors


class KinematicMapper(nn.Module):
    """(B, 1, S, S) float image (1 = obstacle, S = cfg.image_size) -> (B, 1, n, n) logits."""

    name = "unet"
    config_cls = KinematicConfig

    def __init__(self, bins: int, cfg: KinematicConfig):
        super().__init__()
        self.bins, self.cfg = bins, cfg
        self.config = dataclasses.asdict(cfg)
        self.lift = KinematicLift(bins, cfg)
        self.signed = (SignedDistance(cfg.subpixel, cfg.subpixel_depth, cfg.subpixel_blocks)
                       if cfg.subpixel else None)
        lift_channels = LIFT_CHANNELS + (2 if cfg.subpixel else 0)  # one more per link
        self.factors = level_factors(bins, cfg.levels)
        chans = [cfg.width * 2**level for level in range(len(self.factors) + 1)]

        def blocks(c_in: int, c_out: int) -> list[nn.Module]:
            first = ResBlock(c_in, c_out, padding_mode="circular")
            return [first] + [
                ResBlock(c_out, c_out, padding_mode="circular") for _ in range(cfg.blocks - 1)
            ]

        def strided(c_in: int, c_out: int, f: int) -> list[nn.Module]:
            # kernel = stride = f tiles the cells exactly: no padding, no phase to break rolls
            return [nn.Conv2d(c_in, c_out, f, f, bias=False), norm(c_out), nn.ReLU()]

        self.stem = nn.Sequential(
            nn.Conv2d(lift_channels, chans[0], 1, bias=False), norm(chans[0]), nn.ReLU(),
            *blocks(chans[0], chans[0]),
        )  # (B, w, n, n)
        self.down = nn.ModuleList(
            [nn.Sequential(*strided(chans[i], chans[i + 1], f), *blocks(chans[i + 1], chans[i + 1]))
             for i, f in enumerate(self.factors)]
        )
        self.up = nn.ModuleList(
            [nn.Sequential(*blocks(chans[i + 1] + chans[i], chans[i]))
             for i in range(len(self.factors))]
        )
        self.head = nn.Conv2d(chans[0], 1, KERNEL, 1, KERNEL // 2, padding_mode="circular")

    def forward(self, image: Tensor, with_aux: bool = False
                ) -> Tensor | tuple[Tensor, dict[str, Tensor]]:
        """Logits; with `with_aux` (the sub-pixel stage on), also the stage's signed distance
        "signed" (B, 1, S, S) px and the lift's "reach" (B, 1, n, n) px, the min over both links
        of d + s, for their own losses (train --train-opt sdf_weight, the reach_loss probe;
        through forward, so DDP sees them)."""
        check_image(image, self.cfg.image_size)
        signed = None if self.signed is None else self.signed(image)
        features = self.lift(image, signed)
        logits = self.cspace(features)
        if not with_aux:
            return logits
        if signed is None:
            raise ValueError("with_aux needs the sub-pixel stage (--mapper-opt subpixel=W)")
        return logits, {"signed": signed, "reach": reach_channel(features)}

    def cspace(self, features: Tensor) -> Tensor:
        """The C-space U-Net: (B, LIFT_CHANNELS, n, n) lifted features -> (B, 1, n, n) logits."""
        h = self.stem(features)  # (B, w, n, n)
        skips = []
        for block in self.down:
            skips.append(h)
            h = block(h)  # (B, 2w, n/3, n/3), (B, 4w, n/9, n/9)
        for i in reversed(range(len(self.factors))):
            f = self.factors[i]
            h = h.repeat_interleave(f, -2).repeat_interleave(f, -1)  # nearest, cell-aligned
            h = self.up[i](torch.cat([h, skips[i]], 1))  # back to (B, w, n, n)
        return self.head(h)  # (B, 1, n, n)
