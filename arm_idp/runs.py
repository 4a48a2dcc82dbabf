"""Trained runs: checkpoint format, atomic save, reload, and the run folder's files (metrics,
the current test); choosing actions and scoring them is arm_idp.evaluation.

A checkpoint is a flat dict (nanoGPT style)::

    format        int, CHECKPOINT_FORMAT
    planner       planner state_dict          planner_name, planner_bins, planner_config
    mapper        mapper state_dict or None   mapper_name, mapper_config (None without a mapper)
    optimizer     optimizer state_dict
    epoch         completed epochs            step: optimizer steps so far
    best_val      best validation %success so far (fraction)   best_epoch
    config        the run's training config (dict, as in config.json)
    rng           {"torch", "numpy", "python", "cuda"} generator states at the end of `epoch`
"""

from __future__ import annotations

import errno
import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from arm_idp.config import atomic_write_text, replace_when_done
from arm_idp.nets.mapper import build_mapper, stored_name

CHECKPOINT_FORMAT = 1
CHECKPOINT_NAMES = ("best", "last")
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"


class RunError(ValueError):
    """A run directory or checkpoint that is missing, incomplete or foreign (one-line message)."""


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """torch.save to a temporary file beside `path`, then os.replace (never a partial file)."""
    path = Path(path)
    with replace_when_done(path) as tmp:
        try:
            torch.save(obj, tmp)
        except RuntimeError as e:  # torch reports a failed write as "file write failed"
            raise _write_error(path, e) from None


def _write_error(path: Path, e: RuntimeError) -> OSError:
    """The OSError behind torch's RuntimeError of a failed save: ENOSPC when the disk is full
    (torch.save's C++ writer loses the errno, so a full disk is recognised by its free space)."""
    try:
        st = os.statvfs(path.parent)
        full = st.f_bavail * st.f_frsize < (1 << 20)
    except OSError:
        full = False
    if full:
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
    return OSError(errno.EIO, f"write failed ({str(e).splitlines()[0][:120]})", str(path))


def all_finite(*modules: nn.Module | None) -> bool:
    """True when every parameter and buffer of the given modules is finite."""
    return all(bool(torch.isfinite(t).all()) for m in modules if m is not None
               for t in (*m.parameters(), *m.buffers()) if t.is_floating_point())


def make_checkpoint(planner: nn.Module, mapper: nn.Module | None,
                    optimizer: torch.optim.Optimizer, *, epoch: int, step: int, best_val: float,
                    best_epoch: int, config: dict[str, Any], rng: dict[str, Any]
                    ) -> dict[str, Any]:
    """Builds the flat checkpoint dict described in the module docstring."""
    planner, mapper = (getattr(m, "module", m) for m in (planner, mapper))  # inside DDP
    return {
        "format": CHECKPOINT_FORMAT,
        "planner": planner.state_dict(), "planner_name": planner.name,
        "planner_bins": planner.bins, "planner_config": dict(planner.config),
        "mapper": None if mapper is None else mapper.state_dict(),
        "mapper_name": None if mapper is None else mapper.name,
        "mapper_config": None if mapper is None else dict(mapper.config),
        "optimizer": optimizer.state_dict(),
        "epoch": epoch, "step": step, "best_val": best_val, "best_epoch": best_epoch,
        "config": config, "rng": rng,
    }


def save_checkpoint(ckpt: dict[str, Any], path: str | os.PathLike) -> None:
    """Atomically saves a checkpoint; refuses one whose weights are not finite."""
    for key in ("planner", "mapper"):
        for name, t in (ckpt.get(key) or {}).items():
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                raise RunError(f"refusing to save {path}: {key} tensor {name} is not finite")
    atomic_torch_save(ckpt, path)


