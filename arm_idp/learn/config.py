"""`TrainConfig`: every flag of `python -m arm_idp.train`, checked where it is built, with the
schedule it implies (stages, phases, rates); and the helpers that turn it into a planner's or a
mapper's keyword arguments, or read one back from a saved config.json."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

from arm_idp.config import default_threads, from_dict
from arm_idp.nets.mapper import MAPPERS, canonical, config_cls, stored_name
from arm_idp.nets.planners import PLANNERS, IterConfig
from arm_idp.world.expert import MIN_BINS

OPTIMIZERS = ("rmsprop", "adam")
LR_DECAYS = ("constant", "cosine")
DEFAULT_JAC_WEIGHT = 0.5  # --jac-weight of implicit planners: keeps them near a fixed point
DEFAULT_EPOCHS = 22  # the planner's epochs under a constant schedule (else its weights' sum)
DEFAULT_JOINT_EPOCHS = 3  # a workspace run's joint epochs after its mapper's, below 36 bins
COARSE_FROM_BINS = 36  # the bins from which a fresh implicit planner trains coarse-to-fine
# A forward solve that ends above this relative residual did not settle; a batch where more than
# DIVERGE_SHARE did not stops the run (non-finite residuals always do).
DIVERGE_RESIDUAL, DIVERGE_SHARE = 0.5, 0.5
# The planner stage's last validation warns when more than this share of its samples missed the
# forward tolerance within K (plans may then change with K).
UNCONVERGED_WARN = 0.1
EVAL_BATCH_SIZE = 64  # validation and test batches (no gradient: larger than training's)
# --schedule: the planner stage's epochs in phases, each (its weight in the epochs, factors of
# --lr, --jac-weight and K, and the grid's pooling: 2 trains on grids of half the --bins).
# "fixed-point": the three chained runs that reach ID-ConvGPPN's fixed point made one run
# (docs/studies/fixed-point.md). "coarse-to-fine": those phases on grids pooled to half the bins,
# then one full-resolution epoch at 4 x K, a quarter of the cost (docs/studies/transfer.md).
SCHEDULES: dict[str, tuple[tuple[int, float, float, int, int], ...]] = {
    "constant": ((1, 1.0, 1.0, 1, 1),),
    "fixed-point": ((15, 1.0, 1.0, 1, 1), (5, 0.2, 2.0, 1, 1), (2, 0.1, 2.0, 2, 1)),
    "coarse-to-fine": ((15, 1.0, 1.0, 1, 2), (5, 0.2, 2.0, 1, 2), (2, 0.1, 2.0, 2, 2),
                       (1, 0.1, 2.0, 4, 1)),
}
DEVICES = ("auto", "cpu", "cuda")
# The planner on the true C-space first, so that the mapper stage is measured through a trained
# planner (best.pt: `TrainConfig.chooses_best`).
STAGES = ("planner", "mapper", "joint")


@dataclass(frozen=True)
class TrainConfig:
    """Every flag of `arm_idp.train` (docs/spec.md §7 defaults: RMSprop 1e-3, batch 32)."""

    data: str = field(default="data/arm2dof.h5", metadata={"help": "dataset file (arm_idp.gen)"})
    # 18: the default in code; the CLI reads an unset --bins from the file (dataset.choose_bins)
    bins: int = field(default=18, metadata={
        "help": "C-space resolution n, one of the file's (default: the file's only one, or "
                "the smallest of several)"})
    planner: str = field(default="id-convgppn",
                         metadata={"help": f"planner, one of {sorted(PLANNERS)}"})
    k: int | None = field(default=None, metadata={
        "help": "unrolled steps (vin, symvin, convgppn) or most forward iterations (id-) "
                f"(default: 60 for convgppn, {IterConfig.k} for vin and symvin)"})
    planner_opt: tuple[str, ...] = field(default=(), metadata={
        "extend": True, "metavar": "KEY=VALUE",
        "help": "planner config, JSON values: hidden=32 l_h=16 k_bwd=15 tol=1e-3 ... "
                "(each planner's keys: docs/cli.md)"})
    epochs: int | None = field(default=None, metadata={
        "help": "total epochs, all stages (default: the planner's, 22, or 23 under "
                "coarse-to-fine; a workspace run: the sum of its stages')"})
    batch_size: int = field(default=32, metadata={"help": "batch size (per process under DDP)"})
    lr: float = field(default=1e-3, metadata={"help": "learning rate (each stage's start)"})
    lr_decay: str = field(default="constant", metadata={
        "opt": True,
        "help": f"learning-rate schedule within each stage, one of {list(LR_DECAYS)} "
                "(cosine: from the stage's rate to 0 at its last step)"})
    schedule: str | None = field(default=None, metadata={
        "help": f"one of {list(SCHEDULES)} (default: fixed-point for id- planners, "
                f"coarse-to-fine for a fresh one from {COARSE_FROM_BINS} bins, constant for "
                "unrolled ones; docs/cli.md)"})
    optimizer: str = field(default="rmsprop",
                           metadata={"opt": True, "help": f"one of {list(OPTIMIZERS)}"})
    clip: float | None = field(default=10.0, metadata={
        "opt": True, "help": "clip the gradient norm to this (inf: no clipping)"})
    seed: int = field(default=0, metadata={"help": "seed of initialisation and sampling"})
    device: str = field(default="auto", metadata={"help": f"one of {list(DEVICES)} (or cuda:K)"})
    workers: int = field(default=0, metadata={"opt": True, "help": "DataLoader worker processes"})
    threads: int | None = field(default=None, metadata={
        "help": "torch threads of this process (default: half the usable cores, here "
                f"{default_threads()}, so that two runs share the machine)"})
    out: str | None = field(default=None, metadata={
        "help": "run directory (default runs/{planner}-n{bins}-s{seed}-{YYYYmmdd-HHMMSS})"})
    train_limit: int | None = field(default=None, metadata={
        "help": "use only the first N train samples (default: all)"})
    val_limit: int | None = field(default=None, metadata={
        "opt": True, "help": "use only the first N val samples (default: all)"})
    mapper: str | None = field(default=None, metadata={
        "help": f"workspace task with this mapper {sorted(MAPPERS)}"})
    mapper_opt: tuple[str, ...] = field(default=(), metadata={
        "extend": True, "metavar": "KEY=VALUE",
        "help": "mapper config, each mapper's own (docs/cli.md)"})
    planner_epochs: int | None = field(default=None, metadata={
        "help": "stage 1: planner epochs on the true C-space (default: the --schedule's, "
                "or 0 with --init-planner)"})
    mapper_epochs: int = field(default=6, metadata={"help": "stage 2: mapper pre-training epochs"})
    joint_lr: float | None = field(default=None, metadata={
        "opt": True,
        "help": "stage 3's learning rate (default: --lr x the --schedule's last phase, the "
                "planner's last rate: 1e-4 under fixed-point; --lr with --init-planner). With "
                "--init-planner the planner's optimizer state starts empty there, so RMSprop's "
                "first steps are ~10x the rate"})
    init_planner: str | None = field(default=None, metadata={
        "help": "start the planner from this run directory's best.pt (its architecture)"})
    init_mapper: str | None = field(default=None, metadata={
        "help": "start the mapper from this workspace run's best.pt (its mapper and config; "
                "implies --mapper; --mapper-epochs 0: straight to the joint stage)"})
    jac_weight: float | None = field(default=None, metadata={
        "help": "weight of the Jacobian penalty at z* (default: "
                f"{DEFAULT_JAC_WEIGHT} for id- planners, 0 (off) for unrolled ones)"})
    tile: int = field(default=1, metadata={
        "opt": True,
        "help": "train and validate on each C-space tiled T x T (one goal, BFS labels "
                "recomputed): paths up to T times longer at the same resolution; the test stays "
                "plain"})
    upsample: int = field(default=1, metadata={
        "opt": True,
        "help": "train and validate on each C-space upsampled U times (U x U blocks, BFS "
                "labels recomputed), before tiling; the test stays plain"})
    sdf_weight: float = field(default=0.0, metadata={
        "opt": True,
        "help": "weight of a loss on the unet mapper's sub-pixel stage (--mapper-opt "
                "subpixel=W) in the mapper stage: the L1 error of its signed distance against "
                "the exact one of the stored polygons, near their edges (0: off, the stage "
                "learns from the mapper's BCE alone)"})
    figure_scenes: int = field(default=4,
                               metadata={"opt": True, "help": "test scenes in scenes.png"})

    def __post_init__(self) -> None:
        for name, choices in (("optimizer", OPTIMIZERS), ("schedule", SCHEDULES),
                              ("lr_decay", LR_DECAYS)):
            if getattr(self, name) not in (*choices, None):
                raise ValueError(f"unknown {flag(name)} {getattr(self, name)!r}; choose from "
                                 f"{list(choices)}")
        if self.mapper is not None:
            object.__setattr__(self, "mapper", canonical(self.mapper))  # `kinematic` -> `unet`
            if self.mapper not in MAPPERS:
                raise ValueError(f"unknown mapper {self.mapper!r}; choose from {sorted(MAPPERS)}")
        lowest = {"bins": MIN_BINS, "batch_size": 1, "epochs": 1, "train_limit": 1,
                  "val_limit": 1, "threads": 1, "tile": 1, "upsample": 1, "figure_scenes": 0,
                  "workers": 0, "mapper_epochs": 0, "planner_epochs": 0, "jac_weight": 0,
                  "sdf_weight": 0}
        for name, low in lowest.items():  # 0 samples or epochs would train nothing; NaN fails
            value = getattr(self, name)
            if value is not None and not value >= low:
                raise ValueError(f"{flag(name)} must be >= {low}, got {value}")
        for name in ("lr", "clip", "joint_lr"):
            if getattr(self, name) is not None and not getattr(self, name) > 0:
                raise ValueError(f"{flag(name)} must be > 0, got {getattr(self, name)}")
        if self.sdf_weight > 0 and self.mapper is None and self.init_mapper is None:
            raise ValueError(f"{flag('sdf_weight')} trains a mapper's sub-pixel stage: give "
                             "--mapper unet --mapper-opt subpixel=W")
        reshaped = (self.tile, self.upsample) != (1, 1)
        if any(p[4] > 1 for p in SCHEDULES[self.planner_schedule]):
            if reshaped:
                raise ValueError("--schedule coarse-to-fine pools the stored grids: it cannot "
                                 "also tile or upsample them")
            if self.bins % 2 or self.bins // 2 < MIN_BINS:
                raise ValueError(f"--schedule coarse-to-fine trains on half the bins: --bins "
                                 f"{self.bins} is not an even number >= {2 * MIN_BINS}")
        if self.mapper is not None and reshaped:
            raise ValueError("--train-opt tile and upsample reshape the C-space, not the "
                             "workspace image: they train a planner without --mapper")
        p, m, j = self.stage_epochs()
        if self.mapper is not None and j < 0:
            raise ValueError(f"--epochs {self.epochs} is less than --mapper-epochs {m} + "
                             f"--planner-epochs {p}")
        if self.mapper is not None and m + j == 0:
            raise ValueError("a workspace run needs a mapper or joint epoch (its best.pt is "
                             "chosen among them): raise --epochs or --mapper-epochs")

    def stage_epochs(self) -> tuple[int, int, int]:
        """(planner, mapper, joint) epochs, in STAGES' order; a C-space run is all `planner`."""
        phases = SCHEDULES[self.planner_schedule]
        default = DEFAULT_EPOCHS if len(phases) == 1 else sum(p[0] for p in phases)
        if self.mapper is None:
            return (self.epochs or default), 0, 0
        p = self.planner_epochs
        if p is None:
            p = 0 if self.init_planner else default
        if self.epochs is None:
            j = DEFAULT_JOINT_EPOCHS if self.bins < COARSE_FROM_BINS else 0
        else:
            j = self.epochs - self.mapper_epochs - p
        return p, self.mapper_epochs, j

    def stage_span(self, stage: str) -> tuple[int, int]:
        """(first 0-based epoch, epochs) of `stage`."""
        epochs = self.stage_epochs()
        i = STAGES.index(stage)
        return sum(epochs[:i]), epochs[i]

    def phase(self, epoch: int) -> tuple[float, float, int, int]:
        """(factors of --lr, --jac-weight and K, and the grid's pooling) of 0-based `epoch`: its
        phase of the planner stage (the last after it; all ones for a run without one)."""
        first, count = self.stage_span("planner")
        phases = SCHEDULES[self.planner_schedule]
        if count == 0:  # a run without a planner stage
            return 1.0, 1.0, 1, 1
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
        """Whether 0-based `epoch` may be best.pt: a workspace run's mapper and joint epochs, a
        C-space run's epochs of its schedule's last phase (the planner at the K it keeps)."""
        if self.mapper is not None:
            return self.stage(epoch) != "planner"
        return self.phase(epoch) == self.phase(self.total_epochs - 1)

    def stage_lr(self, stage: str, progress: float, epoch: int = 0) -> float:
        """Learning rate of `stage` after `progress` (0 to 1) of its steps: --lr times the
        --schedule factor at 0-based `epoch` (joint: joint_lr when given; mapper: --lr), constant
        or cosine-decayed."""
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


