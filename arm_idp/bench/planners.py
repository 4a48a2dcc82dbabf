"""Planner benchmark: ADP vs IDP training-step time, peak memory, solver iterations.

    python -m arm_idp.bench planners                          # 3 families, n 18 36, K 30 50 80
    python -m arm_idp.bench planners --families vin --bins 18 --ks 30 80 --repeats 2
    python -m arm_idp.bench planners --device cuda --json /tmp/planners.json
    python -m arm_idp.bench planners --modes IDP --tol 0      # IDP always runs K_fwd steps

For each family, n and K, the ADP planner (K_layer = K) and the IDP planner (K_fwd = K) take a
training step on random maps; what is timed, how memory is counted and the targets: docs/cli.md
(`bench planners`).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import accumulate, product
from typing import Any

import torch
import torch.nn.functional as F

from arm_idp.bench import parse_config, sync, timed_step, write_json
from arm_idp.config import git_commit, resolve_device, to_dict
from arm_idp.nets.planners import build_planner
from arm_idp.world.expert import MIN_BINS

_FAMILIES = ("vin", "symvin", "convgppn")
_MODES = {"ADP": "", "IDP": "id-"}  # mode -> planner name prefix
_OCCUPIED = 0.3          # Bernoulli probability of an occupied cell in the random maps
_MB = 1e6
_TARGET_K = 80           # the targets are stated at K = 80 ...
_BASE_K = 30             # ... and IDP backward at K_fwd = 80 against K_fwd = 30
_TARGET_TIME = 0.5       # IDP step <= 0.5x ADP step
_TARGET_MEMORY = 0.25    # IDP peak <= 0.25x ADP peak
_TARGET_BACKWARD = 1.15  # IDP backward(K=80) <= 1.15x backward(K=30), time and memory


@dataclass(frozen=True)
class BenchConfig:
    """What to benchmark."""

    device: str = field(default="auto", metadata={"help": "auto | cpu | cuda"})
    batch_size: int = field(default=32, metadata={"help": "maps per step"})
    families: tuple[str, ...] = field(default=_FAMILIES, metadata={"help": "planner families"})
    bins: tuple[int, ...] = field(default=(18, 36), metadata={"help": "grid sizes n"})
    ks: tuple[int, ...] = field(default=(30, 50, 80),
                                metadata={"help": "K (K_layer for ADP, K_fwd for IDP)"})
    modes: tuple[str, ...] = field(default=("ADP", "IDP"), metadata={"help": "ADP and/or IDP"})
    repeats: int = field(default=3, metadata={"help": "timed steps per configuration (best of)"})
    tol: float | None = field(default=None,
                              metadata={"help": "IDP forward tolerance (default: planner's)"})
    seed: int = field(default=0, metadata={"help": "seed of weights and maps"})
    warmup: int = field(default=1, metadata={"help": "untimed steps after the memory step"})
    threads: int = field(default=0,
                         metadata={"help": "torch intra-op threads (0: torch's default)"})


def _check(cfg: BenchConfig, parser: argparse.ArgumentParser) -> None:
    unknown = sorted(set(cfg.families) - set(_FAMILIES))
    if unknown:
        parser.error(f"unknown families {unknown}; choose from {list(_FAMILIES)}")
    if not cfg.modes or set(cfg.modes) - set(_MODES):
        parser.error(f"modes must be among {list(_MODES)}, got {list(cfg.modes)}")
    if cfg.threads < 0 or cfg.warmup < 0:
        parser.error(f"threads and warmup must be >= 0, got {cfg.threads}, {cfg.warmup}")
    if cfg.batch_size < 1 or cfg.repeats < 1:
        parser.error(f"batch-size and repeats must be >= 1, got {cfg.batch_size}, {cfg.repeats}")
    if any(n < MIN_BINS for n in cfg.bins) or any(k < 1 for k in cfg.ks):
        parser.error(
            f"bins must be >= {MIN_BINS} and ks >= 1, got {list(cfg.bins)}, {list(cfg.ks)}")


def _maps(batch: int, n: int, gen: torch.Generator, device: torch.device):
    occupancy = (torch.rand(batch, 1, n, n, generator=gen) < _OCCUPIED).float()
    goal = torch.zeros(batch, 1, n, n)
    cells = torch.randint(n * n, (batch,), generator=gen)
    goal.view(batch, -1)[torch.arange(batch), cells] = 1.0
    occupancy.view(batch, -1)[torch.arange(batch), cells] = 0.0
    labels = torch.randint(4, (batch, n, n), generator=gen)
    return occupancy.to(device), goal.to(device), labels.to(device)


def _memory_step(planner, loss, device) -> tuple[int, int]:
    """One untimed step (the first warm-up); returns (peak bytes, saved bytes), as the module
    docstring defines them. Saved storages are counted in the forward pass only: all are alive
    until the backward, so no address counts twice (the implicit backward's vjp graphs, freed one
    by one, would let the allocator reuse addresses)."""
    params = {p.untyped_storage().data_ptr() for p in planner.parameters()}
    storages: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        if storage.data_ptr() not in params:
            storages[storage.data_ptr()] = storage.nbytes()
        return t

    def step() -> None:
        planner.zero_grad(set_to_none=True)
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            value = loss()[0]
        value.backward()
        sync(device)

    if device.type == "cuda":
        sync(device)
        before = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        step()
        return torch.cuda.max_memory_allocated(device) - before, sum(storages.values())
    from torch.profiler import ProfilerActivity, profile

    with _without_profiler_chatter(), profile(activities=[ProfilerActivity.CPU],
                                               profile_memory=True) as prof:
        step()
    events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events()
                    if e.name() == "[memory]")
    peak = max(accumulate((nbytes for _, nbytes in events), initial=0))  # of the running sum
    return peak, sum(storages.values())


_PROFILER_CHATTER = ("USDT:", "STAGE:")  # kineto's own log lines, written by C++ to fd 2


@contextlib.contextmanager
def _without_profiler_chatter() -> Iterator[None]:
    """Drops the profiler's "USDT: ..." lines from stderr, keeps the rest: kineto writes them
    from C++ straight to fd 2 (no log level hides them), so fd 2 goes to a temporary file."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            kept = [line for line in tmp.read().decode(errors="replace").splitlines(True)
                    if not line.startswith(_PROFILER_CHATTER)]
            if kept:
                sys.stderr.write("".join(kept))
                sys.stderr.flush()


