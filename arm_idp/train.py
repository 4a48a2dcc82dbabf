"""Train a planner on true C-spaces, or a mapper + planner on workspace images (SPEC §7, §8).

    python -m arm_idp.train --data data/arm2dof.h5 --bins 18 --planner id-convgppn
    python -m arm_idp.train --data data/arm2dof.h5 --bins 18 --planner id-vin --k 30 --epochs 10 --out runs/vin
    python -m arm_idp.train --data data/arm2dof.h5 --bins 18 --planner id-convgppn --mapper unet \\
        --mapper-epochs 15 --planner-epochs 15 --epochs 60          # or --init-planner runs/vin
    torchrun --nproc-per-node 2 -m arm_idp.train --data data/arm2dof.h5 --planner id-vin --device cpu

A run directory (default runs/{planner}-n{bins}-s{seed}-{YYYYmmdd-HHMMSS}) receives config.json,
argv.txt, metrics.jsonl (one line per epoch), last.pt and best.pt (by validation %success),
test.json (test metrics of best.pt), curves.png and scenes.png. `--out DIR --resume` continues
from DIR/last.pt and reproduces the uninterrupted run with the same seed exactly: the sampler is
seeded from (seed, epoch) and every RNG state travels in the checkpoint.

Workspace task (--mapper unet), three stages over the epochs: `mapper` (BCE against the true
C-space), `planner` (planner on true C-spaces; skipped by default with --init-planner RUN), then
`joint` (planner fed sigmoid(mapper(image)); loss = planner loss + λ·BCE). Evaluation always scores
on the true C-space, with the planner fed what it would see at test time (the image's mapping).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, Subset

from arm_idp import __version__, figures, runs
from arm_idp.config import (
    REPO_ROOT,
    OneLineParser,
    add_dataclass_args,
    dataclass_from_args,
    git_commit,
    resolve_device,
)
from arm_idp.mapper import build_mapper
from arm_idp.trainer import (
    STAGES,
    Dist,
    TrainConfig,
    TrainingError,
    barrier,
    check_planner,
    epoch_summary,
    init_distributed,
    mapper_kwargs,
    parse_opts,
    planner_kwargs,
    rng_state,
    runs_config_from,
    seed_all,
    set_rng_state,
    train_epoch,
    unconverged_warning,
)

_RESUME_OVERRIDES = ("epochs", "joint_epochs", "workers", "device", "eval_batch_size", "val_every")
_RUNS_DIR = "runs"
_STAMP = "%Y%m%d-%H%M%S"


# ---------------------------------------------------------------------------------------- config
def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="python -m arm_idp.train",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dataclass_args(parser, TrainConfig)
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out from last.pt"
    )
    parser.add_argument(
        "--force", action="store_true", help="overwrite an existing --out directory"
    )
    return parser


def _resolve(
    parser: argparse.ArgumentParser, args: argparse.Namespace
) -> tuple[TrainConfig, Path, str]:
    """Validates every input before anything is written; bad input -> parser.error (one line)."""
    from arm_idp.dataset import SPLITS, ArmDataset, DatasetError
    from arm_idp.planners import PLANNERS, build_planner

    try:
        cfg = dataclass_from_args(TrainConfig, args)
    except (TypeError, ValueError) as e:
        parser.error(str(e))
    if args.resume:
        if cfg.out is None:
            parser.error("--resume needs --out RUN_DIR")
        saved_path = Path(cfg.out) / runs.CONFIG_FILE
        if not (Path(cfg.out) / "last.pt").is_file() or not saved_path.is_file():
            parser.error(f"--resume: {cfg.out} holds no last.pt / config.json to resume from")
        saved = json.loads(saved_path.read_text())["train"]
        given = {
            k: getattr(cfg, k) for k in _RESUME_OVERRIDES if getattr(args, k, None) is not None
        }
        given["out"] = cfg.out
        try:
            cfg = dataclasses.replace(runs_config_from(saved), **given)
        except (TypeError, ValueError) as e:
            parser.error(f"--resume: {e}")
    if cfg.planner not in PLANNERS and cfg.init_planner is None:
        parser.error(f"unknown planner {cfg.planner!r}; choose from {sorted(PLANNERS)}")
    try:
        resolve_device(cfg.device)
    except ValueError as e:
        parser.error(str(e))
    try:
        for split in SPLITS:
            ds = ArmDataset(cfg.data, split, cfg.bins, with_image=True if cfg.mapper else None)
    except DatasetError as e:
        msg = str(e)
        if cfg.mapper and "workspace" in msg:
            msg += f" (--mapper {cfg.mapper} needs them)"
        parser.error(msg)
    try:
        parse_opts(cfg.planner_opt, "--planner-opt")
        if cfg.mapper:  # built for the file's image size, which a mapper cannot change
            build_mapper(cfg.bins, cfg.mapper, **mapper_kwargs(cfg, ds.attrs["image_size"]))
    except (TypeError, ValueError) as e:
        parser.error(f"bad --mapper-opt / --planner-opt: {e}")
    if cfg.init_planner is not None:
        try:
            ck = runs.read_checkpoint(Path(cfg.init_planner) / "best.pt")
        except runs.RunError as e:
            parser.error(f"--init-planner: {e}")
        if ck["planner_bins"] != cfg.bins:
            parser.error(
                f"--init-planner: {cfg.init_planner} was trained at {ck['planner_bins']} bins, "
                f"not {cfg.bins}"
            )
        cfg = dataclasses.replace(cfg, planner=ck["planner_name"])
    try:  # every planner value is checked at build time, before any file is written
        if cfg.init_planner is not None:
            planner = runs.build_planner_from(ck, **planner_kwargs(cfg))
        else:
            planner = build_planner(cfg.planner, cfg.bins, **planner_kwargs(cfg))
        check_planner(cfg, planner)
    except (TypeError, ValueError) as e:
        parser.error(f"bad planner config: {e}")
    stamp = datetime.datetime.now().strftime(_STAMP)
    out = (
        Path(cfg.out)
        if cfg.out
        else Path(_RUNS_DIR) / f"{cfg.planner}-n{cfg.bins}-s{cfg.seed}-{stamp}"
    )
    if out.exists() and not out.is_dir():
        parser.error(f"--out {out} exists and is not a directory")
    if out.exists() and not args.resume and not args.force and any(out.iterdir()):
        parser.error(f"--out {out} exists; pass --force to overwrite or --resume to continue")
    return (
        dataclasses.replace(cfg, out=str(out)),
        out,
        "resume" if args.resume else ("force" if args.force else "new"),
    )


# ------------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        try:
            d = init_distributed(args.device or TrainConfig.device)
        except ValueError as e:
            parser.error(str(e))
        cfg, out, mode = _resolve(parser, args)
        barrier(d)  # every rank has validated before rank 0 creates the run directory
        if d.world > 1:  # one name for all ranks (the default name holds a time stamp)
            box = [str(out)]
            dist.broadcast_object_list(box, src=0)
            out = Path(box[0])
            cfg = dataclasses.replace(cfg, out=str(out))
        try:
            train(cfg, out, mode, d, list(argv) if argv is not None else sys.argv[1:])
        except (TrainingError, runs.RunError) as e:
            if d.main:
                print(f"error: {e}", file=sys.stderr)
            return 1
        return 0
    finally:
        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()


def _prepare_out(out: Path, mode: str) -> None:
    if mode == "force" and out.exists():
        for name in (
            "config.json",
            "argv.txt",
            "metrics.jsonl",
            "best.pt",
            "last.pt",
            "test.json",
            "curves.png",
            "scenes.png",
        ):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


def train(cfg: TrainConfig, out: Path, mode: str, d: Dist, argv: list[str]) -> None:
    """The training loop (section order of nanoGPT's train.py, inside a function)."""
    from arm_idp.dataset import ArmDataset
    from arm_idp.planners import build_planner

    # -- seeds / device -------------------------------------------------------------------------
    seed_all(cfg.seed)
    device = d.device
    if d.main:
        _prepare_out(out, mode)
    barrier(d)

    # -- data -----------------------------------------------------------------------------------
    with_image = cfg.mapper is not None
    train_ds = ArmDataset(cfg.data, "train", cfg.bins, with_image=with_image or False)
    val_ds = ArmDataset(cfg.data, "val", cfg.bins, with_image=with_image or False)
    train_set = (
        train_ds
        if cfg.train_limit is None
        else Subset(train_ds, range(min(cfg.train_limit, len(train_ds))))
    )
    val_set = (
        val_ds if cfg.val_limit is None else Subset(val_ds, range(min(cfg.val_limit, len(val_ds))))
    )
    sampler = DistributedSampler(
        train_set, num_replicas=d.world, rank=d.rank, shuffle=True, seed=cfg.seed
    )  # epoch seed = (seed, epoch) through set_epoch
    loader = DataLoader(
        train_set, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.workers
    )
    val_loader = DataLoader(val_set, batch_size=cfg.eval_batch_size, num_workers=cfg.workers)

    # -- model / optimizer ----------------------------------------------------------------------
    if cfg.init_planner is not None:
        init = runs.read_checkpoint(Path(cfg.init_planner) / "best.pt")
        planner = runs.build_planner_from(init, **planner_kwargs(cfg))
    else:
        planner = build_planner(cfg.planner, cfg.bins, **planner_kwargs(cfg))
    mapper = (
        build_mapper(cfg.bins, cfg.mapper, **mapper_kwargs(cfg, train_ds.attrs["image_size"]))
        if cfg.mapper
        else None
    )
    planner.to(device)
    if mapper is not None:
        mapper.to(device)
    params = list(planner.parameters()) + (list(mapper.parameters()) if mapper is not None else [])
    opt_cls = {"rmsprop": torch.optim.RMSprop, "adam": torch.optim.Adam}[cfg.optimizer]
    optimizer = opt_cls(params, lr=cfg.lr)
    config_doc = _config_doc(cfg, planner, mapper, train_ds.attrs, d, argv)

    # -- resume ---------------------------------------------------------------------------------
    start_epoch, step, best_val, best_epoch = 0, 0, -math.inf, 0
    if mode == "resume":
        # read on the CPU: load_state_dict copies onto each module's (and the optimizer's
        # parameters') device, and the RNG states must stay CPU ByteTensors
        ck = runs.read_checkpoint(out / "last.pt")
        planner.load_state_dict(ck["planner"])
        if mapper is not None:
            mapper.load_state_dict(ck["mapper"])
        optimizer.load_state_dict(ck["optimizer"])
        start_epoch, step, best_val, best_epoch = (
            ck["epoch"],
            ck["step"],
            ck["best_val"],
            ck["best_epoch"],
        )
        set_rng_state(ck["rng"])
        config_doc["resumed_at_epochs"] = json.loads((out / runs.CONFIG_FILE).read_text()).get(
            "resumed_at_epochs", []
        ) + [start_epoch]
        if d.main:  # lines past the checkpoint (a crash between the two writes) are dropped
            kept = [r for r in runs.read_metrics(out) if r["epoch"] <= start_epoch]
            runs.atomic_write_text(
                "".join(json.dumps(r) + "\n" for r in kept), out / runs.METRICS_FILE
            )
    if d.main:
        runs.atomic_write_text(
            json.dumps(config_doc, indent=2, sort_keys=True) + "\n", out / runs.CONFIG_FILE
        )
        runs.atomic_write_text(
            shlex.join(["python", "-m", "arm_idp.train", *argv]) + "\n", out / "argv.txt"
        )

    ddp_planner, ddp_mapper = planner, mapper
    if d.world > 1:
        ids = [device.index] if device.type == "cuda" else None
        ddp_planner = nn.parallel.DistributedDataParallel(planner, device_ids=ids)
        if mapper is not None:
            ddp_mapper = nn.parallel.DistributedDataParallel(mapper, device_ids=ids)

    # -- loop -----------------------------------------------------------------------------------
    total = cfg.total_epochs
    for epoch in range(start_epoch, total):
        stage = cfg.stage(epoch)
        sampler.set_epoch(epoch)
        t0 = time.perf_counter()
        stats, step = train_epoch(
            cfg, stage, epoch, step, ddp_planner, ddp_mapper, loader, optimizer, d, total
        )
        train_seconds = time.perf_counter() - t0
        warning = unconverged_warning(stats, cfg, epoch)
        if warning and d.main:
            print(warning, file=sys.stderr, flush=True)
        row: dict[str, Any] = {
            "epoch": epoch + 1,
            "stage": stage,
            "step": step,
            "lr": optimizer.param_groups[0]["lr"],
            "train/seconds": train_seconds,
        }
        row.update({f"train/{k}": runs.finite_or_none(v) for k, v in stats.items()})
        rng = rng_state()  # state at the end of the epoch, before evaluation touches anything
        if d.main:
            if not runs.all_finite(planner, mapper):
                raise TrainingError(
                    f"non-finite weights after epoch {epoch + 1} (step {step}); "
                    "no checkpoint written"
                )
            improved = False
            if (epoch + 1) % cfg.val_every == 0 or epoch + 1 == total:
                t1 = time.perf_counter()
                val = runs.evaluate_loader(
                    planner, mapper, val_loader, device, oracle=mapper is not None
                )
                row["val/seconds"] = time.perf_counter() - t1
                row.update({f"val/{k}": runs.finite_or_none(v) for k, v in val.items()})
                improved = val["success"] > best_val
            if improved:
                best_val, best_epoch = val["success"], epoch + 1
            row["best/val_success"], row["best/epoch"] = best_val, best_epoch
            ck = runs.make_checkpoint(
                planner,
                mapper,
                optimizer,
                epoch=epoch + 1,
                step=step,
                best_val=best_val,
                best_epoch=best_epoch,
                config=config_doc["train"],
                rng=rng,
            )
            with open(out / runs.METRICS_FILE, "a") as f:
                f.write(json.dumps(row) + "\n")
            if improved:
                runs.save_checkpoint(ck, out / "best.pt")
            runs.save_checkpoint(ck, out / "last.pt")
            print(epoch_summary(row, total), flush=True)
        barrier(d)
        set_rng_state(rng)

    # -- final: test metrics of the best checkpoint, figures ---------------------------------
    if d.main:
        _finish(cfg, out, device)
    barrier(d)


def _config_doc(
    cfg: TrainConfig,
    planner: nn.Module,
    mapper: nn.Module | None,
    attrs: dict[str, Any],
    d: Dist,
    argv: list[str],
) -> dict[str, Any]:
    return {
        "train": json.loads(json.dumps(dataclasses.asdict(cfg))),
        "stage_epochs": dict(zip(STAGES, cfg.stage_epochs())),
        "planner": {
            "name": planner.name,
            "bins": planner.bins,
            "config": dict(planner.config),
            "parameters": sum(p.numel() for p in planner.parameters()),
        },
        "mapper": None
        if mapper is None
        else {
            "name": mapper.name,
            "config": dict(mapper.config),
            "parameters": sum(p.numel() for p in mapper.parameters()),
        },
        "data_attrs": json.loads(json.dumps(attrs, default=str)),
        "git_commit": git_commit(),
        "package_version": __version__,
        "torch_version": torch.__version__,
        "world_size": d.world,
        "device": str(d.device),
        "argv": list(argv),
        "repo_root": str(REPO_ROOT),
    }


def _finish(cfg: TrainConfig, out: Path, device: torch.device) -> None:
    from arm_idp.dataset import ArmDataset

    run = runs.load_run(out, device, "best")
    test_ds = ArmDataset(cfg.data, "test", cfg.bins, with_image=cfg.mapper is not None or None)
    loader = DataLoader(test_ds, batch_size=cfg.eval_batch_size, num_workers=cfg.workers)
    t0 = time.perf_counter()
    metrics = runs.evaluate_loader(
        run.planner, run.mapper, loader, device, oracle=run.mapper is not None
    )
    doc = {
        "split": "test",
        "checkpoint": "best.pt",
        "epoch": run.checkpoint["epoch"],
        "val_success": run.checkpoint["best_val"],
        "samples": len(test_ds),
        "seconds": time.perf_counter() - t0,
        "k": run.planner.config.get("k"),
        **{k: runs.finite_or_none(v) for k, v in metrics.items()},
    }
    runs.atomic_write_text(json.dumps(doc, indent=2) + "\n", out / "test.json")
    print(
        f"test ({len(test_ds)} scenes, best epoch {doc['epoch']}): success {doc['success']:.2%} "
        f"optimal {doc['optimal']:.2%} episode {doc['episode_success']:.2%}",
        flush=True,
    )
    figures.plot_curves(runs.read_metrics(out), out / "curves.png")
    if cfg.figure_scenes:
        figures.plot_scenes(
            run, test_ds, range(min(cfg.figure_scenes, len(test_ds))), out / "scenes.png"
        )


if __name__ == "__main__":
    raise SystemExit(main())
