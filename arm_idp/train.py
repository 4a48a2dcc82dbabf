"""Train a planner on true C-spaces, or a mapper + planner on workspace images.

    python -m arm_idp.train --data data/arm2dof.h5 --planner id-convgppn     # bins: the file's
    python -m arm_idp.train --data data/arm2dof.h5 --bins 18 --planner id-vin --k 30 --epochs 10 --out runs/vin
    python -m arm_idp.train --data data/arm2dof.h5 --bins 18 --planner id-convgppn --mapper unet \\
        --mapper-epochs 15 --planner-epochs 15 --epochs 60          # or --init-planner runs/vin
    torchrun --nproc-per-node 2 -m arm_idp.train --data data/arm2dof.h5 --planner id-vin --device cpu

A run directory (default runs/{planner}-n{bins}-s{seed}-{YYYYmmdd-HHMMSS}) receives config.json,
argv.txt, metrics.jsonl (one line per epoch), last.pt and best.pt (by validation %success),
test.json (test metrics of best.pt), curves.png and scenes.png. `--out DIR --resume` continues
from DIR/last.pt and reproduces the uninterrupted run with the same seed exactly: the sampler is
seeded from (seed, epoch) and every RNG state travels in the checkpoint. A resume takes the run's
config; only --epochs, --joint-epochs, --workers, --device, --eval-batch-size, --val-every,
--figure-scenes, --threads and --no-progress may differ (any other flag that differs is refused).
Ctrl-C or SIGTERM stops with one line saying where, and the command that resumes (exit 130 / 143).
A run that diverges (a non-finite loss, gradient or weight, or a forward solve that does not
settle) stops with exit 3, its best checkpoint tested into test.json with `diverged` (the error):
a result, as the paper counts such runs; diverged before its first checkpoint, it exits 1.
`--force` over an existing run writes the new run aside and replaces the old one only once the
new one has its first checkpoint, so a run killed early loses neither.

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
import shlex
import shutil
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
    Interrupted,
    OneLineParser,
    add_dataclass_args,
    atomic_write_text,
    check_field_types,
    check_writable_dir,
    dataclass_from_args,
    default_threads,
    git_commit,
    interrupts_deferred,
    os_error_line,
    pid_alive,
    replace_when_done,
    resolve_device,
    set_threads,
    signals_as_interrupt,
)
from arm_idp.dataset import DatasetError
from arm_idp.mapper import build_mapper
from arm_idp.trainer import (
    STAGES,
    Diverged,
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

# flags that may differ on --resume: how long, where and how fast, not what is trained
_RESUME_MAY_CHANGE = (
    "epochs",
    "joint_epochs",
    "workers",
    "device",
    "eval_batch_size",
    "val_every",
    "figure_scenes",
    "threads",
)
DIVERGED_EXIT = 3  # the run diverged; its test.json holds best.pt's test metrics, flagged
_RUNS_DIR = "runs"
_STAMP = "%Y%m%d-%H%M%S"
_PROG = "python -m arm_idp.train"


# ---------------------------------------------------------------------------------------- config
def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=_PROG,
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dataclass_args(parser, TrainConfig)
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out from last.pt"
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace an existing --out run (kept until the new run's first checkpoint)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _flag_value(key: str, value: Any) -> str:
    return " ".join(map(str, value)) if isinstance(value, tuple) else str(value)


def _same(key: str, old: Any, new: Any) -> bool:
    if key in ("data", "init_planner") and old is not None and new is not None:
        return Path(old).resolve() == Path(new).resolve()  # one file, however it is spelled
    return old == new


def changed_flags(
    saved: TrainConfig, cfg: TrainConfig, names: list[str] | None = None
) -> list[str]:
    """"--FLAG OLD -> NEW" for each field of `names` (default: all) in which `cfg` differs from
    the `saved` run's config, leaving out what a resume may change (how long, where, how fast)."""
    names = [f.name for f in dataclasses.fields(TrainConfig)] if names is None else names
    return [
        f"{flag(k)} {_flag_value(k, getattr(saved, k))} -> {_flag_value(k, getattr(cfg, k))}"
        for k in names
        if k not in (*_RESUME_MAY_CHANGE, "out")
        and not _same(k, getattr(saved, k), getattr(cfg, k))
    ]