# Settings that are not flags of their own (one study's, or rarely changed): --train-opt KEY=VALUE.
TRAIN_OPTS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.metadata.get("opt"))


def flag(name: str) -> str:
    """How a user sets TrainConfig field `name` on train's command line."""
    return f"--train-opt {name}" if name in TRAIN_OPTS else "--" + name.replace("_", "-")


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


def format_opts(opts: dict[str, Any]) -> tuple[str, ...]:
    """dict -> KEY=VALUE items, as `parse_opts` reads them back (JSON values; plain strings)."""
    return tuple(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in opts.items())


def planner_kwargs(cfg: TrainConfig) -> dict[str, Any]:
    """Planner config from --planner-opt and --k; --jac-weight needs a Hutchinson probe, so
    jac_samples defaults to 1 then."""
    kw = parse_opts(cfg.planner_opt, "--planner-opt")
    if cfg.k is not None:
        kw["k"] = cfg.k
    if cfg.penalty > 0:
        kw.setdefault("jac_samples", 1)
    return kw


def check_planner(cfg: TrainConfig, name: str, planner: Any) -> None:
    """ValueError when the flags ask planner `name` (checked config `planner`) for what it lacks."""
    if cfg.penalty > 0 and not (PLANNERS[name].implicit and planner.jac_samples > 0):
        raise ValueError(f"--jac-weight needs an implicit (id-) planner with jac_samples >= 1, "
                         f"got {name} with jac_samples={planner.jac_samples}")


