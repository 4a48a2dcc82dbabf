"""The process group and the random state: `Dist` (rank, world, device under torchrun; gloo on
CPU, nccl on CUDA), reductions and barriers, seeding, and `rng_state`, what a checkpoint carries
so that a resumed run draws exactly what the uninterrupted one would have."""

from __future__ import annotations

import os
import random
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from arm_idp.config import resolve_device


@dataclass
class Dist:
    """This process under torchrun: rank, world size, device (rank 0 writes the run)."""

    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_name: str) -> Dist:
    """This process from torchrun's WORLD_SIZE/RANK/LOCAL_RANK; under torchrun the group starts
    even for one process (what `make gpu-check` tests nccl with)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    device = resolve_device(device_name)
    if world <= 1 and "RANK" not in os.environ:  # a plain process
        return Dist(0, 1, device)
    rank = int(os.environ["RANK"])
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(rank, world, device)


def all_reduce(values: list[float], d: Dist, op: Any = None) -> list[float]:
    """Sums (or reduces with `op`) floats over every rank; with one process, the values as given."""
    if d.world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=d.device)
    dist.all_reduce(t, op=op or dist.ReduceOp.SUM)
    return t.tolist()


def barrier(d: Dist) -> None:
    """Waits for every rank (nothing to wait for with one process)."""
    if d.world > 1:
        dist.barrier()


def seed_all(seed: int) -> None:
    """Seeds python, numpy and torch."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """Every generator state (torch, numpy, python, cuda or None), as the checkpoint holds it."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restores a `rng_state()` dict; each state back on the host first (a checkpoint mapped to
    the GPU moves them there, and both `set_rng_state` calls reject that)."""
    torch.set_rng_state(state["torch"].cpu())
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
