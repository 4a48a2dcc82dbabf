"""A run folder's life: a new run is staged beside its `--out` and replaces an old one only once
it has a checkpoint (`--force`); a resume reuses it; figures are written atomically."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from arm_idp.config import (
    pid_alive,
    replace_when_done,
)


def staging_dir(out: Path, tag: str) -> Path:
    return out.parent / f".{out.name}.{tag}-{os.getpid()}"


def remove_dead_staging(out: Path) -> None:
    """Removes staged new runs of `out` whose process died (SIGKILL leaves them), never a live
    process's."""
    for path in out.parent.glob(f".{out.name}.new-*"):
        pid = path.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(path, ignore_errors=True)


def prepare_out(out: Path, mode: str) -> tuple[Path, bool, bool]:
    """(directory this run writes to, staged beside `out`, a fresh directory of this run's).

    A new run over an existing one (--force) writes into a hidden sibling until its first
    checkpoint (`commit_staged`), so a run killed in its first seconds loses neither run. A
    run stopped before its first checkpoint removes what it wrote (staged or fresh): nothing of
    it could be resumed, and the same command then works again.
    """
    if mode == "force" and out.exists() and any(out.iterdir()):
        out = out.resolve()  # "--out ." cannot be renamed, its resolved path can
        remove_dead_staging(out)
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
