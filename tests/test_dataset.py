"""HDF5 writer/reader/merge on synthetic records (no geometry): layout, round trip, safety, errors."""
import json
import os
import pickle
import re
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from arm_idp import dataset
from arm_idp.datafile.duplicates import translation_key
from arm_idp.datafile.format import FORMAT, FORMAT_VERSION, shard_range
from arm_idp.datafile.merge import merge
from arm_idp.datafile.writer import DatasetWriter, OutputBusyError
from arm_idp.dataset import SPLITS, ArmDataset, DatasetError
from arm_idp.world import cspace, expert

_BINS = (4, 8)
_SIZES = {"train": 5, "val": 3, "test": 2}
_IMAGE = 8


def _record(split, index, seed=0, occ_override=None):
    rng = np.random.default_rng([seed, SPLITS.index(split), index])
    rec = {"workspace": (rng.random((_IMAGE, _IMAGE)) < 0.3).astype(np.uint8),
           "mjcf": f"<mujoco model='s{split}{index}'>é</mujoco>",
           "obstacles": np.full((5, 7, 2), np.nan, np.float32), "n_obstacles": index % 3}
    rec["obstacles"][: rec["n_obstacles"], :4] = rng.random((rec["n_obstacles"], 4, 2))
    for n in _BINS:
        occ = (rng.random((n, n)) < 0.3).astype(np.uint8) if occ_override is None else occ_override(n)
        start, goal, dist, opt = expert.sample_task(occ, rng)
        rec.update({f"{n}/occupancy": occ, f"{n}/goal": goal, f"{n}/start": start,
                    f"{n}/dist": dist, f"{n}/opt_actions": opt})
    return rec


def _write(path, records=None, shard=None, ranges=None, force=False, seed=0):
    ranges = ranges or {s: (0, _SIZES[s], _SIZES[s]) for s in SPLITS}
    records = records or {s: [_record(s, i, seed) for i in range(*ranges[s][:2])] for s in SPLITS}
    with DatasetWriter(path, bins=_BINS, ranges=ranges, attrs={"seed": seed, "label": "swept",
                       "scene_config": "{}", "command_line": "test", "render_method": "test"},
                       image_size=_IMAGE, shard=shard, force=force) as w:
        for s in SPLITS:
            for rec in records[s]:
                w.write(s, rec)
    return records


def _arrays(path):
    out = {}
    with h5py.File(path) as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
    return out


