"""Trained runs: checkpoint format, atomic save, reload, prediction and evaluation on a loader.

Imported by `train`, `evaluate` and `replay`; it is not a CLI. A checkpoint is a flat dict
(nanoGPT style, STYLE §5)::

    format        int, CHECKPOINT_FORMAT
    planner       planner state_dict          planner_name, planner_bins, planner_config
    mapper        mapper state_dict or None   mapper_name, mapper_config (None without a mapper)
    optimizer     optimizer state_dict
    epoch         completed epochs            step: optimizer steps so far
    best_val      best validation %success so far (fraction)   best_epoch
    config        the run's training config (dict, as in config.json)
    rng           {"torch", "numpy", "python", "cuda"} generator states at the end of `epoch`

A run directory holds config.json, argv.txt, metrics.jsonl, best.pt, last.pt, test.json,
curves.png and scenes.png (see arm_idp.train).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from arm_idp.mapper import build_mapper
from arm_idp.metrics import action_set_loss, mapper_metrics, policy_metrics

CHECKPOINT_FORMAT = 1
_FILE_MODE = 0o666
CHECKPOINT_NAMES = ("best", "last")
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"


class RunError(ValueError):
    """A run directory or checkpoint that is missing, incomplete or foreign (one-line message)."""


def _umask_mode() -> int:
    """rw for everyone the umask allows (mkstemp's files are 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return _FILE_MODE & ~mask


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """torch.save to a temporary file in the same directory, then os.replace (never a partial file)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, _umask_mode())
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(text: str, path: str | os.PathLike) -> None:
    """Writes text through a temporary file and os.replace."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, _umask_mode())
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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


def build_planner_from(ckpt: dict[str, Any], k: int | None = None, **overrides: Any) -> nn.Module:
    """Rebuilds and loads the checkpoint's planner; `k` (test-time K) overrides the trained one."""
    from arm_idp.planners import build_planner

    config = dict(ckpt["planner_config"])
    if k is not None:
        config["k"] = k
    config.update(overrides)
    planner = build_planner(ckpt["planner_name"], ckpt["planner_bins"], **config)
    planner.load_state_dict(ckpt["planner"])
    return planner


def build_mapper_from(ckpt: dict[str, Any]) -> nn.Module | None:
    """Rebuilds and loads the checkpoint's mapper, or None for a C-space run."""
    if ckpt.get("mapper") is None:
        return None
    mapper = build_mapper(ckpt["planner_bins"], ckpt["mapper_name"], **ckpt["mapper_config"])
    mapper.load_state_dict(ckpt["mapper"])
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
        return int(self.planner.bins)


def load_run(
    run_dir: str | os.PathLike,
    device: torch.device | str = "cpu",
    which: str = "best",
    k: int | None = None,
) -> Run:
    """Reloads a run directory's `best.pt` or `last.pt`.

    Args:
        run_dir: the run directory (holds config.json and the checkpoints).
        device: where the modules go.
        which: "best" or "last".
        k: optional test-time K (forward iterations) replacing the trained one.

    Returns:
        Run with .planner, .mapper (None for a C-space run), .config (training config dict).
    """
    if which not in CHECKPOINT_NAMES:
        raise ValueError(f"unknown checkpoint {which!r}; choose from {list(CHECKPOINT_NAMES)}")
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"run directory {run_dir} does not exist")
    device = torch.device(device)
    ckpt = read_checkpoint(run_dir / f"{which}.pt", device)
    planner = build_planner_from(ckpt, k=k).to(device).eval()
    mapper = build_mapper_from(ckpt)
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
    """The occupancy the planner sees: the true C-space, or sigmoid(mapper(image)) (SPEC §8).

    Returns:
        (occupancy (B, 1, n, n) float, mapper logits (B, 1, n, n) or None).
    """
    if mapper is None:
        return batch["occupancy"], None
    if "workspace" not in batch:
        raise RunError("this run has a mapper but the batch holds no workspace image")
    logits = mapper(batch["workspace"])
    return torch.sigmoid(logits), logits


@torch.no_grad()
def predict(run: Run, batch: dict[str, Tensor], use_mapper: bool = True) -> dict[str, Tensor]:
    """Plans one batch with a reloaded run.

    Args:
        run: from load_run.
        batch: ArmDataset sample(s): "occupancy" (B, 1, n, n), "goal_map" (B, 1, n, n) and, for a
            run with a mapper, "workspace" (B, 1, 96, 96); a single unbatched sample also works.
        use_mapper: False plans on the true C-space even when the run has a mapper.

    Returns:
        dict: "actions" (B, n, n) int64 argmax actions (SPEC §4 order), "logits" (B, 4, n, n),
        "occupancy_in" (B, 1, n, n) what the planner saw, "mapper_logits" or None, "info".
    """
    b = _batched(batch, run.device)
    mapper = run.mapper if use_mapper else None
    occ_in, m_logits = planner_input(mapper, b)
    logits, info = run.planner(occ_in, b["goal_map"])
    return {
        "actions": logits.argmax(1),
        "logits": logits,
        "occupancy_in": occ_in,
        "mapper_logits": m_logits,
        "info": info,
    }


