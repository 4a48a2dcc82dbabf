"""HDF5 dataset file (SPEC §6): atomic writer, shard merge, validation, torch Dataset reader.

Layout, per split group `train` / `val` / `test` (N samples each):

    workspace      (N, S, S) uint8        obstacle mask, SPEC §5 (S = image size, 96)
    mjcf           (N,) vlen UTF-8 str    the scene, loadable by mujoco.MjModel.from_xml_string
    obstacles      (N, 5, 7, 2) float32   polygon vertices (m), NaN-padded
    n_obstacles    (N,) uint8
    <n>/occupancy  (N, n, n) uint8        1 = occupied, axis 0 = θ1
    <n>/goal       (N, 2) int16           cell (i, j);  <n>/start likewise
    <n>/dist       (N, n, n) int16        BFS steps to the goal, −1 = occupied or unreachable
    <n>/opt_actions (N, n, n) uint8       bitmask of optimal actions (SPEC §4)

Every dataset is chunked in small blocks along N (one image per chunk; about _CHUNK_BYTES of grid
data per chunk) and gzip-compressed (all but the variable-length `mjcf` strings), so a reader decompresses one sample's neighbourhood only.
The file is written to a hidden temporary file in the target folder and renamed over the final
name only when complete; any exception (KeyboardInterrupt included) deletes the temporary file.

Duplicate policy (SPEC §6, "training C-spaces must not duplicate validation or test ones"). The
generator draws the goals of all-free C-spaces from a per-split partition of the cells (see
arm_idp.gen): all-free grids are common (about 1/6 of scenes) and cannot be avoided without
dropping zero-obstacle scenes from val/test. Everything else is settled when a complete file is
finalised (a single run and a merge run the same code on the same arrays, so they agree):

1. `redraw_duplicates`: a val/test sample whose non-empty occupancy at some resolution occurs in
   train (at 18 bins about 0.5 % of them do) is replaced by a fresh scene from the caller's
   `redraw(split, index, attempt)` (the generator draws it from SeedSequence([seed, split id,
   index, 2, attempt])) until none of its non-empty grids is a train grid. Counts: `redrawn`.
2. `relabel_duplicates`: any val/test (occupancy, goal) pair still in train (all-free grids with
   no partition, or files finalised without a `redraw`) gets a new goal and start, drawn from
   SeedSequence([seed, split id, index, _RELABEL_STREAM, n]) among the usable goals train never
   pairs with that occupancy, and is relabelled (BFS again). Counts: `relabelled`.
"""
from __future__ import annotations

import json
import os
import tempfile
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from arm_idp import __version__, expert
from arm_idp.config import git_commit

FORMAT = "arm_idp.dataset"
FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")
SPLIT_IDS = {name: i for i, name in enumerate(SPLITS)}
GRID_KEYS = ("occupancy", "goal", "start", "dist", "opt_actions")

_COMPRESSION = "gzip"
_COMPRESSION_LEVEL = 4
_CHUNK_BYTES = 16 * 1024  # grid chunks hold about this much raw data (one image per chunk)
_WRITE_BLOCK = 64  # samples buffered per h5py write call
_READ_BLOCK = 1024  # samples per read in the relabel pass
_FILE_MODE = 0o666
_RELABEL_STREAM = 1  # fourth SeedSequence word of the relabel pass
_MAX_REDRAWS = 1000  # attempts to draw a val/test scene whose grids are not train grids
# Header attributes that must agree across the shards of one dataset.
_COMPATIBLE = ("format_version", "package_version", "seed", "bins", "label", "image_size",
               "scene_config", "sizes", "obstacles_shape", "render_method")


# redraw(split, index, attempt) -> a fresh record for that sample (attempt = 1, 2, ...)
Redraw = Callable[[str, int, int], dict[str, Any]]


class DatasetError(ValueError):
    """A missing, truncated, foreign or incomplete dataset file (one-line message)."""


def shard_range(size: int, shard: int, n_shards: int) -> tuple[int, int]:
    """Returns [start, stop) of the indices shard `shard` of `n_shards` covers in a split of `size`."""
    return size * shard // n_shards, size * (shard + 1) // n_shards


