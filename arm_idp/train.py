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
import os
import random
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, Subset

from arm_idp import __version__, runs
from arm_idp.config import (
    REPO_ROOT,
    add_dataclass_args,
    dataclass_from_args,
    git_commit,
    resolve_device,
)
from arm_idp.mapper import MAPPERS, build_mapper
from arm_idp.metrics import action_set_loss

OPTIMIZERS = ("rmsprop", "adam")
DEVICES = ("auto", "cpu", "cuda")
STAGES = ("mapper", "planner", "joint")
_RESUME_OVERRIDES = ("epochs", "joint_epochs", "workers", "device", "eval_batch_size", "val_every")
_PLANNER_FLAGS = ("k", "k_bwd", "solver_fwd", "solver_bwd", "tol", "hidden", "l_q", "l_h", "kernel")
_RUNS_DIR = "runs"
_STAMP = "%Y%m%d-%H%M%S"


@dataclass(frozen=True)
class TrainConfig:
    """Every flag of `python -m arm_idp.train` (SPEC §7 defaults: RMSprop 1e-3, batch 32)."""

    data: str = field(default="data/arm2dof.h5", metadata={"help": "dataset file (arm_idp.gen)"})
    bins: int = field(
        default=18, metadata={"help": "C-space resolution n (one of the file's bins)"}
    )
    planner: str = field(
        default="id-convgppn", metadata={"help": "planner name (arm_idp.planners.PLANNERS)"}
    )
    k: int | None = field(
        default=None, metadata={"help": "K_layer (ADP) / K_fwd (IDP); None: planner default"}
    )
    k_bwd: int | None = field(default=None, metadata={"help": "K_bwd backward iterations (IDP)"})
    solver_fwd: str | None = field(default=None, metadata={"help": "forward solver (IDP)"})
    solver_bwd: str | None = field(default=None, metadata={"help": "backward solver (IDP)"})
    tol: float | None = field(
        default=None, metadata={"help": "forward relative residual tolerance (IDP)"}
    )
    hidden: int | None = field(default=None, metadata={"help": "planner map-encoder channels"})
    l_q: int | None = field(default=None, metadata={"help": "planner Q channels (vin, symvin)"})
    l_h: int | None = field(default=None, metadata={"help": "planner ConvGRU channels (convgppn)"})
    kernel: int | None = field(default=None, metadata={"help": "planner kernel size (odd)"})
    planner_opt: tuple[str, ...] = field(
        default=(),
        metadata={"help": "more planner config as KEY=VALUE (JSON values), e.g. hidden=32 l_q=20"},
    )
    epochs: int = field(default=60, metadata={"help": "total epochs (all stages)"})
    batch_size: int = field(default=32, metadata={"help": "batch size (per process under DDP)"})
    eval_batch_size: int = field(
        default=64, metadata={"help": "batch size for validation and test"}
    )
    lr: float = field(default=1e-3, metadata={"help": "learning rate (constant)"})
    optimizer: str = field(default="rmsprop", metadata={"help": f"one of {list(OPTIMIZERS)}"})
    clip: float | None = field(
        default=None, metadata={"help": "clip the gradient norm to this (None: off)"}
    )
    seed: int = field(default=0, metadata={"help": "seed of initialisation and sampling"})
    device: str = field(default="auto", metadata={"help": f"one of {list(DEVICES)} (or cuda:K)"})
    workers: int = field(default=0, metadata={"help": "DataLoader worker processes"})
    out: str | None = field(
        default=None,
        metadata={
            "help": "run directory (default runs/{planner}-n{bins}-s{seed}-{YYYYmmdd-HHMMSS})"
        },
    )
    train_limit: int | None = field(
        default=None, metadata={"help": "use only the first N train samples"}
    )
    val_limit: int | None = field(
        default=None, metadata={"help": "use only the first N val samples"}
    )
    val_every: int = field(
        default=1,
        metadata={"help": "validate (and update best.pt) every N epochs and after the last"},
    )
    mapper: str | None = field(
        default=None, metadata={"help": f"workspace task with this mapper {sorted(MAPPERS)}"}
    )
    mapper_opt: tuple[str, ...] = field(
        default=(), metadata={"help": "mapper config as KEY=VALUE (arm_idp.mapper.MapperConfig)"}
    )
    mapper_epochs: int = field(default=15, metadata={"help": "stage 1: mapper pre-training epochs"})
    planner_epochs: int | None = field(
        default=None,
        metadata={
            "help": "stage 2: planner pre-training epochs (default 15, or 0 with --init-planner)"
        },
    )
    joint_epochs: int | None = field(
        default=None, metadata={"help": "stage 3: joint epochs (default: the rest of --epochs)"}
    )
    mapper_lambda: float = field(
        default=1.0, metadata={"help": "λ of the mapper BCE in the joint loss"}
    )
    init_planner: str | None = field(
        default=None,
        metadata={"help": "start the planner from this run directory's best.pt (its architecture)"},
    )
    diverge_residual: float = field(
        default=10.0,
        metadata={"help": "stop when a forward relative residual exceeds this (or is not finite)"},
    )
    figure_scenes: int = field(default=4, metadata={"help": "test scenes in scenes.png"})

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(
                f"unknown optimizer {self.optimizer!r}; choose from {list(OPTIMIZERS)}"
            )
        if self.mapper is not None and self.mapper not in MAPPERS:
            raise ValueError(f"unknown mapper {self.mapper!r}; choose from {sorted(MAPPERS)}")
        for name in (
            "epochs",
            "batch_size",
            "eval_batch_size",
            "bins",
            "figure_scenes",
            "val_every",
        ):
            if getattr(self, name) < (4 if name == "bins" else 0 if name == "figure_scenes" else 1):
                raise ValueError(
                    f"--{name.replace('_', '-')} is out of range: {getattr(self, name)}"
                )
        for name in ("workers", "mapper_epochs", "planner_epochs", "joint_epochs"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {value}")
        if self.lr <= 0 or (self.clip is not None and self.clip <= 0):
            raise ValueError("--lr and --clip must be > 0")
        if self.mapper is not None and self.stage_epochs()[2] < 0:
            m, p, _ = self.stage_epochs()
            raise ValueError(
                f"--epochs {self.epochs} is less than --mapper-epochs {m} + --planner-epochs {p}"
            )

    def stage_epochs(self) -> tuple[int, int, int]:
        """(mapper, planner, joint) epochs; a C-space run is all `planner`."""
        if self.mapper is None:
            return 0, self.epochs, 0
        p = (
            self.planner_epochs
            if self.planner_epochs is not None
            else (0 if self.init_planner else 15)
        )
        j = (
            self.joint_epochs
            if self.joint_epochs is not None
            else self.epochs - self.mapper_epochs - p
        )
        return self.mapper_epochs, p, j

    @property
    def total_epochs(self) -> int:
        return sum(self.stage_epochs())

    def stage(self, epoch: int) -> str:
        """Stage of 0-based `epoch`."""
        m, p, _ = self.stage_epochs()
        return STAGES[0] if epoch < m else STAGES[1] if epoch < m + p else STAGES[2]


class TrainingError(RuntimeError):
    """The run cannot go on (non-finite loss, diverging solve); the message names epoch and step."""


# ---------------------------------------------------------------------------------------- config
def _parse_opts(items: tuple[str, ...], flag: str) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} expects KEY=VALUE, got {item!r}")
        try:
            out[key.replace("-", "_")] = json.loads(value)
        except json.JSONDecodeError:
            out[key.replace("-", "_")] = value
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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


