"""Per-sample against batch-wise stopping of the forward solve, in evaluation and training.

    python -m arm_idp.bench stop                                  # the default runs, 18/36/72 bins
    python -m arm_idp.bench stop --runs results/fixed-point/i16-n18-k120 --bins 18 --k-factor 4
    python -m arm_idp.bench stop --bins 72 --limit 64 --epoch-scenes 0 --json /tmp/stop.json

Both stopping rules plan the same scenes with the same weights, batch and threads, then train one
epoch of the first run each; what is reported: docs/cli.md (`bench stop`).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from arm_idp.bench import parse_config, sync, write_json
from arm_idp.config import git_commit, resolve_device, set_threads, to_dict

_RUNS = ("results/fixed-point/i16-n18-k120", "results/fixed-point/i15-n18-id-vin",
         "results/fixed-point/i15-n18-id-symvin", "results/fixed-point/i18-n18-up4")
_RULES = ("batch", "sample")


@dataclass(frozen=True)
class StopBenchConfig:
    """What to plan and train under both stopping rules."""

    runs: tuple[str, ...] = field(default=_RUNS,
                                  metadata={"help": "run folders of implicit planners"})
    bins: tuple[int, ...] = field(default=(18, 36, 72), metadata={"help": "grid sizes n"})
    k_factor: float = field(default=1.0, metadata={
        "help": "K = the trained K x bins / trained bins x this (4: the fixed-point check)"})
    data: str = field(default="data/fresh-18-36-72.h5", metadata={"help": "test scenes to plan"})
    limit: int = field(default=128, metadata={"help": "test scenes per row"})
    batch_size: int = field(default=64, metadata={"help": "evaluation batch (evaluate's default)"})
    train_data: str = field(default="data/arm2dof.h5", metadata={"help": "training scenes"})
    epoch_scenes: int = field(default=640, metadata={
        "help": "training scenes in the timed epoch (0: no training rows)"})
    device: str = field(default="auto", metadata={"help": "auto | cpu | cuda"})
    threads: int = field(default=1, metadata={"help": "torch intra-op threads"})
    seed: int = field(default=0, metadata={"help": "seed of the training epoch"})


def _check(cfg: StopBenchConfig, parser: argparse.ArgumentParser) -> None:
    if cfg.limit < 1 or cfg.batch_size < 1 or cfg.threads < 1 or cfg.epoch_scenes < 0:
        parser.error("--limit, --batch-size and --threads must be >= 1 and --epoch-scenes >= 0")
    if not cfg.k_factor > 0:
        parser.error(f"--k-factor must be > 0, got {cfg.k_factor}")
    for run in cfg.runs:
        if not (Path(run) / "best.pt").is_file():
            parser.error(f"{run}: no best.pt (a run folder, e.g. under results/fixed-point)")
    for path in (cfg.data, *([cfg.train_data] if cfg.epoch_scenes else [])):
        if not Path(path).is_file():
            parser.error(f"{path}: no such data file (python -m arm_idp.gen, see docs/cli.md)")


def _counting(planner: Any) -> list[int]:
    """Counts the samples each call of the planner's step computes (into the returned list)."""
    family, counts = planner.family, [0]
    step = family.step

    def counted(z: Any, x: Any) -> Any:
        counts[0] += z.shape[0]
        return step(z, x)

    family.step = counted
    return counts


def _evaluate(cfg: StopBenchConfig, run: str, bins: int, rule: str) -> dict[str, Any]:
    from torch.utils.data import DataLoader, Subset

    from arm_idp.dataset import ArmDataset
    from arm_idp.evaluation import evaluate_loader
    from arm_idp.runs import load_run, read_checkpoint, scaled_k

    ckpt = read_checkpoint(Path(run) / "best.pt")
    k = max(1, round(scaled_k(int(ckpt["planner_config"]["k"]), int(ckpt["planner_bins"]), bins)
                     * cfg.k_factor))
    device = resolve_device(cfg.device)
    loaded = load_run(run, device=device, k=k, bins=bins, stop=rule)
    counts = _counting(loaded.planner)
    data = ArmDataset(cfg.data, "test", bins=bins)
    scenes = Subset(data, range(min(cfg.limit, len(data))))
    loader = DataLoader(scenes, batch_size=cfg.batch_size)
    sync(device)
    t0 = time.perf_counter()
    out = evaluate_loader(loaded.planner, None, loader, device)
    sync(device)
    seconds = time.perf_counter() - t0
    return {"run": run, "planner": ckpt["planner_name"], "bins": bins, "k": k, "rule": rule,
            "scenes": len(scenes), "seconds": seconds, "scenes_per_s": len(scenes) / seconds,
            "fwd_iters": out["fwd_iters"], "evaluations": counts[0] / len(scenes),
            "fwd_converged": out["fwd_converged"], "success": out["success"]}


