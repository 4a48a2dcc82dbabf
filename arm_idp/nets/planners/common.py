"""What the three planner families share: circular convolution, the map input, the iteration
config, the value-iteration step of VIN and SymVIN, and the ADP/IDP wrapper `Planner` that runs a
family's weight-tied step either unrolled or as an implicit layer."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from arm_idp.nets.implicit import BACKWARD_MODES, implicit_solve, jacobian_penalty
from arm_idp.nets.implicit import solver_options as options_of
from arm_idp.nets.solvers import SOLVERS, STOPS
from arm_idp.world.expert import ACTIONS

N_ACTIONS = len(ACTIONS)  # docs/spec.md §4: N, W, S, E (the action table's home: world.expert)
MAP_CHANNELS = 2  # the planner input [occupancy, goal]
_EPS = 1e-12  # guards a relative change of an all-zero state
# On a CPU a step over more cells (samples x n x n) than this runs in chunks: at 72 bins a batch
# of 64 costs up to 1.5x more per sample than chunks of 8 (`python -m arm_idp.bench stop`)
_CHUNK_CELLS = 8 * 72 * 72
# solver option -> IterConfig field that holds it (plus "_bwd" for the backward solve)
SOLVER_FIELDS = {"damping": "damping", "check_every": "check_every", "m": "anderson_m",
                 "lam": "anderson_lam"}
SHARED_SOLVER_FIELDS = {"stop": "stop"}  # one field for both solves


def cat_maps(occupancy: Tensor, goal: Tensor) -> Tensor:
    """(B, MAP_CHANNELS = 2, n, n) = [occupancy, goal] in the occupancy's dtype."""
    return torch.cat([occupancy, goal.to(occupancy.dtype)], dim=1)


