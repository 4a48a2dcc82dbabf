"""HDF5 writer/reader/merge on synthetic records (no geometry): layout, round trip, safety, errors."""
import json
import os
import pickle

import h5py
import numpy as np
import pytest
import torch

from arm_idp import dataset, expert
from arm_idp.dataset import SPLITS, ArmDataset, DatasetError, DatasetWriter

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
        assert f.attrs["format"] == dataset.FORMAT and f.attrs["format_version"] == dataset.FORMAT_VERSION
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
    assert issubclass(DatasetError, ValueError)


def test_read_scene_errors(tmp_path):
    path = tmp_path / "d.h5"
    _write(path)
    with pytest.raises(DatasetError, match="out of range"):
        dataset.read_scene(path, "val", 3)
    with pytest.raises(DatasetError, match="no such file"):
        dataset.read_scene(tmp_path / "nope.h5", "val", 0)


def _all_free(n):
    return np.zeros((n, n), np.uint8)


def test_relabel_removes_train_duplicates(tmp_path):
    # Every split all-free with goals drawn freely: val/test (occupancy, goal) pairs repeat train.
    records = {s: [_record(s, i, occ_override=_all_free) for i in range(_SIZES[s])] for s in SPLITS}
    for s in ("val", "test"):  # force at least one exact duplicate per split
        for n in _BINS:
            for key in ("goal", "start", "dist", "opt_actions"):
                records[s][0][f"{n}/{key}"] = records["train"][0][f"{n}/{key}"]
    path = tmp_path / "d.h5"
    _write(path, records)
    with h5py.File(path) as f:
        counts = json.loads(f.attrs["relabelled"])
        for n in _BINS:
            train = {(f[f"train/{n}/occupancy"][i].tobytes(), tuple(f[f"train/{n}/goal"][i]))
                     for i in range(_SIZES["train"])}
            for s in ("val", "test"):
                assert counts[str(n)][s] >= 1
                for i in range(_SIZES[s]):
                    occ, goal = f[f"{s}/{n}/occupancy"][i], f[f"{s}/{n}/goal"][i]
                    assert (occ.tobytes(), tuple(goal)) not in train
                    dist, opt = expert.bfs(occ, goal)  # relabelled consistently
                    np.testing.assert_array_equal(f[f"{s}/{n}/dist"][i], dist)
                    np.testing.assert_array_equal(f[f"{s}/{n}/opt_actions"][i], opt)
                    assert dist[tuple(f[f"{s}/{n}/start"][i])] > 0


def _shard_ranges(k, total):
    return {s: (*dataset.shard_range(_SIZES[s], k, total), _SIZES[s]) for s in SPLITS}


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
    dataset.merge(merged, shards[::-1])  # any order
    _assert_same_arrays(_arrays(full), _arrays(merged))
    with pytest.raises(DatasetError, match=r"missing shard\(s\) 1/3"):
        dataset.merge(tmp_path / "m2.h5", [shards[0], shards[2]])
    with pytest.raises(DatasetError, match="given twice"):
        dataset.merge(tmp_path / "m2.h5", [shards[0], shards[0], shards[1], shards[2]])
    other = tmp_path / "other.h5"
    _write(other, shard="1/3", ranges=_shard_ranges(1, 3), seed=7)
    with pytest.raises(DatasetError, match="'seed'"):
        dataset.merge(tmp_path / "m2.h5", [shards[0], other, shards[2]])
    with pytest.raises(DatasetError, match="not a shard"):
        dataset.merge(tmp_path / "m2.h5", [full])
    with pytest.raises(FileExistsError):
        dataset.merge(merged, shards)
    assert not (tmp_path / "m2.h5").exists()


def test_redraw_replaces_val_test_grids_that_repeat_train(tmp_path):
    wall = lambda n: np.eye(n, dtype=np.uint8)  # noqa: E731  one non-empty grid shared by all splits
    records = {s: [_record(s, i, occ_override=wall if i == 0 else None) for i in range(_SIZES[s])]
               for s in SPLITS}
    calls = []

    def redraw(split, index, attempt):
        calls.append((split, index, attempt))
        # the first attempt repeats train again; the second is new
        return _record(split, index, seed=100 + attempt, occ_override=wall if attempt == 1 else None)

    path = tmp_path / "d.h5"
    with DatasetWriter(path, bins=_BINS, ranges={s: (0, _SIZES[s], _SIZES[s]) for s in SPLITS},
                       attrs={"seed": 0}, image_size=_IMAGE, redraw=redraw) as w:
        for s in SPLITS:
            for rec in records[s]:
                w.write(s, rec)
    assert calls == [("val", 0, 1), ("val", 0, 2), ("test", 0, 1), ("test", 0, 2)]
    with h5py.File(path) as f:
        assert json.loads(f.attrs["redrawn"]) == {"val": 1, "test": 1}
        expected = _record("val", 0, seed=102)
        np.testing.assert_array_equal(f["val/8/occupancy"][0], expected["8/occupancy"])
        np.testing.assert_array_equal(f["val/workspace"][0], expected["workspace"])
        assert f["val/mjcf"].asstr()[0] == expected["mjcf"]
        np.testing.assert_array_equal(f["train/8/occupancy"][0], wall(8))  # train untouched

    with pytest.raises(RuntimeError, match="every redraw repeats a train C-space"):
        with DatasetWriter(tmp_path / "e.h5", bins=_BINS, ranges={s: (0, _SIZES[s], _SIZES[s]) for s in SPLITS},
                           attrs={"seed": 0}, image_size=_IMAGE,
                           redraw=lambda s, i, a: _record(s, i, occ_override=wall)) as w:
            for s in SPLITS:
                for rec in records[s]:
                    w.write(s, rec)
    assert not (tmp_path / "e.h5").exists()