def read_checkpoint(path: str | os.PathLike, device: torch.device | str = "cpu") -> dict[str, Any]:
    """Loads a checkpoint dict, checking its format."""
    path = Path(path)
    if not path.is_file():
        raise RunError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=False)
    except Exception as e:  # truncated or foreign file: one line, not a traceback
        raise RunError(f"cannot read checkpoint {path}: {type(e).__name__}: {e}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise RunError(f"{path} is not an arm_idp checkpoint (format {CHECKPOINT_FORMAT})")
    return ckpt


def scaled_k(trained_k: int, trained_bins: int, bins: int) -> int:
    """K for `bins`-bin grids of a planner trained with trained_k at trained_bins, at least 1
    (docs/spec.md §7: paths grow with n, so K scales by n / trained n)."""
    return max(1, round(trained_k * bins / trained_bins))


def build_planner_from(ckpt: dict[str, Any], k: int | None = None, bins: int | None = None,
                       name: str | None = None, **overrides: Any) -> nn.Module:
    """Rebuilds and loads the checkpoint's planner, as `name` (default: the checkpoint's; the
    other form of its family shares its parameters) for `bins`-bin grids (fully convolutional
    on the torus, the weights plan any n) at test-time `k` (default: the trained K, scaled by
    bins / trained bins), with other planner config keys `overrides`."""
    from arm_idp.nets.planners import build_planner

    config = dict(ckpt["planner_config"])
    trained_bins = int(ckpt["planner_bins"])
    bins = trained_bins if bins is None else bins
    if k is None and bins != trained_bins:
        k = scaled_k(int(config["k"]), trained_bins, bins)
    if k is not None:
        config["k"] = k
    config.update(overrides)
    planner = build_planner(name or ckpt["planner_name"], bins, **config)
    planner.load_state_dict(ckpt["planner"])
    return planner


def build_mapper_from(ckpt: dict[str, Any]) -> nn.Module | None:
    """Rebuilds and loads the checkpoint's mapper, or None for a C-space run."""
    if ckpt.get("mapper") is None:
        return None
    name = stored_name(ckpt["mapper_name"], ckpt["mapper_config"])  # pre-rename runs: "unet"
    try:
        mapper = build_mapper(name=name, bins=ckpt["planner_bins"], **ckpt["mapper_config"])
        mapper.load_state_dict(ckpt["mapper"])
    except (TypeError, ValueError, RuntimeError) as e:  # a design that changed since the run
        raise RunError(f"its {name} mapper (config {ckpt['mapper_config']}) does not build with "
                       f"this version of arm_idp ({str(e).splitlines()[0]}): retrain it") from e
    return mapper


@dataclass
class Run:
    """A reloaded run: modules in eval mode on `device`, plus its training config."""

    planner: nn.Module
    mapper: nn.Module | None
    config: dict[str, Any]
    checkpoint: dict[str, Any]
    path: Path
    device: torch.device

    @property
    def bins(self) -> int:
        """The grid size the planner plans now (`load_run(bins=...)`)."""
        return int(self.planner.bins)

    @property
    def trained_bins(self) -> int:
        return int(self.checkpoint["planner_bins"])


def load_run(run_dir: str | os.PathLike, device: torch.device | str = "cpu",
             which: str = "best", k: int | None = None, bins: int | None = None,
             **overrides: Any) -> Run:
    """Reloads a run directory's `best.pt` or `last.pt` on `device`, its planner as
    `build_planner_from` builds it (`bins` other than the trained one: a C-space run only, a
    mapper outputs its own resolution)."""
    if which not in CHECKPOINT_NAMES:
        raise ValueError(f"unknown checkpoint {which!r}; choose from {list(CHECKPOINT_NAMES)}")
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"run directory {run_dir} does not exist")
    device = torch.device(device)
    ckpt = read_checkpoint(run_dir / f"{which}.pt", device)
    trained_bins = int(ckpt["planner_bins"])
    if bins is not None and bins != trained_bins and ckpt.get("mapper") is not None:
        raise RunError(f"{run_dir} plans through its {ckpt['mapper_name']} mapper, which outputs "
                       f"{trained_bins}-bin maps: a run with a mapper plans only at "
                       f"{trained_bins} bins (a C-space run plans any resolution)")
    planner = build_planner_from(ckpt, k=k, bins=bins, **overrides).to(device).eval()
    try:
        mapper = build_mapper_from(ckpt)
    except RunError as e:
        raise RunError(f"{run_dir / f'{which}.pt'}: {e}") from e.__cause__
    if mapper is not None:
        mapper = mapper.to(device).eval()
    return Run(planner, mapper, dict(ckpt["config"]), ckpt, run_dir, device)


@functools.lru_cache(maxsize=256)
def _epoch_of(path: str, mtime_ns: int, size: int) -> int:
    """The epoch a checkpoint holds; keyed by its stat, so a rewritten file is read again (a grid's
    bookkeeping asks each run's last.pt several times per command)."""
    return int(read_checkpoint(path)["epoch"])


def checkpoint_epoch(path: str | os.PathLike) -> int:
    """The completed epochs a checkpoint file holds (read once per version of the file)."""
    st = Path(path).stat()
    return _epoch_of(str(Path(path).resolve()), st.st_mtime_ns, st.st_size)


def current_test(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """test.json, always with `epochs_done`, if it tests the run as it stands (last.pt still holds
    its `epochs_done`: an extended run must not pass for finished with its old numbers), else
    None. Without last.pt (a published run) test.json stands; one from before `epochs_done`
    existed stands when it is newer than last.pt."""
    run_dir = Path(run_dir)
    try:
        test = json.loads((run_dir / "test.json").read_text())
    except (OSError, ValueError):
        return None
    last = run_dir / "last.pt"
    if not last.is_file():
        return {"epochs_done": test.get("epochs_done", test.get("epoch")), **test}
    epoch = checkpoint_epoch(last)
    if "epochs_done" not in test:  # legacy: tested after last.pt was written
        fresh = (run_dir / "test.json").stat().st_mtime_ns >= last.stat().st_mtime_ns
        return {**test, "epochs_done": epoch} if fresh else None
    return test if test["epochs_done"] == epoch else None


def check_finished(run_dir: str | os.PathLike) -> None:
    """Raises RunError unless `run_dir` is a tested run (best.pt, and a test.json that tests the
    checkpoints as they stand: `current_test`)."""
    run_dir = Path(run_dir)
    if not (run_dir / "best.pt").is_file() or current_test(run_dir) is None:
        raise RunError(f"{run_dir} is not a finished run (it needs best.pt and a test.json "
                       "written after its last epoch)")


def append_metrics(run_dir: str | os.PathLike, row: dict[str, Any]) -> None:
    """Appends one row to metrics.jsonl by rewriting it atomically (cheap: a line per epoch): a
    plain append that fails on a full disk leaves half a JSON line every reader trips over."""
    path = Path(run_dir) / METRICS_FILE
    old = path.read_text() if path.is_file() else ""
    atomic_write_text(old + json.dumps(row) + "\n", path)


def read_metrics(run_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """The run's metrics.jsonl as a list of dicts (one per epoch)."""
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