def circular_conv2d(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """2D cross-correlation on the torus: circular padding, odd square kernel, 'same' size.

    Args:
        x: (B, C_in, n, n).
        weight: (C_out, C_in, k, k), k odd.
        bias: (C_out,) or None.

    Returns:
        (B, C_out, n, n).
    """
    pad = weight.shape[-1] // 2
    if pad:
        x = F.pad(x, (pad, pad, pad, pad), mode="circular")
    return F.conv2d(x, weight, bias)


class CircularConv2d(nn.Conv2d):
    """nn.Conv2d with circular padding and 'same' output size (odd kernel)."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, bias: bool = True):
        if kernel % 2 != 1:
            raise ValueError(f"kernel must be odd, got {kernel}")
        super().__init__(in_channels, out_channels, kernel, padding=kernel // 2,
                         padding_mode="circular", bias=bias)


def l1_contract(weight: Tensor, gamma: float) -> Tensor:
    """Scales each output filter to L1 norm <= gamma: γ W / max(1, ||W_a||_1).

    With the max over output channels that follows (VIN's v = max_a Q_a), the step is then a
    γ-contraction in the sup norm, whatever the learned weights (see vin.py).

    Args:
        weight: (C_out, ...) filter bank.
        gamma: discount in (0, 1).

    Returns:
        weight's shape, each output filter's absolute sum <= gamma.
    """
    norm = weight.abs().flatten(1).sum(dim=1).clamp_min(1.0)  # (C_out,)
    return gamma * weight / norm.view(-1, *([1] * (weight.dim() - 1)))


def _check_number(cfg: Any, name: str, low: float, high: float = math.inf, *,
                  integer: bool = False, open_low: bool = False) -> None:
    """Raises ValueError unless cfg.<name> is a finite number >= low (> low) and <= high."""
    value = getattr(cfg, name)
    kinds = (int,) if integer else (int, float)
    ok = isinstance(value, kinds) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if open_low else value >= low) and value <= high
    if not ok:
        kind = "an integer" if integer else "a number"
        span = (f"{'>' if open_low else '>='} {low}" if high == math.inf
                else f"in {'(' if open_low else '['}{low}, {high}]")
        raise ValueError(f"{name} must be {kind} {span}, got {value!r}")


@dataclass(frozen=True)
class IterConfig:
    """Iteration options every family shares (ADP uses k only; IDP all of them).

    The forward and the backward solve each have their own solver options (torchdeq's f_/b_
    split): `damping`, `check_every`, `anderson_m`, `anderson_lam` for the forward solve and the
    same names with `_bwd` for the backward one, as `k`/`k_bwd` and `tol`/`tol_bwd` already were.
    """

    k: int = field(default=50, metadata={"help": "K_layer (ADP) or K_fwd (IDP): steps / max forward iterations"})
    k_bwd: int = field(default=15, metadata={"help": "K_bwd: max backward solver iterations (IDP)"})
    solver_fwd: str = field(default="fixed-point", metadata={"help": f"forward solver {sorted(SOLVERS)}"})
    solver_bwd: str = field(default="anderson", metadata={"help": f"backward solver {sorted(SOLVERS)}"})
    tol: float = field(default=1e-3, metadata={"help": "forward relative residual tolerance (IDP)"})
    tol_bwd: float = field(default=1e-4, metadata={"help": "backward relative residual tolerance (IDP)"})
    damping: float = field(default=1.0, metadata={"help": "forward damping β in (0, 1]"})
    damping_bwd: float = field(default=1.0, metadata={"help": "backward damping β in (0, 1]"})
    anderson_m: int = field(default=5, metadata={"help": "forward Anderson history m"})
    anderson_m_bwd: int = field(default=5, metadata={"help": "backward Anderson history m"})
    anderson_lam: float = field(default=1e-4, metadata={"help": "forward Anderson ridge λ (relative)"})
    anderson_lam_bwd: float = field(default=1e-4, metadata={"help": "backward Anderson ridge λ"})
    check_every: int = field(default=5, metadata={"help": "forward host check period (0: never)"})
    check_every_bwd: int = field(default=5, metadata={"help": "backward host check period (0: never)"})
    stop: str = field(default="sample", metadata={
        "help": f"{list(STOPS)}: each sample's solves stop at its own tolerance, or the batch's "
                "once every sample met it (the older rule, for comparisons)"})
    backward: str = field(default="ift", metadata={"help": f"IDP gradient {list(BACKWARD_MODES)}"})
    jac_samples: int = field(default=0, metadata={
        "help": "Hutchinson probes for info['jac_penalty'] at z* (IDP; 0: off; --jac-weight)"})
    init_noise: float = field(default=0.0, metadata={
        "help": "in training, start each iteration from z0 + this std of Gaussian noise (path "
                "independence, Anil et al. 2022; 0: off)"})

    def __post_init__(self) -> None:
        # every value is checked here, at build time: a bad one must not wait for the first
        # forward (after `train` has created its run directory)
        _check_number(self, "k", 1, integer=True)
        if not isinstance(self.k_bwd, int) or isinstance(self.k_bwd, bool) or self.k_bwd < 1:
            raise ValueError(f"k_bwd must be >= 1, got {self.k_bwd} (backward='one-step' skips the solve)")
        for key in ("solver_fwd", "solver_bwd"):
            if getattr(self, key) not in SOLVERS:
                raise ValueError(f"unknown {key} {getattr(self, key)!r}; choose from {sorted(SOLVERS)}")
        if self.stop not in STOPS:
            raise ValueError(f"unknown stop {self.stop!r}; choose from {list(STOPS)}")
        if self.backward not in BACKWARD_MODES:
            raise ValueError(f"unknown backward {self.backward!r}; choose from {list(BACKWARD_MODES)}")
        for suffix in ("", "_bwd"):
            _check_number(self, "tol" + suffix, 0.0)
            _check_number(self, "damping" + suffix, 0.0, 1.0, open_low=True)
            _check_number(self, "anderson_m" + suffix, 1, integer=True)
            _check_number(self, "anderson_lam" + suffix, 0.0)
            _check_number(self, "check_every" + suffix, 0, integer=True)
        _check_number(self, "jac_samples", 0, integer=True)
        _check_number(self, "init_noise", 0.0)

    def solver_options(self, suffix: str) -> dict[str, Any]:
        """Solver options of the forward (suffix "") or backward ("_bwd") solve: only those its
        solver takes (fixed-point has no m, lam), as `solver_call` rejects any other."""
        solver = self.solver_bwd if suffix == "_bwd" else self.solver_fwd
        options = {key: getattr(self, name + suffix) for key, name in SOLVER_FIELDS.items()
                   if key in options_of(solver)}
        return options | {key: getattr(self, name) for key, name in SHARED_SOLVER_FIELDS.items()}


@dataclass(frozen=True)
class DiscountedConfig(IterConfig):
    """Iteration options plus the discount that makes the value step a contraction (VIN, SymVIN).

    `contract` off uses the value filter as learned (no normalisation, no discount), as the
    paper's unrolled baselines did; the step then need not have a fixed point, so only the
    unrolled forms accept it (`build_planner` refuses it for the implicit ones).
    """

    discount: float = field(default=0.9, metadata={"help": "γ: each value filter's L1 norm is <= γ"})
    contract: bool = field(default=True, metadata={
        "help": "value filter scaled to γ W / max(1, ||W||_1) (off: as learned; unrolled only)"})

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.discount < 1.0:
            raise ValueError(f"discount must be in (0, 1), got {self.discount}")


def value_filter(weight: Tensor, cfg: DiscountedConfig) -> Tensor:
    """The value filter the step uses: L1-contracted by γ (`l1_contract`), or as learned when
    cfg.contract is off."""
    return l1_contract(weight, cfg.discount) if cfg.contract else weight


def check_width(cfg: Any, *names: str) -> None:
    """Raises ValueError unless cfg.kernel is odd and every named width is >= 1."""
    if cfg.kernel < 1 or cfg.kernel % 2 != 1:
        raise ValueError(f"kernel must be odd and >= 1, got {cfg.kernel}")
    for name in names:
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")


class Family(nn.Module):
    """Interface of a planner family: encode the map once, iterate a weight-tied step, read out.

    Subclasses define `encode(occupancy, goal) -> x` (whatever the step needs, computed once),
    `init_state(x) -> z0`, `step(z, x) -> z` and `head(z, x) -> (logits (B,4,n,n), values
    (B,1,n,n))`; `select(x, rows)` is x of the samples `rows` (indices or a slice) alone, so that
    a solve computes only the samples still iterating (x a (B, ...) tensor unless overridden).
    """

    def encode(self, occupancy: Tensor, goal: Tensor) -> Any:
        raise NotImplementedError

    def select(self, x: Any, rows: Tensor | slice) -> Any:
        return x[rows]

    def init_state(self, x: Any) -> Tensor:
        raise NotImplementedError

    def step(self, z: Tensor, x: Any) -> Tensor:
        raise NotImplementedError

    def head(self, z: Tensor, x: Any) -> tuple[Tensor, Tensor]:
        raise NotImplementedError


class ValueIterationFamily(Family):
    """The value-iteration step VIN and SymVIN share; z is the value map v (B, 1, n, n).

    `encode` must return {"q_r": (B, C_q, n, n) reward term, "w_v": (C_q, 1, k, k) value filters
    (already passed through `value_filter`)}; Q(v) = q_r + W_v ⋆ v and the step is
    v' = max over Q's channels.
    """

    def init_state(self, x: dict[str, Tensor]) -> Tensor:
        q_r = x["q_r"]
        return q_r.new_zeros(q_r.shape[0], 1, *q_r.shape[2:])          # (B, 1, n, n)

    def select(self, x: dict[str, Tensor], rows: Tensor | slice) -> dict[str, Tensor]:
        return {"q_r": x["q_r"][rows], "w_v": x["w_v"]}                # filters are shared

    def q(self, v: Tensor, x: dict[str, Tensor]) -> Tensor:
        return x["q_r"] + circular_conv2d(v, x["w_v"])                 # (B, C_q, n, n)

    def step(self, v: Tensor, x: dict[str, Tensor]) -> Tensor:
        # max (not amax): its backward keeps only the argmax indices, not Q
        return self.q(v, x).max(dim=1, keepdim=True).values            # (B, 1, n, n)


class Planner(nn.Module):
    """A family's step run as ADP (unrolled k times, full autograd) or IDP (implicit layer).

    Both forms iterate the very same `family.step` from the same `family.init_state`, share all
    parameters (a state_dict moves between `vin` and `id-vin`), and read out with the same head.

    Call: `logits, info = planner(occupancy, goal_map)`:
        occupancy: (B, 1, n, n) float in [0, 1], 1 = occupied, axis 2 = θ1.
        goal_map: (B, 1, n, n) one-hot goal.
        logits: (B, 4, n, n), actions N, W, S, E (docs/spec.md §4).
        info: "fwd_iters" (B,) int64, "fwd_residual" (B,), "bwd_iters" (B,) int64,
            "bwd_residual" (B,), "values" (B, 1, n, n) detached, and "jac_penalty" (B,) when
            config jac_samples > 0 and a graph is built. IDP adds "fwd_converged" and
            "bwd_converged" (B,) bool: the solve's residual fell below tol / tol_bwd. For IDP the
            bwd tensors hold -1 / NaN / False until `loss.backward()` runs and are then
            overwritten in place: read the same info["bwd_iters"] object after backward. For ADP
            fwd_iters = k, fwd_residual is the last step's relative change, bwd_iters = k (exact
            backprop through k steps) and bwd_residual = 0; ADP has no tolerance, hence no
            *_converged.
    """

    def __init__(self, name: str, bins: int, family: Family, config: Any, implicit: bool):
        super().__init__()
        self.name, self.bins, self.implicit = name, bins, implicit
        self.family = family
        self._cfg = config

    @property
    def config(self) -> dict[str, Any]:
        """JSON-able config: build_planner(self.name, self.bins, **self.config) rebuilds it."""
        return dataclasses.asdict(self._cfg)

    def set_k(self, k: int) -> None:
        """Sets K (ADP steps, IDP's most forward iterations): a training schedule's phases."""
        if k < 1:
            raise ValueError(f"K must be >= 1, got {k}")
        self._cfg = dataclasses.replace(self._cfg, k=int(k))

    def forward(self, occupancy: Tensor, goal: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        _check_maps(occupancy, goal)
        cfg = self._cfg
        x = self.family.encode(occupancy, goal)
        z0 = self.family.init_state(x)
        if self.training and cfg.init_noise > 0:  # a fixed point that forgets where it started
            z0 = z0 + cfg.init_noise * torch.randn_like(z0)
        info: dict[str, Tensor] = {}
        if self.implicit:
            res = implicit_solve(self._step_on(x), z0, solver_fwd=cfg.solver_fwd,
                                 solver_bwd=cfg.solver_bwd, max_iter=cfg.k, max_iter_bwd=cfg.k_bwd,
                                 tol=cfg.tol, tol_bwd=cfg.tol_bwd, backward=cfg.backward,
                                 options=cfg.solver_options(""),
                                 options_bwd=cfg.solver_options("_bwd"),
                                 restrict=lambda rows: self._step_on(self.family.select(x, rows)))
            z = res.z
            info.update(fwd_iters=res.fwd.iterations, fwd_residual=res.fwd.residual,
                        fwd_converged=res.fwd.converged, bwd_iters=res.bwd.iterations,
                        bwd_residual=res.bwd.residual, bwd_converged=res.bwd.converged)
            if cfg.jac_samples > 0 and res.z_in is not None:
                info["jac_penalty"] = jacobian_penalty(res.z_out, res.z_in, samples=cfg.jac_samples)
        else:
            z, z_prev = z0, z0
            for _ in range(cfg.k):
                z_prev, z = z, self.family.step(z, x)
            batch = z.shape[0]
            with torch.no_grad():
                change = (z - z_prev).reshape(batch, -1).norm(dim=1)
                residual = change / (z.reshape(batch, -1).norm(dim=1) + _EPS)
            k = torch.full((batch,), cfg.k, dtype=torch.int64, device=z.device)
            info.update(fwd_iters=k, fwd_residual=residual, bwd_iters=k.clone(),
                        bwd_residual=torch.zeros_like(residual))
        logits, values = self.family.head(z, x)
        info["values"] = values.detach()
        return logits, info

    def _step_on(self, x: Any) -> Callable[[Tensor], Tensor]:
        """The step on encode's output x, in chunks of at most _CHUNK_CELLS cells on a CPU."""
        family = self.family

        def step(z: Tensor) -> Tensor:
            per = max(1, _CHUNK_CELLS // z[0, 0].numel())
            if z.device.type != "cpu" or z.shape[0] <= per:
                return family.step(z, x)
            return torch.cat([family.step(z[i:i + per], family.select(x, slice(i, i + per)))
                              for i in range(0, z.shape[0], per)])
        return step


def _check_maps(occupancy: Tensor, goal: Tensor) -> None:
    """Square maps, one channel (any n: the planners are fully convolutional on the torus)."""
    shape = tuple(occupancy.shape)
    if occupancy.dim() != 4 or shape[1] != 1 or shape[2] != shape[3]:
        raise ValueError(f"occupancy must be (B, 1, n, n), got {shape}")
    if tuple(goal.shape) != tuple(occupancy.shape):
        raise ValueError(f"goal_map must match occupancy {tuple(occupancy.shape)}, got {tuple(goal.shape)}")