def planner_kwargs(cfg: TrainConfig) -> dict[str, Any]:
    """Planner config from the flags: --planner-opt, then the named flags (which win)."""
    kw = _parse_opts(cfg.planner_opt, "--planner-opt")
    for key in _PLANNER_FLAGS:
        if getattr(cfg, key) is not None:
            kw[key] = getattr(cfg, key)
    return kw


def _resolve(
    parser: argparse.ArgumentParser, args: argparse.Namespace
) -> tuple[TrainConfig, Path, str]:
    """Validates every input before anything is written; bad input -> parser.error (one line)."""
    from arm_idp.dataset import ArmDataset, DatasetError
    from arm_idp.planners import PLANNERS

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
        for split in ("train", "val", "test"):
            ArmDataset(cfg.data, split, cfg.bins, with_image=True if cfg.mapper else None)
    except DatasetError as e:
        msg = str(e)
        if cfg.mapper and "workspace" in msg:
            msg += f" (--mapper {cfg.mapper} needs them)"
        parser.error(msg)
    try:
        _parse_opts(cfg.planner_opt, "--planner-opt")
        mapper_kw = _parse_opts(cfg.mapper_opt, "--mapper-opt")
        if cfg.mapper:
            build_mapper(cfg.bins, cfg.mapper, **mapper_kw)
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
    else:
        try:
            from arm_idp.planners import build_planner

            build_planner(cfg.planner, cfg.bins, **planner_kwargs(cfg))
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


