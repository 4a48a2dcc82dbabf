"""Run figures: learning curves (curves.png) and a few planned scenes (scenes.png)."""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import Any

import numpy as np
from torch import Tensor

from arm_idp import palette
from arm_idp.evaluation import predict
from arm_idp.runs import Run
from arm_idp.world.cspace import cell_centers
from arm_idp.world.policy import ACTION_DELTAS, rollout
from arm_idp.world.scene import forward_kinematics


def pyplot() -> Any:
    """matplotlib.pyplot on the file-only Agg backend, imported only when a figure is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


_FIG_DPI = 110
_ARROW_LEN = 0.4  # cells
_PANEL_SIZE = 2.6  # inches
# the roles' colours (`arm_idp.palette`, as in the replay video) for matplotlib
_START, _GOAL, _PATH, _OBSTACLE, _FREE = map(palette.rgba, (
    palette.START, palette.GOAL, palette.PATH, palette.OBSTACLE, palette.FREE))


# (key, panel, line style): a twin (train/loss equals train/planner_loss in the planner stage)
# keeps a style of its own, so neither hides the other: train/loss is a wide pale band under it.
_CURVES = (
    ("train/loss", 0, "-"), ("train/planner_loss", 0, "--s"), ("train/mapper_bce", 0, ":^"),
    ("val/loss", 0, "-.D"), ("val/mapper_bce", 0, ":v"),
    ("val/success", 1, "-o"), ("val/optimal", 1, "--s"), ("val/episode_success", 1, ":^"),
    ("val/oracle_success", 1, "-.D"), ("val/mapper_iou_pooled", 1, ":v"),
    ("train/fwd_iters", 2, "-o"), ("train/bwd_iters", 2, "--s"), ("val/fwd_iters", 2, ":^"),
    ("train/fwd_residual", 3, "-o"), ("train/bwd_residual", 3, "--s"),
    ("val/fwd_residual", 3, ":^"),
)
_PERCENT_PANEL = 1  # fractions in metrics.jsonl, % for people
_PANELS = (("loss", "loss (log)"), ("validation", "% of cells / scenes"),
           ("solver iterations", "iterations"), ("relative residual", "residual (log)"))


def _save(fig: Any, path: str | os.PathLike) -> None:
    fig.savefig(path, dpi=_FIG_DPI)
    pyplot().close(fig)


def plot_curves(rows: list[dict[str, Any]], path: str | os.PathLike) -> None:
    """Writes `curves_figure(rows)` to path (nothing without rows)."""
    if rows:
        _save(curves_figure(rows), path)


def curves_figure(rows: list[dict[str, Any]]) -> Any:
    """2 x 2 axes of metrics.jsonl rows' curves (losses, validation, solver stats), each training
    stage named above its span, a dotted line where it changes."""
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    ep = [r["epoch"] for r in rows]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    ax = axes.ravel()
    for key, panel, style in _CURVES:
        if any(r.get(key) is not None for r in rows):
            scale = 100.0 if panel == _PERCENT_PANEL else 1.0
            values = [np.nan if r.get(key) is None else scale * r[key] for r in rows]
            wide = style == "-"
            ax[panel].plot(ep, values, style, ms=4, lw=5 if wide else 1.3, label=key,
                           alpha=0.4 if wide else 0.9, zorder=1 if wide else 2)
    spans = _stage_spans(rows)
    for a, (title, ylabel) in zip(ax, _PANELS):
        a.set_title(title, pad=14)
        a.set(xlabel="epoch", ylabel=ylabel, xlim=(min(ep) - 0.5, max(ep) + 0.5),
              yscale="log" if ylabel.endswith("(log)") else "linear")
        for lo, hi, stage in spans:
            if lo > spans[0][0]:
                a.axvline(lo - 0.5, color="grey", ls=":", lw=1)
            a.text((lo + hi) / 2, 1.0, stage, transform=a.get_xaxis_transform(), ha="center",
                   va="bottom", fontsize=8, color="dimgrey")
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
        else:  # e.g. the solver panels of an explicit (unrolled) planner
            a.text(0.5, 0.5, "not recorded for this run", transform=a.transAxes, ha="center",
                   color="grey")
    ax[_PERCENT_PANEL].set_ylim(0, 102)
    fig.tight_layout()
    return fig


def _stage_spans(rows: list[dict[str, Any]]) -> list[tuple[int, int, str]]:
    """(first epoch, last epoch, stage) of each run of equal `stage` values."""
    spans: list[tuple[int, int, str]] = []
    for r in rows:
        stage = str(r.get("stage", ""))
        if spans and spans[-1][2] == stage:
            spans[-1] = (spans[-1][0], r["epoch"], stage)
        else:
            spans.append((r["epoch"], r["epoch"], stage))
    return spans


def _draw_path(ax: Any, path: list[tuple[int, int]], start: list[int], goal: list[int]) -> None:
    """The path (broken at the torus seams), start and goal on an imshow'd C-space: x = j, y = i."""
    cells = np.asarray(path, dtype=float).reshape(-1, 2)
    seams = np.nonzero(np.abs(np.diff(cells, axis=0)).max(1, initial=0) > 1)[0] + 1
    cells = np.insert(cells, seams, np.nan, axis=0)
    ax.plot(cells[:, 1], cells[:, 0], color=_PATH, lw=1.8)
    ax.plot(start[1], start[0], "o", color=_START, mec="white", ms=7)
    ax.plot(goal[1], goal[0], "*", color=_GOAL, mec="white", ms=12)