def _measure(cfg: BenchConfig, name: str, n: int, k: int, device: torch.device) -> dict[str, Any]:
    torch.manual_seed(cfg.seed)
    idp = name.startswith("id-")
    tol = {"tol": cfg.tol} if cfg.tol is not None and idp else {}
    planner = build_planner(name, n, k=k, **tol).to(device)
    gen = torch.Generator().manual_seed(cfg.seed)
    occupancy, goal, labels = _maps(cfg.batch_size, n, gen, device)

    def loss() -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        logits, info = planner(occupancy, goal)
        return F.cross_entropy(logits, labels), info

    peak, saved = _memory_step(planner, loss, device)  # also the warm-up
    for _ in range(cfg.warmup):
        timed_step(planner, loss, device)
    steps = [timed_step(planner, loss, device) for _ in range(cfg.repeats)]
    info = steps[-1][1]
    fwd_ms, bwd_ms, fwd_cpu, bwd_cpu = (1e3 * min(t) for t in zip(*(t for t, _ in steps)))
    return {
        "family": name.removeprefix("id-"), "planner": name, "mode": "IDP" if idp else "ADP",
        "n": n, "k": k, "batch_size": cfg.batch_size, "forward_ms": fwd_ms, "backward_ms": bwd_ms,
        "step_ms": fwd_ms + bwd_ms, "forward_cpu_ms": fwd_cpu, "backward_cpu_ms": bwd_cpu,
        "step_cpu_ms": fwd_cpu + bwd_cpu, "peak_mb": peak / _MB, "saved_mb": saved / _MB,
        "fwd_iters": info["fwd_iters"].float().mean().item(),
        "fwd_residual": info["fwd_residual"].max().item(),
        "bwd_iters": info["bwd_iters"].float().mean().item(),
        "bwd_residual": info["bwd_residual"].max().item(),
        "config": planner.config,
    }