def _assert_same_arrays(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if a[k].dtype.kind == "f":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # NaN == NaN here
        else:
            assert np.array_equal(a[k], b[k]), k


def test_layout_dtypes_chunks_and_attrs(tmp_path):
    path = tmp_path / "d.h5"
    _write(path)
    with h5py.File(path) as f:
        assert f.attrs["format"] == FORMAT and f.attrs["format_version"] == FORMAT_VERSION
        for key in ("package_version", "git_commit", "seed", "bins", "label", "image_size", "scene_config",
                    "created", "command_line", "render_method"):
            assert key in f.attrs, key
        for s in SPLITS:
            g, n_s = f[s], _SIZES[s]
            assert g["workspace"].shape == (n_s, _IMAGE, _IMAGE) and g["workspace"].dtype == np.uint8
            assert g["workspace"].chunks[0] == 1 and g["workspace"].compression == "gzip"
            assert h5py.check_string_dtype(g["mjcf"].dtype).encoding == "utf-8"
            assert g["obstacles"].shape == (n_s, 5, 7, 2) and g["obstacles"].dtype == np.float32
            assert g["n_obstacles"].dtype == np.uint8
            for n in _BINS:
                for name, dtype, shape in (("occupancy", np.uint8, (n, n)), ("goal", np.int16, (2,)),
                                           ("start", np.int16, (2,)), ("dist", np.int16, (n, n)),
                                           ("opt_actions", np.uint8, (n, n))):
                    ds = g[f"{n}/{name}"]
                    assert ds.shape == (n_s, *shape) and ds.dtype == dtype, (s, n, name)
                    assert ds.chunks is not None and ds.compression == "gzip"


def test_round_trip_through_arm_dataset(tmp_path):
    path = tmp_path / "d.h5"
    records = _write(path)
    for s in SPLITS:
        for n in _BINS:
            ds = ArmDataset(path, s, n)
            assert len(ds) == _SIZES[s] and ds.with_image
            for i, rec in enumerate(records[s]):
                item = ds[i]
                np.testing.assert_array_equal(item["occupancy"][0].numpy(), rec[f"{n}/occupancy"])
                assert item["occupancy"].dtype == torch.float32 and item["occupancy"].shape == (1, n, n)
                np.testing.assert_array_equal(item["dist"].numpy(), rec[f"{n}/dist"])
                np.testing.assert_array_equal(item["opt_actions"].numpy(), rec[f"{n}/opt_actions"])
                np.testing.assert_array_equal(item["goal"].numpy(), rec[f"{n}/goal"])
                np.testing.assert_array_equal(item["start"].numpy(), rec[f"{n}/start"])
                gm = item["goal_map"][0].numpy()
                assert gm.sum() == 1 and gm[tuple(rec[f"{n}/goal"])] == 1
                np.testing.assert_array_equal(item["workspace"][0].numpy(), rec["workspace"])
                assert item["dist"].dtype == torch.int64 and int(item["index"]) == i
    with h5py.File(path) as f:
        assert f["val/mjcf"].asstr()[1] == records["val"][1]["mjcf"]
        np.testing.assert_array_equal(f["train/obstacles"][2], records["train"][2]["obstacles"])
    no_img = ArmDataset(path, "train", 4, with_image=False)
    assert "workspace" not in no_img[0]


def test_dataset_is_lazy_and_picklable(tmp_path):
    path = tmp_path / "d.h5"
    _write(path)
    ds = ArmDataset(path, "train", 8)
    assert ds._file is None  # nothing held open after construction
    first = ds[0]
    clone = pickle.loads(pickle.dumps(ds))  # as a spawned DataLoader worker receives it
    assert clone._file is None
    np.testing.assert_array_equal(clone[0]["dist"], first["dist"])
    # the parent holds an open handle; forked workers must open their own (pid check)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2)
    batches = list(loader)
    assert batches[0]["occupancy"].shape == (2, 1, 8, 8)
    np.testing.assert_array_equal(torch.cat([b["dist"] for b in batches]).numpy(),
                                  np.stack([ds[i]["dist"].numpy() for i in range(len(ds))]))


def test_exception_leaves_no_file(tmp_path):
    path = tmp_path / "d.h5"
    for exc in (KeyboardInterrupt, RuntimeError):
        with pytest.raises(exc):
            with DatasetWriter(path, bins=_BINS, ranges={s: (0, 1, 1) for s in SPLITS},
                               attrs={"seed": 0}, image_size=_IMAGE) as w:
                w.write("train", _record("train", 0))
                raise exc()
        assert os.listdir(tmp_path) == []  # neither the final name nor the temporary file


def test_incomplete_write_leaves_no_file(tmp_path):
    with pytest.raises(RuntimeError, match="wrote 0 of 1"):
        with DatasetWriter(tmp_path / "d.h5", bins=_BINS, ranges={s: (0, 1, 1) for s in SPLITS},
                           attrs={"seed": 0}, image_size=_IMAGE):
            pass
    assert os.listdir(tmp_path) == []


def test_no_overwrite_without_force(tmp_path):
    path = tmp_path / "d.h5"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="--force"):
        _write(path)
    assert path.read_bytes() == b"precious"
    _write(path, force=True)
    assert ArmDataset(path, "val", 4)[0]["dist"].shape == (4, 4)


def test_reader_errors(tmp_path):
    path = tmp_path / "d.h5"
    _write(path)
    with pytest.raises(DatasetError, match=r"no 18-bin grids; available bins \[4, 8\]"):
        ArmDataset(path, "train", 18)
    with pytest.raises(DatasetError, match="unknown split 'dev'"):
        ArmDataset(path, "dev", 4)
    with pytest.raises(DatasetError, match="no such file"):
        ArmDataset(tmp_path / "missing.h5", "train", 4)
    truncated = tmp_path / "t.h5"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(DatasetError, match="truncated"):
        ArmDataset(truncated, "train", 4)
    text = tmp_path / "x.h5"
    text.write_text("not hdf5")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        ArmDataset(text, "train", 4)
    foreign = tmp_path / "f.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(DatasetError, match="not an arm_idp dataset"):
        ArmDataset(foreign, "train", 4)
    broken = tmp_path / "b.h5"
    broken.write_bytes(path.read_bytes())
    with h5py.File(broken, "a") as f:
        del f["val/8/dist"]
    with pytest.raises(DatasetError, match="missing dataset val/8/dist"):
        ArmDataset(broken, "train", 4)
    old = tmp_path / "old.h5"
    old.write_bytes(path.read_bytes())
    with h5py.File(old, "a") as f:
        f.attrs["format_version"] = 1
    with pytest.raises(DatasetError) as err:
        ArmDataset(old, "train", 4)
    assert str(err.value) == (f"{old}: dataset format version 1, this arm_idp reads version "
                              f"{FORMAT_VERSION}; regenerate it with python -m arm_idp.gen")
    assert FORMAT_VERSION == 2
    assert issubclass(DatasetError, ValueError)


