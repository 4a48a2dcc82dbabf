"""Run figures: learning curves (curves.png) and a few planned scenes (scenes.png)."""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import Any

import numpy as np
from torch import Tensor

from arm_idp.cspace import cell_centers
from arm_idp.policy import ACTION_DELTAS, rollout
from arm_idp.runs import Run, predict
from arm_idp.scene import forward_kinematics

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


def _draw_path(ax: Any, path: list[tuple[int, int]], **kw: Any) -> None:
    """Path on an imshow'd C-space (x = θ2 index j, y = θ1 index i), broken at the torus seam."""
    xs, ys = [], []
    for k, (i, j) in enumerate(path):
        if k and (abs(i - path[k - 1][0]) > 1 or abs(j - path[k - 1][1]) > 1):
            xs.append(np.nan)
            ys.append(np.nan)
        xs.append(j)
        ys.append(i)
    ax.plot(xs, ys, **kw)


def _arm_points(cell: Tensor | tuple[int, int], n: int) -> np.ndarray:
    """(3, 2) base, elbow, tip (m) at a cell's centre configuration (SPEC §3)."""
    q = cell_centers(n)[[int(cell[0]), int(cell[1])]]  # (2,) rad
    elbow, tip = forward_kinematics(q)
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
                ax.plot(pts[:, 0], pts[:, 1], "-o", color=colour, lw=2, ms=3)
        ax.set_title(f"scene {idx}: workspace", fontsize=8)
        ax = row[1]
        ax.imshow(occ, cmap="Greys", vmin=0, vmax=1)
        _draw_path(ax, cells, color="tab:red", lw=1.5)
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
        _draw_path(ax, cells, color="tab:red", lw=1.5)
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
