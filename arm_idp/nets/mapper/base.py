"""What every mapper shares: the image size, the config base class, residual blocks."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch.nn.functional as F
from torch import Tensor, nn

from arm_idp.world.scene import (
    IMAGE_SIZE,  # default S; a mapper is built for its file's `image_size`
)

KERNEL = 3
_MAX_GROUPS = 8  # GroupNorm groups (batch-size independent, so DDP shards and eval agree)


@dataclass(frozen=True)
class MapperConfig:
    """Fields every mapper's config has; each mapper subclasses it (`MAPPERS[name].config_cls`)."""

    image_size: int = field(
        default=IMAGE_SIZE, metadata={"help": "side S of the input image (train: the file's)"}
    )

    def __post_init__(self) -> None:
        if self.image_size < 1:
            raise ValueError(f"mapper image_size must be >= 1, got {self.image_size}")


def norm(c: int) -> nn.GroupNorm:
    """GroupNorm: per-sample statistics, so it also commutes with rolls of the torus."""
    return nn.GroupNorm(math.gcd(c, _MAX_GROUPS), c)


class ResBlock(nn.Module):
    """Two 3x3 convs (GroupNorm unless normalise=False), identity or 1x1 shortcut, then ReLU."""

    def __init__(
        self,
        c_in: int,
        c_out: int,
        stride: int = 1,
        padding_mode: str = "zeros",
        normalise: bool = True,
    ):
        super().__init__()
        pad = KERNEL // 2
        self.conv1 = nn.Conv2d(
            c_in, c_out, KERNEL, stride, pad, bias=False, padding_mode=padding_mode
        )
        self.norm1 = norm(c_out) if normalise else nn.Identity()
        self.conv2 = nn.Conv2d(c_out, c_out, KERNEL, 1, pad, bias=False, padding_mode=padding_mode)
        self.norm2 = norm(c_out) if normalise else nn.Identity()
        self.skip = (
            nn.Identity()
            if c_in == c_out and stride == 1
            else nn.Conv2d(c_in, c_out, 1, stride, bias=False)
        )

    def forward(self, x: Tensor) -> Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        return F.relu(h + self.skip(x))


def check_image(image: Tensor, size: int) -> None:
    """Raises ValueError unless image is (B, 1, size, size)."""
    if image.dim() != 4 or tuple(image.shape[1:]) != (1, size, size):
        raise ValueError(f"mapper expects (B, 1, {size}, {size}) images, got {tuple(image.shape)}")