def _resume_config(
    parser: argparse.ArgumentParser, args: argparse.Namespace, cfg: TrainConfig
) -> TrainConfig:
    """The saved config, with the flags that may change on resume; refuses any other change."""
    if cfg.out is None:
        parser.error("--resume needs --out RUN_DIR")
    saved_path = Path(cfg.out) / runs.CONFIG_FILE
    if not (Path(cfg.out) / "last.pt").is_file() or not saved_path.is_file():
        parser.error(f"--resume: {cfg.out} holds no last.pt / config.json to resume from")
    try:
        saved = runs_config_from(json.loads(saved_path.read_text())["train"])
    except (OSError, KeyError, TypeError, ValueError) as e:
        parser.error(f"--resume: cannot read {saved_path}: {e}")
    differ = changed_flags(saved, cfg, [f.name for f in dataclasses.fields(TrainConfig)
                                        if getattr(args, f.name, None) is not None])
    if differ:
        parser.error(
            f"--resume: {', '.join(differ)} differ from the run in {cfg.out}; a resume may only "
            f"change {', '.join(flag(k) for k in _RESUME_MAY_CHANGE)} and --no-progress "
            "(start a new run with another --out to train something else)"
        )
    given = {k: getattr(cfg, k) for k in _RESUME_MAY_CHANGE if getattr(args, k, None) is not None}
    given.setdefault("threads", None)  # a thread count belongs to the machine, not to the run
    try:
        return dataclasses.replace(saved, **given, out=cfg.out)
    except (TypeError, ValueError) as e:
        parser.error(f"--resume: {e}")


def flag(name: str) -> str:
    """The command-line flag of a TrainConfig field."""
    return "--" + name.replace("_", "-")


def _resolve(
    parser: argparse.ArgumentParser, args: argparse.Namespace
) -> tuple[TrainConfig, Path, str, list[str]]:
    """Validates every input before anything is written; bad input -> parser.error (one line).

    Returns:
        (config, run directory, mode, notes to print): mode is "new", "force", "resume" or
        "finished" (a resume of a run that has done every asked epoch: nothing to do).
    """
    from arm_idp.dataset import SPLITS, ArmDataset, choose_bins
    from arm_idp.planners import PLANNERS, build_planner

    try:
        cfg = dataclass_from_args(TrainConfig, args)
    except (TypeError, ValueError) as e:
        parser.error(str(e))
    notes = []
    if args.resume:
        cfg = _resume_config(parser, args, cfg)
    elif args.bins is None:  # the file's resolution, said aloud (the card's gen --bins 36 case)
        try:
            bins, note = choose_bins(cfg.data, None)
        except DatasetError as e:
            parser.error(str(e))
        cfg = dataclasses.replace(cfg, bins=bins)
        notes.append(note)
    cfg = dataclasses.replace(cfg, threads=cfg.threads or default_threads())
    if cfg.planner not in PLANNERS and cfg.init_planner is None:
        parser.error(f"unknown planner {cfg.planner!r}; choose from {sorted(PLANNERS)}")
    try:
        resolve_device(cfg.device)
    except ValueError as e:
        parser.error(str(e))
    try:
        for split in SPLITS:
            ds = ArmDataset(cfg.data, split, cfg.bins, with_image=True if cfg.mapper else None)
            if len(ds) == 0:  # an empty split trains, validates or tests nothing
                parser.error(
                    f"{cfg.data}: the {split} split is empty; training needs train, val and "
                    "test scenes"
                )
    except DatasetError as e:
        msg = str(e)
        if cfg.mapper and "workspace" in msg:
            msg += f" (--mapper {cfg.mapper} needs them)"
        parser.error(msg)
    try:  # say which key wants which type, naming the flag (not a failed comparison later)
        opts = parse_opts(cfg.planner_opt, "--planner-opt")
        if cfg.planner in PLANNERS:
            check_field_types(PLANNERS[cfg.planner].config_cls, opts, "--planner-opt")
        if cfg.mapper:  # built for the file's image size, which a mapper cannot change
            try:  # the mapper checks its own options (each registry entry has its own)
                build_mapper(
                    name=cfg.mapper, bins=cfg.bins, **mapper_kwargs(cfg, ds.attrs)
                )
            except (TypeError, ValueError) as e:
                msg = str(e)
                raise ValueError(msg if msg.startswith("--") else f"--mapper-opt: {msg}") from e
    except (TypeError, ValueError) as e:
        parser.error(str(e) if str(e).startswith("--") else f"bad --mapper-opt: {e}")
    if cfg.init_planner is not None:
        try:
            ck = runs.read_checkpoint(Path(cfg.init_planner) / "best.pt")
        except runs.RunError as e:
            parser.error(f"--init-planner: {e}")
        cfg, note = _init_planner_config(parser, args, cfg, ck)
        notes += [note] if note else []
    try:  # every planner value is checked at build time, before any file is written
        if cfg.init_planner is not None:
            planner = runs.build_planner_from(ck, bins=cfg.bins, name=cfg.planner,
                                              **planner_kwargs(cfg))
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
    try:  # a read-only or foreign directory fails now, not at the first checkpoint
        check_writable_dir(out)
        if args.force and out.exists():  # the new run is staged beside it
            check_writable_dir(out.parent)
    except OSError as e:
        parser.error(f"--out {out}: {e}")
    mode = "resume" if args.resume else ("force" if args.force else "new")
    if args.resume:
        try:
            done = runs.read_checkpoint(out / "last.pt")["epoch"]
        except runs.RunError as e:
            parser.error(f"--resume: {e}")
        test = runs.current_test(out)
        if test is not None and test.get("diverged"):
            notes.append(f"{out} diverged after {done} epochs ({test['diverged']}); its test.json "
                         "is its result, nothing rewritten (--force starts it over)")
            mode = "finished"
        elif test is not None and done >= cfg.total_epochs:
            notes.append(
                f"{out} is finished: {done} of {cfg.total_epochs} epochs done and tested; "
                f"nothing rewritten (--epochs N with N > {done} extends it)"
            )
            mode = "finished"
    return dataclasses.replace(cfg, out=str(out)), out, mode, notes


