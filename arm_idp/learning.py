"""The learning stages behind `python -m arm_idp.train`: the config, the process group, one
epoch, the loop of a run and its test.

`TrainConfig` holds every flag of the CLI (arm_idp.train parses them and calls `train`). `train`
runs the stages over the epochs (mapper pre-training, planner pre-training, joint fine-tuning;
docs/spec.md §8), validates, checkpoints (the epoch's metrics row and its checkpoints land together) and
finally tests best.pt into test.json. `train_epoch` runs the stage's loss (docs/spec.md §7, §8: mapper
BCE, planner action-set loss, or both in the joint stage; plus the optional Jacobian penalty),
stops with `Diverged` on a non-finite loss or gradient or a diverging forward solve (a run's
result: its best checkpoint is tested, flagged) and `TrainingError` on a crash, clips, steps,
counts the samples whose implicit solves missed their tolerance and averages the per-step
statistics over all ranks. Under torchrun, `init_distributed` joins the process group (gloo on
CPU, nccl on CUDA); `rng_state` is what the checkpoint carries so that a resumed run draws exactly
what the uninterrupted one would have.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import shlex
import shutil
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

from arm_idp import __version__, figures, runs
from arm_idp.config import (
    REPO_ROOT,
    atomic_write_text,
    default_threads,
    environment,
    git_commit,
    interrupts_deferred,
    pid_alive,
    raise_if_interrupted,
    replace_when_done,
    resolve_device,
    show_progress,
)
from arm_idp.nets.mapper import MAPPERS, build_mapper, canonical, config_cls, stored_name
from arm_idp.nets.mapper.kinematic import SDF_REACH, reach_loss, signed_distance_loss
from arm_idp.nets.metrics import action_set_loss
from arm_idp.nets.planners import PLANNERS, IterConfig
from arm_idp.nets.solvers import SOLVERS
from arm_idp.runs import planner_input
from arm_idp.world.expert import MIN_BINS

OPTIMIZERS = ("rmsprop", "adam")
LR_DECAYS = ("constant", "cosine")
# --schedule: the planner stage's epochs in phases, each (its weight in the epochs, factors of
# --lr, --jac-weight and K, and the pooling of the grid: 2 trains on grids of half the --bins,
# dataset.CoarserGrids). "fixed-point" is the three chained runs that reach ID-ConvGPPN's fixed
# point (15 epochs; 5 at a fifth of the rate with twice the penalty; 2 more at a tenth and twice
# K: docs/studies/fixed-point.md) made one run. "coarse-to-fine" (a fresh implicit planner's
# default from 36 bins up) runs those phases on the grids pooled to half the bins, then one epoch
# at the full resolution with K scaled with the grid (4 x K): the 36-bin recipe's chain, whose
# 18-bin stages cost a quarter per epoch (docs/studies/transfer.md), from the fine grids alone.
DEFAULT_JAC_WEIGHT = 0.5  # --jac-weight of implicit planners: keeps them near a fixed point
DEFAULT_EPOCHS = 22  # the planner's epochs under a constant schedule (else its weights' sum)
DEFAULT_JOINT_EPOCHS = 3  # a workspace run's joint epochs after its mapper's, below 36 bins
COARSE_FROM_BINS = 36  # the bins from which a fresh implicit planner trains coarse-to-fine
SCHEDULES: dict[str, tuple[tuple[int, float, float, int, int], ...]] = {
    "constant": ((1, 1.0, 1.0, 1, 1),),
    "fixed-point": ((15, 1.0, 1.0, 1, 1), (5, 0.2, 2.0, 1, 1), (2, 0.1, 2.0, 2, 1)),
    "coarse-to-fine": ((15, 1.0, 1.0, 1, 2), (5, 0.2, 2.0, 1, 2), (2, 0.1, 2.0, 2, 2),
                       (1, 0.1, 2.0, 4, 1)),
}
_NO_PHASE = (1.0, 1.0, 1, 1)  # the factors of a run without a planner stage
DEVICES = ("auto", "cpu", "cuda")
# A workspace run's stages in order: the planner on the true C-space first, so that the mapper
# stage is measured through a trained planner (best.pt: `TrainConfig.chooses_best`).
STAGES = ("planner", "mapper", "joint")
_PLANNER_FLAGS = ("k", "k_bwd", "solver_fwd", "solver_bwd", "tol", "hidden", "l_q", "l_h", "kernel")
_UNCONVERGED_KEYS = ("unconverged", "fwd_unconverged", "bwd_unconverged")


# ---------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class TrainConfig:
    """Every flag of `python -m arm_idp.train` (docs/spec.md §7 defaults: RMSprop 1e-3, batch 32)."""

    data: str = field(default="data/arm2dof.h5", metadata={"help": "dataset file (arm_idp.gen)"})
    # the CLI reads --bins from the file when it is not given (dataset.choose_bins); 18 is the
    # default of a TrainConfig built in code
    bins: int = field(
        default=18,
        metadata={
            "help": "C-space resolution n, one of the file's (default: the file's only one, or "
            "the smallest of several)"
        },
    )
    planner: str = field(
        default="id-convgppn", metadata={"help": f"planner, one of {sorted(PLANNERS)}"}
    )
    k: int | None = field(
        default=None,
        metadata={
            "help": "unrolled steps (vin, symvin, convgppn) or most forward iterations (id-) "
            f"(default: 60 for convgppn, {IterConfig.k} for vin and symvin)"
        },
    )
    k_bwd: int | None = field(
        default=None,
        metadata={
            "help": f"most backward iterations, id- planners (default: {IterConfig.k_bwd})"
        },
    )
    solver_fwd: str | None = field(
        default=None,
        metadata={"help": f"forward solver of id- planners, one of {sorted(SOLVERS)} "
                          f"(default: {IterConfig.solver_fwd})"},
    )
    solver_bwd: str | None = field(
        default=None,
        metadata={"help": f"backward solver of id- planners, one of {sorted(SOLVERS)} "
                          f"(default: {IterConfig.solver_bwd})"},
    )
    tol: float | None = field(
        default=None,
        metadata={
            "help": "forward relative residual tolerance, id- planners "
            f"(default: {IterConfig.tol})"
        },
    )
    hidden: int | None = field(
        default=None, metadata={"help": "planner map-encoder channels (default: the planner's)"}
    )
    l_q: int | None = field(
        default=None, metadata={"help": "Q channels of vin, symvin (default: the planner's)"}
    )
    l_h: int | None = field(
        default=None, metadata={"help": "ConvGRU channels of convgppn (default: the planner's)"}
    )
    kernel: int | None = field(
        default=None, metadata={"help": "planner kernel size, odd (default: the planner's)"}
    )
    planner_opt: tuple[str, ...] = field(
        default=(),
        metadata={"help": "more planner config as KEY=VALUE (JSON values), e.g. hidden=32 l_q=20"},
    )
    epochs: int | None = field(
        default=None,
        metadata={"help": "total epochs, all stages (default: the planner's, 22, or 23 under "
                          "coarse-to-fine; a workspace run: the sum of its stages')"},
    )
    batch_size: int = field(default=32, metadata={"help": "batch size (per process under DDP)"})
    eval_batch_size: int = field(
        default=64, metadata={"help": "batch size for validation and test"}
    )
    lr: float = field(default=1e-3, metadata={"help": "learning rate (each stage's start)"})
    lr_decay: str = field(
        default="constant",
        metadata={
            "help": f"learning-rate schedule within each stage, one of {list(LR_DECAYS)} "
            "(cosine: from the stage's rate to 0 at its last step)"
        },
    )
    schedule: str | None = field(
        default=None,
        metadata={
            "help": f"one of {list(SCHEDULES)} (default: fixed-point for id- planners, "
            f"coarse-to-fine for a fresh one from {COARSE_FROM_BINS} bins, constant for unrolled "
            "ones): fixed-point splits the planner's epochs 15:5:2, the later phases at 0.2 and "
            "0.1 x --lr with 2 x --jac-weight, the last at 2 x K; coarse-to-fine runs them on "
            "grids pooled to half the bins, then 1 epoch at the full bins and 4 x K (the mapper "
            "and joint stages after it keep the last phase's)"
        },
    )
    optimizer: str = field(default="rmsprop", metadata={"help": f"one of {list(OPTIMIZERS)}"})
    clip: float | None = field(
        default=10.0, metadata={"help": "clip the gradient norm to this (inf: no clipping)"}
    )
    seed: int = field(default=0, metadata={"help": "seed of initialisation and sampling"})
    device: str = field(default="auto", metadata={"help": f"one of {list(DEVICES)} (or cuda:K)"})
    workers: int = field(default=0, metadata={"help": "DataLoader worker processes"})
    threads: int | None = field(
        default=None,
        metadata={
            "help": "torch intra-op threads of this process (default: half the usable cores, "
            f"at least 1; here {default_threads()}), so that two runs can share the machine"
        },
    )
    out: str | None = field(
        default=None,
        metadata={
            "help": "run directory (default runs/{planner}-n{bins}-s{seed}-{YYYYmmdd-HHMMSS})"
        },
    )
    train_limit: int | None = field(
        default=None, metadata={"help": "use only the first N train samples (default: all)"}
    )
    val_limit: int | None = field(
        default=None, metadata={"help": "use only the first N val samples (default: all)"}
    )
    val_every: int = field(
        default=1,
        metadata={"help": "validate (and update best.pt) every N epochs and after the last"},
    )
    mapper: str | None = field(
        default=None, metadata={"help": f"workspace task with this mapper {sorted(MAPPERS)}"}
    )
    mapper_opt: tuple[str, ...] = field(
        default=(),
        metadata={"help": "mapper config as KEY=VALUE (each mapper's own, arm_idp.nets.mapper)"},
    )
    planner_epochs: int | None = field(
        default=None,
        metadata={
            "help": "stage 1: planner pre-training epochs on the true C-space (default: "
            "the --schedule's, 22 or 23, or 0 with --init-planner)"
        },
    )
    mapper_epochs: int = field(default=6, metadata={"help": "stage 2: mapper pre-training epochs"})
    joint_epochs: int | None = field(
        default=None,
        metadata={"help": f"stage 3: joint epochs (default: the rest of --epochs, else "
                          f"{DEFAULT_JOINT_EPOCHS}, or 0 from {COARSE_FROM_BINS} bins, where joint "
                          "tuning lowered every measured run)"},
    )
    mapper_lambda: float = field(
        default=1.0, metadata={"help": "λ of the mapper BCE in the joint loss"}
    )
    joint_lr: float | None = field(
        default=None,
        metadata={
            "help": "stage 3's learning rate (default: --lr x the --schedule's last phase, the "
            "planner's last rate: 1e-4 under fixed-point; --lr with --init-planner). With "
            "--init-planner the planner's optimizer state starts empty there, so RMSprop's first "
            "steps are ~10x the rate"
        },
    )
    freeze_planner: bool = field(
        default=False,
        metadata={
            "help": "stage 3 trains the mapper alone, through the fixed planner's loss (and its "
            "BCE): the planner stays the one measured on the true C-space, and --jac-weight, "
            "a penalty on the planner, is not added"
        },
    )
    freeze_mapper: bool = field(
        default=False,
        metadata={
            "help": "stage 3 trains the planner alone, on the fixed mapper's maps: the planner "
            "learns the mapper's errors, the mapper stays the one pre-trained (its BCE is "
            "logged, not trained)"
        },
    )
    init_planner: str | None = field(
        default=None,
        metadata={"help": "start the planner from this run directory's best.pt (its architecture)"},
    )
    init_mapper: str | None = field(
        default=None,
        metadata={
            "help": "start the mapper from this workspace run directory's best.pt (its mapper "
            "and config; implies --mapper). --mapper-epochs still pre-trains it: 0 goes "
            "straight to the joint stage"
        },
    )
    diverge_residual: float | None = field(
        default=0.5,
        metadata={
            "help": "id- planners: a forward solve ending with relative residual above this did "
            "not settle (non-finite residuals always stop the run)"
        },
    )
    diverge_share: float = field(
        default=0.5,
        metadata={"help": "stop when more than this share of a batch did not settle (id-)"},
    )
    unconverged_warn: float = field(
        default=0.1,
        metadata={
            "help": "warn at the planner stage's last epoch when more than this share of the "
            "validation samples missed the forward tolerance within K (id- planners: not at "
            "their fixed point, so their plans may change with K)"
        },
    )
    jac_weight: float | None = field(
        default=None,
        metadata={
            "help": "weight of the Jacobian penalty ||df/dz||_F^2 / dim at z* (Hutchinson; id- "
            f"planners, default {DEFAULT_JAC_WEIGHT}; 0: off; unrolled planners: 0; probes: "
            "--planner-opt jac_samples=N, default 1)"
        },
    )
    dist_power: float = field(
        default=0.0,
        metadata={
            "help": "weight each cell's training loss by its BFS distance ** P (0: the plain "
            "mean; validation and test losses stay plain)"
        },
    )
    tile: int = field(
        default=1,
        metadata={
            "help": "train and validate on each C-space tiled T x T (one goal, BFS labels "
            "recomputed): paths up to T times longer at the same resolution; the test stays plain"
        },
    )
    upsample: int = field(
        default=1,
        metadata={
            "help": "train and validate on each C-space upsampled U times (U x U blocks, BFS "
            "labels recomputed), before --tile; the test stays plain"
        },
    )
    mirror: float = field(
        default=0.0,
        metadata={
            "help": "mirror each training sample with this probability (y -> -y: the image's "
            "rows and both joint angles reversed, an exact symmetry of the labels; 0: off); "
            "validation and test stay as stored"
        },
    )
    sdf_weight: float = field(
        default=0.0,
        metadata={
            "help": "weight of a loss on the unet mapper's sub-pixel stage (--mapper-opt "
            "subpixel=W) in the mapper stage: the L1 error of its signed distance against the "
            "exact one of the stored polygons, near their edges (0: off, the stage learns from "
            "the mapper's BCE alone)"
        },
    )
    reach_weight: float = field(
        default=0.0,
        metadata={
            "help": "weight of a second loss on the sub-pixel stage in the mapper stage: the BCE "
            "of the lift's own decision from it (occupied iff min over a cell's pixels of "
            "distance + signed distance <= 0, softened) against the labels (0: off)"
        },
    )
    figure_scenes: int = field(default=4, metadata={"help": "test scenes in scenes.png"})

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(
                f"unknown optimizer {self.optimizer!r}; choose from {list(OPTIMIZERS)}"
            )
        if self.schedule is not None and self.schedule not in SCHEDULES:
            raise ValueError(f"unknown --schedule {self.schedule!r}; choose from "
                             f"{list(SCHEDULES)}")
        if self.lr_decay not in LR_DECAYS:
            raise ValueError(f"unknown --lr-decay {self.lr_decay!r}; choose from {list(LR_DECAYS)}")
        if self.mapper is not None:
            object.__setattr__(self, "mapper", canonical(self.mapper))  # `kinematic` -> `unet`
            if self.mapper not in MAPPERS:
                raise ValueError(f"unknown mapper {self.mapper!r}; choose from {sorted(MAPPERS)}")
        for name in (
            "batch_size",
            "eval_batch_size",
            "bins",
            "figure_scenes",
            "val_every",
        ):
            low = MIN_BINS if name == "bins" else 0 if name == "figure_scenes" else 1
            if getattr(self, name) < low:
                raise ValueError(
                    f"--{name.replace('_', '-')} is out of range: {getattr(self, name)}"
                )
        if self.epochs is not None and self.epochs < 1:
            raise ValueError(f"--epochs is out of range: {self.epochs}")
        for name in ("train_limit", "val_limit", "threads"):  # 0 samples would train nothing
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
        for name in ("workers", "mapper_epochs", "planner_epochs", "joint_epochs"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {value}")
        if self.lr <= 0 or (self.clip is not None and self.clip <= 0):
            raise ValueError("--lr and --clip must be > 0")
        if self.joint_lr is not None and not self.joint_lr > 0:
            raise ValueError(f"--joint-lr must be > 0, got {self.joint_lr}")
        if self.diverge_residual is not None and not self.diverge_residual > 0:
            raise ValueError(f"--diverge-residual must be > 0, got {self.diverge_residual}")
        for name in ("diverge_share", "unconverged_warn"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be in [0, 1), got {getattr(self, name)}"
                )
        if self.jac_weight is not None and not self.jac_weight >= 0:
            raise ValueError(f"--jac-weight must be >= 0, got {self.jac_weight}")
        if not self.dist_power >= 0:
            raise ValueError(f"--dist-power must be >= 0, got {self.dist_power}")
        for flag, weight in self.subpixel_weights().items():
            if not weight >= 0:
                raise ValueError(f"{flag} must be >= 0, got {weight}")
            if weight > 0 and self.mapper is None and self.init_mapper is None:
                raise ValueError(f"{flag} trains a mapper's sub-pixel stage: give --mapper "
                                 "unet --mapper-opt subpixel=W")
        if not 0.0 <= self.mirror <= 1.0:
            raise ValueError(f"--mirror is a probability in [0, 1], got {self.mirror}")
        for name in ("tile", "upsample"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.freeze_planner and self.mapper is None and self.init_mapper is None:
            raise ValueError("--freeze-planner fixes the planner in the joint stage of the "
                             "workspace task: give --mapper NAME or --init-mapper RUN")
        if self.freeze_mapper and self.mapper is None and self.init_mapper is None:
            raise ValueError("--freeze-mapper fixes the mapper in the joint stage of the "
                             "workspace task: give --mapper NAME or --init-mapper RUN")
        if self.freeze_mapper and self.freeze_planner:
            raise ValueError("--freeze-mapper with --freeze-planner leaves nothing to train in "
                             "the joint stage: fix one of them")
        if any(p[4] > 1 for p in SCHEDULES[self.planner_schedule]):
            if (self.tile, self.upsample) != (1, 1):
                raise ValueError("--schedule coarse-to-fine pools the stored grids: it cannot "
                                 "also --tile or --upsample them")
            if self.bins % 2 or self.bins // 2 < MIN_BINS:
                raise ValueError(f"--schedule coarse-to-fine trains on half the bins: --bins "
                                 f"{self.bins} is not an even number >= {2 * MIN_BINS}")
        if self.mapper is not None and (self.tile, self.upsample) != (1, 1):
            raise ValueError("--tile and --upsample reshape the C-space, not the workspace image: "
                             "they train a planner without --mapper")
        if self.mapper is not None and self.stage_epochs()[2] < 0:
            p, m, _ = self.stage_epochs()
            raise ValueError(
                f"--epochs {self.epochs} is less than --mapper-epochs {m} + --planner-epochs {p}"
            )
        if self.mapper is not None and sum(self.stage_epochs()[1:]) == 0:
            raise ValueError("a workspace run needs a mapper or joint epoch (its best.pt is "
                             "chosen among them): raise --epochs or --mapper-epochs")

    def stage_epochs(self) -> tuple[int, int, int]:
        """(planner, mapper, joint) epochs, in STAGES' order; a C-space run is all `planner`."""
        phases = SCHEDULES[self.planner_schedule]
        default = DEFAULT_EPOCHS if len(phases) == 1 else sum(p[0] for p in phases)
        if self.mapper is None:
            return (self.epochs or default), 0, 0
        p = (
            self.planner_epochs
            if self.planner_epochs is not None
            else (0 if self.init_planner else default)
        )
        if self.joint_epochs is not None:
            j = self.joint_epochs
        elif self.epochs is None:
            j = DEFAULT_JOINT_EPOCHS if self.bins < COARSE_FROM_BINS else 0
        else:
            j = self.epochs - self.mapper_epochs - p
        return p, self.mapper_epochs, j

    def subpixel_weights(self) -> dict[str, float]:
        """The flags that weight a loss on the unet mapper's sub-pixel stage."""
        return {"--sdf-weight": self.sdf_weight, "--reach-weight": self.reach_weight}

    def stage_span(self, stage: str) -> tuple[int, int]:
        """(first 0-based epoch, epochs) of `stage`."""
        epochs = self.stage_epochs()
        i = STAGES.index(stage)
        return sum(epochs[:i]), epochs[i]

    def phase(self, epoch: int) -> tuple[float, float, int, int]:
        """(factors of --lr, --jac-weight and K, and the grid's pooling) of 0-based `epoch`
        under --schedule: its phase of the planner stage (the last after it; all ones for a run
        without one: a planner from --init-planner is tuned as it was trained)."""
        first, count = self.stage_span("planner")
        phases = SCHEDULES[self.planner_schedule]
        if count == 0:
            return _NO_PHASE
        whole = sum(p[0] for p in phases)  # each phase ends at its share of count, rounded half up
        ends = [(2 * count * sum(p[0] for p in phases[: i + 1]) + whole) // (2 * whole)
                for i in range(len(phases))]
        if phases[-1][4] < phases[0][4]:  # the full grid, however few the epochs: the last one
            ends = [min(end, count - 1) for end in ends[:-1]] + [count]
        at = next((i for i, end in enumerate(ends) if epoch - first < end), len(phases) - 1)
        return phases[at][1:]

    @property
    def implicit(self) -> bool:
        return self.planner.startswith("id-")

    @property
    def penalty(self) -> float:
        """--jac-weight, or its default: DEFAULT_JAC_WEIGHT for an implicit planner, else 0."""
        if self.jac_weight is not None:
            return self.jac_weight
        return DEFAULT_JAC_WEIGHT if self.implicit else 0.0

    @property
    def planner_schedule(self) -> str:
        """--schedule, or its default: fixed-point for an implicit planner, else constant."""
        if self.schedule is not None:
            return self.schedule
        if not self.implicit:
            return "constant"
        fresh = self.init_planner is None and (self.tile, self.upsample) == (1, 1)
        return "coarse-to-fine" if fresh and self.bins >= COARSE_FROM_BINS else "fixed-point"

    def chooses_best(self, epoch: int) -> bool:
        """Whether 0-based `epoch` may be best.pt: a workspace run's mapper and joint epochs (they
        measure the workspace task), a C-space run's epochs of its schedule's last phase (the
        planner at the K it keeps; every epoch under a constant schedule)."""
        if self.mapper is not None:
            return self.stage(epoch) != "planner"
        return self.phase(epoch) == self.phase(self.total_epochs - 1)

    def stage_lr(self, stage: str, progress: float, epoch: int = 0) -> float:
        """Learning rate of `stage` after `progress` (0 to 1) of its steps: --lr times the
        --schedule factor at 0-based `epoch` (the joint stage: --joint-lr when given, else the
        last phase's, where the planner ended; the fresh mapper's stage: --lr), constant or
        decayed by --lr-decay cosine."""
        if stage == "joint" and self.joint_lr is not None:
            lr = self.joint_lr
        else:
            lr = self.lr * (self.phase(epoch)[0] if stage != "mapper" else 1.0)
        if self.lr_decay == "cosine":
            lr *= 0.5 * (1.0 + math.cos(math.pi * progress))
        return lr

    @property
    def total_epochs(self) -> int:
        return sum(self.stage_epochs())

    def stage(self, epoch: int) -> str:
        """Stage of 0-based `epoch`."""
        a, b, _ = self.stage_epochs()
        return STAGES[0] if epoch < a else STAGES[1] if epoch < a + b else STAGES[2]


