"""Trained runs: checkpoint format, atomic save, reload, prediction and evaluation on a loader.

Imported by `train`, `evaluate` and `replay`; it is not a CLI. A checkpoint is a flat dict
(nanoGPT style)::

    format        int, CHECKPOINT_FORMAT
    planner       planner state_dict          planner_name, planner_bins, planner_config
    mapper        mapper state_dict or None   mapper_name, mapper_config (None without a mapper)
    optimizer     optimizer state_dict
    epoch         completed epochs            step: optimizer steps so far
    best_val      best validation %success so far (fraction)   best_epoch
    config        the run's training config (dict, as in config.json)
    rng           {"torch", "numpy", "python", "cuda"} generator states at the end of `epoch`

A run directory holds config.json, argv.txt, metrics.jsonl, best.pt, last.pt, test.json,
curves.png and scenes.png (see arm_idp.train; the figures come from arm_idp.figures).
"""

from __future__ import annotations

import errno
import functools
import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from arm_idp.config import atomic_write_text, replace_when_done
from arm_idp.nets.mapper import build_mapper, stored_name
from arm_idp.nets.metrics import (
    action_set_loss,
    mapper_metrics,
    policy_metrics,
    pooled_iou,
    torus_bfs,
)
from arm_idp.world import expert

CHECKPOINT_FORMAT = 1
CHECKPOINT_NAMES = ("best", "last")
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
# how a run chooses its actions: the trained planner, or the classical baseline (BFS on the
# mapper's thresholded map); `choose_actions` is the one place that tells them apart
POLICIES = ("planner", "bfs")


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
    """The OSError behind torch's RuntimeError of a failed save: ENOSPC when the disk is full.

    torch.save's C++ writer loses the errno (its message reads "[enforce fail at
    inline_container.cc:...] ... file write failed"), so a full disk is recognised by its free
    space.
    """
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
    for m in modules:
        if m is None:
            continue
        for t in list(m.parameters()) + list(m.buffers()):
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                return False
    return True


def _unwrap(m: nn.Module | None) -> nn.Module | None:
    """The module inside a DistributedDataParallel wrapper (or the module itself)."""
    return getattr(m, "module", m)


def make_checkpoint(
    planner: nn.Module,
    mapper: nn.Module | None,
    optimizer: torch.optim.Optimizer,
    *,
    epoch: int,
    step: int,
    best_val: float,
    best_epoch: int,
    config: dict[str, Any],
    rng: dict[str, Any],
) -> dict[str, Any]:
    """Builds the flat checkpoint dict described in the module docstring."""
    planner, mapper = _unwrap(planner), _unwrap(mapper)
    return {
        "format": CHECKPOINT_FORMAT,
        "planner": planner.state_dict(),
        "planner_name": planner.name,
        "planner_bins": planner.bins,
        "planner_config": dict(planner.config),
        "mapper": None if mapper is None else mapper.state_dict(),
        "mapper_name": None if mapper is None else mapper.name,
        "mapper_config": None if mapper is None else dict(mapper.config),
        "optimizer": optimizer.state_dict(),
        "epoch": epoch,
        "step": step,
        "best_val": best_val,
        "best_epoch": best_epoch,
        "config": config,
        "rng": rng,
    }


def save_checkpoint(ckpt: dict[str, Any], path: str | os.PathLike) -> None:
    """Atomically saves a checkpoint; refuses one whose weights are not finite."""
    for key in ("planner", "mapper"):
        state = ckpt.get(key)
        for name, t in (state or {}).items():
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
    """K for `bins`-bin grids of a planner trained with K = trained_k at trained_bins (docs/spec.md §7:
    paths grow with n, so K scales by n / trained n), at least 1."""
    return max(1, round(trained_k * bins / trained_bins))


def build_planner_from(ckpt: dict[str, Any], k: int | None = None, bins: int | None = None,
                       name: str | None = None, **overrides: Any) -> nn.Module:
    """Rebuilds and loads the checkpoint's planner.

    Args:
        ckpt: a checkpoint dict (`read_checkpoint`).
        name: the planner to build (default: the checkpoint's); the other form of its family
            (`convgppn` for `id-convgppn`) shares its parameters.
        k: test-time K replacing the trained one (default: the trained K, scaled by
            bins / trained bins when `bins` differs).
        bins: grid size to plan (default: the trained one). The planners are fully
            convolutional on the torus, so the same weights plan any n.
        **overrides: other planner config keys.
    """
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
    # keywords: the registry's one signature, whatever its positional order
    name = stored_name(ckpt["mapper_name"], ckpt["mapper_config"])  # pre-rename runs: "unet"
    try:
        mapper = build_mapper(name=name, bins=ckpt["planner_bins"], **ckpt["mapper_config"])
        mapper.load_state_dict(ckpt["mapper"])
    except (TypeError, ValueError, RuntimeError) as e:  # a design that changed since the run
        raise RunError(
            f"its {name} mapper (config {ckpt['mapper_config']}) does not build with this version "
            f"of arm_idp ({str(e).splitlines()[0]}): retrain it"
        ) from e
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