def _init_planner_config(
    parser: argparse.ArgumentParser, args: argparse.Namespace, cfg: TrainConfig,
    ck: dict[str, Any],
) -> tuple[TrainConfig, str]:
    """The config of a run that starts from --init-planner's checkpoint `ck`: its planner (or
    --planner, when that is the other form of the same family: `convgppn` and `id-convgppn`
    share their parameters) and, at another resolution, its K scaled by bins / trained bins
    unless --k is given. Returns (config, a note for the user or "")."""
    from arm_idp.planners import PLANNERS

    held = ck["planner_name"]
    family = held.removeprefix("id-")
    name = cfg.planner if args.resume else held  # a resumed run keeps the name it chose
    if args.planner is not None and not args.resume:
        if args.planner.removeprefix("id-") != family or args.planner not in PLANNERS:
            parser.error(
                f"--init-planner: {cfg.init_planner} holds a {held!r} planner; --planner "
                f"{args.planner!r} cannot start from it (choose {family!r} or 'id-{family}', "
                "or drop --planner)"
            )
        name = args.planner
    note = ""
    trained_bins = int(ck["planner_bins"])
    if trained_bins != cfg.bins and cfg.k is None:
        k = runs.scaled_k(int(ck["planner_config"]["k"]), trained_bins, cfg.bins)
        cfg = dataclasses.replace(cfg, k=k)
        note = (f"--init-planner: {cfg.init_planner} was trained at {trained_bins} bins with "
                f"K={ck['planner_config']['k']}; fine-tuning at {cfg.bins} bins with K={k} "
                "(scaled by bins; --k sets it)")
    return dataclasses.replace(cfg, planner=name), note


# ------------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    argv = list(argv) if argv is not None else sys.argv[1:]
    try:
        try:
            d = init_distributed(args.device or TrainConfig.device)
        except ValueError as e:
            parser.error(str(e))
        cfg, out, mode, notes = _resolve(parser, args)
        if mode == "finished":
            if d.main:
                print(notes[-1], flush=True)
            return 0
        set_threads(cfg.threads)
        barrier(d)  # every rank has validated before rank 0 creates the run directory
        if d.world > 1:  # one name for all ranks (the default name holds a time stamp)
            box = [str(out)]
            dist.broadcast_object_list(box, src=0)
            out = Path(box[0])
            cfg = dataclasses.replace(cfg, out=str(out))
        if d.main:
            print(
                f"run {out} ({'resumed' if mode == 'resume' else 'new'}): {cfg.planner}"
                f"{' + ' + cfg.mapper + ' mapper' if cfg.mapper else ''}, {cfg.bins} bins, "
                f"{cfg.total_epochs} epoch{'s' * (cfg.total_epochs != 1)}, device {d.device}, "
                f"threads {cfg.threads}",
                flush=True,
            )
            for note in notes:
                print(note, flush=True)
        where = {"epoch": 0, "step": 0, "saved": 0}
        try:
            with signals_as_interrupt():
                train(cfg, out, mode, d, argv, progress=not args.no_progress, where=where)
        except Interrupted as e:
            if d.main:
                print(_interrupt_line(e, out, mode, where), file=sys.stderr, flush=True)
            return 128 + e.signum
        except Diverged as e:
            test = runs.current_test(out) if d.main else None
            if d.main:
                print(f"error: {e}", file=sys.stderr)
            if test is None or not test.get("diverged"):
                return 1  # diverged before its first checkpoint: there is nothing to test
            print(f"the run diverged: {out / 'test.json'} holds the test metrics of best.pt "
                  f"(epoch {test['epoch']}), flagged diverged: {runs.result_text(test)}",
                  file=sys.stderr, flush=True)
            return DIVERGED_EXIT
        except (TrainingError, runs.RunError) as e:
            if d.main:
                print(f"error: {e}", file=sys.stderr)
            return 1
        except OSError as e:  # a full disk, a directory gone read-only mid-run
            if d.main:
                print(f"error: {os_error_line(e)}; {_kept(out, mode, where)}", file=sys.stderr)
            return 1
        except DatasetError as e:  # a corrupt chunk read mid-run (DatasetError names the place)
            if d.main:
                print(f"error: {_one_line(e)}; {_kept(out, mode, where)}", file=sys.stderr)
            return 1
        if d.main:
            print(f"run directory: {out}", flush=True)
        return 0
    finally:
        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()