def test_read_scene_errors(tmp_path):
    path = tmp_path / "d.h5"
    _write(path)
    with pytest.raises(DatasetError, match="out of range"):
        dataset.read_scene(path, "val", 3)
    with pytest.raises(DatasetError, match="no such file"):
        dataset.read_scene(tmp_path / "nope.h5", "val", 0)


def test_translation_key_names_the_roll_class():
    """Brute force: two grids share a key iff one is a torus roll of the other (both axes)."""
    rng = np.random.default_rng(0)
    for n in (4, 5, 8):
        grids = [(rng.random((n, n)) < p).astype(np.uint8) for p in (0.1, 0.3, 0.6) for _ in range(30)]
        grids += [np.roll(grids[k], (int(rng.integers(n)), int(rng.integers(n))), axis=(0, 1))
                  for k in range(0, len(grids), 3)]
        grids += [grids[1].T.copy(), grids[2][::-1].copy(), np.zeros((n, n), np.uint8),
                  np.ones((n, n), np.uint8), np.eye(n, dtype=np.uint8)]
        keys = [translation_key(g) for g in grids]
        for a, ka in zip(grids, keys):
            rolls = {np.roll(a, (i, j), axis=(0, 1)).tobytes() for i in range(n) for j in range(n)}
            for b, kb in zip(grids, keys):
                assert (ka == kb) == (b.tobytes() in rolls)


def _rolled(grid_fn, shift):
    return lambda n: np.roll(grid_fn(n), shift, axis=(0, 1))


def test_redraw_replaces_translated_copies(tmp_path):
    """val[0] is a roll of train[0], test[1] a roll of val[1] (along θ2), train holds two all-free
    grids: each later copy is redrawn, until an attempt clashes with nothing."""
    corner = lambda n: np.pad(np.ones((2, 1), np.uint8), ((0, n - 2), (0, n - 1)))  # noqa: E731
    bar = lambda n: np.pad(np.ones((1, 3), np.uint8), ((0, n - 1), (0, n - 3)))  # noqa: E731
    free = lambda n: np.zeros((n, n), np.uint8)  # noqa: E731
    override = {("train", 0): corner, ("val", 0): _rolled(corner, (1, 2)), ("val", 1): bar,
                ("test", 1): _rolled(bar, (0, 3)), ("train", 2): free, ("train", 3): free}
    records = {s: [_record(s, i, occ_override=override.get((s, i))) for i in range(_SIZES[s])]
               for s in SPLITS}
    calls = []

    def redraw(split, index, attempt):
        calls.append((split, index, attempt))
        # the first attempt repeats the train corner again (rolled); the second is new
        return _record(split, index, seed=100 + attempt,
                       occ_override=_rolled(corner, (3, 1)) if attempt == 1 else None)

    path = tmp_path / "d.h5"
    ranges = {s: (0, _SIZES[s], _SIZES[s]) for s in SPLITS}
    with DatasetWriter(path, bins=_BINS, ranges=ranges, attrs={"seed": 0}, image_size=_IMAGE,
                       redraw=redraw) as w:
        for s in SPLITS:
            for rec in records[s]:
                w.write(s, rec)
    # train may repeat a training problem (the rolled corner is taken at once); val/test may not
    assert calls == [("train", 3, 1), ("val", 0, 1), ("val", 0, 2), ("test", 1, 1), ("test", 1, 2)]
    with h5py.File(path) as f:
        assert json.loads(f.attrs["redrawn"]) == {"train": 1, "val": 1, "test": 1}
        expected = _record("val", 0, seed=102)
        np.testing.assert_array_equal(f["val/8/occupancy"][0], expected["8/occupancy"])
        np.testing.assert_array_equal(f["val/workspace"][0], expected["workspace"])
        assert f["val/mjcf"].asstr()[0] == expected["mjcf"]
        np.testing.assert_array_equal(f["train/8/occupancy"][0], corner(8))  # the first stays
        np.testing.assert_array_equal(f["train/8/occupancy"][2], free(8))
        np.testing.assert_array_equal(f["val/4/occupancy"][1], bar(4))
        for n in _BINS:  # what the policy promises, checked from the file alone
            keys = {s: [translation_key(o) for o in f[f"{s}/{n}/occupancy"][()]] for s in SPLITS}
            held_out = keys["val"] + keys["test"]
            assert len(set(held_out)) == len(held_out) and not set(held_out) & set(keys["train"])
            assert sum(not o.any() for s in SPLITS for o in f[f"{s}/{n}/occupancy"][()]) == 1

    for bad_redraw, message in ((lambda s, i, a: _record(s, i, occ_override=corner), "redraws all"),
                                (None, "has no redraw")):
        with pytest.raises(DatasetError, match=message):
            with DatasetWriter(tmp_path / "e.h5", bins=_BINS, ranges=ranges, attrs={"seed": 0},
                               image_size=_IMAGE, redraw=bad_redraw) as w:
                for s in SPLITS:
                    for rec in records[s]:
                        w.write(s, rec)
        assert not (tmp_path / "e.h5").exists()


