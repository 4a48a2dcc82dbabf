"""Joins shard files (`python -m arm_idp.gen --shard K/N`) into the file one run would write."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

from arm_idp.datafile.duplicates import Redraw
from arm_idp.datafile.format import (SPLITS, DatasetError, file_attrs, file_layout, open_checked,
                                     read_item, shard_range)
from arm_idp.datafile.writer import DatasetWriter

_READ_BLOCK = 1024  # samples copied at a time
# Header attributes that must agree across the shards of one dataset.
_COMPATIBLE = ("format_version", "package_version", "seed", "bins", "label", "image_size",
               "scene_config", "sizes", "obstacles_shape", "render_method")
# Header attributes the writer sets itself, not copied from the shards.
_WRITTEN = ("format", "format_version", "package_version", "bins", "image_size", "obstacles_shape",
            "sizes", "shard", "created", "redrawn")


def merge(out: str | os.PathLike, shards: Sequence[str | os.PathLike], *, force: bool = False,
          command_line: str = "", redraw: Redraw | None = None) -> Path:
    """Joins shard files into the file a single run with the same settings writes (identical
    arrays): `redraw` must be the single run's (arm_idp.gen passes its scene generator). Raises
    DatasetError for a shard missing, truncated, foreign, incomplete, duplicated, out of range or
    disagreeing with the first shard's header; FileExistsError when `out` exists and not force.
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
        keep = {k: v for k, v in first.items() if k not in _WRITTEN}
        keep["git_commit"] = ",".join(sorted({h["git_commit"] for h in headers}))
        keep["command_line"] = command_line or first.get("command_line", "")
        keep["merged_from"] = json.dumps([str(shards[i]) for i in order])
        bins = [int(n) for n in first["bins"]]
        ranges = {s: (0, sizes[s], sizes[s]) for s in SPLITS}
        src_names = list(file_layout(files[0]))
        with DatasetWriter(out, bins=bins, ranges=ranges, attrs=keep, force=force, redraw=redraw,
                           image_size=int(first["image_size"]),
                           obstacles_shape=tuple(first["obstacles_shape"])) as w:
            for split in SPLITS:
                for i in order:
                    src = files[i][split]
                    count = src["n_obstacles"].shape[0]
                    for lo in range(0, count, _READ_BLOCK):
                        hi = min(count, lo + _READ_BLOCK)
                        w.write_block(split, {name: read_item(shards[i], split, name, src[name],
                                                              slice(lo, hi)) for name in src_names})
        return Path(out)
    finally:
        for f in files:
            f.close()