def runs_config_from(d: dict[str, Any]) -> TrainConfig:
    """TrainConfig from a saved config.json "train" dict (lists back to tuples)."""
    from arm_idp.config import from_dict

    return from_dict(TrainConfig, d)


# ----------------------------------------------------------------------------------- distributed
@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_name: str) -> _Dist:
    """torchrun sets WORLD_SIZE/RANK/LOCAL_RANK; gloo on CPU, nccl on CUDA."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    device = resolve_device(device_name)
    if world <= 1:
        return _Dist(0, 1, device)
    rank = int(os.environ["RANK"])
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return _Dist(rank, world, device)


def _all_reduce(values: list[float], d: _Dist, op: Any = None) -> list[float]:
    if d.world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=d.device)
    dist.all_reduce(t, op=op or dist.ReduceOp.SUM)
    return t.tolist()


def _barrier(d: _Dist) -> None:
    if d.world > 1:
        dist.barrier()


# ------------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        try:
            d = _init_distributed(args.device or TrainConfig.device)
        except ValueError as e:
            parser.error(str(e))
        cfg, out, mode = _resolve(parser, args)
        _barrier(d)  # every rank has validated before rank 0 creates the run directory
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


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _rng_state() -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"].cpu())
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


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


def train(cfg: TrainConfig, out: Path, mode: str, d: _Dist, argv: list[str]) -> None:
    """The training loop (section order of nanoGPT's train.py, inside a function)."""
    from arm_idp.dataset import ArmDataset
    from arm_idp.planners import build_planner

    # -- seeds / device -------------------------------------------------------------------------
    _seed_all(cfg.seed)
    device = d.device
    if d.main:
        _prepare_out(out, mode)
    _barrier(d)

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
        build_mapper(cfg.bins, cfg.mapper, **_parse_opts(cfg.mapper_opt, "--mapper-opt"))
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
        ck = runs.read_checkpoint(out / "last.pt", device)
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
        _set_rng_state(ck["rng"])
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
        stats, step = _train_epoch(
            cfg, stage, epoch, step, ddp_planner, ddp_mapper, loader, optimizer, d, total
        )
        train_seconds = time.perf_counter() - t0
        row: dict[str, Any] = {
            "epoch": epoch + 1,
            "stage": stage,
            "step": step,
            "lr": optimizer.param_groups[0]["lr"],
            "train/seconds": train_seconds,
        }
        row.update({f"train/{k}": runs.finite_or_none(v) for k, v in stats.items()})
        rng = _rng_state()  # state at the end of the epoch, before evaluation touches anything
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
            print(_summary(row, total), flush=True)
        _barrier(d)
        _set_rng_state(rng)

    # -- final: test metrics of the best checkpoint, figures ---------------------------------
    if d.main:
        _finish(cfg, out, device)
    _barrier(d)


def _config_doc(
    cfg: TrainConfig,
    planner: nn.Module,
    mapper: nn.Module | None,
    attrs: dict[str, Any],
    d: _Dist,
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


def _train_epoch(
    cfg: TrainConfig,
    stage: str,
    epoch: int,
    step: int,
    planner: nn.Module,
    mapper: nn.Module | None,
    loader: DataLoader,
    optimizer: torch.optim.Optimizer,
    d: _Dist,
    total: int,
) -> tuple[dict[str, float], int]:
    from tqdm import tqdm

    device = d.device
    planner.train()
    if mapper is not None:
        mapper.train()
    sums: dict[str, float] = {}
    n_steps = 0
    bar = tqdm(
        loader,
        desc=f"epoch {epoch + 1}/{total} [{stage}]",
        leave=False,
        disable=not d.main,
        dynamic_ncols=True,
    )
    for batch in bar:
        b = {k: v.to(device) for k, v in batch.items()}
        step += 1
        where = f"epoch {epoch + 1} step {step}"
        parts: dict[str, torch.Tensor] = {}
        info: dict[str, Any] = {}
        try:
            if stage == "mapper":
                m_logits = mapper(b["workspace"])
                parts["mapper_bce"] = F.binary_cross_entropy_with_logits(m_logits, b["occupancy"])
                loss = parts["mapper_bce"]
            else:
                if stage == "joint":
                    m_logits = mapper(b["workspace"])
                    parts["mapper_bce"] = F.binary_cross_entropy_with_logits(
                        m_logits, b["occupancy"]
                    )
                    occ_in = torch.sigmoid(m_logits)
                else:
                    occ_in = b["occupancy"]
                logits, info = planner(occ_in, b["goal_map"])
                parts["planner_loss"] = action_set_loss(logits, b["opt_actions"], b["dist"])
                loss = parts["planner_loss"] + cfg.mapper_lambda * parts.get("mapper_bce", 0.0)
        except (RuntimeError, ValueError, FloatingPointError) as e:
            raise TrainingError(
                f"forward failed at {where}: {type(e).__name__}: "
                f"{str(e).splitlines()[0] if str(e) else ''}"
            ) from e
        residual = info.get("fwd_residual")
        res_max = float(residual.detach().max()) if residual is not None else 0.0
        bad_loss, bad_res = _all_reduce(
            [
                float(not math.isfinite(float(loss.detach()))),
                float(not math.isfinite(res_max) or res_max > cfg.diverge_residual),
            ],
            d,
            dist.ReduceOp.MAX if d.world > 1 else None,
        )
        if bad_loss:
            raise TrainingError(
                f"non-finite loss at {where} (stage {stage}); stopped, last good checkpoint kept"
            )
        if bad_res:
            raise TrainingError(
                f"forward solve diverged at {where}: max relative residual {res_max:.3g} "
                f"> {cfg.diverge_residual} (lower --lr, set --clip, or raise "
                "--diverge-residual)"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
        norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.clip if cfg.clip else float("inf")))
        if not math.isfinite(norm):
            raise TrainingError(
                f"non-finite gradient at {where} (stage {stage}); stopped, last good "
                "checkpoint kept"
            )
        optimizer.step()
        n_steps += 1
        vals = {"loss": float(loss.detach()), "grad_norm": norm}
        vals.update({k: float(v.detach()) for k, v in parts.items()})
        for key in ("fwd_iters", "fwd_residual", "bwd_iters", "bwd_residual"):
            if key in info:
                vals[key] = float(info[key].detach().float().mean())
        for k, v in vals.items():
            sums[k] = sums.get(k, 0.0) + v
        bar.set_postfix(loss=f"{vals['loss']:.4f}")
    bar.close()
    keys = sorted(sums)
    reduced = _all_reduce([sums[k] for k in keys] + [float(n_steps)], d)
    count = max(reduced[-1], 1.0)
    stats = {k: v / count for k, v in zip(keys, reduced[:-1])}
    stats["steps"] = float(n_steps)
    return stats, step


def _summary(row: dict[str, Any], total: int) -> str:
    def f(key: str, fmt: str = "{:.4f}") -> str:
        v = row.get(key)
        return "-" if v is None else fmt.format(v)

    text = (
        f"epoch {row['epoch']}/{total} [{row['stage']}] loss {f('train/loss')} "
        f"val success {f('val/success', '{:.2%}')} optimal {f('val/optimal', '{:.2%}')}"
    )
    if row.get("val/mapper_iou") is not None:
        text += f" iou {f('val/mapper_iou', '{:.3f}')}"
    if row.get("train/fwd_iters") is not None:
        text += f" fwd {f('train/fwd_iters', '{:.1f}')} it res {f('train/fwd_residual', '{:.1e}')}"
    if row.get("train/bwd_iters") is not None:
        text += f" bwd {f('train/bwd_iters', '{:.1f}')} it"
    return text + f" | {row['train/seconds']:.1f}s"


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
    runs.plot_curves(runs.read_metrics(out), out / "curves.png")
    if cfg.figure_scenes:
        runs.plot_scenes(
            run, test_ds, range(min(cfg.figure_scenes, len(test_ds))), out / "scenes.png"
        )


if __name__ == "__main__":
    raise SystemExit(main())