def parse_opts(items: tuple[str, ...], flag: str) -> dict[str, Any]:
    """KEY=VALUE items (`flag` names them in errors) -> dict; JSON values, else the string."""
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


def planner_kwargs(cfg: TrainConfig) -> dict[str, Any]:
    """Planner config from the flags: --planner-opt, then the named flags (which win).

    --jac-weight needs a Hutchinson probe: jac_samples defaults to 1 then (an explicit
    --planner-opt jac_samples=N wins).
    """
    kw = parse_opts(cfg.planner_opt, "--planner-opt")
    for key in _PLANNER_FLAGS:
        if getattr(cfg, key) is not None:
            kw[key] = getattr(cfg, key)
    if cfg.penalty > 0:
        kw.setdefault("jac_samples", 1)
    return kw


def check_planner(cfg: TrainConfig, planner: nn.Module) -> None:
    """Raises ValueError when the flags ask the planner for what it cannot give."""
    if cfg.penalty > 0 and not (planner.implicit and planner.config["jac_samples"] > 0):
        raise ValueError(
            f"--jac-weight needs an implicit (id-) planner with jac_samples >= 1, got "
            f"{planner.name} with jac_samples={planner.config['jac_samples']}"
        )


def check_mapper(cfg: TrainConfig, mapper: nn.Module) -> None:
    """Raises ValueError when the flags ask the mapper for what it cannot give."""
    for flag, weight in cfg.subpixel_weights().items():
        if weight > 0 and getattr(mapper, "signed", None) is None:
            raise ValueError(f"{flag} needs the unet mapper's sub-pixel stage "
                             f"(--mapper-opt subpixel=W); this {mapper.name} mapper has none")


