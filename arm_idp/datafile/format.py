"""Layout, version and validation of the HDF5 dataset file (docs/spec.md §6).

Per split group `train` / `val` / `test` (N samples each):

    workspace      (N, S, S) uint8        obstacle mask, docs/spec.md §5 (S = image size, 96)
    mjcf           (N,) vlen UTF-8 str    the scene, loadable by mujoco.MjModel.from_xml_string
    obstacles      (N, 5, 7, 2) float32   vertex loops (m), NaN-padded
    n_obstacles    (N,) uint8
    <n>/occupancy  (N, n, n) uint8        1 = occupied, axis 0 = θ1
    <n>/goal       (N, 2) int16           cell (i, j);  <n>/start likewise
    <n>/dist       (N, n, n) int16        BFS steps to the goal, −1 = occupied or unreachable
    <n>/opt_actions (N, n, n) uint8       bitmask of optimal actions (docs/spec.md §4)

Version history: 1 = first release; 2 = reference obstacle shapes (no vertex-gap redraw, slots a
random subset), no all-free C-space, no val/test C-space a torus translation of another split's.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import h5py
import numpy as np

FORMAT = "arm_idp.dataset"
FORMAT_VERSION = 2
SPLITS = ("train", "val", "test")
SPLIT_IDS = {name: i for i, name in enumerate(SPLITS)}
GRID_KEYS = ("occupancy", "goal", "start", "dist", "opt_actions")


class DatasetError(ValueError):
    """A missing, truncated, foreign or incomplete dataset file (one-line message)."""


def shard_range(size: int, shard: int, n_shards: int) -> tuple[int, int]:
    """[start, stop) of the indices shard `shard` of `n_shards` covers in a split of `size`."""
    return size * shard // n_shards, size * (shard + 1) // n_shards


def layout(bins: Sequence[int], image_size: int, obstacles_shape: Sequence[int]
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


def file_layout(f: h5py.File) -> dict[str, tuple[tuple[int, ...], Any]]:
    """The split-group layout an open dataset file declares in its attributes."""
    return layout([int(n) for n in f.attrs["bins"]], int(f.attrs["image_size"]),
                  tuple(int(v) for v in f.attrs["obstacles_shape"]))


def open_checked(path: str | os.PathLike, *, allow_shard: bool = False) -> h5py.File:
    """Opens a dataset file read-only after checking it is a complete arm_idp dataset (else a
    DatasetError: missing, not HDF5, foreign, another format version, a shard unless
    allow_shard, a split group missing a dataset or of the wrong length, an unreadable header)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"{path}: not a readable HDF5 file (truncated or foreign): "
                           f"{error_line(err)}") from None
    try:
        _check(f, path, allow_shard)
    except (OSError, RuntimeError, UnicodeError) as err:  # h5py's errors from a damaged header
        f.close()
        raise DatasetError(f"{path}: corrupt HDF5 file (its attributes cannot be read): "
                           f"{error_line(err)}") from None
    except BaseException:
        f.close()
        raise
    return f


def read_item(path: str | os.PathLike, split: str, name: str, ds: Any,
              index: int | slice) -> Any:
    """Returns ds[index]; a damaged chunk (h5py's OSError) becomes a DatasetError naming the file,
    the split, the dataset and the index, so a long read does not end in an HDF5 traceback."""
    try:
        return ds[index]
    except (OSError, RuntimeError) as err:
        where = (f"indices {index.start}..{index.stop - 1}" if isinstance(index, slice)
                 else f"index {index}")
        raise DatasetError(f"{path}: cannot read {split}/{name} at {where} (corrupt file?): "
                           f"{error_line(err)}") from None


def error_line(err: BaseException) -> str:
    """One line for an error h5py raised: the errno's text when it has one (h5py's own message is
    the HDF5 error stack, with timestamps and buffer addresses), else its message's first line."""
    if isinstance(err, OSError) and err.errno:
        return os.strerror(err.errno)
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _check(f: h5py.File, path: Path, allow_shard: bool) -> None:
    if f.attrs.get("format") != FORMAT:
        raise DatasetError(f"{path}: not an arm_idp dataset (format attribute is "
                           f"{f.attrs.get('format')!r}, expected {FORMAT!r})")
    version = int(f.attrs.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise DatasetError(f"{path}: dataset format version {version}, this arm_idp reads version "
                           f"{FORMAT_VERSION}; regenerate it with python -m arm_idp.gen")
    if f.attrs.get("shard") and not allow_shard:
        raise DatasetError(f"{path}: is shard {f.attrs['shard']} of a dataset; merge the shards "
                           "first (python -m arm_idp.gen merge OUT SHARD...)")
    try:
        groups = file_layout(f)
    except KeyError as err:
        raise DatasetError(f"{path}: missing file attribute {err}") from None
    for split in SPLITS:
        if split not in f:
            raise DatasetError(f"{path}: incomplete, no {split!r} group")
        group, count = f[split], None
        for name, (shape, _) in groups.items():
            if name not in group:
                raise DatasetError(f"{path}: incomplete, missing dataset {split}/{name}")
            ds = group[name]
            if ds.shape[1:] != shape or (count is not None and ds.shape[0] != count):
                raise DatasetError(f"{path}: {split}/{name} has shape {ds.shape}, inconsistent "
                                   "with the layout")
            count = ds.shape[0]


def file_attrs(f: h5py.File) -> dict[str, Any]:
    """Returns the file attributes as plain Python values (bytes decoded, arrays as lists)."""
    out = {}
    for key, value in f.attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        elif isinstance(value, (np.ndarray, np.generic)):
            value = value.tolist()  # a numpy scalar's is its Python value
        out[key] = value
    return out
