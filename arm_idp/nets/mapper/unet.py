"""`unet-image`: the reference's residual U-Net in image space (docs/spec.md §8), the paper's workspace
baseline (named `unet` until the lifted U-Net of mapper/kinematic.py, the better one, took the name).

Stride-3 stem (96 -> 32) and a residual block, then levels of max-pool + residual block with
16/32/64/128 channels and one more pool to a 128-channel 2x2 bottleneck; a bilinear decoder that
concatenates each level's skip; a circular last 3x3 conv to one logit at 32x32; a resize to n x n
(nearest, as the reference's F.interpolate default). The skips align image pixels with C-space
cells, which is geometrically meaningless (the map is non-local): that is the point of the
baseline. Differences from the reference: GroupNorm in the residual blocks (the reference has none;
`norm=false` removes it), and any image size (each decoder level resizes to its skip's size).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from arm_idp.nets.mapper.base import KERNEL, MapperConfig, ResBlock, check_image, norm

_STEM_STRIDE = 3  # 96 -> 32 (the reference's stem, padding 1)
_POOL = 2
_RESIZES = ("nearest", "bilinear", "area")


@dataclass(frozen=True)
class UNetConfig(MapperConfig):
    """Architecture of the `unet-image` mapper (the reference's defaults); every number lives here."""

    width: int = field(default=16, metadata={"help": "channels of the first level (then doubled)"})
    levels: int = field(
        default=4, metadata={"help": "encoder levels before the bottleneck (each pools by 2)"}
    )
    blocks: int = field(default=1, metadata={"help": "residual blocks per level"})
    norm: bool = field(default=True, metadata={"help": "GroupNorm in the residual blocks"})
    resize: str = field(
        default="nearest", metadata={"help": f"last resize to n x n, one of {list(_RESIZES)}"}
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("width", "levels", "blocks"):
            if getattr(self, name) < 1:
                raise ValueError(f"mapper {name} must be >= 1, got {getattr(self, name)}")
        if self.resize not in _RESIZES:
            raise ValueError(f"unknown resize {self.resize!r}; choose from {list(_RESIZES)}")
        if stem_side(self.image_size) < _POOL**self.levels:
            raise ValueError(
                f"mapper levels={self.levels} shrinks a {self.image_size}-pixel image below 1 pixel"
            )


def stem_side(size: int) -> int:
    """Side after the stride-3, padding-1 stem: 96 -> 32."""
    return (size + 2 * (KERNEL // 2) - KERNEL) // _STEM_STRIDE + 1


class UNetMapper(nn.Module):
    """(B, 1, S, S) float image (1 = obstacle, S = cfg.image_size) -> (B, 1, n, n) logits."""

    name = "unet-image"
    config_cls = UNetConfig

    def __init__(self, bins: int, cfg: UNetConfig):
        super().__init__()
        self.bins, self.cfg = bins, cfg
        self.config = dataclasses.asdict(cfg)
        chans = [cfg.width * 2**level for level in range(cfg.levels)]  # 16, 32, 64, 128

        def blocks(c_in: int, c_out: int) -> nn.Sequential:
            first = ResBlock(c_in, c_out, normalise=cfg.norm)
            rest = [ResBlock(c_out, c_out, normalise=cfg.norm) for _ in range(cfg.blocks - 1)]
            return nn.Sequential(first, *rest)

        pad = KERNEL // 2
        self.stem = nn.Sequential(
            nn.Conv2d(1, chans[0], KERNEL, _STEM_STRIDE, pad, bias=not cfg.norm),
            norm(chans[0]) if cfg.norm else nn.Identity(),
            nn.ReLU(),
            blocks(chans[0], chans[0]),
        )  # (B, 16, 32, 32)
        self.down = nn.ModuleList(
            [blocks(chans[level - 1], chans[level]) for level in range(1, cfg.levels)]
        )
        self.bottleneck = blocks(chans[-1], chans[-1])  # (B, 128, 2, 2)
        up, c = [], chans[-1]
        for level in reversed(range(cfg.levels)):  # 256 -> 64, 128 -> 32, 64 -> 16, 32 -> 16
            c_out = chans[max(level - 1, 0)]
            up.append(blocks(c + chans[level], c_out))
            c = c_out
        self.up = nn.ModuleList(up)
        # the reference's only circular layer (it pads image space as if it were the torus)
        self.head = nn.Conv2d(chans[0], 1, KERNEL, 1, pad, padding_mode="circular")

    def forward(self, image: Tensor) -> Tensor:
        check_image(image, self.cfg.image_size)
        h = self.stem(image)  # (B, 16, 32, 32)
        skips = [h]
        for block in self.down:
            h = block(F.max_pool2d(h, _POOL))  # (B, 32, 16, 16), (B, 64, 8, 8), (B, 128, 4, 4)
            skips.append(h)
        h = self.bottleneck(F.max_pool2d(h, _POOL))  # (B, 128, 2, 2)
        for block, skip in zip(self.up, reversed(skips)):
            h = F.interpolate(h, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            h = block(torch.cat([h, skip], 1))  # (B, 64, 4, 4) ... (B, 16, 32, 32)
        logits = self.head(h)  # (B, 1, 32, 32)
        n = self.bins
        return F.interpolate(logits, size=(n, n), mode=self.cfg.resize)  # (B, 1, n, n)