_COLUMNS = (("family", "{:<9}"), ("n", "{:>3}"), ("k", "{:>3}"), ("mode", "{:<4}"),
            ("forward_ms", "{:>10.1f}"), ("backward_ms", "{:>11.1f}"), ("step_ms", "{:>9.1f}"),
            ("forward_cpu_ms", "{:>14.1f}"), ("backward_cpu_ms", "{:>15.1f}"),
            ("step_cpu_ms", "{:>11.1f}"), ("peak_mb", "{:>9.1f}"), ("saved_mb", "{:>9.1f}"),
            ("fwd_iters", "{:>9.1f}"), ("fwd_residual", "{:>12.2e}"), ("bwd_iters", "{:>9.1f}"),
            ("bwd_residual", "{:>12.2e}"))


def _print_table(rows: list[dict[str, Any]]) -> None:
    print(" ".join(f"{name:>{len(fmt.format(rows[0][name]))}}" if rows else name
                   for name, fmt in _COLUMNS))
    for row in rows:
        print(" ".join(fmt.format(row[name]) for name, fmt in _COLUMNS))


def _targets(rows: list[dict[str, Any]], clock: str) -> list[dict[str, Any]]:
    """The speed targets per (family, n) where the needed rows exist; times from `clock` columns."""
    step, bwd = ("step_cpu_ms", "backward_cpu_ms") if clock == "cpu" else ("step_ms", "backward_ms")
    index = {(r["family"], r["n"], r["k"], r["mode"]): r for r in rows}
    checks = []
    for family, n in sorted({(r["family"], r["n"]) for r in rows}):
        adp, idp, base = (index.get((family, n, k, mode)) for k, mode in
                          ((_TARGET_K, "ADP"), (_TARGET_K, "IDP"), (_BASE_K, "IDP")))
        found = []
        if adp and idp:
            found += [(f"IDP/ADP step time at K={_TARGET_K}", idp[step] / adp[step], _TARGET_TIME),
                      (f"IDP/ADP peak memory at K={_TARGET_K}", idp["peak_mb"] / adp["peak_mb"],
                       _TARGET_MEMORY)]
        if idp and base:
            found += [(f"IDP backward time K_fwd={_TARGET_K}/{_BASE_K}", idp[bwd] / base[bwd],
                       _TARGET_BACKWARD),
                      (f"IDP peak memory K_fwd={_TARGET_K}/{_BASE_K}",
                       idp["peak_mb"] / base["peak_mb"], _TARGET_BACKWARD)]
        checks += [{"family": family, "n": n, "check": check, "ratio": ratio, "target": target,
                    "met": ratio <= target} for check, ratio, target in found]
    return checks


def main(argv: list[str] | None = None) -> int:
    cfg, parser, args = parse_config("python -m arm_idp.bench planners", __doc__, BenchConfig,
                                     argv, check=_check)
    device = resolve_device(cfg.device)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    rows = []
    for family, n, k, mode in product(cfg.families, cfg.bins, cfg.ks, cfg.modes):
        name = _MODES[mode] + family
        rows.append(_measure(cfg, name, n, k, device))
        print(f"# {name} n={n} k={k}: {rows[-1]['step_ms']:.0f} ms, {rows[-1]['peak_mb']:.1f} MB",
              file=sys.stderr, flush=True)
    print(f"device {device}, batch {cfg.batch_size}, threads {torch.get_num_threads()}, "
          f"torch {torch.__version__}")
    _print_table(rows)
    clock = "wall" if device.type == "cuda" else "cpu"
    print("targets (IDP against ADP, and IDP backward at K_fwd 80 against 30), times from the "
          + ("wall clock (CUDA)" if clock == "wall" else
             "process CPU time, the work done, which other processes on a shared CPU do not "
             "inflate"))
    checks = _targets(rows, clock)
    for c in checks:
        print(f"{c['family']:<9} n={c['n']:<3} {c['check']:<38} {c['ratio']:6.3f} "
              f"(target <= {c['target']}) {'met' if c['met'] else 'NOT met'}")
    return write_json(parser, args.json, {
        "config": to_dict(cfg), "device": str(device), "git_commit": git_commit(),
        "torch": torch.__version__, "threads": torch.get_num_threads(), "rows": rows,
        "targets": checks})