def _one_line(e: BaseException) -> str:
    """The message of `e` on one line; an error re-raised from a DataLoader worker carries the
    worker's traceback in its message, whose last line is the original "Type: message"."""
    text = str(e).strip()
    if "Traceback" in text:
        last = text.splitlines()[-1]
        text = last.split(": ", 1)[1] if ": " in last else last
    return text.splitlines()[0] if text else type(e).__name__


def _kept(out: Path, mode: str, where: dict[str, int]) -> str:
    """What is left of the run after a stop, and the command that continues it."""
    if where["saved"]:
        resume = shlex.join(["python", "-m", "arm_idp.train", "--out", str(out), "--resume"])
        return f"last.pt holds epoch {where['saved']}; resume with: {resume}"
    if mode == "force":
        return f"no checkpoint yet: nothing kept, and the previous run in {out} is untouched"
    return "no checkpoint yet: nothing kept (run the same command again)"


def _interrupt_line(e: Interrupted, out: Path, mode: str, where: dict[str, int]) -> str:
    at = f"epoch {where['epoch']} step {where['step']}" if where["epoch"] else "before training"
    return f"interrupted by {e.name} at {at}; {_kept(out, mode, where)}"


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
    from arm_idp.dataset import ArmDataset
    from arm_idp.planners import build_planner

    device = d.device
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
        planner = runs.build_planner_from(init, bins=cfg.bins, name=cfg.planner,
                                          **planner_kwargs(cfg))
    else:
        planner = build_planner(cfg.planner, cfg.bins, **planner_kwargs(cfg))
    mapper = (
        build_mapper(
            name=cfg.mapper, bins=cfg.bins, **mapper_kwargs(cfg, train_ds.attrs)
        )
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
    warned = False  # the unconverged-share warning, said once a run
    for epoch in range(start_epoch, total):
        stage = cfg.stage(epoch)
        for group in optimizer.param_groups:  # set each epoch: a resumed run gets it too
            group["lr"] = cfg.stage_lr(stage)
        sampler.set_epoch(epoch)
        t0 = time.perf_counter()
        stats, step = train_epoch(
            cfg, stage, epoch, step, ddp_planner, ddp_mapper, loader, optimizer, d, total,
            progress=progress, where=where,
        )
        train_seconds = time.perf_counter() - t0
        warning = unconverged_warning(stats, cfg, epoch)
        if warning and d.main and not warned:  # once a run: each epoch line shows the share
            print(warning, file=sys.stderr, flush=True)
            warned = True
        row: dict[str, Any] = {
            "epoch": epoch + 1,
            "stage": stage,
            "step": step,
            "lr": optimizer.param_groups[0]["lr"],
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
            with interrupts_deferred():  # the epoch's row and its checkpoints, or neither
                runs.append_metrics(run_dir, row)
                if improved:
                    runs.save_checkpoint(ck, run_dir / "best.pt")
                runs.save_checkpoint(ck, run_dir / "last.pt")
                if staged and not where["saved"]:  # the new run has a checkpoint: replace the old
                    _commit_staged(run_dir, out)
                    run_dir = out
                where["saved"] = epoch + 1
            print(epoch_summary(row, total), flush=True)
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


if __name__ == "__main__":
    raise SystemExit(main())