def mapper_kwargs(cfg: TrainConfig, attrs: dict[str, Any]) -> dict[str, Any]:
    """Mapper config from --mapper-opt, built for the dataset (file attributes `attrs`): its
    `image_size` (S of S x S) and, for a mapper that models the labels (`unet`), its `label`
    unless --mapper-opt sets one.

    Raises:
        ValueError: --mapper-opt image_size differs from the file's (the first forward would fail).
    """
    kw = parse_opts(cfg.mapper_opt, "--mapper-opt")
    image_size = int(attrs["image_size"])
    if kw.get("image_size", image_size) != image_size:
        raise ValueError(
            f"--mapper-opt image_size={kw['image_size']} differs from the dataset's image size "
            f"{image_size}"
        )
    fields = {f.name for f in dataclasses.fields(config_cls(cfg.mapper))}
    if "label" in fields and "label" not in kw and "label" in attrs:
        kw["label"] = str(attrs["label"])
    return {**kw, "image_size": image_size}


# What a field meant before its default changed (or before it existed): a saved config without
# the key was trained with this value.
_LEGACY_DEFAULTS = {"epochs": 60, "mapper_epochs": 15, "clip": None, "jac_weight": 0.0,
                    "schedule": "constant"}


def runs_config_from(saved: dict[str, Any]) -> TrainConfig:
    """TrainConfig from a saved config.json (lists back to tuples; a key its "train" dict lacks
    takes the value the run was trained with, `_LEGACY_DEFAULTS`; its mapper by today's name,
    `mapper.stored_name`)."""
    from arm_idp.config import from_dict

    d = {**_LEGACY_DEFAULTS, **saved["train"]}
    if saved.get("mapper"):
        d["mapper"] = stored_name(saved["mapper"]["name"], saved["mapper"]["config"])
    return from_dict(TrainConfig, d)