def load_run(
    run_dir: str | os.PathLike,
    device: torch.device | str = "cpu",
    which: str = "best",
    k: int | None = None,
    bins: int | None = None,
    **overrides: Any,
) -> Run:
    """Reloads a run directory's `best.pt` or `last.pt`.

    Args:
        run_dir: the run directory (holds config.json and the checkpoints).
        device: where the modules go.
        which: "best" or "last".
        k: optional test-time K (forward iterations) replacing the trained one.
        bins: optional grid size to plan, other than the trained one (a C-space run only: a
            mapper outputs its own resolution); K then defaults to the trained K scaled by
            bins / trained bins (`scaled_k`).
        **overrides: other planner config keys for the test-time planner (e.g. tol).

    Returns:
        Run with .planner, .mapper (None for a C-space run), .config (training config dict).

    Raises:
        RunError: a missing or foreign checkpoint, or `bins` other than the trained one for a
            run with a mapper.
    """
    if which not in CHECKPOINT_NAMES:
        raise ValueError(f"unknown checkpoint {which!r}; choose from {list(CHECKPOINT_NAMES)}")
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"run directory {run_dir} does not exist")
    device = torch.device(device)
    ckpt = read_checkpoint(run_dir / f"{which}.pt", device)
    trained_bins = int(ckpt["planner_bins"])
    if bins is not None and bins != trained_bins and ckpt.get("mapper") is not None:
        raise RunError(
            f"{run_dir} plans through its {ckpt['mapper_name']} mapper, which outputs "
            f"{trained_bins}-bin maps: a run with a mapper plans only at {trained_bins} bins "
            "(a C-space run plans any resolution)"
        )
    planner = build_planner_from(ckpt, k=k, bins=bins, **overrides).to(device).eval()
    try:
        mapper = build_mapper_from(ckpt)
    except RunError as e:
        raise RunError(f"{run_dir / f'{which}.pt'}: {e}") from e.__cause__
    if mapper is not None:
        mapper = mapper.to(device).eval()
    return Run(planner, mapper, dict(ckpt["config"]), ckpt, run_dir, device)


def _batched(batch: dict[str, Tensor], device: torch.device) -> dict[str, Tensor]:
    """Moves a batch to `device`; a single sample (occupancy (1, n, n)) gains a batch axis."""
    single = batch["occupancy"].dim() == 3
    return {
        k: (v[None] if single else v).to(device) for k, v in batch.items() if isinstance(v, Tensor)
    }


def planner_input(
    mapper: nn.Module | None, batch: dict[str, Tensor]
) -> tuple[Tensor, Tensor | None]:
    """The occupancy the planner sees: the true C-space, or sigmoid(mapper(image)) (docs/spec.md §8).

    The one definition: the trainer's joint stage, evaluation and prediction all call it.

    Returns:
        (occupancy (B, 1, n, n) float, mapper logits (B, 1, n, n) or None).
    """
    if mapper is None:
        return batch["occupancy"], None
    if "workspace" not in batch:
        raise RunError("this run has a mapper but the batch holds no workspace image")
    logits = mapper(batch["workspace"])
    return torch.sigmoid(logits), logits


def bfs_actions(occupancy: Tensor, goal: Tensor) -> Tensor:
    """The classical baseline's policy: the BFS expert (docs/spec.md §4) on a thresholded C-space map.

    Args:
        occupancy: (B, 1, n, n) or (B, n, n) float, a map in [0, 1] (the mapper's probabilities);
            a cell is occupied above OCCUPIED_THRESHOLD (0.5), as everywhere else.
        goal: (B, 2) int cell indices.

    Returns:
        (B, n, n) int64 actions (docs/spec.md §4 order) on the occupancy's device: the expert's lowest
        optimal action, 0 (N) where the map offers no path (the metrics then score the failure).
        The goal cell counts as free whatever the map says: the task names it, so it is known to
        be reachable, and a map that blocked it would leave every cell without an action.
    """
    occ = occupancy.reshape(-1, *occupancy.shape[-2:]).clone()
    g = goal.reshape(-1, 2).long()
    occ[torch.arange(len(g)), g[:, 0], g[:, 1]] = 0.0
    dist = torus_bfs(occ, g).cpu().numpy()
    opt = np.stack([expert.optimal_actions(d) for d in dist])
    return torch.from_numpy(expert.expert_actions(opt)).to(occupancy.device)