def _arm_points(cell: Tensor | tuple[int, int], n: int) -> np.ndarray:
    """(3, 2) base, elbow, tip (m) at a cell's centre configuration (docs/spec.md §3)."""
    q = cell_centers(n)[[int(cell[0]), int(cell[1])]]  # (2,) rad
    elbow, tip = forward_kinematics(q)
    return np.stack([np.zeros(2), elbow, tip])


# Policy cells coloured by action (N, W, S, E; docs/spec.md §4): light hues none of the roles use.
_ACTION_COLOURS = ((0.99, 0.87, 0.45), (0.96, 0.71, 0.84), (0.62, 0.85, 0.90), (0.80, 0.74, 0.60))
_ACTION_NAMES = ("N (θ1 −)", "W (θ2 −)", "S (θ1 +)", "E (θ2 +)")
_MAX_ARROW_BINS = 18  # above this an arrow per cell is a dot: the colours alone tell the action


def plot_scenes(run: Run, dataset: Any, indices: Iterable[int], path: str | os.PathLike) -> None:
    """Writes `scenes_figure(run, dataset, indices)` to path (nothing without indices)."""
    indices = list(indices)
    if indices:
        _save(scenes_figure(run, dataset, indices), path)


def scenes_figure(run: Run, dataset: Any, indices: list[int]) -> Any:
    """A row of panels per sample index (at least one) of an ArmDataset (with images when the run
    has a mapper): workspace, true C-space + path, planner input, value map, policy (by action)."""
    plt = pyplot()
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    cols = 5
    fig, axes = plt.subplots(len(indices), cols, squeeze=False,
                             figsize=(cols * _PANEL_SIZE * 1.1, len(indices) * _PANEL_SIZE + 0.7))
    occupancy_cmap = ListedColormap([_FREE, _OBSTACLE])
    for row, idx in zip(axes, indices):
        sample = dataset[idx]
        pred = predict(run, sample)
        occ = sample["occupancy"][0].numpy()
        start, goal = sample["start"].tolist(), sample["goal"].tolist()
        actions = pred["actions"][0].cpu().numpy()
        cells, status = rollout(actions, occ, start, goal)
        values = pred["info"].get("values")
        vmap = values[0, 0] if values is not None else pred["logits"][0].max(0).values
        ax = row[0]
        if "workspace" in sample:
            ax.imshow(sample["workspace"][0].numpy(), cmap=occupancy_cmap, vmin=0, vmax=1,
                      extent=(-1, 1, -1, 1))
            for cell, colour in ((start, _START), (goal, _GOAL)):
                pts = _arm_points(cell, run.bins)
                ax.plot(pts[:, 0], pts[:, 1], "-o", color=colour, lw=2, ms=3)
            ax.set_xlabel("x (m)", fontsize=7)
            ax.set_ylabel("y (m)", fontsize=7)
        ax.set_title(f"scene {idx}: workspace", fontsize=8)
        ax = row[1]
        ax.imshow(occ, cmap=occupancy_cmap, vmin=0, vmax=1)
        _draw_path(ax, cells, start, goal)
        ax.set_title(f"true C-space, path: {status} ({len(cells) - 1} steps, "
                     f"opt {int(sample['dist'][start[0], start[1]])})", fontsize=8)
        ax = row[2]
        image = ax.imshow(pred["occupancy_in"][0, 0].cpu().numpy(), cmap="Greys", vmin=0, vmax=1)
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.03, label="P(occupied)")
        ax.set_title("mapper probability" if run.mapper is not None else "planner input (true)",
                     fontsize=8)
        ax = row[3]
        image = ax.imshow(np.ma.masked_where(occ > 0.5, vmap.cpu().numpy()), cmap="viridis")
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.03, label="value")
        _draw_path(ax, cells, start, goal)
        ax.set_title("value map, path", fontsize=8)
        _policy_panel(row[4], occ, actions, cells, start, goal)
        for a in row[1:]:
            a.set_xlabel("θ2 bin", fontsize=7)
            a.set_ylabel("θ1 bin", fontsize=7)
            a.tick_params(labelsize=6)
        row[0].tick_params(labelsize=6)
    roles = [Line2D([], [], color=_START, marker="o", ls="-", label="start"),
             Line2D([], [], color=_GOAL, marker="*", ms=10, ls="-", label="goal"),
             Line2D([], [], color=_PATH, lw=2, label="path"),
             Patch(color=_OBSTACLE, label="obstacle")]
    roles += [Patch(color=c, label=f"action {name}") for c, name in
              zip(_ACTION_COLOURS, _ACTION_NAMES)]
    fig.legend(handles=roles, loc="upper center", ncol=len(roles), fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / fig.get_figheight()))
    return fig


def _policy_panel(ax: Any, occ: np.ndarray, actions: np.ndarray, cells: list, start: list[int],
                  goal: list[int]) -> None:
    """Each free cell coloured by its greedy action (arrows up to _MAX_ARROW_BINS), the path."""
    n = len(occ)
    policy = np.ones((n, n, 4))
    policy[occ > 0.5] = _OBSTACLE
    free = occ < 0.5
    policy[free, :3] = np.asarray(_ACTION_COLOURS)[actions[free]]
    ax.imshow(policy)
    if n <= _MAX_ARROW_BINS:
        free_i, free_j = np.nonzero(free)
        d = np.asarray(ACTION_DELTAS, dtype=float)[actions[free_i, free_j]]
        ax.quiver(free_j, free_i, d[:, 1] * _ARROW_LEN, d[:, 0] * _ARROW_LEN, angles="xy",
                  scale_units="xy", scale=1, width=0.006, color="0.25")
    _draw_path(ax, cells, start, goal)
    ax.set_title("policy (greedy action), path", fontsize=8)