@pytest.mark.parametrize("clash_bins", _BINS)
def test_redraw_checks_every_stored_resolution(clash_bins, tmp_path):
    """val[0] is a roll of train[0] at one stored resolution only (its other grid is new): it is
    redrawn all the same, whichever resolution clashes (not just the first stored one)."""
    ell = lambda n: np.pad(np.ones((3, 2), np.uint8), ((0, n - 3), (0, n - 2)))  # noqa: E731
    new = lambda n: np.pad(np.eye(3, dtype=np.uint8)[::-1], ((0, n - 3), (0, n - 3)))  # noqa: E731
    val0 = lambda n: np.roll(ell(n), (1, 2), axis=(0, 1)) if n == clash_bins else new(n)  # noqa: E731
    assert all((translation_key(val0(n)) == translation_key(ell(n))) == (n == clash_bins)
               for n in _BINS)
    override = {("train", 0): ell, ("val", 0): val0}
    records = {s: [_record(s, i, occ_override=override.get((s, i))) for i in range(_SIZES[s])]
               for s in SPLITS}
    calls = []

    def redraw(split, index, attempt):
        calls.append((split, index, attempt))
        return _record(split, index, seed=100 + attempt)

    ranges = {s: (0, _SIZES[s], _SIZES[s]) for s in SPLITS}
    with DatasetWriter(tmp_path / "d.h5", bins=_BINS, ranges=ranges, attrs={"seed": 0},
                       image_size=_IMAGE, redraw=redraw) as w:
        for s in SPLITS:
            for rec in records[s]:
                w.write(s, rec)
    assert calls == [("val", 0, 1)]
    with h5py.File(tmp_path / "d.h5") as f:
        assert json.loads(f.attrs["redrawn"]) == {"train": 0, "val": 1, "test": 0}
        for n in _BINS:
            np.testing.assert_array_equal(f[f"val/{n}/occupancy"][0],
                                          _record("val", 0, seed=101)[f"{n}/occupancy"])


def _shard_ranges(k, total):
    return {s: (*shard_range(_SIZES[s], k, total), _SIZES[s]) for s in SPLITS}


def test_merge_equals_single_write(tmp_path):
    full = tmp_path / "full.h5"
    _write(full)
    shards = []
    for k in range(3):
        p = tmp_path / f"s{k}.h5"
        _write(p, shard=f"{k}/3", ranges=_shard_ranges(k, 3))
        shards.append(p)
    with pytest.raises(DatasetError, match="is shard 0/3"):
        ArmDataset(shards[0], "train", 4)
    merged = tmp_path / "merged.h5"
    merge(merged, shards[::-1])  # any order
    _assert_same_arrays(_arrays(full), _arrays(merged))
    with pytest.raises(DatasetError, match=r"missing shard\(s\) 1/3"):
        merge(tmp_path / "m2.h5", [shards[0], shards[2]])
    with pytest.raises(DatasetError, match="given twice"):
        merge(tmp_path / "m2.h5", [shards[0], shards[0], shards[1], shards[2]])
    other = tmp_path / "other.h5"
    _write(other, shard="1/3", ranges=_shard_ranges(1, 3), seed=7)
    with pytest.raises(DatasetError, match="'seed'"):
        merge(tmp_path / "m2.h5", [shards[0], other, shards[2]])
    with pytest.raises(DatasetError, match="not a shard"):
        merge(tmp_path / "m2.h5", [full])
    with pytest.raises(FileExistsError):
        merge(merged, shards)
    assert not (tmp_path / "m2.h5").exists()