def predict_actions(run: Run, batch: dict[str, Tensor]) -> Tensor:
    """(B, n, n) int64 argmax actions, from the image through the mapper when the run has one."""
    return predict(run, batch)["actions"]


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
) -> dict[str, float]:
    """Mean metrics over a loader; always measured on the TRUE C-space (SPEC §8).

    Returns:
        dict of floats: success, optimal, episode_success, episode_optimal, loss, fwd_iters,
        fwd_residual; with a mapper also mapper_accuracy, mapper_iou, mapper_bce and (when
        `oracle`) oracle_success / oracle_optimal (the planner on the true C-space).
    """
    was = [(m, m.training) for m in (planner, mapper) if m is not None]
    for m, _ in was:
        m.eval()
    sums: dict[str, float] = {}
    count = 0

    def add(key: str, values: Tensor | float, weight: int) -> None:
        if isinstance(values, Tensor) and values.dim() > 0:  # per-sample values
            v = float(values.float().sum())
        else:  # a batch mean
            v = float(values) * weight
        sums[key] = sums.get(key, 0.0) + v

    for batch in loader:
        b = _batched(batch, device)
        bsz = b["occupancy"].shape[0]
        occ_in, m_logits = planner_input(mapper, b)
        logits, info = planner(occ_in, b["goal_map"])
        pm = policy_metrics(
            logits.argmax(1), b["occupancy"], b["goal"], start=b["start"], dist=b["dist"]
        )
        for key, v in pm.items():
            add(key, v, bsz)
        add("loss", action_set_loss(logits, b["opt_actions"], b["dist"]), bsz)
        for key in ("fwd_iters", "fwd_residual"):
            mean = _mean_info(info, key)
            if mean is not None:
                add(key, mean, bsz)
        if m_logits is not None:
            mm = mapper_metrics(m_logits, b["occupancy"])
            add("mapper_accuracy", mm["accuracy"], bsz)
            add("mapper_iou", mm["iou"], bsz)
            bce = torch.nn.functional.binary_cross_entropy_with_logits(m_logits, b["occupancy"])
            add("mapper_bce", bce, bsz)
            if oracle:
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
    return {k: v / count for k, v in sums.items()}


