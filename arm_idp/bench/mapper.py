"""Mapper benchmark: forward and backward ms per batch, and parameters, per mapper and n.

    python -m arm_idp.bench mapper                            # every mapper, n 18 36, batch 32
    python -m arm_idp.bench mapper --mappers unet --bins 36 --threads 2
    python -m arm_idp.bench mapper --device cuda --json /tmp/mapper.json

Each mapper takes training steps (BCE against a random C-space) on random images of the default
size; times are the best of --repeats after --warmup untimed steps (interference only adds time),
as wall-clock ms (CUDA synchronised) and as this process's CPU time (all threads). One intra-op
thread unless --threads.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F

from arm_idp.bench import parse_config, timed_step, write_json
from arm_idp.config import git_commit, resolve_device, to_dict
from arm_idp.nets.mapper import IMAGE_SIZE, MAPPERS, build_mapper
from arm_idp.world.expert import MIN_BINS

_OCCUPIED = 0.1  # Bernoulli probability of an obstacle pixel / an occupied target cell


@dataclass(frozen=True)
class BenchConfig:
    """What to benchmark."""

    device: str = field(default="auto", metadata={"help": "auto | cpu | cuda"})
    batch_size: int = field(default=32, metadata={"help": "images per step"})
    mappers: tuple[str, ...] = field(default=tuple(sorted(MAPPERS)), metadata={"help": "mappers"})
    bins: tuple[int, ...] = field(default=(18, 36), metadata={"help": "C-space sizes n"})
    repeats: int = field(default=3, metadata={"help": "timed steps per configuration (best of)"})
    warmup: int = field(default=1, metadata={"help": "untimed steps first"})
    seed: int = field(default=0, metadata={"help": "seed of weights and inputs"})
    threads: int = field(default=1, metadata={"help": "torch intra-op threads (0: torch's)"})


def _check(cfg: BenchConfig, parser: argparse.ArgumentParser) -> None:
    unknown = sorted(set(cfg.mappers) - set(MAPPERS))
    if not cfg.mappers or unknown:
        parser.error(f"unknown mappers {unknown}; choose from {sorted(MAPPERS)}")
    if cfg.threads < 0 or cfg.warmup < 0:
        parser.error(f"threads and warmup must be >= 0, got {cfg.threads}, {cfg.warmup}")
    if cfg.batch_size < 1 or cfg.repeats < 1:
        parser.error(f"batch-size and repeats must be >= 1, got {cfg.batch_size}, {cfg.repeats}")
    if any(n < MIN_BINS for n in cfg.bins):
        parser.error(f"bins must be >= {MIN_BINS}, got {list(cfg.bins)}")


def measure(cfg: BenchConfig, name: str, n: int, device: torch.device) -> dict[str, Any]:
    """Returns one row {mapper, bins, params, fwd_ms, bwd_ms, fwd_cpu_ms, bwd_cpu_ms}."""
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    mapper = build_mapper(n, name).to(device).train()
    b, size = cfg.batch_size, IMAGE_SIZE
    image = (torch.rand(b, 1, size, size, generator=gen) < _OCCUPIED).float().to(device)
    target = (torch.rand(b, 1, n, n, generator=gen) < _OCCUPIED).float().to(device)

    def loss() -> tuple[torch.Tensor, None]:
        return F.binary_cross_entropy_with_logits(mapper(image), target), None

    for _ in range(cfg.warmup):
        timed_step(mapper, loss, device)
    times = [timed_step(mapper, loss, device)[0] for _ in range(cfg.repeats)]
    best = [min(t[i] for t in times) * 1e3 for i in range(4)]
    return {"mapper": name, "bins": n, "params": sum(p.numel() for p in mapper.parameters()),
            "fwd_ms": best[0], "bwd_ms": best[1], "fwd_cpu_ms": best[2], "bwd_cpu_ms": best[3]}


def main(argv: list[str] | None = None) -> int:
    cfg, parser, args = parse_config("python -m arm_idp.bench mapper", __doc__, BenchConfig, argv,
                                     check=_check)
    device = resolve_device(cfg.device)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    rows = [measure(cfg, name, n, device) for name in cfg.mappers for n in cfg.bins]
    print(f"device {device}, batch {cfg.batch_size}, image {IMAGE_SIZE}, "
          f"threads {torch.get_num_threads()}, torch {torch.__version__}")
    print(f"{'mapper':<10} {'n':>3} {'params':>10} {'fwd ms':>8} {'bwd ms':>8} "
          f"{'fwd cpu ms':>10} {'bwd cpu ms':>10}")
    for r in rows:
        print(f"{r['mapper']:<10} {r['bins']:>3} {r['params']:>10,} {r['fwd_ms']:>8.1f} "
              f"{r['bwd_ms']:>8.1f} {r['fwd_cpu_ms']:>10.1f} {r['bwd_cpu_ms']:>10.1f}")
    return write_json(parser, args.json, {
        "config": to_dict(cfg), "device": str(device), "commit": git_commit(),
        "torch": torch.__version__, "threads": torch.get_num_threads(), "rows": rows})