# ----------------------------------------------------------------------------------- distributed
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
    """torchrun sets WORLD_SIZE/RANK/LOCAL_RANK; gloo on CPU, nccl on CUDA. Under torchrun the
    process group starts even for one process (what `make gpu-check` tests nccl with)."""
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
    """Restores a `rng_state()` dict.

    Generator states are CPU ByteTensors whatever device a checkpoint was mapped to
    (`torch.load(map_location="cuda")` moves them to the GPU, and both `set_rng_state` calls
    reject that), so each is moved back to the host first.
    """
    torch.set_rng_state(state["torch"].cpu())
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


# ----------------------------------------------------------------------------------------- epoch
class TrainingError(RuntimeError):
    """The run cannot go on (non-finite loss, diverging solve); the message names epoch and step."""


class Diverged(TrainingError):
    """Training left the finite, settled regime: a non-finite loss, gradient or weight, or a
    forward solve that did not settle. A result of the run (its best checkpoint is tested and
    flagged diverged, as the paper counts such runs), not a crash."""


def make_optimizer(cfg: TrainConfig, params: list[nn.Parameter]) -> torch.optim.Optimizer:
    """cfg.optimizer (RMSprop or Adam) at cfg.lr over `params`."""
    opt_cls = {"rmsprop": torch.optim.RMSprop, "adam": torch.optim.Adam}[cfg.optimizer]
    return opt_cls(params, lr=cfg.lr)


