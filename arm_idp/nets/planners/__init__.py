"""Differentiable planners on the C-space torus: VIN, SymVIN, ConvGPPN, each as ADP and IDP.

    planner = build_planner("id-vin", 18, k=50, solver_bwd="anderson")
    logits, info = planner(occupancy, goal_map)     # (B,1,n,n) each -> (B,4,n,n) logits N,W,S,E
    loss.backward()                                 # info["bwd_iters"], info["bwd_residual"] now set
    clone = build_planner(planner.name, planner.bins, **planner.config)

`vin`, `symvin`, `convgppn` unroll their step k times (ADP); the `id-` names solve the same step's
fixed point with at most k forward iterations and differentiate it implicitly (IDP, docs/spec.md §7). See
`arm_idp.nets.planners.common.Planner` for the `info` dict.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from arm_idp.config import check_field_types
from arm_idp.nets.planners.common import Family, IterConfig, Planner
from arm_idp.nets.planners.convgppn import ConvGPPNConfig, ConvGPPNFamily
from arm_idp.nets.planners.symvin import SymVINConfig, SymVINFamily
from arm_idp.nets.planners.vin import VINConfig, VINFamily
from arm_idp.world.expert import MIN_BINS

_IMPLICIT_PREFIX = "id-"


@dataclass(frozen=True)
class PlannerSpec:
    """A registry entry: the family's config class and module, and the differentiation form."""

    config_cls: type[IterConfig]
    family_cls: type[Family]
    implicit: bool


_FAMILIES = {"vin": (VINConfig, VINFamily), "symvin": (SymVINConfig, SymVINFamily),
             "convgppn": (ConvGPPNConfig, ConvGPPNFamily)}

PLANNERS: dict[str, PlannerSpec] = {}
for _family, (_cfg_cls, _fam_cls) in _FAMILIES.items():
    PLANNERS[_family] = PlannerSpec(_cfg_cls, _fam_cls, implicit=False)
    PLANNERS[_IMPLICIT_PREFIX + _family] = PlannerSpec(_cfg_cls, _fam_cls, implicit=True)


def config_keys(name: str) -> list[str]:
    """Returns the config keys planner `name` accepts."""
    return [f.name for f in fields(_spec(name).config_cls)]


def _spec(name: str) -> PlannerSpec:
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose from {sorted(PLANNERS)}")
    return PLANNERS[name]


def build_planner(name: str, bins: int, base: Mapping[str, Any] | None = None,
                  **config: Any) -> Planner:
    """Builds planner `name` for n = bins maps.

    Args:
        name: one of `sorted(PLANNERS)`.
        bins: grid size n (recorded as `planner.bins`; the planners are fully convolutional).
        base: optional saved config (e.g. a checkpoint's `planner.config`); the keyword arguments
            override its keys (explicit arguments beat config).
        **config: config keys of the family (`config_keys(name)`), e.g. k, k_bwd, solver_fwd,
            solver_bwd, tol, hidden, l_q / l_h, kernel.

    Returns:
        The planner module (`name`, `bins`, `config` attributes).

    Raises:
        ValueError: unknown name, unknown config key (both list the valid ones), a value of the
            wrong type (names the key and the type), a bad value, or contract=False for an
            implicit planner (no fixed point guarantee).
    """
    spec = _spec(name)
    cfg = planner_config(name, bins, base, **config)
    return Planner(name, bins, spec.family_cls(cfg), cfg, implicit=spec.implicit)


def planner_config(name: str, bins: int, base: Mapping[str, Any] | None = None,
                   **config: Any) -> IterConfig:
    """The checked config of the planner `build_planner` would build (no module is built).

    Raises:
        ValueError: as build_planner.
    """
    spec = _spec(name)
    if not isinstance(bins, int) or isinstance(bins, bool) or bins < MIN_BINS:
        raise ValueError(f"bins must be an integer >= {MIN_BINS}, got {bins!r}")
    merged = {**(base or {}), **config}
    valid = config_keys(name)
    unknown = sorted(set(merged) - set(valid))
    if unknown:
        raise ValueError(f"unknown config key(s) {unknown} for planner {name!r}; choose from {valid}")
    check_field_types(spec.config_cls, merged, f"planner {name!r}")
    cfg = spec.config_cls(**merged)
    if spec.implicit and not getattr(cfg, "contract", True):
        # an implicit layer solves for a fixed point, which only the contraction guarantees
        raise ValueError(f"planner {name!r} needs contract=true: without it the step need not "
                         "have a fixed point (contract=false is for the unrolled "
                         f"{name.removeprefix(_IMPLICIT_PREFIX)!r})")
    return cfg


__all__ = ["PLANNERS", "Planner", "PlannerSpec", "build_planner", "config_keys", "planner_config"]