def choose_actions(
    planner: nn.Module, mapper: nn.Module | None, b: dict[str, Tensor], policy: str = "planner"
) -> dict[str, Any]:
    """The one place a run's actions are chosen, for evaluation, prediction and execution.

    Args:
        planner, mapper: the run's modules (mapper None for a C-space run).
        b: a batch on the modules' device ("occupancy", "goal_map", "goal", and "workspace" with
            a mapper).
        policy: "planner" (argmax of the planner's logits on `planner_input`) or "bfs" (the BFS
            expert on the mapper's probabilities thresholded at 0.5, `bfs_actions`).

    Returns:
        dict: "actions" (B, n, n) int64, "logits" (B, 4, n, n) or None (bfs), "occupancy_in"
        (B, 1, n, n) the map the policy saw, "mapper_logits" or None, "info" (solver stats).

    Raises:
        ValueError: an unknown policy; RunError: "bfs" without a mapper (on the true C-space
            the BFS expert is the label itself, not a baseline).
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose from {list(POLICIES)}")
    if policy == "bfs" and mapper is None:
        raise RunError("policy bfs plans on a mapper's C-space, and this run has no mapper")
    occ_in, m_logits = planner_input(mapper, b)
    if policy == "bfs":
        actions, logits, info = bfs_actions(occ_in, b["goal"]), None, {}
    else:
        logits, info = planner(occ_in, b["goal_map"])
        actions = logits.argmax(1)
    return {
        "actions": actions,
        "logits": logits,
        "occupancy_in": occ_in,
        "mapper_logits": m_logits,
        "info": info,
    }


@torch.no_grad()
def predict(
    run: Run, batch: dict[str, Tensor], use_mapper: bool = True, policy: str = "planner"
) -> dict[str, Any]:
    """Plans one batch with a reloaded run.

    Args:
        run: from load_run.
        batch: ArmDataset sample(s): "occupancy" (B, 1, n, n), "goal_map" (B, 1, n, n), "goal"
            (B, 2) and, for a run with a mapper, "workspace" (B, 1, S, S); a single unbatched
            sample also works.
        use_mapper: False plans on the true C-space even when the run has a mapper.
        policy: one of POLICIES (see `choose_actions`).

    Returns:
        `choose_actions`'s dict: "actions" (B, n, n) int64 (docs/spec.md §4 order), "logits" (B, 4, n, n)
        (None for bfs), "occupancy_in" (B, 1, n, n) what the policy saw, "mapper_logits" or
        None, "info".
    """
    b = _batched(batch, run.device)
    return choose_actions(run.planner, run.mapper if use_mapper else None, b, policy)


def predict_actions(run: Run, batch: dict[str, Tensor], policy: str = "planner") -> Tensor:
    """(B, n, n) int64 actions of `policy`, from the image through the mapper when the run has
    one."""
    return predict(run, batch, policy=policy)["actions"]


def _mean_info(info: dict[str, Any], key: str) -> float | None:
    v = info.get(key)
    if v is None:
        return None
    return float(torch.as_tensor(v, dtype=torch.float32).mean())


@torch.no_grad()
def evaluate_loader(
    planner: nn.Module,
    mapper: nn.Module | None,
    loader: Iterable[dict[str, Tensor]],
    device: torch.device,
    *,
    oracle: bool = True,
    progress: Any | None = None,
    policy: str = "planner",
) -> dict[str, float]:
    """Mean metrics over a loader; always measured on the TRUE C-space (docs/spec.md §8).

    Args:
        policy: one of POLICIES (`choose_actions`); "bfs" has no planner logits, so no loss,
            solver statistics or oracle.

    Returns:
        dict of floats: success, optimal, episode_success, episode_optimal, loss, fwd_iters
        (mean forward iterations per sample), fwd_residual (mean final relative residual),
        fwd_converged (IDP only: the share of samples whose forward solve met its tolerance
        within K); with a mapper also mapper_accuracy, mapper_iou_pooled (over every cell of
        the loader), mapper_iou_per_scene (mean over scenes, an all-free scene predicted all
        free counting 1.0), mapper_bce and (when `oracle`) oracle_success / oracle_optimal (the
        planner on the true C-space).
    """
    was = [(m, m.training) for m in (planner, mapper) if m is not None]
    for m, _ in was:
        m.eval()
    sums: dict[str, float] = {}
    count = 0
    inter = union = 0.0  # occupied-cell counts over the whole loader (pooled IoU)

    def add(key: str, values: Tensor | float, weight: int) -> None:
        if isinstance(values, Tensor) and values.dim() > 0:  # per-sample values
            v = float(values.float().sum())
        else:  # a batch mean
            v = float(values) * weight
        sums[key] = sums.get(key, 0.0) + v

    for batch in loader:
        b = _batched(batch, device)
        bsz = b["occupancy"].shape[0]
        chosen = choose_actions(planner, mapper, b, policy)
        logits, info, m_logits = chosen["logits"], chosen["info"], chosen["mapper_logits"]
        pm = policy_metrics(
            chosen["actions"], b["occupancy"], b["goal"], start=b["start"], dist=b["dist"]
        )
        for key, v in pm.items():
            add(key, v, bsz)
        if logits is not None:
            add("loss", action_set_loss(logits, b["opt_actions"], b["dist"]), bsz)
        for key in ("fwd_iters", "fwd_residual", "fwd_converged"):  # converged: IDP only
            mean = _mean_info(info, key)
            if mean is not None:
                add(key, mean, bsz)
        if m_logits is not None:
            mm = mapper_metrics(m_logits, b["occupancy"])
            add("mapper_accuracy", mm["accuracy"], bsz)
            add("mapper_iou_per_scene", mm["iou"], bsz)
            inter += float(mm["intersection"].sum())
            union += float(mm["union"].sum())
            bce = torch.nn.functional.binary_cross_entropy_with_logits(m_logits, b["occupancy"])
            add("mapper_bce", bce, bsz)
            if oracle and logits is not None:
                logits_o, _ = planner(b["occupancy"], b["goal_map"])
                po = policy_metrics(logits_o.argmax(1), b["occupancy"], b["goal"], dist=b["dist"])
                add("oracle_success", po["success"], bsz)
                add("oracle_optimal", po["optimal"], bsz)
        count += bsz
        if progress is not None:
            progress.update(1)
    for m, mode in was:
        m.train(mode)
    if count == 0:
        raise RunError("evaluation loader is empty")
    out = {k: v / count for k, v in sums.items()}
    if mapper is not None:  # a ratio of sums, not a mean of per-batch ratios
        out["mapper_iou_pooled"] = pooled_iou(inter, union)
    return out


def result_text(doc: dict[str, Any]) -> str:
    """The people's summary of an evaluation result (evaluate_loader's keys), in %."""
    text = (f"success {doc['success']:.2%} optimal {doc['optimal']:.2%} "
            f"episode {doc['episode_success']:.2%}")
    if doc.get("mapper_iou_pooled") is not None:
        text += (f" | mapper acc {doc['mapper_accuracy']:.2%} iou pooled "
                 f"{doc['mapper_iou_pooled']:.3f} per-scene {doc['mapper_iou_per_scene']:.3f}")
    return text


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
    """test.json if it tests the run as it stands, else None (missing, or older than training).

    train writes `epochs_done` (last.pt's epoch when it tested) into test.json; the test is
    current when last.pt still holds that epoch: an extended run (a larger --epochs, resumed)
    keeps its old test.json until it is tested again, and must not pass for finished with the old
    numbers. A diverged run's test.json also says `diverged` (the error). Without last.pt (a
    published run) test.json stands; a test.json from before `epochs_done` stands when it is
    newer than last.pt. The returned doc always holds `epochs_done`.
    """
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
    """Appends one row to metrics.jsonl atomically (the file is rewritten through a temporary).

    A plain append that fails on a full disk leaves half a JSON line, which every later reader
    (and --resume) trips over; the file holds one short line per epoch, so a rewrite is cheap.
    """
    path = Path(run_dir) / METRICS_FILE
    old = path.read_text() if path.is_file() else ""
    atomic_write_text(old + json.dumps(row) + "\n", path)


def read_metrics(run_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """The run's metrics.jsonl as a list of dicts (one per epoch)."""
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def finite_or_none(x: float | None) -> float | None:
    """JSON has no NaN: non-finite floats become None."""
    return None if x is None or not math.isfinite(x) else x
