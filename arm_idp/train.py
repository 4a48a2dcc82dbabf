"""Train a planner on true C-spaces, or a mapper + planner on workspace images.

    python -m arm_idp.train --data data/arm2dof.h5   # ID-ConvGPPN to its fixed point, file's bins
    python -m arm_idp.train --bins 18 --planner id-vin --k 30 --epochs 10 --out runs/vin
    python -m arm_idp.train --bins 18 --mapper unet   # or --init-planner runs/vin
    torchrun --nproc-per-node 2 -m arm_idp.train --planner id-vin --device cpu

A run directory (default runs/{planner}-n{bins}-s{seed}-{YYYYmmdd-HHMMSS}) receives config.json,
argv.txt, metrics.jsonl, last.pt, best.pt (by validation %success), test.json and figures; `--out
DIR --resume` reproduces the uninterrupted run exactly (every RNG state travels in the
checkpoint). A workspace run trains `planner`, `mapper`, then `joint`. Every flag, stage, exit
status and message: docs/cli.md; the loop lives in arm_idp.learn.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from pathlib import Path

import torch.distributed as dist

from arm_idp import evaluation, runs
from arm_idp.config import (Interrupted, OneLineParser, os_error_line, set_threads,
                            signals_as_interrupt)
from arm_idp.dataset import DatasetError
from arm_idp.learn import (DIVERGED_EXIT, Diverged, TrainConfig, TrainingError, add_train_args,
                           barrier, config_from_args, given_fields, init_distributed, resolve,
                           resumed_config, run_folder, train)

_PROG = "python -m arm_idp.train"


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog=_PROG, description=__doc__.split("\n")[0],
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    add_train_args(parser)
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from last.pt")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing --out run (kept until the new run's first "
                             "checkpoint)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _resolve(parser: argparse.ArgumentParser, args: argparse.Namespace
             ) -> tuple[TrainConfig, Path, str, list[str]]:
    """(config, run folder, mode, notes to print), every input checked before anything is
    written (`learn.resolve`, `learn.run_folder`); bad input -> parser.error (one line)."""
    try:
        cfg = config_from_args(args)
        if args.resume:
            cfg = resumed_config(cfg, given_fields(args))
        cfg, notes = resolve(cfg, given_fields(args), resumed=args.resume)
        out, mode, more = run_folder(cfg, args.resume, args.force)
    except (TypeError, ValueError) as e:  # ConfigError among them
        parser.error(str(e))
    return dataclasses.replace(cfg, out=str(out)), out, mode, notes + more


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
            print(f"run {out} ({'resumed' if mode == 'resume' else 'new'}): {cfg.planner}"
                  f"{' + ' + cfg.mapper + ' mapper' if cfg.mapper else ''}, {cfg.bins} bins, "
                  f"{cfg.total_epochs} epoch{'s' * (cfg.total_epochs != 1)}, device {d.device}, "
                  f"threads {cfg.threads}", flush=True)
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
            try:
                test = runs.current_test(out) if d.main else None
            except runs.RunError:  # its checkpoint unreadable: nothing tested
                test = None
            if d.main:
                print(f"error: {e}", file=sys.stderr)
            if test is None or not test.get("diverged"):
                return 1  # diverged before its first checkpoint: there is nothing to test
            print(f"the run diverged: {out / 'test.json'} holds the test metrics of best.pt "
                  f"(epoch {test['epoch']}), flagged diverged: {evaluation.result_text(test)}",
                  file=sys.stderr, flush=True)
            return DIVERGED_EXIT
        except (TrainingError, runs.RunError) as e:
            if d.main:
                print(f"error: {e}", file=sys.stderr)
            return 1
        except (OSError, DatasetError) as e:  # a full disk, a folder gone read-only, a bad chunk
            if d.main:
                why = os_error_line(e) if isinstance(e, OSError) else _one_line(e)
                print(f"error: {why}; {_kept(out, mode, where)}", file=sys.stderr)
            return 1
        if d.main:
            print(f"run directory: {out}", flush=True)
        return 0
    finally:
        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()


def _one_line(e: BaseException) -> str:
    """The message of `e` on one line (from a DataLoader worker: its traceback's last line's)."""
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


if __name__ == "__main__":
    raise SystemExit(main())
