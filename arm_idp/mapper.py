"""Residual U-Net mapper: 1xSxS workspace image -> n x n C-space logits (SPEC §8).

The reference mapper is a U-Net whose skips align image pixels with C-space cells. A C-space cell
(θ1, θ2) is occupied when the arm *anywhere along its two links* meets an obstacle, a non-local
function of the image, so aligned skips carry little. This design keeps the residual encoder
(stride-3 stem to 32x32, residual levels halving the resolution and doubling the channels) and
replaces the skip decoder by a global stage: the bottleneck is flattened and mapped by two fully
connected layers to a coarse g x g C-space feature grid, which is resized to n x n and refined by
residual blocks with circular padding (the C-space is a torus), with the cell angles (sin, cos of
θ1 and θ2 at the cell centres) as extra input channels, then a circular last conv to one logit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from arm_idp.config import check_field_types

IMAGE_SIZE = 96  # default S; a mapper is built for its dataset's `image_size` attribute
_STEM_STRIDE = 3  # 96 -> 32 (the reference's stem)
_KERNEL = 3
_MAX_GROUPS = 8  # GroupNorm groups (batch-size independent, so DDP shards and eval agree)
_ANGLE_CHANNELS = 4  # sin θ1, cos θ1, sin θ2, cos θ2


@dataclass(frozen=True)
class MapperConfig:
    """Architecture of the mapper; every number lives here."""

    width: int = field(default=16, metadata={"help": "channels of the first encoder level"})
    levels: int = field(
        default=4, metadata={"help": "encoder levels (channels double, size halves)"}
    )
    blocks: int = field(default=1, metadata={"help": "residual blocks per encoder level"})
    hidden: int = field(default=256, metadata={"help": "width of the fully connected stage"})
    grid: int = field(default=9, metadata={"help": "side of the coarse C-space grid (capped at n)"})
    dec_channels: int = field(default=32, metadata={"help": "channels of the C-space decoder"})
    dec_blocks: int = field(default=2, metadata={"help": "circular residual blocks at n x n"})
    dropout: float = field(default=0.0, metadata={"help": "dropout in the fully connected stage"})
    image_size: int = field(
        default=IMAGE_SIZE, metadata={"help": "side S of the input image (train: the file's)"}
    )

    def __post_init__(self) -> None:
        for name in ("width", "levels", "hidden", "grid", "dec_channels", "image_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"mapper {name} must be >= 1, got {getattr(self, name)}")
        if self.blocks < 0 or self.dec_blocks < 0:
            raise ValueError("mapper blocks and dec_blocks must be >= 0")
        if self.image_size // _STEM_STRIDE < 2 ** (self.levels - 1):
            raise ValueError(
                f"mapper levels={self.levels} shrinks a {self.image_size}-pixel image below 1 pixel"
            )


def _norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(c, _MAX_GROUPS), c)


class ResBlock(nn.Module):
    """Two 3x3 convs with GroupNorm and an identity (or 1x1) shortcut; stride, padding mode."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, padding_mode: str = "zeros"):
        super().__init__()
        pad = _KERNEL // 2
        self.conv1 = nn.Conv2d(
            c_in, c_out, _KERNEL, stride, pad, bias=False, padding_mode=padding_mode
        )
        self.norm1 = _norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, _KERNEL, 1, pad, bias=False, padding_mode=padding_mode)
        self.norm2 = _norm(c_out)
        self.skip = (
            nn.Identity()
            if c_in == c_out and stride == 1
            else nn.Conv2d(c_in, c_out, 1, stride, bias=False)
        )

    def forward(self, x: Tensor) -> Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        return F.relu(h + self.skip(x))


def _angle_channels(n: int) -> Tensor:
    """(1, 4, n, n): sin/cos of θ1 (rows) and θ2 (columns) at the cell centres (i+½)Δ."""
    theta = (torch.arange(n, dtype=torch.float32) + 0.5) * (2 * math.pi / n)
    t1, t2 = torch.meshgrid(theta, theta, indexing="ij")
    return torch.stack([t1.sin(), t1.cos(), t2.sin(), t2.cos()])[None]