def _epoch(cfg: StopBenchConfig, run: str, rule: str) -> dict[str, Any]:
    """One training epoch of `run`'s recipe from its weights; seconds and solver work."""
    import torch
    from torch.utils.data import DataLoader, Subset

    from arm_idp.dataset import ArmDataset
    from arm_idp.learn import Dist, TrainConfig, make_optimizer, train_epoch
    from arm_idp.runs import build_planner_from, read_checkpoint

    ckpt = read_checkpoint(Path(run) / "best.pt")
    trained = ckpt["config"]
    keys = ("k", "jac_weight", "clip", "lr", "optimizer", "batch_size")
    tcfg = TrainConfig(planner=ckpt["planner_name"], bins=int(ckpt["planner_bins"]),
                       **{key: trained[key] for key in keys if key in trained})
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    planner = build_planner_from(ckpt, stop=rule).to(device)
    counts = _counting(planner)
    optimizer = make_optimizer(tcfg, list(planner.parameters()))
    data = ArmDataset(cfg.train_data, "train", bins=tcfg.bins, with_image=False)
    scenes = Subset(data, range(min(cfg.epoch_scenes, len(data))))
    loader = DataLoader(scenes, batch_size=tcfg.batch_size, shuffle=True,
                        generator=torch.Generator().manual_seed(cfg.seed))
    t0 = time.perf_counter()
    stats, _ = train_epoch(tcfg, "planner", 0, 0, planner, None, loader, optimizer,
                           Dist(device=device), 1, progress=False)
    seconds = time.perf_counter() - t0
    return {"run": run, "rule": rule, "k": tcfg.k, "scenes": len(scenes), "seconds": seconds,
            "fwd_iters": stats.get("fwd_iters"), "bwd_iters": stats.get("bwd_iters"),
            "evaluations": counts[0] / len(scenes), "loss": stats.get("loss")}


def main(argv: list[str] | None = None) -> int:
    cfg, parser, args = parse_config("python -m arm_idp.bench stop", __doc__, StopBenchConfig, argv,
                                     check=_check)
    set_threads(cfg.threads)
    print(f"stop rules: {len(cfg.runs)} runs x bins {list(cfg.bins)}, {cfg.limit} test scenes of "
          f"{cfg.data}, batch {cfg.batch_size}, {cfg.threads} thread(s), commit {git_commit()}",
          flush=True)
    print(f"{'run':<22} {'n':>3} {'K':>4} {'rule':<6} {'scenes/s':>9} {'iters':>7} "
          f"{'evals':>7} {'conv %':>7} {'succ %':>7} {'speed-up':>8}", flush=True)
    rows: list[dict[str, Any]] = []
    for run in cfg.runs:
        for bins in cfg.bins:
            pair = [_evaluate(cfg, run, bins, rule) for rule in _RULES]
            ratio = f"{pair[1]['scenes_per_s'] / pair[0]['scenes_per_s']:.2f}x"  # sample / batch
            for row in pair:
                print(f"{Path(run).name:<22} {bins:>3} {row['k']:>4} {row['rule']:<6} "
                      f"{row['scenes_per_s']:>9.2f} {row['fwd_iters']:>7.1f} "
                      f"{row['evaluations']:>7.1f} {100 * row['fwd_converged']:>7.2f} "
                      f"{100 * row['success']:>7.2f} {ratio if row['rule'] == 'sample' else '':>8}",
                      flush=True)
            rows += pair
    epochs: list[dict[str, Any]] = []
    if cfg.epoch_scenes:
        run = cfg.runs[0]
        epochs = [_epoch(cfg, run, rule) for rule in _RULES]
        ratio = f"{epochs[0]['seconds'] / epochs[1]['seconds']:.2f}x"  # batch / sample
        print(f"\ntraining epoch of {Path(run).name} (K {epochs[0]['k']}, "
              f"{epochs[0]['scenes']} scenes):")
        print(f"{'rule':<6} {'seconds':>8} {'fwd iters':>9} {'bwd iters':>9} {'evals':>7} "
              f"{'speed-up':>8}")
        for row in epochs:
            print(f"{row['rule']:<6} {row['seconds']:>8.1f} {row['fwd_iters']:>9.1f} "
                  f"{row['bwd_iters']:>9.1f} {row['evaluations']:>7.1f} "
                  f"{ratio if row['rule'] == 'sample' else '':>8}")
    return write_json(parser, args.json, {"config": to_dict(cfg), "commit": git_commit(),
                                          "evaluation": rows, "epoch": epochs})
