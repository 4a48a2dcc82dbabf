"""Atomic writer of the dataset file (layout in arm_idp.datafile.format).

Datasets are gzip-compressed (all but `mjcf`) in small chunks along N (one image, or about
_CHUNK_BYTES of grids), so a reader decompresses one sample's neighbourhood only. The file is
written to a hidden `.NAME.<pid>.<random>.tmp` beside the target, renamed over it when complete
and deleted on any exception; one a SIGKILL left is removed once its owner pid is dead. An
exclusive flock on `.NAME.lock` (dropped by the kernel when its holder dies) makes a second
writer fail at once with OutputBusyError instead of silently replacing the first one's file.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import tempfile
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

import h5py
import numpy as np

from arm_idp import __version__
from arm_idp.config import file_mode, git_commit, raise_if_interrupted, remove_dead_temporaries
from arm_idp.datafile.duplicates import Redraw, redraw_duplicates
from arm_idp.datafile.format import FORMAT, FORMAT_VERSION, SPLITS, DatasetError, layout

_COMPRESSION = "gzip"
_COMPRESSION_LEVEL = 4
_CHUNK_BYTES = 16 * 1024  # grid chunks hold about this much raw data (one image per chunk)
_WRITE_BLOCK = 64  # samples buffered per h5py write call


class OutputBusyError(DatasetError):
    """Another live process is writing the same target file (one-line message)."""


def _chunk_len(sample_bytes: int, n: int) -> int:
    return max(1, min(max(n, 1), _CHUNK_BYTES // max(sample_bytes, 1)))


class DatasetWriter:
    """Writes one dataset file (or one shard, `shard` "K/N") atomically; a context manager.

    `ranges` is {split: (start, stop, size)}: the indices this file holds, the split's full size.
    On a clean exit a complete file goes through the duplicate policy (`redraw` replaces rejected
    samples; None: a rejection is an error) and is renamed to `path`; on any exception it is
    deleted. Entering raises FileExistsError (checked again under the lock), OutputBusyError or
    OSError (the folder cannot take the temporary file).
    """

    def __init__(self, path: str | os.PathLike, *, bins: Sequence[int],
                 ranges: dict[str, tuple[int, int, int]], attrs: dict[str, Any], image_size: int,
                 obstacles_shape: Sequence[int] = (5, 7), shard: str | None = None,
                 force: bool = False, redraw: Redraw | None = None):
        self.path = Path(path)
        self._redraw = redraw
        self.redrawn: dict[str, int] = {}  # after a clean exit: samples redrawn per split
        if self.path.exists() and not force:
            raise FileExistsError(f"{self.path} exists; pass --force to overwrite it")
        self.bins = tuple(int(n) for n in bins)
        self.ranges = {s: tuple(int(v) for v in ranges[s]) for s in SPLITS}
        self.shard = shard
        self._attrs = dict(attrs)
        self._layout = layout(self.bins, image_size, obstacles_shape)
        self._image_size, self._obstacles_shape = image_size, tuple(obstacles_shape)
        self._buffers: dict[str, list[dict]] = {s: [] for s in SPLITS}
        self._pos = {s: 0 for s in SPLITS}
        self._force = force
        self._file: h5py.File | None = None
        self._tmp: str | None = None
        self._lock: int | None = None  # fd of the held lock file

    def __enter__(self) -> "DatasetWriter":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = _lock(self.path)
        try:
            # re-checked under the lock: a writer that held it may have finished meanwhile
            if self.path.exists() and not self._force:
                raise FileExistsError(f"{self.path} exists; pass --force to overwrite it")
            remove_dead_temporaries(self.path.parent, f".{self.path.name}.", ".tmp")
            fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.{os.getpid()}.",
                                             suffix=".tmp", dir=self.path.parent)
            os.close(fd)
            os.chmod(self._tmp, file_mode())  # mkstemp makes 0600; give the usual mode
            self._file = h5py.File(self._tmp, "w")
            self._create()
        except BaseException:
            self._abort()
            raise
        return self

    def _create(self) -> None:
        f = self._file
        header = {"format": FORMAT, "format_version": FORMAT_VERSION,
                  "package_version": __version__, "git_commit": git_commit(),
                  "bins": np.array(self.bins, np.int64), "image_size": self._image_size,
                  "obstacles_shape": np.array(self._obstacles_shape), "shard": self.shard or "",
                  "sizes": json.dumps({s: self.ranges[s][2] for s in SPLITS}),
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
                group.create_dataset(name, shape=(count, *shape), maxshape=(None, *shape),
                                     dtype=dtype, chunks=(chunk, *shape), **kw)

    def write(self, split: str, record: dict[str, Any]) -> None:
        """Appends one sample to `split` (samples arrive in index order)."""
        buf = self._buffers[split]
        buf.append(record)
        if len(buf) >= _WRITE_BLOCK:
            self._flush(split)

    def set_attrs(self, **attrs: Any) -> None:
        """Sets file attributes known only after writing (e.g. the render method)."""
        for key, value in attrs.items():
            self._file.attrs[key] = value

    def write_block(self, split: str, arrays: dict[str, np.ndarray]) -> None:
        """Appends consecutive samples given as arrays keyed like the split group (all names)."""
        self._flush(split)
        self._put(split, arrays, len(arrays["n_obstacles"]))

    def _flush(self, split: str) -> None:
        buf = self._buffers[split]
        if not buf:
            return
        arrays = {}
        for name, (_, dtype) in self._layout.items():
            values = [r[name] for r in buf]
            arrays[name] = (np.array(values, dtype=object) if name == "mjcf"
                            else np.stack([np.asarray(v, dtype=dtype) for v in values]))
        self._put(split, arrays, len(buf))
        buf.clear()

    def _put(self, split: str, arrays: dict[str, np.ndarray], count: int) -> None:
        group, pos = self._file[split], self._pos[split]
        if pos + count > group["n_obstacles"].shape[0]:
            raise RuntimeError(f"more samples than declared for {split}")
        for name in self._layout:
            group[name][pos:pos + count] = arrays[name]
        self._pos[split] = pos + count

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
                self.redrawn = redraw_duplicates(self._file, self._redraw)
                self._file.attrs["redrawn"] = json.dumps(self.redrawn)
            self._file.close()
            self._file = None
            raise_if_interrupted()  # a signal whose exception was swallowed must not commit it
            os.replace(self._tmp, self.path)
            self._tmp = None
            self._release()
        except BaseException:
            self._abort()
            raise

    def _abort(self) -> None:
        """Deletes the temporary file and releases the lock; never raises over the first error."""
        if self._file is not None:
            with contextlib.suppress(Exception):  # e.g. a full disk fails the close's flush too
                self._file.close()
            self._file = None
        if self._tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._tmp)
            self._tmp = None
        self._release()

    def _release(self) -> None:
        if self._lock is not None:
            _unlock(self.path, self._lock)
            self._lock = None


def _lock_path(path: Path) -> Path:
    return path.parent / f".{path.name}.lock"


def _lock(path: Path) -> int:
    """Takes the exclusive lock of target `path`; returns its fd. Raises OutputBusyError."""
    lock = _lock_path(path)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, file_mode())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.read(fd, 32).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise OutputBusyError(f"{path} is being written by another process (pid {owner}); "
                                  "wait for it to finish or choose another output") from None
        except BaseException:
            os.close(fd)
            raise
        try:  # the holder unlinks the lock file on release: retry unless we locked the live one
            if os.path.samestat(os.fstat(fd), os.stat(lock)):
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    os.ftruncate(fd, 0)
    os.write(fd, str(os.getpid()).encode())
    return fd


def _unlock(path: Path, fd: int) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(_lock_path(path))  # unlinked before the unlock, so no one locks a stale inode
    os.close(fd)
