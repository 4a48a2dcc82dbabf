"""`resfc`: ResNet encoder, fully connected bottleneck, circular residual decoder on the torus.

A C-space cell (θ1, θ2) is occupied when the arm *anywhere along its two links* meets an obstacle,
a non-local function of the image. This design keeps a residual encoder (stride-3 stem to 32x32,
residual levels halving the resolution and doubling the channels) and replaces a U-Net's skip
decoder by a global stage: the bottleneck is flattened and mapped by two fully connected layers to a
coarse g x g C-space feature grid, which is resized to n x n and refined by residual blocks with
circular padding (the C-space is a torus), with the cell angles (sin, cos of θ1 and θ2 at the cell
centres) as extra input channels, then a circular last conv to one logit. (It was `--mapper unet`
before the U-Nets took the name; runs trained then hold its config under that name.)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from arm_idp.nets.mapper.base import KERNEL, MapperConfig, ResBlock, check_image, norm

_STEM_STRIDE = 3  # 96 -> 32 (the reference's stem)
_ANGLE_CHANNELS = 4  # sin θ1, cos θ1, sin θ2, cos θ2


@dataclass(frozen=True)
class ResFCConfig(MapperConfig):
    """Architecture of the `resfc` mapper; every number lives here."""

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

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("width", "levels", "hidden", "grid", "dec_channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"mapper {name} must be >= 1, got {getattr(self, name)}")
        if self.blocks < 0 or self.dec_blocks < 0:
            raise ValueError("mapper blocks and dec_blocks must be >= 0")
        if self.image_size // _STEM_STRIDE < 2 ** (self.levels - 1):
            raise ValueError(
                f"mapper levels={self.levels} shrinks a {self.image_size}-pixel image below 1 pixel"
            )


def _angle_channels(n: int) -> Tensor:
    """(1, 4, n, n): sin/cos of θ1 (rows) and θ2 (columns) at the cell centres (i+½)Δ."""
    theta = (torch.arange(n, dtype=torch.float32) + 0.5) * (2 * math.pi / n)
    t1, t2 = torch.meshgrid(theta, theta, indexing="ij")
    return torch.stack([t1.sin(), t1.cos(), t2.sin(), t2.cos()])[None]


class ResFCMapper(nn.Module):
    """(B, 1, S, S) float image (1 = obstacle, S = cfg.image_size) -> (B, 1, n, n) logits."""

    name = "resfc"
    config_cls = ResFCConfig

    def __init__(self, bins: int, cfg: ResFCConfig):
        super().__init__()
        self.bins, self.cfg = bins, cfg
        self.config = dataclasses.asdict(cfg)
        w = cfg.width
        self.stem = nn.Sequential(
            nn.Conv2d(1, w, KERNEL, _STEM_STRIDE, 0, bias=False), norm(w), nn.ReLU()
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
        self.head = nn.Conv2d(c_dec, 1, KERNEL, 1, KERNEL // 2, padding_mode="circular")
        self.register_buffer("angles", _angle_channels(bins), persistent=False)

    def forward(self, image: Tensor) -> Tensor:
        check_image(image, self.cfg.image_size)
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
