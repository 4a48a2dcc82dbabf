"""`kinematic` (ours): a differentiable kinematic lift of the image into C-space, then a circular
residual U-Net on the torus (SPEC §8).

The lift: the arm's geometry (assets/arm.xml) is known, so for every cell (i, j) the arm is placed
at an r x r lattice of configurations inside the *closed* cell, θ = (i + k/(r-1))Δ, k = 0..r-1
(edges included, as the swept labels of SPEC §3), and the image is sampled (bilinear
`grid_sample`, so gradients reach the image) at p points along each link, ends included. Per link
three statistics go into the feature map: the max over all samples, their mean, and the share of
the cell's configurations whose link touches an obstacle (mean over configurations of the max
over points), plus sin/cos of θ2 at the cell centre: (B, 8, n, n). Link 1 depends on θ1 only, so
it is sampled once per row. A cell's features depend only on the image under that cell's sweep
(locality), and because the base is the image centre, rotating the image by 90° rolls them by n/4
cells along θ1 exactly (no θ1 channel, on purpose).

The C-space U-Net learns what the lift cannot see (pixelisation, the capsule radius, the swept
labels' conservative inflation). Every conv is circular on both axes. Each level downsamples by a
strided conv of kernel = stride = f (f = 3 where 3 divides the side, else 2) that tiles the cells
exactly, and the decoder upsamples by nearest repetition, so the whole mapper commutes with rolls
along θ1 by multiples of the product of the factors: at 18 and 36 bins that is 9, which divides the
symmetric rolls (n/2 at 18, n/4 and n/2 at 36); levels stop early where the side would fall below 2.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from arm_idp import scene
from arm_idp.mapper.base import KERNEL, MapperConfig, ResBlock, check_image, norm

LIFT_CHANNELS = 8  # per link: max, mean, share of configurations hit; then sin θ2, cos θ2
_FACTORS = (3, 2)  # C-space downsampling factors, tried in this order at each level
_MIN_SIDE = 2  # a level stops before the C-space side would fall below this


@dataclass(frozen=True)
class KinematicConfig(MapperConfig):
    """The lift and the C-space U-Net of the `kinematic` mapper; every number lives here."""

    lattice: int = field(
        default=3, metadata={"help": "r: r x r configurations per cell, cell edges included"}
    )
    points: int = field(default=24, metadata={"help": "sample points per link, ends included"})
    dilate: int = field(
        default=1, metadata={"help": "pixels: max-pool the image by 2k+1 before sampling"}
    )
    width: int = field(default=32, metadata={"help": "channels of the full-resolution level"})
    levels: int = field(
        default=2, metadata={"help": "strided levels of the C-space U-Net (by 3, else 2)"}
    )
    blocks: int = field(default=2, metadata={"help": "circular residual blocks per level"})

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("lattice", "width", "blocks"):
            if getattr(self, name) < 1:
                raise ValueError(f"mapper {name} must be >= 1, got {getattr(self, name)}")
        if self.points < 2:
            raise ValueError(f"mapper points must be >= 2 (both link ends), got {self.points}")
        if self.dilate < 0 or self.levels < 0:
            raise ValueError("mapper dilate and levels must be >= 0")


def lattice_angles(bins: int, lattice: int) -> Tensor:
    """(n, r) float64 radians: (i + k/(r-1))Δ, the closed cell's lattice (r = 1: the centre)."""
    if lattice > 1:
        frac = torch.linspace(0, 1, lattice, dtype=torch.float64)
    else:
        frac = torch.full((1,), 0.5, dtype=torch.float64)
    return (torch.arange(bins, dtype=torch.float64)[:, None] + frac) * (2 * math.pi / bins)


def lift_points(bins: int, lattice: int, points: int) -> tuple[Tensor, Tensor]:
    """World points (metres, float64) where the lift samples, from assets/arm.xml's geometry.

    Returns:
        link1 (n, r, p, 2): base -> elbow at θ1 = lattice_angles[i, k];
        link2 (n, n, r, r, p, 2): elbow -> tip at (θ1, θ2) = (lattice[i, k], lattice[j, l]).
    """
    l1, l2 = scene.arm_xml_config().link_lengths
    a = lattice_angles(bins, lattice)  # (n, r)
    t = torch.linspace(0, 1, points, dtype=torch.float64)  # (p,)
    u1 = torch.stack([a.cos(), a.sin()], -1)  # (n, r, 2)
    link1 = t[:, None] * l1 * u1[:, :, None, :]  # (n, r, p, 2)
    elbow = (l1 * u1)[:, None, :, None, None, :]  # (n, 1, r, 1, 1, 2)
    a12 = a[:, None, :, None] + a[None, :, None, :]  # (n, n, r, r): θ1 + θ2
    u2 = torch.stack([a12.cos(), a12.sin()], -1)[..., None, :]  # (n, n, r, r, 1, 2)
    link2 = elbow + t[:, None] * l2 * u2  # (n, n, r, r, p, 2)
    return link1, link2


