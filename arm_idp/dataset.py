"""The dataset as torch sees it: `ArmDataset` (one split at one resolution, read lazily) and
`read_scene` (one stored scene, for replay). File layout and validation: arm_idp.datafile.format."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

# The reader's vocabulary, importable from here too: split names, the error of a bad file.
from arm_idp.datafile.format import (
    GRID_KEYS,
    SPLITS,
    DatasetError,
    error_line,
    file_attrs,
    open_checked,
    read_item,
)
from arm_idp.world.cspace import pool_any
from arm_idp.world.expert import bfs, usable_goals

__all__ = ["ArmDataset", "LongerPaths", "CoarserGrids", "choose_bins", "read_scene", "SPLITS",
           "DatasetError", "open_checked", "file_attrs"]

_SPLIT_KEYS = ("workspace", "obstacles", "n_obstacles")  # per scene, not per resolution


class ArmDataset(Dataset):
    """One split at one resolution `bins` of a dataset file, read lazily one sample at a time.

    The h5py handle is opened on first access in each process (DataLoader workers included), so
    nothing but the path crosses a pickle. with_image: include "workspace" (None: when the file
    has images, True: require them). sdf_cap: include "sdf", `scene.signed_distance_px` to the
    stored polygons clipped to +-sdf_cap (needs the images).

    An item is a dict of tensors: "occupancy" float32 (1, n, n); "goal_map" float32 (1, n, n)
    one-hot; "goal", "start" int64 (2,); "dist" int64 (n, n) (−1 occupied/unreachable);
    "opt_actions" int64 (n, n) bitmask; "workspace", "sdf" float32 (1, S, S); "index" int64 ().
    """

    def __init__(self, path: str | os.PathLike, split: str, bins: int,
                 with_image: bool | None = None, sdf_cap: float | None = None):
        self.path, self.split, self.bins = Path(path), split, int(bins)
        with open_checked(self.path) as f:
            self.attrs = file_attrs(f)
            if split not in SPLITS:
                raise DatasetError(f"unknown split {split!r}; choose from {list(SPLITS)}")
            available = [int(n) for n in f.attrs["bins"]]
            if self.bins not in available:
                raise DatasetError(f"{self.path}: no {self.bins}-bin grids; available bins {available}")
            has_image = "workspace" in f[split]
            self._len = int(f[split][f"{self.bins}/occupancy"].shape[0])
        if with_image and not has_image:
            raise DatasetError(f"{self.path}: has no workspace images")
        self.with_image = has_image if with_image is None else bool(with_image)
        if sdf_cap is not None and not (self.with_image and sdf_cap > 0):
            raise DatasetError(f"{self.path}: the signed distance needs the images and a cap > 0")
        self.sdf_cap = sdf_cap
        self._file: h5py.File | None = None
        self._pid: int | None = None
        self._ds: dict[str, h5py.Dataset] = {}

    def __len__(self) -> int:
        return self._len

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_file"], state["_pid"], state["_ds"] = None, None, {}
        return state

    def _datasets(self) -> dict[str, h5py.Dataset]:
        """The h5py datasets of this split/resolution, opened once per process (handles do not
        survive fork or pickle; looking datasets up by name costs more than reading a sample)."""
        if self._file is None or self._pid != os.getpid():
            try:  # checked at construction, but it may have been replaced or removed since
                self._file, self._pid = h5py.File(self.path, "r"), os.getpid()
            except OSError as err:
                raise DatasetError(f"{self.path}: cannot open: {error_line(err)}") from None
            group = self._file[self.split]
            self._ds = {key: group[f"{self.bins}/{key}"] for key in GRID_KEYS}
            if self.with_image:
                self._ds["workspace"] = group["workspace"]
            if self.sdf_cap is not None:
                self._ds.update({key: group[key] for key in ("obstacles", "n_obstacles")})
        return self._ds

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -self._len <= index < self._len:
            raise IndexError(f"index {index} out of range for {self._len} samples")
        index = int(index) % self._len
        ds, n = self._datasets(), self.bins
        raw = {key: read_item(self.path, self.split, key if key in _SPLIT_KEYS else f"{n}/{key}",
                              d, index) for key, d in ds.items()}
        item = _item(raw["occupancy"], raw["goal"].astype(np.int64),
                     raw["start"].astype(np.int64), raw["dist"], raw["opt_actions"], index)
        if self.with_image:
            item["workspace"] = torch.from_numpy(raw["workspace"].astype(np.float32)[None])
        if self.sdf_cap is not None:
            from arm_idp.world.scene import Scene, signed_distance_px  # local: only this path

            polygons = Scene.from_padded(raw["obstacles"], int(raw["n_obstacles"])).obstacles
            sdf = signed_distance_px(polygons, raw["workspace"], self.sdf_cap)
            item["sdf"] = torch.from_numpy(sdf[None])
        return item

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file, self._ds = None, {}


class LongerPaths(Dataset):
    """C-space samples made larger, labels recomputed: training on paths longer than the stored
    resolution holds (docs/studies/transfer.md, "Where a transferred planner fails").

    Each (n, n) grid of `base` is upsampled `upsample` times (every cell a u x u block), then tiled
    `tile` x `tile` (t² copies of the scene and one goal: paths up to t times longer). The goal
    keeps its block's first cell; BFS relabels. Items are (n·u·t)² ArmDataset ones, no image.
    """

    def __init__(self, base: Dataset, tile: int = 1, upsample: int = 1):
        if tile < 1 or upsample < 1:
            raise ValueError(f"tile and upsample must be >= 1, got {tile} and {upsample}")
        self.base, self.tile, self.upsample = base, int(tile), int(upsample)

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        item = self.base[index]
        u, t = self.upsample, self.tile
        occupancy = item["occupancy"][0].numpy()
        occupancy = np.tile(np.kron(occupancy, np.ones((u, u), occupancy.dtype)), (t, t))
        side = occupancy.shape[0] // t
        goal = item["goal"] * u
        dist, opt_actions = bfs(occupancy, goal.tolist())
        # the first copy of the start that reaches the goal: a path that winds around the stored
        # torus ends at another copy of the goal, and one copy always lies on a path to this one
        copies = [item["start"] * u + side * torch.tensor([a, b])
                  for a in range(t) for b in range(t)]
        start = next(c for c in copies if dist[c[0], c[1]] >= 0)
        return _item(occupancy, goal, start, dist, opt_actions, item["index"])


class CoarserGrids(Dataset):
    """C-space samples of `base` at 1/`factor` of their resolution, labels recomputed: the coarse
    phases of `train --schedule coarse-to-fine` (docs/studies/transfer.md), from the fine grids.

    The grid is any-pooled (what a direct sweep at n/f bins gives: docs/spec.md §3). The goal
    keeps its coarse cell or moves to the nearest usable one (`_nearest`), the start likewise to
    the nearest cell reachable from it; BFS relabels. A grid with no usable goal keeps its goal's
    cell (start there too) and no labelled cell (the loss skips it). No workspace image.
    """

    def __init__(self, base: Dataset, factor: int):
        if factor < 1:
            raise ValueError(f"factor must be >= 1, got {factor}")
        self.base, self.factor = base, int(factor)

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        item = self.base[index]
        n = item["occupancy"].shape[-1] // self.factor
        occupancy = pool_any(item["occupancy"][0].numpy().astype(np.uint8), n)
        usable = usable_goals(occupancy)
        goal = _nearest(usable, item["goal"].numpy() // self.factor)
        if not usable[goal[0], goal[1]]:  # no usable goal: nothing to learn from this grid
            dist, opt_actions = np.full((n, n), -1, np.int16), np.zeros((n, n), np.uint8)
            start = goal
        else:
            dist, opt_actions = bfs(occupancy, goal.tolist())
            start = _nearest(dist > 0, item["start"].numpy() // self.factor)
        return _item(occupancy, goal, start, dist, opt_actions, item["index"])


def _item(occupancy: np.ndarray, goal: Any, start: Any, dist: np.ndarray, opt_actions: np.ndarray,
          index: Any) -> dict[str, torch.Tensor]:
    """An item in ArmDataset's format (no image) from an (n, n) grid, its labels and (2,) cells."""
    n = occupancy.shape[0]
    goal_map = np.zeros((1, n, n), np.float32)
    goal_map[0, goal[0], goal[1]] = 1.0
    return {
        "occupancy": torch.from_numpy(occupancy[None].astype(np.float32)),
        "goal_map": torch.from_numpy(goal_map),
        "goal": torch.as_tensor(goal),
        "start": torch.as_tensor(start),
        "dist": torch.from_numpy(dist.astype(np.int64)),
        "opt_actions": torch.from_numpy(opt_actions.astype(np.int64)),
        "index": torch.as_tensor(index, dtype=torch.int64),
    }