class UNetMapper(nn.Module):
    """(B, 1, S, S) float image (1 = obstacle, S = cfg.image_size) -> (B, 1, n, n) logits."""

    name = "unet"

    def __init__(self, bins: int, cfg: MapperConfig):
        super().__init__()
        self.bins, self.cfg = bins, cfg
        self.config = dataclasses.asdict(cfg)
        w = cfg.width
        self.stem = nn.Sequential(
            nn.Conv2d(1, w, _KERNEL, _STEM_STRIDE, 0, bias=False), _norm(w), nn.ReLU()
        )  # (B, w, 32, 32)
        layers: list[nn.Module] = []
        c, side = w, cfg.image_size // _STEM_STRIDE
        for level in range(cfg.levels):
            c_out = w * 2**level
            stride = 1 if level == 0 else 2
            layers.append(ResBlock(c, c_out, stride))
            layers += [ResBlock(c_out, c_out) for _ in range(cfg.blocks - 1)]
            c = c_out
            side = side if level == 0 else (side + 1) // 2
        self.encoder = nn.Sequential(*layers)  # (B, c, side, side)
        self.grid = min(cfg.grid, bins)
        self.fc = nn.Sequential(
            nn.Flatten(),
            nn.Linear(c * side * side, cfg.hidden),
            nn.ReLU(),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.hidden, cfg.dec_channels * self.grid * self.grid),
            nn.ReLU(),
        )
        c_dec = cfg.dec_channels
        self.lift = nn.Conv2d(c_dec + _ANGLE_CHANNELS, c_dec, 1)
        self.decoder = nn.Sequential(
            *[ResBlock(c_dec, c_dec, padding_mode="circular") for _ in range(cfg.dec_blocks)]
        )
        self.head = nn.Conv2d(c_dec, 1, _KERNEL, 1, _KERNEL // 2, padding_mode="circular")
        self.register_buffer("angles", _angle_channels(bins), persistent=False)

    def forward(self, image: Tensor) -> Tensor:
        size = self.cfg.image_size
        if image.dim() != 4 or tuple(image.shape[1:]) != (1, size, size):
            raise ValueError(
                f"mapper expects (B, 1, {size}, {size}) images, got {tuple(image.shape)}"
            )
        b = image.shape[0]
        h = self.encoder(self.stem(image))  # (B, c, 4, 4)
        g = self.fc(h).view(b, self.cfg.dec_channels, self.grid, self.grid)  # (B, c_dec, g, g)
        # bilinear resize on the torus: tile 3x3, resize by exactly n/g, keep the centre tile
        n = self.bins
        tiled = g.repeat(1, 1, 3, 3)  # (B, c_dec, 3g, 3g)
        up = F.interpolate(tiled, size=(3 * n, 3 * n), mode="bilinear", align_corners=False)
        up = up[:, :, n : 2 * n, n : 2 * n]  # (B, c_dec, n, n)
        z = torch.cat([up, self.angles.expand(b, -1, -1, -1)], 1)
        z = self.decoder(self.lift(z))
        return self.head(z)  # (B, 1, n, n)


MAPPERS = {"unet": UNetMapper}


def build_mapper(bins: int, name: str = "unet", **config) -> nn.Module:
    """Builds a mapper for an n x n C-space.

    Args:
        bins: n, the C-space side (>= 4).
        name: registry key (see MAPPERS).
        **config: MapperConfig fields; an unknown key raises TypeError, a value of the wrong
            type ValueError (naming the key and the type).

    Returns:
        nn.Module with `.name`, `.bins`, `.config` (JSON-able; build_mapper(m.bins, m.name,
        **m.config) rebuilds it): (B, 1, S, S) float -> (B, 1, n, n) logits, S = image_size.
    """
    if name not in MAPPERS:
        raise ValueError(f"unknown mapper {name!r}; choose from {sorted(MAPPERS)}")
    if int(bins) != bins or bins < 4:
        raise ValueError(f"bins must be an integer >= 4, got {bins}")
    check_field_types(MapperConfig, config, f"mapper {name!r}")
    return MAPPERS[name](int(bins), MapperConfig(**config))