def _chunk_len(sample_bytes: int, n: int) -> int:
    return max(1, min(max(n, 1), _CHUNK_BYTES // max(sample_bytes, 1)))


def _layout(bins: Sequence[int], image_size: int, obstacles_shape: Sequence[int]
            ) -> dict[str, tuple[tuple[int, ...], Any]]:
    """Returns {name: (per-sample shape, dtype)} of one split group."""
    out: dict[str, tuple[tuple[int, ...], Any]] = {
        "workspace": ((image_size, image_size), np.uint8),
        "mjcf": ((), h5py.string_dtype("utf-8")),
        "obstacles": ((*obstacles_shape, 2), np.float32),
        "n_obstacles": ((), np.uint8),
    }
    for n in bins:
        out.update({f"{n}/occupancy": ((n, n), np.uint8), f"{n}/goal": ((2,), np.int16),
                    f"{n}/start": ((2,), np.int16), f"{n}/dist": ((n, n), np.int16),
                    f"{n}/opt_actions": ((n, n), np.uint8)})
    return out


class DatasetWriter:
    """Writes one dataset file (or one shard) atomically; use as a context manager.

        with DatasetWriter(path, bins=(18, 36), ranges={...}, attrs={...}) as w:
            for split, record in ...:        # records in index order within each split
                w.write(split, record)

    A record is a dict keyed like the split group (`workspace`, `mjcf`, `obstacles`, `n_obstacles`,
    `<n>/occupancy`, ...). On a clean exit the relabel pass runs (full files only) and the temporary
    file is renamed to `path`; on any exception it is deleted.

    Args:
        path: final file name.
        bins: resolutions stored.
        ranges: {split: (start, stop, size)}: the indices this file holds and the split's full size.
        attrs: provenance attributes (seed, label, scene_config, command_line, render_method, ...).
        image_size: S of the workspace images.
        obstacles_shape: (max obstacles, max vertices) of the padded polygons.
        shard: "K/N" for a shard file, None for a complete file.
        force: overwrite an existing `path`.
        redraw: replaces val/test samples whose grids occur in train (complete files only).
    """

    def __init__(self, path: str | os.PathLike, *, bins: Sequence[int], ranges: dict[str, tuple[int, int, int]],
                 attrs: dict[str, Any], image_size: int, obstacles_shape: Sequence[int] = (5, 7),
                 shard: str | None = None, force: bool = False, redraw: Redraw | None = None):
        self.path = Path(path)
        self._redraw = redraw
        self.duplicates: dict[str, Any] = {}  # after a clean exit: redrawn / relabelled counts
        if self.path.exists() and not force:
            raise FileExistsError(f"{self.path} exists; pass --force to overwrite it")
        self.bins = tuple(int(n) for n in bins)
        self.ranges = {s: tuple(int(v) for v in ranges[s]) for s in SPLITS}
        self.shard = shard
        self._attrs = dict(attrs)
        self._layout = _layout(self.bins, image_size, obstacles_shape)
        self._image_size, self._obstacles_shape = image_size, tuple(obstacles_shape)
        self._buffers: dict[str, list[dict]] = {s: [] for s in SPLITS}
        self._pos = {s: 0 for s in SPLITS}
        self._file: h5py.File | None = None
        self._tmp: str | None = None

    def __enter__(self) -> "DatasetWriter":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        os.close(fd)
        os.chmod(self._tmp, _FILE_MODE & ~_umask())  # mkstemp makes 0600; give the usual mode
        try:
            self._file = h5py.File(self._tmp, "w")
            self._create()
        except BaseException:
            self._abort()
            raise
        return self

    def _create(self) -> None:
        f = self._file
        sizes = {s: self.ranges[s][2] for s in SPLITS}
        header = {"format": FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__,
                  "git_commit": git_commit(), "bins": np.array(self.bins, np.int64),
                  "image_size": self._image_size, "obstacles_shape": np.array(self._obstacles_shape),
                  "sizes": json.dumps(sizes), "shard": self.shard or "",
                  "created": datetime.now(timezone.utc).isoformat(timespec="seconds")}
        header.update(self._attrs)
        for key, value in header.items():
            f.attrs[key] = value
        for split in SPLITS:
            start, stop, size = self.ranges[split]
            group = f.create_group(split)
            group.attrs["start_index"], group.attrs["size"] = start, size
            count = stop - start
            for name, (shape, dtype) in self._layout.items():
                itemsize = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
                chunk = 1 if name == "workspace" else _chunk_len(itemsize, count)
                kw = {} if name == "mjcf" else {"compression": _COMPRESSION,
                                                "compression_opts": _COMPRESSION_LEVEL}
                # maxshape=None along N lets a chunk exceed an empty (0-sample) split
                group.create_dataset(name, shape=(count, *shape), maxshape=(None, *shape), dtype=dtype,
                                     chunks=(chunk, *shape), **kw)

    def write(self, split: str, record: dict[str, Any]) -> None:
        """Appends one sample to `split` (samples arrive in index order)."""
        buf = self._buffers[split]
        buf.append(record)
        if len(buf) >= _WRITE_BLOCK:
            self._flush(split)

    def set_attrs(self, **attrs: Any) -> None:
        """Sets file attributes known only after writing (e.g. the render method)."""
        self._attrs.update(attrs)
        for key, value in attrs.items():
            self._file.attrs[key] = value

    def _flush(self, split: str) -> None:
        buf = self._buffers[split]
        if not buf:
            return
        group, pos = self._file[split], self._pos[split]
        if pos + len(buf) > group["n_obstacles"].shape[0]:
            raise RuntimeError(f"more samples than declared for {split}")
        for name, (_, dtype) in self._layout.items():
            if name == "mjcf":
                data = np.array([r[name] for r in buf], dtype=object)
            else:
                data = np.stack([np.asarray(r[name], dtype=dtype) for r in buf])
            group[name][pos:pos + len(buf)] = data
        self._pos[split] = pos + len(buf)
        buf.clear()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self._abort()
            return
        try:
            for split in SPLITS:
                self._flush(split)
                start, stop, _ = self.ranges[split]
                if self._pos[split] != stop - start:
                    raise RuntimeError(f"{split}: wrote {self._pos[split]} of {stop - start} samples")
            if self.shard is None:
                if self._redraw is not None:
                    self.duplicates["redrawn"] = redraw_duplicates(self._file, self._layout, self._redraw)
                    self._file.attrs["redrawn"] = json.dumps(self.duplicates["redrawn"])
                self.duplicates["relabelled"] = relabel_duplicates(self._file, int(self._attrs["seed"]), self.bins)
                self._file.attrs["relabelled"] = json.dumps(self.duplicates["relabelled"])
            self._file.close()
            self._file = None
            os.replace(self._tmp, self.path)
            self._tmp = None
        except BaseException:
            self._abort()
            raise

    def _abort(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            finally:
                self._file = None
        if self._tmp is not None and os.path.exists(self._tmp):
            os.unlink(self._tmp)
        self._tmp = None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _key(occupancy: np.ndarray, goal: np.ndarray) -> tuple[bytes, tuple[int, int]]:
    return np.packbits(occupancy).tobytes(), (int(goal[0]), int(goal[1]))


def _train_grids(f: h5py.File, bins: Iterable[int]) -> dict[int, set[bytes]]:
    """Returns {n: packed bytes of every non-empty train grid at n bins}."""
    out: dict[int, set[bytes]] = {}
    for n in bins:
        ds, keys = f[f"train/{n}/occupancy"], set()
        for lo in range(0, ds.shape[0], _READ_BLOCK):
            keys.update(np.packbits(o).tobytes() for o in ds[lo:lo + _READ_BLOCK] if o.any())
        out[n] = keys
    return out


def redraw_duplicates(f: h5py.File, layout: dict[str, Any], redraw: Redraw) -> dict[str, int]:
    """Replaces every val/test sample with a non-empty grid that is also a train grid (policy 1).

    Args:
        f: an open, complete file (writable).
        layout: {name: (shape, dtype)} of a split group.
        redraw: (split, index, attempt) -> record; attempts 1, 2, ... until no grid clashes.

    Returns:
        {split: number of samples replaced}.
    """
    bins = [int(n) for n in f.attrs["bins"]]
    train = _train_grids(f, bins)

    def clashes(grids: dict[int, np.ndarray]) -> bool:
        return any(g.any() and np.packbits(g).tobytes() in train[n] for n, g in grids.items())

    counts = {}
    for split in SPLITS[1:]:
        group, done = f[split], 0
        size = group["n_obstacles"].shape[0]
        for lo in range(0, size, _READ_BLOCK):
            block = {n: group[f"{n}/occupancy"][lo:lo + _READ_BLOCK] for n in bins}
            for k in range(len(block[bins[0]])):
                if not clashes({n: block[n][k] for n in bins}):
                    continue
                index = int(group.attrs["start_index"]) + lo + k
                for attempt in range(1, _MAX_REDRAWS + 1):
                    record = redraw(split, index, attempt)
                    if not clashes({n: np.asarray(record[f"{n}/occupancy"]) for n in bins}):
                        break
                else:
                    raise RuntimeError(f"{split}[{index}]: every redraw repeats a train C-space")
                for name in layout:
                    group[name][lo + k] = record[name]
                done += 1
        counts[split] = done
    return counts


def relabel_duplicates(f: h5py.File, seed: int, bins: Iterable[int]) -> dict[str, dict[str, int]]:
    """Gives every val/test sample whose (occupancy, goal) occurs in train a fresh goal (policy 2).

    Args:
        f: an open, complete file (writable).
        seed: the dataset seed.
        bins: the resolutions to check.

    Returns:
        {str(n): {split: number of samples relabelled}}.
    """
    counts: dict[str, dict[str, int]] = {}
    for n in bins:
        train_goals: dict[bytes, set[tuple[int, int]]] = {}
        occ_ds, goal_ds = f[f"train/{n}/occupancy"], f[f"train/{n}/goal"]
        for lo in range(0, occ_ds.shape[0], _READ_BLOCK):
            for occ, goal in zip(occ_ds[lo:lo + _READ_BLOCK], goal_ds[lo:lo + _READ_BLOCK]):
                occ_key, g = _key(occ, goal)
                train_goals.setdefault(occ_key, set()).add(g)
        counts[str(n)] = {}
        for split in SPLITS[1:]:
            group, done = f[split], 0
            size = group[f"{n}/goal"].shape[0]
            for lo in range(0, size, _READ_BLOCK):
                occs, goals = group[f"{n}/occupancy"][lo:lo + _READ_BLOCK], group[f"{n}/goal"][lo:lo + _READ_BLOCK]
                for k, (occ, goal) in enumerate(zip(occs, goals)):
                    occ_key, g = _key(occ, goal)
                    if g not in train_goals.get(occ_key, ()):
                        continue
                    index = int(group.attrs["start_index"]) + lo + k
                    allowed = np.ones((n, n), bool)
                    for i, j in train_goals[occ_key]:
                        allowed[i, j] = False
                    rng = np.random.default_rng(np.random.SeedSequence(
                        [seed, SPLIT_IDS[split], index, _RELABEL_STREAM, n]))
                    try:
                        start, new_goal, dist, opt = expert.sample_task(occ, rng, goal_mask=allowed)
                    except expert.NoStartGoalError as err:
                        raise RuntimeError(f"{split}[{index}] at {n} bins duplicates train with no "
                                           f"unused goal left") from err
                    row = lo + k
                    group[f"{n}/goal"][row], group[f"{n}/start"][row] = new_goal, start
                    group[f"{n}/dist"][row], group[f"{n}/opt_actions"][row] = dist, opt
                    done += 1
            counts[str(n)][split] = done
    return counts


def open_checked(path: str | os.PathLike, *, allow_shard: bool = False) -> h5py.File:
    """Opens a dataset file read-only after checking it is a complete arm_idp dataset.

    Raises:
        DatasetError: missing, not HDF5 / truncated, foreign (no or wrong format attribute),
            a shard (unless allow_shard), or a split group missing a dataset or of the wrong length.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"{path}: not a readable HDF5 file (truncated or foreign): "
                           f"{str(err).splitlines()[0]}") from None
    try:
        _check(f, path, allow_shard)
    except BaseException:
        f.close()
        raise
    return f


def _check(f: h5py.File, path: Path, allow_shard: bool) -> None:
    if f.attrs.get("format") != FORMAT:
        raise DatasetError(f"{path}: not an arm_idp dataset (format attribute is "
                           f"{f.attrs.get('format')!r}, expected {FORMAT!r})")
    version = int(f.attrs.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise DatasetError(f"{path}: format version {version}, this reader expects {FORMAT_VERSION}")
    if f.attrs.get("shard") and not allow_shard:
        raise DatasetError(f"{path}: is shard {f.attrs['shard']} of a dataset; merge the shards first "
                           f"(python -m arm_idp.gen merge OUT SHARD...)")
    try:
        bins = [int(n) for n in f.attrs["bins"]]
        layout = _layout(bins, int(f.attrs["image_size"]), tuple(f.attrs["obstacles_shape"]))
    except KeyError as err:
        raise DatasetError(f"{path}: missing file attribute {err}") from None
    for split in SPLITS:
        if split not in f:
            raise DatasetError(f"{path}: incomplete, no {split!r} group")
        group = f[split]
        count = None
        for name, (shape, _) in layout.items():
            if name not in group:
                raise DatasetError(f"{path}: incomplete, missing dataset {split}/{name}")
            ds = group[name]
            if ds.shape[1:] != shape or (count is not None and ds.shape[0] != count):
                raise DatasetError(f"{path}: {split}/{name} has shape {ds.shape}, inconsistent with the layout")
            count = ds.shape[0]


def file_attrs(f: h5py.File) -> dict[str, Any]:
    """Returns the file attributes as plain Python values (bytes decoded, arrays as lists)."""
    out = {}
    for key, value in f.attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        elif isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, np.generic):
            value = value.item()
        out[key] = value
    return out


class ArmDataset(Dataset):
    """One split at one resolution of a dataset file, read lazily one sample at a time.

    The h5py handle is opened on first access in each process (DataLoader workers included), so
    nothing but the path crosses a pickle.

    Args:
        path: the .h5 file.
        split: "train", "val" or "test".
        bins: resolution n, one of the file's `bins`.
        with_image: include "workspace"; None = when the file has images, True = require them.

    `__getitem__(i)` returns a dict of tensors: "occupancy" float32 (1, n, n); "goal_map" float32
    (1, n, n) one-hot; "goal", "start" int64 (2,); "dist" int64 (n, n) (−1 occupied/unreachable);
    "opt_actions" int64 (n, n) bitmask; "workspace" float32 (1, S, S) (see with_image); "index"
    int64 ().
    """

    def __init__(self, path: str | os.PathLike, split: str, bins: int, with_image: bool | None = None):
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
        """The h5py datasets of this split/resolution, opened once per process (h5py handles do
        not survive fork or pickle; looking datasets up by name costs more than reading a sample)."""
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = h5py.File(self.path, "r"), os.getpid()
            group = self._file[self.split]
            self._ds = {key: group[f"{self.bins}/{key}"] for key in GRID_KEYS}
            if self.with_image:
                self._ds["workspace"] = group["workspace"]
        return self._ds

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -self._len <= index < self._len:
            raise IndexError(f"index {index} out of range for {self._len} samples")
        index = int(index) % self._len
        ds, n = self._datasets(), self.bins
        goal = ds["goal"][index].astype(np.int64)
        goal_map = np.zeros((1, n, n), np.float32)
        goal_map[0, goal[0], goal[1]] = 1.0
        item = {
            "occupancy": torch.from_numpy(ds["occupancy"][index].astype(np.float32)[None]),
            "goal_map": torch.from_numpy(goal_map),
            "goal": torch.from_numpy(goal),
            "start": torch.from_numpy(ds["start"][index].astype(np.int64)),
            "dist": torch.from_numpy(ds["dist"][index].astype(np.int64)),
            "opt_actions": torch.from_numpy(ds["opt_actions"][index].astype(np.int64)),
            "index": torch.tensor(index, dtype=torch.int64),
        }
        if self.with_image:
            item["workspace"] = torch.from_numpy(ds["workspace"][index].astype(np.float32)[None])
        return item

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file, self._ds = None, {}


def read_scene(path: str | os.PathLike, split: str, index: int):
    """Returns (Scene, mjcf str) of one stored sample, for replay.

    The Scene is rebuilt from the stored polygons and the file's scene config; the MJCF string is
    exactly what was stored (loadable by plain mujoco).
    """
    from arm_idp.config import from_dict
    from arm_idp.scene import Scene, SceneConfig  # local: training loaders need no mujoco/trimesh

    if split not in SPLITS:
        raise DatasetError(f"unknown split {split!r}; choose from {list(SPLITS)}")
    with open_checked(path) as f:
        group = f[split]
        size = group["mjcf"].shape[0]
        if not 0 <= index < size:
            raise DatasetError(f"{path}: index {index} out of range for {split} ({size} samples)")
        config = from_dict(SceneConfig, json.loads(f.attrs["scene_config"]))
        obstacles = group["obstacles"][index]
        n_obstacles = int(group["n_obstacles"][index])
        mjcf = group["mjcf"].asstr()[index]
    return Scene.from_padded(obstacles, n_obstacles, config=config), mjcf


def merge(out: str | os.PathLike, shards: Sequence[str | os.PathLike], *, force: bool = False,
          command_line: str = "", redraw: Redraw | None = None) -> Path:
    """Joins shard files into the file a single run with the same settings writes (identical arrays).

    `redraw` must be what the single run used (arm_idp.gen passes its scene generator).

    Raises:
        DatasetError: a shard missing, truncated, foreign, incomplete, duplicated, out of range,
            or with a header that disagrees with the first shard's.
        FileExistsError: `out` exists and not force.
    """
    files = []
    try:
        for p in shards:
            files.append(open_checked(p, allow_shard=True))
        headers = [file_attrs(f) for f in files]
        by_index: dict[int, int] = {}
        total = None
        for p, h in zip(shards, headers):
            if not h.get("shard"):
                raise DatasetError(f"{p}: is a complete dataset, not a shard")
            k, n_shards = (int(x) for x in h["shard"].split("/"))
            if total is not None and n_shards != total:
                raise DatasetError(f"{p}: is shard {k}/{n_shards}, but {shards[0]} is of {total} shards")
            total = n_shards
            if k in by_index:
                raise DatasetError(f"{p}: shard {k}/{n_shards} given twice (also {shards[by_index[k]]})")
            by_index[k] = len(by_index)
            for key in _COMPATIBLE:
                if h.get(key) != headers[0].get(key):
                    raise DatasetError(f"{p}: attribute {key!r} = {h.get(key)!r} disagrees with "
                                       f"{shards[0]} ({headers[0].get(key)!r})")
        missing = sorted(set(range(total)) - set(by_index))
        if missing:
            raise DatasetError(f"missing shard(s) {', '.join(f'{k}/{total}' for k in missing)}")
        sizes = json.loads(headers[0]["sizes"])
        order = [by_index[k] for k in range(total)]
        for k, i in enumerate(order):
            for split in SPLITS:
                start, stop = shard_range(sizes[split], k, total)
                g = files[i][split]
                if int(g.attrs["start_index"]) != start or g["n_obstacles"].shape[0] != stop - start:
                    raise DatasetError(f"{shards[i]}: {split} holds the wrong index range for shard {k}/{total}")
        first = headers[0]
        keep = {k: v for k, v in first.items() if k not in
                ("format", "format_version", "package_version", "bins", "image_size", "obstacles_shape",
                 "sizes", "shard", "created", "relabelled", "redrawn")}
        keep["git_commit"] = ",".join(sorted({h["git_commit"] for h in headers}))
        keep["command_line"] = command_line or first.get("command_line", "")
        keep["merged_from"] = json.dumps([str(shards[i]) for i in order])
        bins = [int(n) for n in first["bins"]]
        layout = _layout(bins, int(first["image_size"]), tuple(first["obstacles_shape"]))
        ranges = {s: (0, sizes[s], sizes[s]) for s in SPLITS}
        with DatasetWriter(out, bins=bins, ranges=ranges, attrs=keep, image_size=int(first["image_size"]),
                           obstacles_shape=tuple(first["obstacles_shape"]), force=force,
                           redraw=redraw) as w:
            for split in SPLITS:
                dst = w._file[split]
                pos = 0
                for i in order:
                    src = files[i][split]
                    count = src["n_obstacles"].shape[0]
                    for name in layout:
                        for lo in range(0, count, _READ_BLOCK):
                            hi = min(count, lo + _READ_BLOCK)
                            dst[name][pos + lo:pos + hi] = src[name][lo:hi]
                    pos += count
                w._pos[split] = pos
        return Path(out)
    finally:
        for f in files:
            f.close()