def to_grid(xy: Tensor) -> Tensor:
    """World (x, y) -> grid_sample coordinates (float32). With align_corners=False, -1 and 1 are
    the image's outer pixel edges, as [-1, 1]² in SPEC §5: x maps directly, and y is flipped
    because row 0 is the +y edge."""
    return torch.stack([xy[..., 0], -xy[..., 1]], -1).float()


class KinematicLift(nn.Module):
    """(B, 1, S, S) image -> (B, 8, n, n) features local in C-space (module docstring)."""

    def __init__(self, bins: int, cfg: KinematicConfig):
        super().__init__()
        self.bins, self.lattice, self.points = bins, cfg.lattice, cfg.points
        self.dilate = cfg.dilate
        link1, link2 = lift_points(bins, cfg.lattice, cfg.points)
        # buffers, not parameters or state: rebuilt from the config, once per (n, r, p)
        self.register_buffer("grid1", to_grid(link1).view(1, -1, cfg.points, 2), persistent=False)
        self.register_buffer("grid2", to_grid(link2).view(1, -1, cfg.points, 2), persistent=False)
        theta = (torch.arange(bins, dtype=torch.float64) + 0.5) * (2 * math.pi / bins)
        t2 = theta.expand(bins, bins)  # (n, n): θ2 varies along columns
        self.register_buffer("angles", torch.stack([t2.sin(), t2.cos()]).float()[None], False)

    def samples(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """Image values at the lift points: link1 (B, n, r, p), link2 (B, n, n, r, r, p)."""
        if self.dilate:
            image = F.max_pool2d(image, 2 * self.dilate + 1, 1, self.dilate)
        b, n, r, p = image.shape[0], self.bins, self.lattice, self.points

        def sample(grid: Tensor) -> Tensor:
            grid = grid.expand(b, -1, -1, -1)
            return F.grid_sample(image, grid, mode="bilinear", align_corners=False)[:, 0]

        return sample(self.grid1).view(b, n, r, p), sample(self.grid2).view(b, n, n, r, r, p)

    def forward(self, image: Tensor) -> Tensor:
        s1, s2 = self.samples(image)
        b, n = s1.shape[:2]
        s1 = s1.flatten(2)  # (B, n, r·p)
        f1 = torch.stack(
            [s1.amax(-1), s1.mean(-1), s1.view(b, n, self.lattice, -1).amax(-1).mean(-1)], 1
        )  # (B, 3, n): link 1 depends on θ1 only
        s2 = s2.flatten(3)  # (B, n, n, r·r·p)
        hit2 = s2.view(b, n, n, self.lattice**2, -1).amax(-1).mean(-1)  # (B, n, n)
        f2 = torch.stack([s2.amax(-1), s2.mean(-1), hit2], 1)  # (B, 3, n, n)
        return torch.cat(
            [f1[..., None].expand(-1, -1, -1, n), f2, self.angles.expand(b, -1, -1, -1)], 1
        )  # (B, 8, n, n)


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

    name = "kinematic"
    config_cls = KinematicConfig

    def __init__(self, bins: int, cfg: KinematicConfig):
        super().__init__()
        self.bins, self.cfg = bins, cfg
        self.config = dataclasses.asdict(cfg)
        self.lift = KinematicLift(bins, cfg)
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
            nn.Conv2d(LIFT_CHANNELS, chans[0], 1, bias=False), norm(chans[0]), nn.ReLU(),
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

    def forward(self, image: Tensor) -> Tensor:
        check_image(image, self.cfg.image_size)
        return self.cspace(self.lift(image))

    def cspace(self, features: Tensor) -> Tensor:
        """The C-space U-Net: (B, 8, n, n) lifted features -> (B, 1, n, n) logits."""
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