def read_metrics(run_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """The run's metrics.jsonl as a list of dicts (one per epoch)."""
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def finite_or_none(x: float | None) -> float | None:
    """JSON has no NaN: non-finite floats become None."""
    return None if x is None or not math.isfinite(x) else x


# ---------------------------------------------------------------------------------------- figures
_FIG_DPI = 110
_ARROW_LEN = 0.4  # cells
_PANEL_SIZE = 2.6  # inches


def plot_curves(rows: list[dict[str, Any]], path: str | os.PathLike) -> None:
    """Learning curves from metrics.jsonl rows: losses, val %success / %optimal, solver stats."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        return
    ep = [r["epoch"] for r in rows]
    fig, ax = plt.subplots(2, 2, figsize=(10, 7))

    def series(key: str) -> list[float]:
        return [np.nan if r.get(key) is None else r[key] for r in rows]

    for key in (
        "train/loss",
        "train/planner_loss",
        "train/mapper_bce",
        "val/loss",
        "val/mapper_bce",
    ):
        if any(r.get(key) is not None for r in rows):
            ax[0, 0].plot(ep, series(key), marker=".", label=key)
    ax[0, 0].set_title("loss")
    ax[0, 0].set_yscale("log")
    for key in (
        "val/success",
        "val/optimal",
        "val/episode_success",
        "val/oracle_success",
        "val/mapper_iou",
    ):
        if any(r.get(key) is not None for r in rows):
            ax[0, 1].plot(ep, series(key), marker=".", label=key)
    ax[0, 1].set_title("validation")
    ax[0, 1].set_ylim(0, 1.02)
    for key in ("train/fwd_iters", "train/bwd_iters", "val/fwd_iters"):
        if any(r.get(key) is not None for r in rows):
            ax[1, 0].plot(ep, series(key), marker=".", label=key)
    ax[1, 0].set_title("solver iterations")
    for key in ("train/fwd_residual", "train/bwd_residual", "val/fwd_residual"):
        if any(r.get(key) is not None for r in rows):
            ax[1, 1].plot(ep, series(key), marker=".", label=key)
    ax[1, 1].set_title("relative residual")
    ax[1, 1].set_yscale("log")
    changes = [r["epoch"] - 0.5 for r, prev in zip(rows[1:], rows) if r["stage"] != prev["stage"]]
    for a in ax.flat:
        for x in changes:
            a.axvline(x, color="grey", ls=":", lw=1)
        a.set_xlabel("epoch")
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=_FIG_DPI)
    plt.close(fig)


def _draw_path(ax: Any, path: list[tuple[int, int]], n: int, **kw: Any) -> None:
    """Path on an imshow'd C-space (x = θ2 index j, y = θ1 index i), broken at the torus seam."""
    xs, ys = [], []
    for k, (i, j) in enumerate(path):
        if k and (abs(i - path[k - 1][0]) > 1 or abs(j - path[k - 1][1]) > 1):
            xs.append(np.nan)
            ys.append(np.nan)
        xs.append(j)
        ys.append(i)
    ax.plot(xs, ys, **kw)


def _arm_points(cell: Tensor | tuple[int, int], n: int) -> np.ndarray | None:
    """(3, 2) base, elbow, tip at a cell's centre configuration; None without arm_idp.scene."""
    try:
        from arm_idp.scene import ArmConfig
    except ImportError:
        return None
    l1, l2 = ArmConfig().link_lengths
    delta = 2 * math.pi / n
    t1, t2 = (int(cell[0]) + 0.5) * delta, (int(cell[1]) + 0.5) * delta
    elbow = np.array([l1 * math.cos(t1), l1 * math.sin(t1)])
    tip = elbow + np.array([l2 * math.cos(t1 + t2), l2 * math.sin(t1 + t2)])
    return np.stack([np.zeros(2), elbow, tip])


def plot_scenes(run: Run, dataset: Any, indices: Iterable[int], path: str | os.PathLike) -> None:
    """Figure of a few scenes: workspace, true C-space + path, planner input, value map + policy.

    Args:
        run: from load_run.
        dataset: an ArmDataset (with images when the run has a mapper).
        indices: sample indices, one row each.
        path: the PNG to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from arm_idp.metrics import ACTION_DELTAS, rollout

    indices = list(indices)
    if not indices:
        return
    cols = 4
    fig, axes = plt.subplots(
        len(indices), cols, figsize=(cols * _PANEL_SIZE, len(indices) * _PANEL_SIZE), squeeze=False
    )
    deltas = np.asarray(ACTION_DELTAS, dtype=float)
    for row, idx in zip(axes, indices):
        sample = dataset[idx]
        pred = predict(run, sample)
        n = run.bins
        occ = sample["occupancy"][0].numpy()
        start, goal = sample["start"].tolist(), sample["goal"].tolist()
        actions = pred["actions"][0].cpu().numpy()
        cells, status = rollout(actions, occ, start, goal)
        values = pred["info"].get("values")
        vmap = (
            (values[0, 0] if values is not None else pred["logits"][0].max(0).values).cpu().numpy()
        )
        ax = row[0]
        if "workspace" in sample:
            ax.imshow(sample["workspace"][0].numpy(), cmap="Greys", extent=(-1, 1, -1, 1))
            for cell, colour in ((start, "tab:blue"), (goal, "tab:green")):
                pts = _arm_points(cell, n)
                if pts is not None:
                    ax.plot(pts[:, 0], pts[:, 1], "-o", color=colour, lw=2, ms=3)
        ax.set_title(f"scene {idx}: workspace", fontsize=8)
        ax = row[1]
        ax.imshow(occ, cmap="Greys", vmin=0, vmax=1)
        _draw_path(ax, cells, n, color="tab:red", lw=1.5)
        ax.plot(start[1], start[0], "o", color="tab:blue")
        ax.plot(goal[1], goal[0], "*", color="tab:green", ms=10)
        ax.set_title(
            f"true C-space, path: {status} ({len(cells) - 1} steps, "
            f"opt {int(sample['dist'][start[0], start[1]])})",
            fontsize=8,
        )
        ax = row[2]
        ax.imshow(pred["occupancy_in"][0, 0].cpu().numpy(), cmap="Greys", vmin=0, vmax=1)
        ax.set_title(
            "mapper probability" if run.mapper is not None else "planner input (true)", fontsize=8
        )
        ax = row[3]
        ax.imshow(np.ma.masked_where(occ > 0.5, vmap), cmap="viridis")
        free_i, free_j = np.nonzero(occ < 0.5)
        d = deltas[actions[free_i, free_j]]
        ax.quiver(
            free_j,
            free_i,
            d[:, 1] * _ARROW_LEN,
            d[:, 0] * _ARROW_LEN,
            angles="xy",
            scale_units="xy",
            scale=1,
            width=0.006,
            color="white",
        )
        _draw_path(ax, cells, n, color="tab:red", lw=1.5)
        ax.plot(goal[1], goal[0], "*", color="tab:green", ms=10)
        ax.set_title("value map, policy, path", fontsize=8)
        for a in row[1:]:
            a.set_xlabel("θ2 bin", fontsize=7)
            a.set_ylabel("θ1 bin", fontsize=7)
            a.tick_params(labelsize=6)
        row[0].tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=_FIG_DPI)
    plt.close(fig)
