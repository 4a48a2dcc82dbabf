"""A run folder's life: a new run is staged beside its `--out` and replaces an old one only once
it has a checkpoint (`--force`); a resume reuses it; figures are written atomically; config.json
says what the run is and where it ran."""

from __future__ import annotations

import datetime
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from arm_idp import __version__, runs
from arm_idp.config import (REPO_ROOT, check_writable_dir, environment, git_commit, pid_alive,
                            replace_when_done, to_dict)
from arm_idp.learn.config import STAGES
from arm_idp.learn.resolve import ConfigError

RUNS_DIR = "runs"  # where a run without --out goes, as runs/{planner}-n{bins}-s{seed}-{stamp}


def run_folder(cfg: Any, resume: bool, force: bool) -> tuple[Path, str, list[str]]:
    """(folder, mode, notes) of a run about to start, checked before anything is written: mode
    "new", "force", "resume" or "finished" (a resume with nothing to do: the last note says so)."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    name = f"{cfg.planner}-n{cfg.bins}-s{cfg.seed}-{stamp}"
    out = Path(cfg.out) if cfg.out else Path(RUNS_DIR) / name
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a directory")
    if out.exists() and not resume and not force and any(out.iterdir()):
        raise ConfigError(f"--out {out} exists; pass --force to overwrite or --resume to continue")
    try:  # a read-only or foreign directory fails now, not at the first checkpoint
        check_writable_dir(out)
        if force and out.exists():  # the new run is staged beside it
            check_writable_dir(out.parent)
    except OSError as e:
        raise ConfigError(f"--out {out}: {e}") from None
    if not resume:
        return out, "force" if force else "new", []
    try:
        done = runs.checkpoint_epoch(out / "last.pt")
    except runs.RunError as e:
        raise ConfigError(f"--resume: {e}") from None
    test = runs.current_test(out)
    if test is not None and test.get("diverged"):
        return out, "finished", [f"{out} diverged after {done} epochs ({test['diverged']}); its "
                                 "test.json is its result, nothing rewritten (--force starts it "
                                 "over)"]
    if test is not None and done >= cfg.total_epochs:
        return out, "finished", [f"{out} is finished: {done} of {cfg.total_epochs} epochs done "
                                 f"and tested; nothing rewritten (--epochs N with N > {done} "
                                 "extends it)"]
    return out, "resume", []


def staging_dir(out: Path, tag: str) -> Path:
    return out.parent / f".{out.name}.{tag}-{os.getpid()}"


def prepare_out(out: Path, mode: str) -> tuple[Path, bool, bool]:
    """(directory this run writes to, staged beside `out`, a fresh directory of this run's). A
    --force run writes into a hidden sibling until its first checkpoint (`commit_staged`), so a
    run killed early loses neither run; one stopped before it removes what it wrote (nothing of
    it could be resumed), so the same command then works again."""
    if mode == "force" and out.exists() and any(out.iterdir()):
        out = out.resolve()  # "--out ." cannot be renamed, its resolved path can
        for path in out.parent.glob(f".{out.name}.new-*"):  # staged runs SIGKILL left behind
            pid = path.name.rsplit("-", 1)[-1]
            if pid.isdigit() and not pid_alive(int(pid)):
                shutil.rmtree(path, ignore_errors=True)
        staged = staging_dir(out, "new")
        shutil.rmtree(staged, ignore_errors=True)
        staged.mkdir(parents=True)
        return staged, True, True
    fresh = mode != "resume" and not (out.exists() and any(out.iterdir()))
    out.mkdir(parents=True, exist_ok=True)
    return out, False, fresh


def commit_staged(staged: Path, out: Path) -> None:
    """Puts the staged new run in place of the old one: old aside, new in, old removed."""
    out = out.resolve()
    aside = staging_dir(out, "old")
    os.rename(out, aside)
    os.rename(staged, out)
    shutil.rmtree(aside)


def atomic_figure(plot: Any, path: Path, *args: Any) -> None:
    """Draws a figure to a temporary name and renames it (a full disk leaves no half PNG)."""
    with replace_when_done(path) as tmp:
        plot(*args, tmp)


def config_document(cfg: Any, planner: Any, mapper: Any, attrs: dict[str, Any], d: Any,
                    argv: list[str]) -> dict[str, Any]:
    """config.json: the run's TrainConfig, its stages, planner and mapper (name, config,
    parameter count), the data file's attributes, and where and how it ran."""

    def module(m: Any) -> dict[str, Any]:
        return {"name": m.name, "config": dict(m.config),
                "parameters": sum(p.numel() for p in m.parameters())}

    return {
        "train": to_dict(cfg),
        "stage_epochs": dict(zip(STAGES, cfg.stage_epochs())),
        "planner": {**module(planner), "bins": planner.bins},
        "mapper": None if mapper is None else module(mapper),
        "data_attrs": json.loads(json.dumps(attrs, default=str)),
        "git_commit": git_commit(), "package_version": __version__,
        "torch_version": torch.__version__, "environment": environment(),
        "gpu": torch.cuda.get_device_name(d.device) if d.device.type == "cuda" else None,
        "world_size": d.world,
        "backend": dist.get_backend() if dist.is_available() and dist.is_initialized() else None,
        "device": str(d.device), "argv": list(argv), "repo_root": str(REPO_ROOT),
    }
