"""Mappers: 1xSxS workspace image -> n x n C-space logits (docs/spec.md §8).

    unet        kinematic lift into C-space + circular residual U-Net (ours)  (mapper/kinematic.py)
    unet-image  the reference's residual U-Net in image space, the paper's baseline (mapper/unet.py)
    resfc       ResNet encoder + fully connected bottleneck + circular decoder (mapper/resfc.py)

`kinematic`, the lifted U-Net's name before it became the default `unet`, still names it.

Each mapper class has `.name`, `.config_cls` (a MapperConfig subclass: every one has
`image_size`) and, once built, `.bins` and `.config`.
"""

from __future__ import annotations

from torch import nn

from arm_idp.config import check_field_types
from arm_idp.nets.mapper.base import IMAGE_SIZE, MapperConfig
from arm_idp.nets.mapper.kinematic import KinematicConfig, KinematicMapper
from arm_idp.nets.mapper.resfc import ResFCConfig, ResFCMapper
from arm_idp.nets.mapper.unet import UNetConfig, UNetMapper

MAPPERS: dict[str, type[nn.Module]] = {
    "unet": KinematicMapper, "unet-image": UNetMapper, "resfc": ResFCMapper
}
ALIASES = {"kinematic": "unet"}  # earlier names a user may still type (published argv.txt)

__all__ = [
    "IMAGE_SIZE", "MAPPERS", "KinematicConfig", "MapperConfig", "ResFCConfig", "UNetConfig",
    "build_mapper", "canonical", "config_cls", "mapper_config", "stored_name",
]


def canonical(name: str) -> str:
    """The registry key of a mapper name a user typed (an alias resolved)."""
    return ALIASES.get(name, name)


def config_cls(name: str) -> type[MapperConfig]:
    """The config dataclass of mapper `name` (for checking `--mapper-opt` values)."""
    name = canonical(name)
    if name not in MAPPERS:
        raise ValueError(f"unknown mapper {name!r}; choose from {sorted(MAPPERS)}")
    return MAPPERS[name].config_cls


def build_mapper(bins: int, name: str = "unet", **config) -> nn.Module:
    """Builds a mapper for an n x n C-space.

    Args:
        bins: n, the C-space side (>= 4).
        name: registry key (see MAPPERS).
        **config: fields of MAPPERS[name].config_cls; an unknown key raises TypeError, a value of
            the wrong type ValueError (naming the key and the type).

    Returns:
        nn.Module with `.name`, `.bins`, `.config` (JSON-able; build_mapper(m.bins, m.name,
        **m.config) rebuilds it): (B, 1, S, S) float -> (B, 1, n, n) logits, S = image_size.
    """
    cfg = mapper_config(bins, name, **config)  # an unknown name fails here, listing the known
    return MAPPERS[canonical(name)](int(bins), cfg)


def mapper_config(bins: int, name: str = "unet", **config) -> MapperConfig:
    """The checked config of the mapper `build_mapper` would build (no module is built).

    Raises:
        TypeError, ValueError: as build_mapper.
    """
    cls = config_cls(name)
    if int(bins) != bins or bins < 4:
        raise ValueError(f"bins must be an integer >= 4, got {bins}")
    check_field_types(cls, config, f"mapper {canonical(name)!r}")
    return cls(**config)


def stored_name(name: str, config: dict) -> str:
    """The registry name of a mapper stored as (name, config) by any version of arm_idp. "unet"
    named the `resfc` design first (its config has `hidden`), then the image-space U-Net (no
    `label`: only the lift models the labels), and "kinematic" today's `unet`."""
    if name == "unet" and "label" not in config:
        return "resfc" if "hidden" in config else "unet-image"
    return canonical(name)