def train_epoch(
    cfg: TrainConfig,
    stage: str,
    epoch: int,
    step: int,
    planner: nn.Module,
    mapper: nn.Module | None,
    loader: DataLoader,
    optimizer: torch.optim.Optimizer,
    d: Dist,
    total: int,
    progress: bool = True,
    where: dict[str, int] | None = None,
) -> tuple[dict[str, float], int]:
    """One epoch of `stage`: (per-step means over every rank, the step count after it).

    `progress` shows a bar on rank 0; `where`, when given, is kept at {"epoch", "step"} of the
    step in progress (1-based epoch), so that an interrupt can say where it stopped.
    """
    from tqdm import tqdm

    from arm_idp.dataset import mirror

    device = d.device
    planner_frozen = stage == "joint" and cfg.freeze_planner
    mapper_frozen = stage == "joint" and cfg.freeze_mapper
    jac_weight = cfg.penalty * cfg.phase(epoch)[1]
    planner.train()
    if mapper is not None:  # a fixed mapper gives the maps evaluation sees (no dropout)
        mapper.train(not mapper_frozen)
    sums: dict[str, float] = {}
    counts: dict[str, float] = {}  # unconverged samples (summed, not averaged per step)
    n_steps = 0
    bar = tqdm(
        loader,
        desc=f"epoch {epoch + 1}/{total} [{stage}]",
        leave=False,
        disable=not (d.main and show_progress(progress)),
        dynamic_ncols=True,
    )
    first, count = cfg.stage_span(stage)
    for i, batch in enumerate(bar):
        raise_if_interrupted()
        # each step's rate from its place in its stage, so a resumed run follows the same curve
        lr = cfg.stage_lr(stage, ((epoch - first) * len(loader) + i) / (count * len(loader)),
                          epoch)
        for group in optimizer.param_groups:
            group["lr"] = lr
        if cfg.mirror > 0:  # the global torch RNG: seeded by --seed, restored on --resume
            batch = mirror(batch, torch.rand(len(batch["goal"])) < cfg.mirror)
        b = {k: v.to(device) for k, v in batch.items()}
        step += 1
        if where is not None:
            where.update(epoch=epoch + 1, step=step)
        at = f"epoch {epoch + 1} step {step}"
        parts: dict[str, torch.Tensor] = {}
        info: dict[str, Any] = {}
        try:
            if stage == "mapper":
                if any(cfg.subpixel_weights().values()):
                    m_logits, aux = mapper(b["workspace"], with_aux=True)
                    if cfg.sdf_weight > 0:
                        parts["mapper_sdf"] = signed_distance_loss(aux["signed"], b["sdf"])
                    if cfg.reach_weight > 0:
                        parts["mapper_reach"] = reach_loss(aux["reach"], b["occupancy"])
                else:
                    m_logits = mapper(b["workspace"])
                parts["mapper_bce"] = F.binary_cross_entropy_with_logits(m_logits, b["occupancy"])
                loss = (parts["mapper_bce"] + cfg.sdf_weight * parts.get("mapper_sdf", 0.0)
                        + cfg.reach_weight * parts.get("mapper_reach", 0.0))
            else:
                # what the planner sees: the one function evaluation and prediction use too
                with torch.set_grad_enabled(not mapper_frozen):  # a fixed mapper: no graph
                    occ_in, m_logits = planner_input(mapper if stage == "joint" else None, b)
                if m_logits is not None:
                    parts["mapper_bce"] = F.binary_cross_entropy_with_logits(
                        m_logits, b["occupancy"]
                    )
                logits, info = planner(occ_in, b["goal_map"])
                parts["planner_loss"] = action_set_loss(logits, b["opt_actions"], b["dist"],
                                                        cfg.dist_power)
                loss = parts["planner_loss"]
                if not mapper_frozen:
                    loss = loss + cfg.mapper_lambda * parts.get("mapper_bce", 0.0)
                if jac_weight > 0 and not planner_frozen:
                    parts["jac_penalty"] = info["jac_penalty"].mean()
                    loss = loss + jac_weight * parts["jac_penalty"]
        except (RuntimeError, ValueError, FloatingPointError) as e:
            # a solver's non-finite residual is divergence; anything else is a crash
            error = Diverged if isinstance(e, FloatingPointError) else TrainingError
            raise error(
                f"forward failed at {at}: {type(e).__name__}: "
                f"{str(e).splitlines()[0] if str(e) else ''}"
            ) from e
        bad_loss, bad_res, unsettled = all_reduce(
            [float(not math.isfinite(float(loss.detach()))), *_divergence(cfg, info)],
            d,
            dist.ReduceOp.MAX if d.world > 1 else None,
        )
        if bad_loss:
            raise Diverged(
                f"non-finite loss at {at} (stage {stage}); stopped, last good checkpoint kept"
            )
        if bad_res:
            raise Diverged(
                f"forward solve diverged at {at}: {unsettled:.0%} of the batch ended with "
                f"relative residual > {cfg.diverge_residual} (more than --diverge-share "
                f"{cfg.diverge_share}; lower --lr, set --clip, or raise --diverge-residual)"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if planner_frozen:  # no gradient, so no step (optimizers skip them; DDP has reduced them)
            for p in planner.parameters():
                p.grad = None
        params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
        norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.clip if cfg.clip else float("inf")))
        if not math.isfinite(norm):
            raise Diverged(
                f"non-finite gradient at {at} (stage {stage}); stopped, last good "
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
        for k, v in _unconverged_counts(info).items():  # read after backward filled bwd_*
            counts[k] = counts.get(k, 0.0) + v
        bar.set_postfix(loss=f"{vals['loss']:.4f}")
    bar.close()
    keys, count_keys = sorted(sums), sorted(counts)
    reduced = all_reduce(
        [sums[k] for k in keys] + [counts[k] for k in count_keys] + [float(n_steps)], d
    )
    steps = max(reduced[-1], 1.0)
    stats = {k: v / steps for k, v in zip(keys, reduced[: len(keys)])}
    total_counts = dict(zip(count_keys, reduced[len(keys) : -1]))
    if total_counts.get("samples"):  # shares over every sample of the epoch, all ranks
        stats.update({k: total_counts[k] / total_counts["samples"] for k in _UNCONVERGED_KEYS})
    stats["steps"] = float(n_steps)
    return stats, step


def _divergence(cfg: TrainConfig, info: dict[str, Any]) -> tuple[float, float]:
    """(1.0 if the forward solve diverged else 0.0, share of the batch that did not settle).

    Why this definition: the relative residual ||f(z) - z|| / ||f(z)|| of a bounded iterate is
    below 2, so a threshold like the former 10 never fires. What does happen when an implicit
    planner's training goes wrong is that its learned step stops being a contraction; the
    iteration then oscillates or wanders instead of settling, and after K_fwd iterations its last
    step still moves the state by a large fraction of its own size (ConvGPPN's GRU state lives in
    [-1, 1], so it cannot blow up, only fail to settle; a state growing geometrically by ρ per
    step ends near (ρ - 1) / ρ). A slow but healthy solve ends small (`make demo`'s ID-ConvGPPN at
    K = 30: 0.02 mean on validation; counted by `_unconverged_counts` instead). So a sample has not settled when its
    final residual exceeds `diverge_residual` (0.5: the last step moved the state by half its
    norm) and it missed its tolerance (a sample that met it has settled, whatever the tolerance:
    it stops at its first iterate within it), and the solve diverged when more than
    `diverge_share` of the batch has not settled. Only implicit planners are checked: an unrolled
    planner needs no fixed point. A non-finite residual of any planner is divergence too (the
    solvers raise on one first).
    """
    residual = info.get("fwd_residual")
    if residual is None:
        return 0.0, 0.0
    residual = residual.detach()
    if not bool(torch.isfinite(residual).all()):
        return 1.0, 1.0
    if "fwd_converged" not in info or cfg.diverge_residual is None:  # ADP, or the stop is off
        return 0.0, 0.0
    unsettled = (residual > cfg.diverge_residual) & ~info["fwd_converged"].detach()
    share = float(unsettled.float().mean())
    return float(share > cfg.diverge_share), share


def _unconverged_counts(info: dict[str, Any]) -> dict[str, float]:
    """Samples of an implicit step whose forward or backward solve missed its tolerance.

    The implicit gradient is exact only at a fixed point, so a sample that stopped at K_fwd (or
    K_bwd) above its tolerance was trained with a gradient taken away from one. Empty for ADP.
    """
    if "fwd_converged" not in info:
        return {}
    fwd, bwd = info["fwd_converged"].detach(), info["bwd_converged"].detach()
    return {
        "samples": float(fwd.numel()),
        "fwd_unconverged": float((~fwd).sum()),
        "bwd_unconverged": float((~bwd).sum()),
        "unconverged": float((~(fwd & bwd)).sum()),
    }


# Seconds per sample on one core of this project's 2-core AMD EPYC, one thread, beside another
# run (how it trains; the default run's 22 epochs took 82 min): a planner training step per
# C-space cell and iteration, a mapper step per cell (the workspace runs); validation about a
# third of a training step. A first guess only: each epoch line's `eta` rescales it by the
# seconds measured so far.
_PLANNER_S_PER_CELL_ITER = 1.0e-6
_MAPPER_S_PER_CELL = 4e-5
_VAL_SHARE = 1 / 3


def stage_plan(cfg: TrainConfig, k: int, n_train: int, n_val: int) -> list[tuple[str, int, float]]:
    """(stage, epochs, estimated seconds) of each stage the run has, in order; `k`: the planner's
    K before --schedule's factors."""
    plan = []
    for stage, epochs in zip(STAGES, cfg.stage_epochs()):
        first = cfg.stage_span(stage)[0]
        seconds = 0.0
        for epoch in range(first, first + epochs):
            *_, k_factor, pool = cfg.phase(epoch)
            cells = (cfg.bins * cfg.upsample * cfg.tile // pool) ** 2
            planner = _PLANNER_S_PER_CELL_ITER * cells * k * k_factor
            mapper = _MAPPER_S_PER_CELL * cfg.bins ** 2 if cfg.mapper is not None else 0.0
            step = {"planner": planner, "mapper": mapper, "joint": planner + mapper}[stage]
            seconds += n_train * step + n_val * _VAL_SHARE * (planner + (stage != "planner")
                                                               * mapper)
        if epochs:
            plan.append((stage, epochs, seconds))
    return plan


def plan_text(cfg: TrainConfig, plan: list[tuple[str, int, float]]) -> str:
    """The stages ahead for a run's first lines: each stage's epochs and what it measures."""
    measures = {"planner": "the planner on the true C-space", "mapper": "the mapper alone "
                "(IoU, mapper + planner and mapper + BFS success)", "joint": "mapper and planner "
                "together"}
    what = measures if cfg.mapper is not None else {"planner": "the planner"}
    text = "; ".join(f"{stage} {epochs} epoch{'s' * (epochs != 1)} ({what[stage]})"
                     for stage, epochs, _ in plan)
    if cfg.planner_schedule != "constant":
        text += f"; --schedule {cfg.planner_schedule}"
        first, count = cfg.stage_span("planner")
        coarse = sum(cfg.phase(e)[3] > 1 for e in range(first, first + count))
        if coarse:
            text += f" (its first {coarse} epochs on grids pooled to {cfg.bins // 2} bins)"
    minutes = sum(seconds for *_, seconds in plan) / 60
    return (f"stages: {text}; about {minutes:.0f} min on one core of a 2-core CPU like this "
            "project's, beside another run (each epoch line gives its eta)")


def unconverged_warning(val: dict[str, float], cfg: TrainConfig, k: int) -> str | None:
    """The run's one warning, from the validation at the planner stage's last epoch: an implicit
    planner that is not at its fixed point (more than --unconverged-warn of the samples missed
    the forward tolerance within K), else None. Early epochs and the backward solve are not
    judged: a schedule reaches the fixed point at its end, and the backward solve's few
    iterations give a gradient good enough to get there (docs/methods.md)."""
    converged = val.get("fwd_converged")
    if converged is None or 1 - converged <= cfg.unconverged_warn:
        return None
    return (
        f"warning: the planner is not at its fixed point: {1 - converged:.1%} of the validation "
        f"samples missed the forward tolerance within K {k} (above --unconverged-warn "
        f"{cfg.unconverged_warn:.0%}), so its plans may change with K (`evaluate --k {k} "
        f"{2 * k}` compares them); train with --schedule fixed-point and --jac-weight, or longer"
    )


def epoch_summary(row: dict[str, Any], total: int, cspace_of_workspace: bool = False) -> str:
    """The one-line progress print of a metrics.jsonl row (`cspace_of_workspace`: the planner
    stage of a workspace run, validated on the true C-space)."""
    def f(key: str, fmt: str = "{:.4f}") -> str:
        v = row.get(key)
        return "-" if v is None else fmt.format(v)

    coarse = f" at {row['bins']} bins" if row.get("pooled") else ""

    text = (
        f"epoch {row['epoch']}/{total} [{row['stage']}{coarse}] loss {f('train/loss')} "
        f"val success{' (true C-space)' if cspace_of_workspace else ''} "
        f"{f('val/success', '{:.2%}')} optimal {f('val/optimal', '{:.2%}')}"
    )
    if row.get("val/bfs_success") is not None:
        text += f" mapper+BFS {f('val/bfs_success', '{:.2%}')}"
    if row.get("val/mapper_iou_pooled") is not None:
        text += (
            f" iou pooled {f('val/mapper_iou_pooled', '{:.3f}')} "
            f"per-scene {f('val/mapper_iou_per_scene', '{:.3f}')}"
        )
    if row.get("train/fwd_iters") is not None:
        text += f" fwd {f('train/fwd_iters', '{:.1f}')} it res {f('train/fwd_residual', '{:.1e}')}"
    if row.get("train/fwd_unconverged") is not None:  # the forward solve's: off the fixed point
        text += f" unconv {f('train/fwd_unconverged', '{:.1%}')}"
    if row.get("val/fwd_converged") is not None:
        text += f" val met tol {f('val/fwd_converged', '{:.1%}')}"
    if row.get("train/bwd_iters") is not None:
        text += f" bwd {f('train/bwd_iters', '{:.1f}')} it"
    return text + f" | {row['train/seconds']:.1f}s"


# ------------------------------------------------------------------------------- run directory
def _staging_dir(out: Path, tag: str) -> Path:
    return out.parent / f".{out.name}.{tag}-{os.getpid()}"


def _remove_dead_staging(out: Path) -> None:
    """Removes staged new runs of `out` whose process died (SIGKILL leaves them), never a live
    process's."""
    for path in out.parent.glob(f".{out.name}.new-*"):
        pid = path.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(path, ignore_errors=True)


def _prepare_out(out: Path, mode: str) -> tuple[Path, bool, bool]:
    """(directory this run writes to, staged beside `out`, a fresh directory of this run's).

    A new run over an existing one (--force) writes into a hidden sibling until its first
    checkpoint (`_commit_staged`), so a run killed in its first seconds loses neither run. A
    run stopped before its first checkpoint removes what it wrote (staged or fresh): nothing of
    it could be resumed, and the same command then works again.
    """
    if mode == "force" and out.exists() and any(out.iterdir()):
        out = out.resolve()  # "--out ." cannot be renamed, its resolved path can
        _remove_dead_staging(out)
        staged = _staging_dir(out, "new")
        shutil.rmtree(staged, ignore_errors=True)
        staged.mkdir(parents=True)
        return staged, True, True
    fresh = mode != "resume" and not (out.exists() and any(out.iterdir()))
    out.mkdir(parents=True, exist_ok=True)
    return out, False, fresh


def _commit_staged(staged: Path, out: Path) -> None:
    """Puts the staged new run in place of the old one: old aside, new in, old removed."""
    out = out.resolve()
    aside = _staging_dir(out, "old")
    os.rename(out, aside)
    os.rename(staged, out)
    shutil.rmtree(aside)


def _atomic_figure(plot: Any, path: Path, *args: Any) -> None:
    """Draws a figure to a temporary name and renames it (a full disk leaves no half PNG)."""
    with replace_when_done(path) as tmp:
        plot(*args, tmp)


def train(
    cfg: TrainConfig,
    out: Path,
    mode: str,
    d: Dist,
    argv: list[str],
    *,
    progress: bool = True,
    where: dict[str, int] | None = None,
) -> None:
    """The training loop (section order of nanoGPT's train.py, inside a function).

    `where` ({"epoch", "step", "saved"}) is kept current: the step in progress and the epoch
    last.pt holds, for the line an interrupt prints.
    """
    where = where if where is not None else {"epoch": 0, "step": 0, "saved": 0}
    # -- seeds / device -------------------------------------------------------------------------
    seed_all(cfg.seed)
    run_dir, staged, fresh = out, False, False
    if d.main:
        run_dir, staged, fresh = _prepare_out(out, mode)
    barrier(d)
    try:
        _train(cfg, out, run_dir, staged, mode, d, argv, progress, where)
    except Diverged as e:  # a result, not a crash: its best checkpoint is tested, flagged
        if d.main and where["saved"] and (out / "best.pt").is_file():
            _finish(cfg, out, d.device, epochs_done=where["saved"], diverged=str(e))
        raise
    finally:
        if d.main and fresh and not where["saved"]:  # stopped before its first checkpoint
            shutil.rmtree(run_dir, ignore_errors=True)


def _train(
    cfg: TrainConfig,
    out: Path,
    run_dir: Path,
    staged: bool,
    mode: str,
    d: Dist,
    argv: list[str],
    progress: bool,
    where: dict[str, int],
) -> None:
    from arm_idp.dataset import ArmDataset, CoarserGrids, LongerPaths
    from arm_idp.nets.planners import build_planner

    device = d.device
    # -- data -----------------------------------------------------------------------------------
    with_image = cfg.mapper is not None
    train_ds = ArmDataset(cfg.data, "train", cfg.bins, with_image=with_image or False,
                          sdf_cap=SDF_REACH if cfg.sdf_weight > 0 else None)
    val_ds = ArmDataset(cfg.data, "val", cfg.bins, with_image=with_image or False)
    train_set = (
        train_ds
        if cfg.train_limit is None
        else Subset(train_ds, range(min(cfg.train_limit, len(train_ds))))
    )
    val_set = (
        val_ds if cfg.val_limit is None else Subset(val_ds, range(min(cfg.val_limit, len(val_ds))))
    )
    if (cfg.tile, cfg.upsample) != (1, 1):
        train_set, val_set = (LongerPaths(s, cfg.tile, cfg.upsample) for s in (train_set, val_set))
    sampler = DistributedSampler(
        train_set, num_replicas=d.world, rank=d.rank, shuffle=True, seed=cfg.seed
    )  # epoch seed = (seed, epoch) through set_epoch
    loader = DataLoader(
        train_set, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.workers
    )
    val_loader = DataLoader(val_set, batch_size=cfg.eval_batch_size, num_workers=cfg.workers)
    loaders = {1: (loader, val_loader)}  # by the grid's pooling (--schedule coarse-to-fine: 2)
    for pool in {p[4] for p in SCHEDULES[cfg.planner_schedule]} - {1}:
        coarse = [CoarserGrids(s, pool) for s in (train_set, val_set)]
        loaders[pool] = (DataLoader(coarse[0], batch_size=cfg.batch_size, sampler=sampler,
                                    num_workers=cfg.workers),
                         DataLoader(coarse[1], batch_size=cfg.eval_batch_size,
                                    num_workers=cfg.workers))

    # -- model / optimizer ----------------------------------------------------------------------
    if cfg.init_planner is not None:
        init = runs.read_checkpoint(Path(cfg.init_planner) / "best.pt")
        planner = runs.build_planner_from(init, bins=cfg.bins, name=cfg.planner,
                                          **planner_kwargs(cfg))
    else:
        planner = build_planner(cfg.planner, cfg.bins, **planner_kwargs(cfg))
    if cfg.init_mapper is not None:  # its weights and config (train.py checked they fit)
        mapper = runs.build_mapper_from(runs.read_checkpoint(Path(cfg.init_mapper) / "best.pt"))
    elif cfg.mapper:
        mapper = build_mapper(name=cfg.mapper, bins=cfg.bins, **mapper_kwargs(cfg, train_ds.attrs))
    else:
        mapper = None
    planner.to(device)
    if mapper is not None:
        mapper.to(device)
    params = list(planner.parameters()) + (list(mapper.parameters()) if mapper is not None else [])
    optimizer = make_optimizer(cfg, params)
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
        old_doc = json.loads((out / runs.CONFIG_FILE).read_text())
        config_doc["resumed_at_epochs"] = old_doc.get("resumed_at_epochs", []) + [start_epoch]
        # the command that made the run stays its argv; each resume's is added to the list
        config_doc["argv"] = old_doc.get("argv", config_doc["argv"])
        config_doc["resume_argvs"] = old_doc.get("resume_argvs", []) + [list(argv)]
        where["saved"] = start_epoch
        if d.main:  # lines past the checkpoint (a crash between the two writes) are dropped
            kept = [r for r in runs.read_metrics(out) if r["epoch"] <= start_epoch]
            atomic_write_text(
                "".join(json.dumps(r) + "\n" for r in kept), out / runs.METRICS_FILE
            )
    if d.main:
        atomic_write_text(
            json.dumps(config_doc, indent=2, sort_keys=True) + "\n", run_dir / runs.CONFIG_FILE
        )
        command = shlex.join(["python", "-m", "arm_idp.train", *argv]) + "\n"
        old = (run_dir / "argv.txt").read_text() if mode == "resume" else ""
        atomic_write_text(old + command, run_dir / "argv.txt")  # append-only on resume

    ddp_planner, ddp_mapper = planner, mapper
    if d.world > 1:
        ids = [device.index] if device.type == "cuda" else None
        ddp_planner = nn.parallel.DistributedDataParallel(planner, device_ids=ids)
        if mapper is not None:
            ddp_mapper = nn.parallel.DistributedDataParallel(mapper, device_ids=ids)

    # -- loop -----------------------------------------------------------------------------------
    total = cfg.total_epochs
    base_k = planner.config["k"]  # --schedule's K factors multiply the K the planner was built with
    plan = stage_plan(cfg, base_k, len(train_set), len(val_set))
    if d.main and start_epoch == 0:
        print(plan_text(cfg, plan), flush=True)
    guess = [seconds / epochs for _, epochs, seconds in plan for _ in range(epochs)]  # by epoch
    took: list[float] = []  # measured seconds of the epochs this process ran
    for epoch in range(start_epoch, total):
        stage = cfg.stage(epoch)
        *_, k_factor, pool = cfg.phase(epoch)
        planner.set_k(base_k * k_factor)
        loader, val_loader = loaders[pool]
        sampler.set_epoch(epoch)
        t0 = time.perf_counter()
        stats, step = train_epoch(
            cfg, stage, epoch, step, ddp_planner, ddp_mapper, loader, optimizer, d, total,
            progress=progress, where=where,
        )
        train_seconds = time.perf_counter() - t0
        row: dict[str, Any] = {
            "epoch": epoch + 1,
            "stage": stage,
            "step": step,
            "lr": optimizer.param_groups[0]["lr"],  # the epoch's last step's
            "k": planner.config["k"],
            "bins": cfg.bins // pool,
            "pooled": pool > 1,  # a coarse phase: trained and validated on pooled grids
            "train/seconds": train_seconds,
            "train/peak_mb": _peak_mb(device),
        }
        row.update({f"train/{k}": runs.finite_or_none(v) for k, v in stats.items()})
        rng = rng_state()  # state at the end of the epoch, before evaluation touches anything
        if d.main:
            if not runs.all_finite(planner, mapper):
                raise Diverged(
                    f"non-finite weights after epoch {epoch + 1} (step {step}); "
                    "no checkpoint written"
                )
            improved = False
            if (epoch + 1) % cfg.val_every == 0 or epoch + 1 == total:
                t1 = time.perf_counter()
                # a workspace run's planner stage is measured on the true C-space (its mapper is
                # not trained yet), its later stages on the mapper's maps, also by BFS on them
                workspace = mapper is not None and stage != "planner"
                val = runs.evaluate_loader(planner, mapper if workspace else None, val_loader,
                                           device, oracle=workspace)
                if workspace:
                    val["bfs_success"] = runs.evaluate_loader(planner, mapper, val_loader, device,
                                                              policy="bfs")["success"]
                row["val/seconds"] = time.perf_counter() - t1
                row.update({f"val/{k}": runs.finite_or_none(v) for k, v in val.items()})
                if stage == "planner" and epoch + 1 == sum(cfg.stage_span("planner")):
                    warning = unconverged_warning(val, cfg, planner.config["k"])
                    if warning:
                        print(warning, file=sys.stderr, flush=True)
                improved = cfg.chooses_best(epoch) and val["success"] > best_val
            if improved:
                best_val, best_epoch = val["success"], epoch + 1
            # none before the schedule's last phase (a phase best.pt never comes from)
            row["best/val_success"], row["best/epoch"] = (
                (best_val, best_epoch) if best_epoch else (None, None))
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
            with interrupts_deferred():  # the epoch's row and its checkpoints, or neither
                runs.append_metrics(run_dir, row)
                if improved:
                    runs.save_checkpoint(ck, run_dir / "best.pt")
                runs.save_checkpoint(ck, run_dir / "last.pt")
                if staged and not where["saved"]:  # the new run has a checkpoint: replace the old
                    _commit_staged(run_dir, out)
                    run_dir = out
                where["saved"] = epoch + 1
            took.append(time.perf_counter() - t0)
            scale = sum(took) / max(sum(guess[start_epoch: epoch + 1]), 1e-9)  # this machine
            eta = scale * sum(guess[epoch + 1:]) / 60
            print(epoch_summary(row, total, cspace_of_workspace=mapper is not None
                                and stage == "planner") + f", eta {eta:.0f} min", flush=True)
        barrier(d)
        set_rng_state(rng)

    # -- final: test metrics of the best checkpoint, figures ---------------------------------
    if d.main:
        _finish(cfg, out, device, epochs_done=total)
    barrier(d)


def _peak_mb(device: torch.device) -> float:
    """Peak memory of this process so far, MB: CUDA allocations on a GPU, else the peak resident
    set (what a second run beside it must leave room for; torch itself is ~0.3 GB of it)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 1e6
    import resource  # local: POSIX only

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return peak * (1 if sys.platform == "darwin" else 1024) / 1e6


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
        "environment": environment(),
        "gpu": torch.cuda.get_device_name(d.device) if d.device.type == "cuda" else None,
        "world_size": d.world,
        "backend": dist.get_backend() if dist.is_available() and dist.is_initialized() else None,
        "device": str(d.device),
        "argv": list(argv),
        "repo_root": str(REPO_ROOT),
    }


def _finish(
    cfg: TrainConfig, out: Path, device: torch.device, epochs_done: int,
    diverged: str | None = None,
) -> None:
    """test.json (the test metrics of best.pt, with `epochs_done`, and `diverged` when the run
    stopped diverging: `runs.current_test`), curves.png and scenes.png."""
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
        "epochs_done": epochs_done,  # last.pt's epoch: an extended run's old test is not current
        **({"diverged": diverged} if diverged else {}),
        **{k: runs.finite_or_none(v) for k, v in metrics.items()},
    }
    atomic_write_text(json.dumps(doc, indent=2) + "\n", out / "test.json")
    line = f"test ({len(test_ds)} scenes, best epoch {doc['epoch']}): {runs.result_text(doc)}"
    print(line, flush=True)
    _atomic_figure(figures.plot_curves, out / "curves.png", runs.read_metrics(out))
    if cfg.figure_scenes:
        scenes = range(min(cfg.figure_scenes, len(test_ds)))
        _atomic_figure(figures.plot_scenes, out / "scenes.png", run, test_ds, scenes)