def test_choose_bins_takes_the_files_resolution(tmp_path):
    path = tmp_path / "d.h5"
    _write(path)
    assert dataset.choose_bins(path, 8) == (8, "")
    n, note = dataset.choose_bins(path, None)
    assert n == 4 and "the smallest of [4, 8]" in note and str(path) in note
    with pytest.raises(DatasetError, match=r"no 18-bin grids; available bins \[4, 8\]"):
        dataset.choose_bins(path, 18)
    with pytest.raises(DatasetError, match="no such file"):
        dataset.choose_bins(tmp_path / "missing.h5", None)


def _one_line(err: Exception) -> str:
    text = str(err)
    assert "\n" not in text, text
    return text


def test_a_second_writer_of_the_same_file_is_refused(tmp_path):
    path = tmp_path / "d.h5"
    ranges = {s: (0, 1, 1) for s in SPLITS}
    with pytest.raises(RuntimeError, match="first writer gives up"):
        with DatasetWriter(path, bins=_BINS, ranges=ranges, attrs={}, image_size=_IMAGE):
            for force in (False, True):  # --force replaces a finished file, not one being written
                with pytest.raises(OutputBusyError) as err:
                    with DatasetWriter(path, bins=_BINS, ranges=ranges, attrs={}, image_size=_IMAGE,
                                       force=force):
                        pass
                assert _one_line(err.value) == (f"{path} is being written by another process (pid "
                                                f"{os.getpid()}); wait for it to finish or choose another output")
            raise RuntimeError("first writer gives up")
    assert os.listdir(tmp_path) == []  # no file, temporary file or lock left by either
    _write(path)  # the lock was released
    assert sorted(os.listdir(tmp_path)) == ["d.h5"]


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_writer_removes_dead_writers_temporaries_only(tmp_path):
    """Temporary files of the same target whose owner pid is dead go; a live owner's stay, as do
    pid-less ones (older arm_idp) and other targets'."""
    dead, live = _dead_pid(), os.getpid()
    names = {"dead": f".d.h5.{dead}.abc123.tmp", "live": f".d.h5.{live}.def456.tmp",
             "no_pid": ".d.h5.x1y2z3.tmp", "other_target": f".e.h5.{dead}.abc123.tmp"}
    for name in names.values():
        (tmp_path / name).write_bytes(b"partial")
    _write(tmp_path / "d.h5")
    left = set(os.listdir(tmp_path))
    assert left == {"d.h5", names["live"], names["no_pid"], names["other_target"]}


def scribble_attribute_heap(src, dst):
    """Copies src to dst with its global heap (the string values of the attributes) overwritten."""
    data = bytearray(open(src, "rb").read())
    heap = data.index(b"GCOL")  # the global heap collection's signature
    data[heap:heap + 16] = b"\xa5" * 16
    with open(dst, "wb") as fh:
        fh.write(bytes(data))
    return dst


def test_corrupt_attribute_heap_is_one_line_naming_the_file(tmp_path):
    path = tmp_path / "d.h5"
    _write(path)
    bad = scribble_attribute_heap(path, tmp_path / "bad.h5")
    for read in (lambda: ArmDataset(bad, "train", 4), lambda: dataset.read_scene(bad, "val", 0),
                 lambda: dataset.choose_bins(bad, None)):
        with pytest.raises(DatasetError) as err:
            read()
        assert re.fullmatch(rf"{re.escape(str(bad))}: corrupt HDF5 file \(its attributes cannot be "
                            r"read\): .+", _one_line(err.value))


