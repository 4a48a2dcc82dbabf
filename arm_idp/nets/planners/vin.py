"""Value Iteration Network step on the torus (Tamar et al. 2016), with a contraction built in.

    h = relu(conv_k([occupancy, goal]))          # (B, hidden, n, n)   map encoder
    r = conv_1(h)                                # (B, 1, n, n)        reward
    Q(v) = conv_k(r) + conv_k(v; W_v)            # (B, l_q, n, n)      = conv over [r, v]
    v' = max_a Q_a(v)                            # (B, 1, n, n)        the step f(v, x)
    logits = conv_1(Q(v_final))                  # (B, 4, n, n)        policy

Fixed point (docs/spec.md §7): an undiscounted learned Bellman step need not have one. Each value filter
W_v,a is used as W_eff,a = γ W_v,a / max(1, ||W_v,a||_1) (`discount` γ < 1). For sup-norm
distances, |Q_a(v) - Q_a(u)| <= ||W_eff,a||_1 ||v - u||_∞ <= γ ||v - u||_∞, and a max over a of
γ-Lipschitz maps is γ-Lipschitz, so f(·, x) is a γ-contraction for any learned weights: a unique
fixed point exists, plain iteration converges to it from any start at rate γ^k, and the backward
system w = Jᵀw + g has ||Jᵀ||_1 <= γ, so it converges too. This reads as value iteration with
discount γ and a learned transition kernel constrained to absolute mass <= 1 (a true transition
kernel has mass exactly 1). ADP (`vin`) uses the same normalised step, so the two forms iterate one
recurrence. `contract=False` uses W_v as learned (the paper's unrolled VIN; `vin` and `symvin`
only: without the bound the implicit forms have no fixed point to solve for). The reward term is
computed once per forward (it does not change across iterations).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from arm_idp.nets.planners.common import (
    MAP_CHANNELS,
    N_ACTIONS,
    CircularConv2d,
    DiscountedConfig,
    ValueIterationFamily,
    cat_maps,
    check_width,
    value_filter,
)


@dataclass(frozen=True)
class VINConfig(DiscountedConfig):
    """VIN widths. hidden 150 and kernel 3 are the paper's; l_q is 32, not its 100 (Tamar et al.
    used 10 on grid worlds): each step streams a (B, l_q, n, n) Q through add, max and its
    backward, which dominates a CPU step, and 4 actions need few latent ones."""

    hidden: int = field(default=150, metadata={"help": "map encoder channels"})
    l_q: int = field(default=32, metadata={"help": "Q channels (latent actions)"})
    kernel: int = field(default=3, metadata={"help": "kernel size of the encoder and Q convs (odd)"})

    def __post_init__(self) -> None:
        super().__post_init__()
        check_width(self, "hidden", "l_q")


class VINFamily(ValueIterationFamily):
    """VIN's encoder, step and head; z is the value map v (B, 1, n, n)."""

    def __init__(self, cfg: VINConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = CircularConv2d(MAP_CHANNELS, cfg.hidden, cfg.kernel)
        self.reward = nn.Conv2d(cfg.hidden, 1, 1)
        self.q_reward = CircularConv2d(1, cfg.l_q, cfg.kernel)
        self.q_value = nn.Parameter(nn.init.kaiming_uniform_(
            torch.empty(cfg.l_q, 1, cfg.kernel, cfg.kernel), a=5 ** 0.5))
        self.policy = nn.Conv2d(cfg.l_q, N_ACTIONS, 1, bias=False)

    def encode(self, occupancy: Tensor, goal: Tensor) -> dict[str, Tensor]:
        h = self.encoder(cat_maps(occupancy, goal)).relu()            # (B, hidden, n, n)
        r = self.reward(h)                                             # (B, 1, n, n)
        return {"q_r": self.q_reward(r),                               # (B, l_q, n, n)
                "w_v": value_filter(self.q_value, self.cfg)}           # (l_q, 1, k, k)

    def head(self, v: Tensor, x: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        return self.policy(self.q(v, x)), v                            # (B, 4, n, n), (B, 1, n, n)

