"""SymVIN step (Zhao et al. 2022): VIN with D4-equivariant group convolutions, hand-written.

D4 (rotations by 90° and flips) acts on the n x n torus by permuting cells. Element g = (r, s),
r = g % 4 quarter turns, s = g // 4 flips, acts on an array as `transform(a, g)`: flip the last
axis when s, then rot90 r times over the last two axes. Fields of the regular representation have
8 channels per field (field-major: channel c*8 + g), and h acts on them by
(h·F)(·, g) = T_h F(·, h⁻¹g). A group convolution is one conv2d whose filter bank is built from a
base filter ψ: for output group channel g the filter is T_g ψ with its input group axis permuted by
g⁻¹ (`GroupConv`); the lifting layer from trivial (scalar) inputs uses T_g ψ (`LiftConv`). Both use
circular padding, so they commute with the group action on the torus (odd kernels keep the centre).

    h = relu(lift([occupancy, goal]))            # (B, 8·hidden, n, n)   trivial -> regular
    r = gconv_1(h)                               # (B, 8, n, n)          one regular field
    Q(v) = gconv_k(r) + lift_k(v; W_v)           # (B, 8·l_q, n, n)
    v' = max over all Q channels                 # (B, 1, n, n)          invariant: v is trivial
    P = gconv_1(Q(v_final))                      # (B, 8, n, n)          one regular field
    logits_a = Σ_{g : g·N = a} P_g               # (B, 4, n, n)          equivariant policy head

The head pools the regular field over the cosets of the stabiliser of action N, so transforming
the maps by g transforms the logits by T_g and permutes the actions by σ_g (`action_permutation`),
the displacement of each action rotated/flipped by g. The value filters are L1-normalised as in
VIN (vin.py): the step is a γ-contraction, so ID-SymVIN's fixed point exists (`contract=False`:
as learned, unrolled `symvin` only).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import torch
from torch import Tensor, nn

from arm_idp.nets.planners.common import (
    MAP_CHANNELS,
    N_ACTIONS,
    DiscountedConfig,
    ValueIterationFamily,
    cat_maps,
    check_width,
    circular_conv2d,
    value_filter,
)
from arm_idp.world.expert import ACTION_DELTAS

ORDER = 8  # |D4|
_ROTATIONS = 4
_REFERENCE_ACTION = 0  # N: the policy head pools over the cosets of its stabiliser


def transform(a: Tensor, g: int) -> Tensor:
    """Applies D4 element g (0..7) to the last two (square) axes: flip if g >= 4, then rot90."""
    if g >= _ROTATIONS:
        a = a.flip(-1)
    return torch.rot90(a, g % _ROTATIONS, dims=(-2, -1))


@lru_cache(maxsize=None)
def group_tables() -> tuple[tuple[tuple[int, ...], ...], tuple[int, ...]]:
    """Returns (compose, inverse): T_compose[g][h] = T_g ∘ T_h, and T_inverse[g] = T_g⁻¹."""
    probe = torch.arange(9.0).reshape(3, 3)
    images = [transform(probe, g) for g in range(ORDER)]

    def find(a: Tensor) -> int:
        return next(e for e in range(ORDER) if torch.equal(images[e], a))

    compose = tuple(tuple(find(transform(transform(probe, h), g)) for h in range(ORDER))
                    for g in range(ORDER))
    inverse = tuple(next(h for h in range(ORDER) if compose[g][h] == 0) for g in range(ORDER))
    return compose, inverse


@lru_cache(maxsize=None)
def action_permutation() -> tuple[tuple[int, ...], ...]:
    """σ[g][a]: the action whose displacement is action a's, transformed by g."""
    deltas = [tuple(d) for d in ACTION_DELTAS.tolist()]  # (dθ1, dθ2) per action, docs/spec.md §4
    perm = []
    for g in range(ORDER):
        row = []
        for di, dj in deltas:
            probe = torch.zeros(3, 3)
            probe[1 + di, 1 + dj] = 1.0
            i, j = divmod(int(transform(probe, g).argmax()), 3)
            row.append(deltas.index((i - 1, j - 1)))
        perm.append(tuple(row))
    return tuple(perm)