def _nearest(mask: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """The cell of (n, n) bool `mask` nearest `cell` in torus L1 distance (the lowest flat index
    among equals): `cell` itself when set, and when the mask is empty."""
    n = mask.shape[0]
    cells = np.argwhere(mask)
    if not len(cells) or mask[cell[0], cell[1]]:
        return cell.astype(np.int64)
    gap = np.abs(cells - cell)
    return cells[np.argmin(np.minimum(gap, n - gap).sum(1))].astype(np.int64)


def choose_bins(path: str | os.PathLike, bins: int | None) -> tuple[int, str]:
    """(n, note): the resolution a CLI reads from a dataset file, `bins` when given (DatasetError
    unless stored), else the file's only one or the smallest (the paper's main task is 18x18);
    note says how n was chosen, for the CLI to print ("" when `bins` was given)."""
    with open_checked(path) as f:
        available = sorted(int(n) for n in f.attrs["bins"])
    if bins is not None:
        if int(bins) not in available:
            raise DatasetError(f"{path}: no {bins}-bin grids; available bins {available}")
        return int(bins), ""
    how = "its only resolution" if len(available) == 1 else f"the smallest of {available}"
    return available[0], f"using {available[0]} bins from {path} ({how}; --bins picks another)"


def read_scene(path: str | os.PathLike, split: str, index: int):
    """(Scene rebuilt from the stored polygons and scene config, the stored MJCF string) of one
    sample, for replay. DatasetError: a bad file, split or index, or a damaged chunk."""
    from arm_idp.config import from_dict
    from arm_idp.world.scene import Scene, SceneConfig  # local: loaders need no mujoco/trimesh

    if split not in SPLITS:
        raise DatasetError(f"unknown split {split!r}; choose from {list(SPLITS)}")
    with open_checked(path) as f:
        group = f[split]
        size = group["mjcf"].shape[0]
        if not 0 <= index < size:
            raise DatasetError(f"{path}: index {index} out of range for {split} ({size} samples)")
        config = from_dict(SceneConfig, json.loads(f.attrs["scene_config"]))
        obstacles = read_item(path, split, "obstacles", group["obstacles"], index)
        n_obstacles = int(read_item(path, split, "n_obstacles", group["n_obstacles"], index))
        mjcf = read_item(path, split, "mjcf", group["mjcf"].asstr(), index)
    return Scene.from_padded(obstacles, n_obstacles, config=config), mjcf
