"""ConvGPPN step: a convolutional GRU cell iterated to a fixed point (Lee et al. 2018; Kong 2022).

    e = relu(conv_k([occupancy, goal]))          # (B, hidden, n, n)   map features
    r = conv_1(e)                                # (B, 1, n, n)        reward
    x = [r, e]                                   # injected at every step
    z = σ(W_xz ⋆ x + W_hz ⋆ h)                   # update gate          (B, l_h, n, n)
    u = σ(W_xu ⋆ x + W_hu ⋆ h)                   # reset gate
    c = tanh(W_xc ⋆ x + W_hc ⋆ (u ⊙ h))          # candidate
    h' = (1 - z) ⊙ h + z ⊙ c                     # the step f(h, x)
    logits = conv_1(h_final)                     # (B, 4, n, n)

Every convolution, the gates' included, pads circularly (docs/spec.md §7; the reference code padded the
GRU with zeros). `convgppn` unrolls exactly this step k times and `id-convgppn` solves its fixed
point: one recurrence, one set of parameters. The x-side gate terms do not change across steps and
are computed once per forward. No norm bound is imposed; the recurrent filters start at
`recurrent_gain` times PyTorch's default init so that the step is contractive at initialisation
(tests/test_planners.py checks the forward solve converges within K_fwd on random maps). The value
map reported for figures is max_a logits_a (GPPN has no explicit value).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from arm_idp.nets.planners.common import (
    MAP_CHANNELS,
    N_ACTIONS,
    CircularConv2d,
    Family,
    IterConfig,
    cat_maps,
    check_width,
)

_GATES = 3         # update, reset, candidate


@dataclass(frozen=True)
class ConvGPPNConfig(IterConfig):
    """ConvGPPN widths and K. The paper's GPPN used l_h = 40 and a 150-channel encoder; the
    defaults are those of the fixed-point recipe (32 / 16, K 60: docs/studies/fixed-point.md), which reach
    99.8 % at 18 bins, smaller than the paper's and trainable on a 2-core CPU."""

    k: int = field(default=60, metadata={"help": "K_layer (ADP) or K_fwd (IDP): steps / max forward iterations"})
    hidden: int = field(default=32, metadata={"help": "map encoder channels"})
    l_h: int = field(default=16, metadata={"help": "ConvGRU hidden channels"})
    kernel: int = field(default=3, metadata={"help": "kernel size of every spatial conv (odd)"})
    recurrent_gain: float = field(default=0.5, metadata={"help": "init scale of the h-side GRU filters"})

    def __post_init__(self) -> None:
        super().__post_init__()
        check_width(self, "hidden", "l_h")
        if self.recurrent_gain <= 0.0:
            raise ValueError(f"recurrent_gain must be > 0, got {self.recurrent_gain}")


class ConvGPPNFamily(Family):
    """ConvGPPN's encoder, ConvGRU step and head; z is the hidden state h (B, l_h, n, n)."""

    def __init__(self, cfg: ConvGPPNConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = CircularConv2d(MAP_CHANNELS, cfg.hidden, cfg.kernel)
        self.reward = nn.Conv2d(cfg.hidden, 1, 1)
        self.gates_x = CircularConv2d(cfg.hidden + 1, _GATES * cfg.l_h, cfg.kernel)
        self.gates_h = CircularConv2d(cfg.l_h, 2 * cfg.l_h, cfg.kernel, bias=False)  # z, u
        self.cand_h = CircularConv2d(cfg.l_h, cfg.l_h, cfg.kernel, bias=False)       # c
        with torch.no_grad():
            self.gates_h.weight.mul_(cfg.recurrent_gain)
            self.cand_h.weight.mul_(cfg.recurrent_gain)
        self.policy = nn.Conv2d(cfg.l_h, N_ACTIONS, 1)

    def encode(self, occupancy: Tensor, goal: Tensor) -> Tensor:
        e = self.encoder(cat_maps(occupancy, goal)).relu()            # (B, hidden, n, n)
        r = self.reward(e)                                             # (B, 1, n, n)
        return self.gates_x(torch.cat([r, e], dim=1))                  # (B, 3·l_h, n, n)

    def init_state(self, x: Tensor) -> Tensor:
        return x.new_zeros(x.shape[0], self.cfg.l_h, *x.shape[2:])     # (B, l_h, n, n)

    def step(self, h: Tensor, x: Tensor) -> Tensor:
        x_z, x_u, x_c = x.chunk(_GATES, dim=1)                         # (B, l_h, n, n) each
        h_z, h_u = self.gates_h(h).chunk(2, dim=1)
        z = torch.sigmoid(x_z + h_z)
        u = torch.sigmoid(x_u + h_u)
        c = torch.tanh(x_c + self.cand_h(u * h))
        return h + z * (c - h)                                         # (1 - z) h + z c

    def head(self, h: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
        logits = self.policy(h)                                        # (B, 4, n, n)
        return logits, logits.max(dim=1, keepdim=True).values
