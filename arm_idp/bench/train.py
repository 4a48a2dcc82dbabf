"""Training side by side: wall time per step of one training alone vs two at once.

    python -m arm_idp.bench train                       # id-vin, 18 bins, 1 thread each
    python -m arm_idp.bench train --threads 2 --steps 40 --json /tmp/side.json

Each training is a separate process running `arm_idp.learn.train_epoch` (the loop of
`python -m arm_idp.train`) on the same seeded synthetic workload (random C-spaces with BFS
labels), with --threads intra-op threads. One process runs alone, then --runs start together (a
start barrier lines up their timed steps). Reported: each one's median wall time per step, and the
ratio side by side / alone. With a free core per run it stays near 1, and at most about 2 wherever
the runs have a core each; threads that add up to more than the cores can make it 10x (each run's
intra-op threads wait for each other's). The alone time is measured under whatever else runs, so
read both numbers. With --threads above 1 the run alone at one thread is measured too: too many
threads also slow a run that is alone.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from arm_idp.bench import parse_config, write_json
from arm_idp.config import set_threads, to_dict, usable_cores
from arm_idp.world.expert import MIN_BINS

_OCCUPIED = 0.3  # Bernoulli probability of an occupied cell in the synthetic maps
_WARMUP_STEPS = 2


@dataclass(frozen=True)
class TrainBenchConfig:
    """What each of the side-by-side trainings runs."""

    planner: str = field(default="id-vin", metadata={"help": "planner name"})
    bins: int = field(default=18, metadata={"help": "grid size n"})
    k: int = field(default=30, metadata={"help": "K (steps, or most forward iterations)"})
    batch_size: int = field(default=32, metadata={"help": "maps per step"})
    steps: int = field(default=30, metadata={"help": "timed training steps per process"})
    threads: int = field(default=1, metadata={"help": "torch intra-op threads of each process"})
    runs: int = field(default=2, metadata={"help": "trainings started together"})
    seed: int = field(default=0, metadata={"help": "seed of weights and maps"})


def _check(cfg: TrainBenchConfig, parser: argparse.ArgumentParser) -> None:
    from arm_idp.nets.planners import PLANNERS  # local: --help needs no torch

    if cfg.planner not in PLANNERS:
        parser.error(f"unknown planner {cfg.planner!r}; choose from {sorted(PLANNERS)}")
    if cfg.bins < MIN_BINS:
        parser.error(f"--bins must be >= {MIN_BINS}, got {cfg.bins}")
    for name in ("k", "batch_size", "steps", "threads", "runs"):
        if getattr(cfg, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")


def _samples(cfg: TrainBenchConfig, count: int) -> list[dict[str, Any]]:
    """`count` random C-spaces with a free goal and their BFS labels, as ArmDataset samples."""
    import numpy as np
    import torch

    from arm_idp.world import expert

    rng = np.random.default_rng(cfg.seed)
    n, out = cfg.bins, []
    while len(out) < count:
        occ = (rng.random((n, n)) < _OCCUPIED).astype(np.uint8)
        free = np.argwhere(occ == 0)
        if len(free) < 2:
            continue
        goal = free[rng.integers(len(free))]
        dist, opt = expert.bfs(occ, tuple(goal))
        goal_map = np.zeros((1, n, n), np.float32)
        goal_map[0, goal[0], goal[1]] = 1.0
        out.append({"occupancy": torch.from_numpy(occ.astype(np.float32)[None]),
                    "goal_map": torch.from_numpy(goal_map),
                    "dist": torch.from_numpy(dist.astype(np.int64)),
                    "opt_actions": torch.from_numpy(opt.astype(np.int64))})
    return out


def _worker(cfg: TrainBenchConfig) -> int:
    """One training: warm up, wait for "go" on stdin, time each step, print JSON on stdout."""
    import torch
    from torch.utils.data import DataLoader

    from arm_idp.learn import Dist, TrainConfig, train_epoch
    from arm_idp.nets.planners import build_planner

    set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    tcfg = TrainConfig(planner=cfg.planner, bins=cfg.bins, k=cfg.k, batch_size=cfg.batch_size,
                       jac_weight=0.0, schedule="constant")  # a plain step: no penalty, one K
    planner = build_planner(cfg.planner, cfg.bins, k=cfg.k)
    optimizer = torch.optim.RMSprop(planner.parameters(), lr=tcfg.lr)
    data = _samples(cfg, cfg.batch_size * max(cfg.steps, _WARMUP_STEPS))
    d, b = Dist(), cfg.batch_size

    def steps(first: int, count: int) -> None:
        loader = DataLoader(data[first * b:(first + count) * b], batch_size=b)
        train_epoch(tcfg, "planner", 0, 0, planner, None, loader, optimizer, d, 1, progress=False)

    steps(0, _WARMUP_STEPS)
    print("ready", flush=True)
    sys.stdin.readline()  # the start barrier: every process is warm before any is timed
    times = []
    for i in range(cfg.steps):  # one step per call, so each step gets its own clock reading
        t0 = time.perf_counter()
        steps(i, 1)
        times.append(time.perf_counter() - t0)
    print(json.dumps({"step_s": times, "threads": torch.get_num_threads()}), flush=True)
    return 0


def _launch(cfg: TrainBenchConfig, count: int) -> list[dict[str, Any]]:
    """Starts `count` worker processes, lines up their timed steps, returns their results."""
    argv = [sys.executable, "-m", "arm_idp.bench", "train", "--worker",
            *(f"--{k.replace('_', '-')}={v}" for k, v in to_dict(cfg).items())]
    env = {**os.environ, "OMP_NUM_THREADS": str(cfg.threads)}
    procs = [subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                              env=env) for _ in range(count)]
    try:
        for p in procs:
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError("a benchmark worker failed before its timed steps")
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        results = [json.loads(p.stdout.readline()) for p in procs]
    finally:
        for p in procs:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    return results


def main(argv: list[str] | None = None) -> int:
    cfg, parser, args = parse_config(
        "python -m arm_idp.bench train", __doc__, TrainBenchConfig, argv, check=_check,
        json_help="write the result as JSON",
        extra=lambda p: p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS))
    if args.worker:
        return _worker(cfg)
    cores = usable_cores()
    print(f"{cfg.planner} n={cfg.bins} k={cfg.k} batch {cfg.batch_size}, {cfg.steps} steps, "
          f"{cfg.threads} thread(s) per run, {cores} usable cores, load average "
          f"{os.getloadavg()[0]:.2f}", flush=True)
    alone = statistics.median(_launch(cfg, 1)[0]["step_s"])
    together = [statistics.median(r["step_s"]) for r in _launch(cfg, cfg.runs)]
    ratio = max(together) / alone
    print(f"alone:        {1e3 * alone:8.1f} ms/step")
    for i, t in enumerate(together):
        print(f"side by side: {1e3 * t:8.1f} ms/step (run {i + 1} of {cfg.runs})")
    print(f"ratio (slowest side by side / alone): {ratio:.2f}x (target: at most about 2x)")
    single = None
    if cfg.threads != 1:  # oversubscribed threads also slow the run alone: compare with 1 thread
        single = statistics.median(_launch(dataclasses.replace(cfg, threads=1), 1)[0]["step_s"])
        print(f"alone at 1 thread: {1e3 * single:8.1f} ms/step; slowest side by side at "
              f"{cfg.threads} threads / that: {max(together) / single:.2f}x")
    return write_json(parser, args.json, {"config": to_dict(cfg), "cores": cores, "alone_s": alone,
                                          "together_s": together, "ratio": ratio,
                                          "alone_one_thread_s": single})