def check_mapper(cfg: TrainConfig, name: str, mapper: Any) -> None:
    """ValueError when the flags ask mapper `name` (checked config `mapper`) for what it lacks."""
    if cfg.sdf_weight > 0 and not getattr(mapper, "subpixel", 0):
        raise ValueError(f"{flag('sdf_weight')} needs the unet mapper's sub-pixel stage "
                         f"(--mapper-opt subpixel=W); this {name} mapper has none")


def mapper_kwargs(cfg: TrainConfig, attrs: dict[str, Any]) -> dict[str, Any]:
    """Mapper config from --mapper-opt for the data file (attributes `attrs`): its image_size
    and, for a mapper that models the labels (`unet`), its label unless --mapper-opt sets one."""
    kw = parse_opts(cfg.mapper_opt, "--mapper-opt")
    image_size = int(attrs["image_size"])
    if kw.get("image_size", image_size) != image_size:
        raise ValueError(f"--mapper-opt image_size={kw['image_size']} differs from the "
                         f"dataset's image size {image_size}")
    fields = {f.name for f in dataclasses.fields(config_cls(cfg.mapper))}
    if "label" in fields and "label" not in kw and "label" in attrs:
        kw["label"] = str(attrs["label"])
    return {**kw, "image_size": image_size}


# What a field meant before its default changed (or before it existed): a saved config without
# the key was trained with this value.
_LEGACY_DEFAULTS = {"epochs": 60, "mapper_epochs": 15, "clip": None, "jac_weight": 0.0,
                    "schedule": "constant"}