def scribble_chunk(src, dst, name: str, index: int):
    """Copies src to dst and overwrites the middle of the chunk of dataset `name` holding sample
    `index` (found through h5py's low-level chunk index)."""
    shutil.copy(src, dst)
    with h5py.File(dst) as f:
        ds = f[name]
        info = ds.id.get_chunk_info_by_coord((index,) + (0,) * (ds.ndim - 1))
    with open(dst, "r+b") as fh:
        fh.seek(info.byte_offset + info.size // 4)
        fh.write(b"\xa5" * max(4, info.size // 2))
    return dst


@pytest.mark.parametrize("name, read", [
    ("val/8/dist", lambda p: ArmDataset(p, "val", 8)[1]),
    ("val/workspace", lambda p: ArmDataset(p, "val", 4)[1]),
    ("val/obstacles", lambda p: dataset.read_scene(p, "val", 1)),
    ("val/mjcf", lambda p: dataset.read_scene(p, "val", 1)),
])
def test_corrupt_chunk_names_file_split_and_index(name, read, tmp_path):
    path = tmp_path / "d.h5"
    _write(path)
    bad = scribble_chunk(path, tmp_path / "bad.h5", name, 1)
    ArmDataset(bad, "val", 8)  # the header is intact: the damage shows on reading that sample
    with pytest.raises(DatasetError) as err:
        read(bad)
    assert re.fullmatch(rf"{re.escape(str(bad))}: cannot read {name} at index 1 \(corrupt file\?\): .+",
                        _one_line(err.value))


def _item(occupancy, goal, start):
    """One sample as ArmDataset returns it, labelled by BFS."""
    occupancy = np.asarray(occupancy, np.uint8)
    dist, opt = expert.bfs(occupancy, goal)
    goal_map = np.zeros((1, *occupancy.shape), np.float32)
    goal_map[0, goal[0], goal[1]] = 1.0
    return {"occupancy": torch.tensor(occupancy[None], dtype=torch.float32),
            "goal_map": torch.from_numpy(goal_map), "goal": torch.tensor(goal),
            "start": torch.tensor(start), "dist": torch.from_numpy(dist.astype(np.int64)),
            "opt_actions": torch.from_numpy(opt.astype(np.int64)), "index": torch.tensor(0)}


def test_longer_paths_by_hand():
    # column 1 is a wall: from (0, 2) the goal (0, 0) lies 2 steps east, across the seam
    occupancy = np.zeros((4, 4), np.uint8)
    occupancy[:, 1] = 1
    base = [_item(occupancy, (0, 0), (0, 2))]
    assert int(base[0]["dist"][0, 2]) == 2
    tiled = dataset.LongerPaths(base, tile=2)[0]
    assert tiled["occupancy"].shape == (1, 8, 8) and tiled["dist"].shape == (8, 8)
    assert tiled["occupancy"][0, :, 5].all() and not tiled["occupancy"][0, :, 4].any()
    dist = tiled["dist"]
    # the copy of the start in tile (0, 0) lies between walls 1 and 5, cut off from the goal;
    # its copy in tile (0, 1) reaches it across the seam in 2 steps
    assert int(dist[0, 2]) == -1 and tiled["start"].tolist() == [0, 6] and int(dist[0, 6]) == 2
    assert int(dist[4, 0]) == 4 and int(dist[4, 6]) == 6  # 4 rows away on the 8-row torus
    assert tiled["goal"].tolist() == [0, 0] and tiled["goal_map"].sum() == 1
    assert tiled["goal_map"][0, 0, 0] == 1
    assert int(tiled["opt_actions"][0, 7]) == 1 << expert.ACTIONS.index("E")

    up = dataset.LongerPaths(base, upsample=2)[0]
    assert up["occupancy"][0, :, 2:4].all() and up["occupancy"].sum() == 16
    assert up["start"].tolist() == [0, 4] and int(up["dist"][0, 4]) == 4  # 4, 5, 6, 7, 0


def test_coarser_grids_by_hand():
    # fine cell (1, 1) occupies coarse cell (0, 0), the goal's: the goal moves to the nearest
    # usable coarse cell, (0, 1) before (0, 3), (1, 0) and (3, 0) (the lowest index among equals)
    occupancy = np.zeros((8, 8), np.uint8)
    occupancy[1, 1] = 1
    coarse = dataset.CoarserGrids([_item(occupancy, (0, 0), (7, 7))], 2)[0]
    assert coarse["occupancy"].shape == (1, 4, 4) and coarse["occupancy"].sum() == 1
    assert coarse["occupancy"][0, 0, 0] == 1
    assert coarse["goal"].tolist() == [0, 1] and coarse["goal_map"][0, 0, 1] == 1
    assert coarse["start"].tolist() == [3, 3]  # reachable: kept
    assert torch.equal(coarse["dist"], torch.from_numpy(expert.bfs(
        coarse["occupancy"][0].numpy(), (0, 1))[0].astype(np.int64)))
    # a start whose coarse cell is occupied moves to the nearest reachable cell; the goal stays
    occupancy = np.zeros((8, 8), np.uint8)
    occupancy[4:6, 6] = 1  # coarse cells (2, 3)
    coarse = dataset.CoarserGrids([_item(occupancy, (0, 0), (4, 7))], 2)[0]
    assert coarse["goal"].tolist() == [0, 0] and coarse["start"].tolist() == [1, 3]
    assert int(coarse["dist"][1, 3]) == 2 and int(coarse["dist"][2, 3]) == -1
    # no usable goal left (every coarse cell occupied): nothing labelled, the goal's cell kept
    occupancy = np.ones((8, 8), np.uint8)
    occupancy[0, 0] = occupancy[0, 1] = 0
    coarse = dataset.CoarserGrids([_item(occupancy, (0, 0), (0, 1))], 2)[0]
    assert coarse["goal"].tolist() == [0, 0] and coarse["start"].tolist() == [0, 0]
    assert (coarse["dist"] == -1).all() and not coarse["opt_actions"].any()


def test_coarser_grids_pool_the_stored_grids(tmp_path):
    path = tmp_path / "d.h5"
    _write(path)
    ds = ArmDataset(path, "train", 8, with_image=False)
    for i in range(len(ds)):
        item, coarse = ds[i], dataset.CoarserGrids(ds, 2)[i]
        occupancy = cspace.pool_any(item["occupancy"][0].numpy().astype(np.uint8), 4)
        assert np.array_equal(coarse["occupancy"][0].numpy(), occupancy)
        goal, start = coarse["goal"].tolist(), coarse["start"].tolist()
        if not expert.usable_goals(occupancy).any():
            assert start == goal and (coarse["dist"] == -1).all()
            continue
        assert expert.usable_goals(occupancy)[goal[0], goal[1]]
        dist, opt = expert.bfs(occupancy, goal)
        assert torch.equal(coarse["dist"], torch.from_numpy(dist.astype(np.int64)))
        assert torch.equal(coarse["opt_actions"], torch.from_numpy(opt.astype(np.int64)))
        assert dist[start[0], start[1]] > 0
    assert torch.equal(dataset.CoarserGrids(ds, 1)[0]["occupancy"], ds[0]["occupancy"])


def test_longer_paths_relabel_the_stored_grids(tmp_path):
    path = tmp_path / "d.h5"
    _write(path)
    ds = ArmDataset(path, "train", 8, with_image=False)
    for i in range(len(ds)):
        item, n = ds[i], 8
        same = dataset.LongerPaths(ds)[i]  # factors 1: BFS relabels to the stored labels
        assert same.keys() == item.keys()
        for key in item:
            assert torch.equal(same[key], item[key]), key
        # the tiled torus covers the stored one: a cell's distance is its nearest copy's
        tiled = dataset.LongerPaths(ds, tile=2)[i]["dist"].reshape(2, n, 2, n).permute(0, 2, 1, 3)
        copies = tiled.reshape(4, n, n).where(tiled.reshape(4, n, n) >= 0, 10**6).amin(0)
        assert torch.equal(copies.where(copies < 10**6, -1), item["dist"])
        # upsampled u times: the same cells reach the goal, a block's corner at least one step
        # per block and at most u, and every cell of a free block within 2(u - 1) of its corner
        up = dataset.LongerPaths(ds, upsample=3)[i]["dist"]
        corner, coarse = up[::3, ::3], item["dist"]
        assert torch.equal(corner >= 0, coarse >= 0)
        assert bool(((coarse <= corner) & (corner <= 3 * coarse))[coarse >= 0].all())
        blocks = up.reshape(n, 3, n, 3).permute(0, 2, 1, 3).reshape(n, n, 9)
        assert bool((blocks.amax(-1) - blocks.amin(-1) <= 4)[coarse >= 0].all())
