"""No val/test problem is a training problem in disguise (docs/spec.md §6).

The planners are equivariant to torus translations, so a C-space that is a roll of another is the
same problem; `translation_key` names a grid's class under rolls. When a complete file is
finalised (single run and merge alike), `redraw_duplicates` walks the samples in file order and
replaces, by `redraw(split, index, attempt)` with attempts 1, 2, ... until none of its grids
clash, every sample that in val or test has at some resolution the key of an earlier sample, or
anywhere has an all-free grid after the first one (every all-free C-space is the same problem).
"""
from __future__ import annotations

from typing import Any, Callable

import h5py
import numpy as np

from arm_idp.datafile.format import SPLITS, DatasetError, file_layout

# redraw(split, index, attempt) -> a fresh record for that sample (attempt = 1, 2, ...)
Redraw = Callable[[str, int, int], dict[str, Any]]

_READ_BLOCK = 1024  # samples read at a time
_MAX_REDRAWS = 1000  # attempts to draw a sample whose grids clash with nothing


def translation_key(grid: np.ndarray) -> bytes:
    """A key of an (n, n) torus grid that two grids share iff one is a roll of the other.

    The key is the packed bits of the largest roll in row-major bit order. That roll puts an
    occupied cell at (0, 0), so only the rolls of occupied cells compete, and they are pruned
    row by row: a candidate whose row r is smaller than the best row r is out.
    """
    grid = np.asarray(grid, dtype=bool)
    n = grid.shape[0]
    di, dj = np.nonzero(grid)  # candidate rolls: occupied cell (di, dj) to (0, 0)
    if di.size == 0:
        return np.packbits(grid).tobytes()
    cols = (np.arange(n)[None, :] + dj[:, None]) % n
    for r in range(n):
        if len(di) == 1:
            break
        packed = np.packbits(grid[(di + r) % n][np.arange(len(di))[:, None], cols], axis=1)
        for c in range(packed.shape[1]):
            keep = packed[:, c] == packed[:, c].max()
            di, dj, cols, packed = di[keep], dj[keep], cols[keep], packed[keep]
    return np.packbits(np.roll(grid, (-int(di[0]), -int(dj[0])), axis=(0, 1))).tobytes()


def redraw_duplicates(f: h5py.File, redraw: Redraw | None) -> dict[str, int]:
    """Applies the policy above to an open, complete, writable file; returns {split: samples
    replaced}. DatasetError: a clash with no `redraw`, or one that every attempt repeats."""
    bins = [int(n) for n in f.attrs["bins"]]
    groups = file_layout(f)
    seen: dict[int, set[bytes]] = {n: set() for n in bins}
    empty = {n: translation_key(np.zeros((n, n), np.uint8)) for n in bins}

    def clashes(keys: dict[int, bytes], split: str) -> bool:
        if split == "train":  # training problems may repeat; the all-free one only once
            return any(k == empty[n] and k in seen[n] for n, k in keys.items())
        return any(k in seen[n] for n, k in keys.items())

    counts = {}
    for split in SPLITS:
        group, done = f[split], 0
        for lo in range(0, group["n_obstacles"].shape[0], _READ_BLOCK):
            block = {n: group[f"{n}/occupancy"][lo:lo + _READ_BLOCK] for n in bins}
            for k in range(len(block[bins[0]])):
                keys = {n: translation_key(block[n][k]) for n in bins}
                if clashes(keys, split):
                    index = int(group.attrs["start_index"]) + lo + k
                    record, keys = _redraw(redraw, split, index,
                                           lambda ks: clashes(ks, split), bins)
                    for name in groups:
                        group[name][lo + k] = record[name]
                    done += 1
                for n in bins:
                    seen[n].add(keys[n])
        counts[split] = done
    return counts


def _redraw(redraw: Redraw | None, split: str, index: int,
            clashes: Callable[[dict[int, bytes]], bool], bins: list[int]
            ) -> tuple[dict[str, Any], dict[int, bytes]]:
    """The first redraw attempt of sample `index` whose grids clash with nothing, and its keys."""
    if redraw is None:
        raise DatasetError(f"{split}[{index}] repeats an earlier C-space up to translation and the "
                           "writer has no redraw")
    for attempt in range(1, _MAX_REDRAWS + 1):
        record = redraw(split, index, attempt)
        keys = {n: translation_key(record[f"{n}/occupancy"]) for n in bins}
        if not clashes(keys):
            return record, keys
    raise DatasetError(f"{split}[{index}]: {_MAX_REDRAWS} redraws all repeat an earlier C-space")
