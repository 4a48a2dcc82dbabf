"""Planner benchmark: ADP vs IDP training-step time, peak memory, solver iterations.

    python -m arm_idp.bench planners                          # 3 families, n 18 36, K 30 50 80
    python -m arm_idp.bench planners --families vin --bins 18 --ks 30 80 --repeats 2
    python -m arm_idp.bench planners --device cuda --json /tmp/planners.json
    python -m arm_idp.bench planners --modes IDP --tol 0      # IDP always runs K_fwd steps

For each family, n and K, the ADP planner (K_layer = K) and the IDP planner (K_fwd = K) take one
training step on random maps (occupancy Bernoulli(0.3), one goal, random action labels, cross
entropy). Reported: the forward / backward solver iterations (mean over the batch) and residuals
(max over the batch), and forward and backward time, the best of --repeats (as timeit does: on a
shared machine interference only adds time), after an untimed step that measures memory and
--warmup more. Times come as wall-clock ms (`*_ms`; CUDA is synchronised around each) and as this
process's CPU time (`*_cpu_ms`, time.process_time over all its threads). On a shared CPU the wall
clock also measures the other processes; with --threads 1 the CPU time is the work done, and the
target ratios use it on CPU (wall-clock time on CUDA). The targets the implicit planners are held
to: at K = 80 an IDP step takes at most half the ADP step's time and a quarter of its peak memory,
and IDP's backward pass at K_fwd = 80 costs at most 1.15x its cost at K_fwd = 30 (time and memory:
the implicit backward does not grow with the forward iterations).

Memory, in the untimed warm-up step:
  peak_MB   CPU: the peak of the running sum of the CPU allocator's allocation/free events recorded
            by torch.profiler(profile_memory=True) over the step (forward + backward), i.e. the
            most bytes the step held at once beyond what was live before it (params, inputs).
            CUDA: torch.cuda.max_memory_allocated() during the step minus the bytes allocated
            before it.
  saved_MB  bytes autograd kept for backward (torch.autograd.graph.saved_tensors_hooks, distinct
            storages, parameters excluded): the part of memory that grows with K for ADP.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F

from arm_idp.bench import parse_config, write_json
from arm_idp.config import check_output, git_commit, resolve_device, to_dict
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
    ks: tuple[int, ...] = field(default=(30, 50, 80), metadata={"help": "K (K_layer for ADP, K_fwd for IDP)"})
    modes: tuple[str, ...] = field(default=("ADP", "IDP"), metadata={"help": "ADP and/or IDP"})
    repeats: int = field(default=3, metadata={"help": "timed steps per configuration (best of)"})
    tol: float | None = field(default=None, metadata={"help": "IDP forward tolerance (default: planner's)"})
    seed: int = field(default=0, metadata={"help": "seed of weights and maps"})
    warmup: int = field(default=1, metadata={"help": "untimed steps after the memory step"})
    threads: int = field(default=0, metadata={"help": "torch intra-op threads (0: torch's default)"})


def _parse_args(argv: list[str] | None
                ) -> tuple[BenchConfig, argparse.ArgumentParser, str | None]:
    cfg, parser, args = parse_config("python -m arm_idp.bench planners", __doc__, BenchConfig, argv)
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
    try:
        resolve_device(cfg.device)
    except ValueError as err:
        parser.error(str(err))
    if args.json:  # a read-only place fails now, not after the whole benchmark
        check_output(parser, args.json, force=True, flag="--json")
    return cfg, parser, args.json


def _maps(batch: int, n: int, gen: torch.Generator, device: torch.device):
    occupancy = (torch.rand(batch, 1, n, n, generator=gen) < _OCCUPIED).float()
    goal = torch.zeros(batch, 1, n, n)
    cells = torch.randint(n * n, (batch,), generator=gen)
    goal.view(batch, -1)[torch.arange(batch), cells] = 1.0
    occupancy.view(batch, -1)[torch.arange(batch), cells] = 0.0
    labels = torch.randint(4, (batch, n, n), generator=gen)
    return occupancy.to(device), goal.to(device), labels.to(device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _step(planner, occupancy, goal, labels, device) -> tuple[tuple[float, ...], dict[str, torch.Tensor]]:
    """One training step; returns ((forward, backward wall s, forward, backward CPU s), info)."""
    planner.zero_grad(set_to_none=True)
    _sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    logits, info = planner(occupancy, goal)
    loss = F.cross_entropy(logits, labels)
    _sync(device)
    t1, c1 = time.perf_counter(), time.process_time()
    loss.backward()
    _sync(device)
    t2, c2 = time.perf_counter(), time.process_time()
    return (t1 - t0, t2 - t1, c1 - c0, c2 - c1), info


def _memory_step(planner, occupancy, goal, labels, device) -> tuple[int, int]:
    """One untimed step (it doubles as the warm-up); returns (peak bytes, saved bytes).

    Peak: bytes allocated beyond those live before the step (see the module docstring). Saved:
    distinct non-parameter storages that autograd saves for backward in the forward pass (all
    alive until the backward, so no address is counted twice; the implicit backward's own vjp
    graphs, freed one by one, would let the allocator reuse addresses and blur the count).
    """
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
            loss = F.cross_entropy(planner(occupancy, goal)[0], labels)
        loss.backward()
        _sync(device)

    if device.type == "cuda":
        _sync(device)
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
    live = peak = 0
    for _, nbytes in events:
        live += nbytes
        peak = max(peak, live)
    return peak, sum(storages.values())


_PROFILER_CHATTER = ("USDT:", "STAGE:")  # kineto's own log lines, written by C++ to fd 2


@contextlib.contextmanager
def _without_profiler_chatter() -> Iterator[None]:
    """Drops the profiler's "USDT: ... profiler_start/stop" lines from stderr, keeps the rest.

    Kineto writes them from C++ straight to file descriptor 2 (no log level hides them), so fd 2
    is pointed at a temporary file for the profiled step and what is not chatter is copied back.
    """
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
    overrides: dict[str, Any] = {"k": k}
    if cfg.tol is not None and name.startswith("id-"):
        overrides["tol"] = cfg.tol
    planner = build_planner(name, n, **overrides).to(device)
    gen = torch.Generator().manual_seed(cfg.seed)
    occupancy, goal, labels = _maps(cfg.batch_size, n, gen, device)
    peak, saved = _memory_step(planner, occupancy, goal, labels, device)  # also the warm-up
    for _ in range(cfg.warmup):
        _step(planner, occupancy, goal, labels, device)
    times = []
    for _ in range(cfg.repeats):
        seconds, info = _step(planner, occupancy, goal, labels, device)
        times.append(seconds)
    fwd_ms, bwd_ms, fwd_cpu, bwd_cpu = (1e3 * min(t) for t in zip(*times))
    return {
        "family": name.removeprefix("id-"), "planner": name, "mode": "IDP" if name.startswith("id-") else "ADP",
        "n": n, "k": k, "batch_size": cfg.batch_size, "forward_ms": fwd_ms, "backward_ms": bwd_ms,
        "step_ms": fwd_ms + bwd_ms, "forward_cpu_ms": fwd_cpu, "backward_cpu_ms": bwd_cpu,
        "step_cpu_ms": fwd_cpu + bwd_cpu,
        "peak_mb": peak / _MB, "saved_mb": saved / _MB,
        "fwd_iters": info["fwd_iters"].float().mean().item(),
        "fwd_residual": info["fwd_residual"].max().item(),
        "bwd_iters": info["bwd_iters"].float().mean().item(),
        "bwd_residual": info["bwd_residual"].max().item(),
        "config": planner.config,
    }


_COLUMNS = (("family", "{:<9}"), ("n", "{:>3}"), ("k", "{:>3}"), ("mode", "{:<4}"),
            ("forward_ms", "{:>10.1f}"), ("backward_ms", "{:>11.1f}"), ("step_ms", "{:>9.1f}"),
            ("forward_cpu_ms", "{:>14.1f}"), ("backward_cpu_ms", "{:>15.1f}"),
            ("step_cpu_ms", "{:>11.1f}"),
            ("peak_mb", "{:>9.1f}"), ("saved_mb", "{:>9.1f}"), ("fwd_iters", "{:>9.1f}"),
            ("fwd_residual", "{:>12.2e}"), ("bwd_iters", "{:>9.1f}"), ("bwd_residual", "{:>12.2e}"))


def _print_table(rows: list[dict[str, Any]]) -> None:
    header = " ".join(f"{name:>{len(fmt.format(rows[0][name]))}}" if rows else name
                      for name, fmt in _COLUMNS)
    print(header)
    for row in rows:
        print(" ".join(fmt.format(row[name]) for name, fmt in _COLUMNS))


def _targets(rows: list[dict[str, Any]], clock: str) -> list[dict[str, Any]]:
    """The speed targets per (family, n) where the needed rows exist; times from `clock` columns."""
    step, bwd = ("step_cpu_ms", "backward_cpu_ms") if clock == "cpu" else ("step_ms", "backward_ms")
    index = {(r["family"], r["n"], r["k"], r["mode"]): r for r in rows}
    checks = []
    for family, n in sorted({(r["family"], r["n"]) for r in rows}):
        adp, idp = index.get((family, n, _TARGET_K, "ADP")), index.get((family, n, _TARGET_K, "IDP"))
        base = index.get((family, n, _BASE_K, "IDP"))
        if adp and idp:
            checks.append({"family": family, "n": n, "check": f"IDP/ADP step time at K={_TARGET_K}",
                           "ratio": idp[step] / adp[step], "target": _TARGET_TIME})
            checks.append({"family": family, "n": n, "check": f"IDP/ADP peak memory at K={_TARGET_K}",
                           "ratio": idp["peak_mb"] / adp["peak_mb"], "target": _TARGET_MEMORY})
        if idp and base:
            checks.append({"family": family, "n": n,
                           "check": f"IDP backward time K_fwd={_TARGET_K}/{_BASE_K}",
                           "ratio": idp[bwd] / base[bwd], "target": _TARGET_BACKWARD})
            checks.append({"family": family, "n": n,
                           "check": f"IDP peak memory K_fwd={_TARGET_K}/{_BASE_K}",
                           "ratio": idp["peak_mb"] / base["peak_mb"], "target": _TARGET_BACKWARD})
    for c in checks:
        c["met"] = c["ratio"] <= c["target"]
    return checks


def main(argv: list[str] | None = None) -> int:
    cfg, parser, json_path = _parse_args(argv)
    device = resolve_device(cfg.device)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    rows = []
    for family in cfg.families:
        for n in cfg.bins:
            for k in cfg.ks:
                for name in (_MODES[mode] + family for mode in cfg.modes):
                    row = _measure(cfg, name, n, k, device)
                    rows.append(row)
                    print(f"# {name} n={n} k={k}: {row['step_ms']:.0f} ms, {row['peak_mb']:.1f} MB",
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
    if json_path:
        doc = {"config": to_dict(cfg), "device": str(device), "git_commit": git_commit(),
               "torch": torch.__version__, "threads": torch.get_num_threads(),
               "rows": rows, "targets": checks}
        return write_json(parser, json_path, doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