class LiftConv(nn.Module):
    """Trivial -> regular group conv: c_in scalar channels to c_out regular fields (8·c_out)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, bias: bool = True):
        super().__init__()
        self.weight = nn.Parameter(nn.init.kaiming_uniform_(
            torch.empty(c_out, c_in, kernel, kernel), a=5 ** 0.5))
        bound = (c_in * kernel * kernel) ** -0.5
        self.bias = nn.Parameter(torch.empty(c_out).uniform_(-bound, bound)) if bias else None

    def expanded(self, weight: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """Returns the conv2d filter bank (8·c_out, c_in, k, k) and bias (8·c_out,)."""
        psi = self.weight if weight is None else weight
        bank = torch.stack([transform(psi, g) for g in range(ORDER)], dim=1)  # (c_out, 8, c_in, k, k)
        bias = None if self.bias is None else self.bias.repeat_interleave(ORDER)
        return bank.flatten(0, 1), bias

    def forward(self, x: Tensor) -> Tensor:
        return circular_conv2d(x, *self.expanded())


class GroupConv(nn.Module):
    """Regular -> regular group conv: c_in regular fields to c_out regular fields."""

    def __init__(self, c_in: int, c_out: int, kernel: int, bias: bool = True):
        super().__init__()
        self.weight = nn.Parameter(nn.init.kaiming_uniform_(
            torch.empty(c_out, c_in, ORDER, kernel, kernel), a=5 ** 0.5))
        bound = (c_in * ORDER * kernel * kernel) ** -0.5
        self.bias = nn.Parameter(torch.empty(c_out).uniform_(-bound, bound)) if bias else None

    def expanded(self) -> tuple[Tensor, Tensor | None]:
        """Returns the conv2d filter bank (8·c_out, 8·c_in, k, k) and bias (8·c_out,)."""
        compose, inverse = group_tables()
        banks = []
        for g in range(ORDER):  # output group channel g: T_g ψ(g⁻¹ g')
            index = [compose[inverse[g]][h] for h in range(ORDER)]
            banks.append(transform(self.weight[:, :, index], g))       # (c_out, c_in, 8, k, k)
        bank = torch.stack(banks, dim=1)                               # (c_out, 8, c_in, 8, k, k)
        c_out, _, c_in = bank.shape[:3]
        bias = None if self.bias is None else self.bias.repeat_interleave(ORDER)
        return bank.reshape(c_out * ORDER, c_in * ORDER, *bank.shape[-2:]), bias

    def forward(self, x: Tensor) -> Tensor:
        return circular_conv2d(x, *self.expanded())


def _coset_pooling() -> Tensor:
    """(4, 8) 0/1 matrix: row a marks the group elements g with σ_g(N) = a."""
    sigma = action_permutation()
    pool = torch.zeros(N_ACTIONS, ORDER)
    for g in range(ORDER):
        pool[sigma[g][_REFERENCE_ACTION], g] = 1.0
    return pool


@dataclass(frozen=True)
class SymVINConfig(DiscountedConfig):
    """SymVIN widths, counted in regular fields (8 channels each). The paper used 150 trivial
    encoder channels and 100 regular Q fields (800 channels); the defaults here are smaller
    (16 regular encoder fields = 128 channels, 8 regular Q fields = 64 channels) to keep it
    trainable on a 2-core CPU."""

    hidden: int = field(default=16, metadata={"help": "map encoder regular fields (x8 channels)"})
    l_q: int = field(default=8, metadata={"help": "Q regular fields (x8 channels)"})
    kernel: int = field(default=3, metadata={"help": "kernel size of the encoder and Q convs (odd)"})

    def __post_init__(self) -> None:
        super().__post_init__()
        check_width(self, "hidden", "l_q")


class SymVINFamily(ValueIterationFamily):
    """SymVIN's encoder, step and head; z is the (trivial) value map v (B, 1, n, n)."""

    def __init__(self, cfg: SymVINConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = LiftConv(MAP_CHANNELS, cfg.hidden, cfg.kernel)
        self.reward = GroupConv(cfg.hidden, 1, 1)
        self.q_reward = GroupConv(1, cfg.l_q, cfg.kernel)
        self.q_value = LiftConv(1, cfg.l_q, cfg.kernel, bias=False)
        self.policy = GroupConv(cfg.l_q, 1, 1, bias=False)
        self.register_buffer("pool", _coset_pooling(), persistent=False)

    def encode(self, occupancy: Tensor, goal: Tensor) -> dict[str, Tensor]:
        h = self.encoder(cat_maps(occupancy, goal)).relu()            # (B, 8·hidden, n, n)
        r = self.reward(h)                                             # (B, 8, n, n)
        w_v, _ = self.q_value.expanded(value_filter(self.q_value.weight, self.cfg))
        return {"q_r": self.q_reward(r), "w_v": w_v}                   # (B, 8·l_q, n, n), (8·l_q, 1, k, k)

    def head(self, v: Tensor, x: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        p = self.policy(self.q(v, x))                                  # (B, 8, n, n)
        logits = torch.einsum("ag,bgij->baij", self.pool.to(p.dtype), p)  # (B, 4, n, n)
        return logits, v