# Flags since made constants or removed, at the values a saved config may hold (any other value
# trained what today's flags cannot say; `_ANY`: it never changed what was trained).
_ANY = object()
_RETIRED = {"diverge_residual": DIVERGE_RESIDUAL, "diverge_share": DIVERGE_SHARE,
            "unconverged_warn": UNCONVERGED_WARN, "joint_epochs": None, "eval_batch_size": _ANY,
            "val_every": 1, "mapper_lambda": 1.0, "freeze_planner": False, "freeze_mapper": False,
            "dist_power": 0.0, "mirror": 0.0, "reach_weight": 0.0}
# Planner flags since folded into --planner-opt: a saved value joins the config's planner_opt.
_PLANNER_FLAGS = ("k_bwd", "solver_fwd", "solver_bwd", "tol", "hidden", "l_q", "l_h", "kernel")


def runs_config_from(saved: dict[str, Any]) -> TrainConfig:
    """TrainConfig from a saved config.json: a missing key takes the value the run was trained
    with (`_LEGACY_DEFAULTS`), its mapper today's name (`mapper.stored_name`)."""
    d = {**_LEGACY_DEFAULTS, **saved["train"]}
    for key, value in _RETIRED.items():
        if key in d and d.pop(key) != value and value is not _ANY:
            raise ValueError(f"trained with --{key.replace('_', '-')} {saved['train'][key]}, a "
                             f"flag since retired (today's value: {value})")
    folded = {k: d.pop(k) for k in _PLANNER_FLAGS if k in d}
    opts = {**parse_opts(tuple(d.get("planner_opt", ())), "planner_opt"),
            **{k: v for k, v in folded.items() if v is not None}}  # the named flags won
    d["planner_opt"] = format_opts(opts)
    if saved.get("mapper"):
        d["mapper"] = stored_name(saved["mapper"]["name"], saved["mapper"]["config"])
    return from_dict(TrainConfig, d)
