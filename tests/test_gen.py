"""python -m arm_idp.gen in-process on tiny sizes: product, determinism, shards, safety, bad input."""
import contextlib
import errno
import io
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import h5py
import mujoco
import numpy as np
import pytest
from test_dataset import scribble_attribute_heap, scribble_chunk  # corrupt-file fixtures

from arm_idp import dataset, gen
from arm_idp.datafile import generate
from arm_idp.dataset import ArmDataset
from arm_idp.world import cspace, expert, render
from arm_idp.world.scene import Scene

_TINY = ["--train", "6", "--val", "3", "--test", "3", "--bins", "4", "8", "--seed", "3", "--no-progress"]


def _arrays(path):
    out = {}
    with h5py.File(path) as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
    return out


def _assert_same_arrays(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if a[k].dtype.kind == "f":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert np.array_equal(a[k], b[k]), k


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One tiny dataset written with 1 worker, shared by the read-only tests."""
    path = tmp_path_factory.mktemp("gen") / "tiny.h5"
    assert gen.main([*_TINY, "--workers", "1", "--out", str(path)]) == 0
    return path


def test_product_layout_labels_and_attrs(tiny, capsys):
    with h5py.File(tiny) as f:
        assert list(f.attrs["bins"]) == [4, 8] and f.attrs["seed"] == 3 and f.attrs["label"] == "swept"
        assert f.attrs["image_size"] == 96 and "gen" in f.attrs["command_line"]
        assert f.attrs["render_method"] in ("mujoco-segmentation", "analytic-raster")
        assert json.loads(f.attrs["scene_config"])["max_obstacles"] == 5
        for key in ("package_version", "git_commit", "created", "format_version"):
            assert key in f.attrs
        for s, size in (("train", 6), ("val", 3), ("test", 3)):
            g = f[s]
            assert g["workspace"].shape == (size, 96, 96) and g["obstacles"].shape == (size, 5, 7, 2)
            for i in range(size):
                for n in (4, 8):
                    occ, goal = g[f"{n}/occupancy"][i], g[f"{n}/goal"][i]
                    dist, opt = expert.bfs(occ, goal)
                    np.testing.assert_array_equal(g[f"{n}/dist"][i], dist)
                    np.testing.assert_array_equal(g[f"{n}/opt_actions"][i], opt)
                    assert dist[tuple(g[f"{n}/start"][i])] > 0
                # each stored grid is the scene's own direct sweep (the 4-bin one comes from a pool)
                scene, _ = dataset.read_scene(tiny, s, i)
                for n in (4, 8):
                    np.testing.assert_array_equal(g[f"{n}/occupancy"][i], cspace.sweep(scene, n))
                model = mujoco.MjModel.from_xml_string(g["mjcf"].asstr()[i])
                n_obs = int(g["n_obstacles"][i])
                assert sum(model.body(b).name.startswith("obstacle") for b in range(model.nbody)) == n_obs
                scene, mjcf = dataset.read_scene(tiny, s, i)
                assert len(scene.obstacles) == n_obs and mjcf == scene.to_mjcf()
                assert (g["workspace"][i] > 0).any() == (n_obs > 0)


def test_arm_dataset_returns_what_was_written(tiny):
    arrays = _arrays(tiny)
    for n in (4, 8):
        ds = ArmDataset(tiny, "val", n)
        for i in range(len(ds)):
            item = ds[i]
            np.testing.assert_array_equal(item["occupancy"][0].numpy(), arrays[f"val/{n}/occupancy"][i])
            np.testing.assert_array_equal(item["dist"].numpy(), arrays[f"val/{n}/dist"][i])
            np.testing.assert_array_equal(item["workspace"][0].numpy(), arrays["val/workspace"][i])


# 4 bins: coarse grids repeat often, up to translation too, so the redraw is exercised.
_DUP = ["--train", "16", "--val", "8", "--test", "8", "--bins", "4", "--seed", "0", "--no-progress"]


@pytest.fixture(scope="module")
def dup4_run(tmp_path_factory):
    """The 4-bin dataset and the summary its gen run printed."""
    path = tmp_path_factory.mktemp("dup") / "dup.h5"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert gen.main([*_DUP, "--workers", "1", "--out", str(path)]) == 0
    return path, printed.getvalue()


@pytest.fixture(scope="module")
def dup4(dup4_run):
    return dup4_run[0]


def test_no_val_test_cspace_is_a_translated_copy(dup4):
    """No all-free C-space; no val/test C-space is a torus roll of a train or another val/test one
    (brute force over every roll); redrawn samples are consistent with their scene."""
    path = dup4
    with h5py.File(path) as f:
        rolls = lambda o: {np.roll(o, (i, j), axis=(0, 1)).tobytes()  # noqa: E731
                           for i in range(4) for j in range(4)}
        seen = set()
        for o in f["train/4/occupancy"][()]:
            assert o.any()
            seen |= rolls(o)
        for s in ("val", "test"):
            for i in range(8):
                occ, goal = f[f"{s}/4/occupancy"][i], f[f"{s}/4/goal"][i]
                assert occ.any() and occ.tobytes() not in seen
                seen |= rolls(occ)
                dist, opt = expert.bfs(occ, goal)  # a redrawn sample is consistent
                np.testing.assert_array_equal(f[f"{s}/4/dist"][i], dist)
                scene, mjcf = dataset.read_scene(path, s, i)
                assert mjcf == scene.to_mjcf() and int(f[f"{s}/n_obstacles"][i]) == len(scene.obstacles)
                np.testing.assert_array_equal(cspace.sweep(scene, 4), occ)  # grid belongs to the scene
        redrawn = json.loads(f.attrs["redrawn"])
        assert redrawn["val"] + redrawn["test"] > 0  # the redraw actually happened here


def test_summary_reports_the_redraws_the_file_records(dup4_run):
    """gen's closing summary names the samples redrawn per split, as the file's `redrawn` says;
    a run without redraws prints no such line."""
    path, printed = dup4_run
    with h5py.File(path) as f:
        redrawn = json.loads(f.attrs["redrawn"])
    assert sum(redrawn.values()) > 0
    line = re.search(r"^  redrawn for repeating an earlier C-space up to translation: (.*) "
                     r"\(the figures above are before the redraw\)$", printed, re.M)
    assert line, printed
    assert {s: int(c) for s, c in (part.split() for part in line.group(1).split(", "))} == redrawn
    stats = generate.GenStats({"train": 1, "val": 0, "test": 0}, {4: [0.5]}, Counter({1: 1}),
                         {"analytic-raster"}, 1.0, 0.5)
    assert "redrawn" not in generate.format_summary(stats, path, generate.GenConfig(bins=(4,)))


def test_same_seed_identical_and_workers_independent(tiny, tmp_path):
    again = tmp_path / "again.h5"
    assert gen.main([*_TINY, "--workers", "2", "--out", str(again)]) == 0
    _assert_same_arrays(_arrays(tiny), _arrays(again))
    other = tmp_path / "other.h5"
    assert gen.main([*_TINY[:-3], "--seed", "4", "--no-progress", "--workers", "1", "--out", str(other)]) == 0
    assert not np.array_equal(_arrays(other)["train/8/occupancy"], _arrays(tiny)["train/8/occupancy"])


def test_shards_merge_to_the_single_run(dup4, tmp_path, capsys):
    shards = [tmp_path / f"s{k}.h5" for k in range(2)]
    for k, p in enumerate(shards):
        assert gen.main([*_DUP, "--workers", "1", "--shard", f"{k}/2", "--out", str(p)]) == 0
    merged = tmp_path / "merged.h5"
    assert gen.main(["merge", str(merged), str(shards[1]), str(shards[0])]) == 0
    _assert_same_arrays(_arrays(dup4), _arrays(merged))  # redraws included (merge redraws too)
    with h5py.File(merged) as f:
        assert sum(json.loads(f.attrs["redrawn"]).values()) > 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        gen.main(["merge", str(tmp_path / "m.h5"), str(shards[0])])
    assert exc.value.code == 2
    assert re.fullmatch(r".*error: missing shard\(s\) 1/2\n", capsys.readouterr().err)
    assert not (tmp_path / "m.h5").exists()


def test_interrupt_leaves_no_file(tmp_path, monkeypatch, capsys):
    calls = []
    real = generate.make_record

    def interrupted(*args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(generate, "make_record", interrupted)
    out = tmp_path / "out"
    assert gen.main([*_TINY, "--workers", "1", "--out", str(out / "x.h5")]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert os.listdir(out) == []  # no final file and no temporary file


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signal_during_a_pool_run_leaves_no_file(signum, tmp_path, capsys):
    # a real signal to this process while 2 spawned workers are busy: SIGINT is what Ctrl-C
    # sends, SIGTERM what timeout and batch schedulers send
    out = tmp_path / "out"
    timer = threading.Timer(2.5, os.kill, (os.getpid(), signum))
    timer.start()
    try:
        code = gen.main(["--train", "2000", "--val", "0", "--test", "0", "--bins", "4", "8", "--no-progress",
                         "--workers", "2", "--out", str(out / "x.h5")])
    finally:
        timer.cancel()
    assert code == 128 + signum  # 130 for Ctrl-C, 143 for SIGTERM, as shells report them
    assert re.fullmatch(rf"interrupted \({signal.Signals(signum).name}\): no file written\n",
                        capsys.readouterr().err)
    assert os.listdir(out) == []


def test_existing_output_needs_force(tiny, tmp_path, capsys):
    path = tmp_path / "d.h5"
    path.write_bytes(b"keep me")
    with pytest.raises(SystemExit) as exc:
        gen.main([*_TINY, "--workers", "1", "--out", str(path)])
    assert exc.value.code == 2 and path.read_bytes() == b"keep me"
    assert re.fullmatch(r"python -m arm_idp.gen: error: --out .* exists; pass --force.*\n", capsys.readouterr().err)
    assert gen.main([*_TINY, "--workers", "1", "--out", str(path), "--force"]) == 0
    _assert_same_arrays(_arrays(tiny), _arrays(path))


def test_image_size_renders_the_same_scenes_at_that_size(tiny, tmp_path):
    """--image-size changes the images (MuJoCo's render agrees with the raster at that size) and
    the file's attribute, and nothing else: the scenes and labels are those of the 96-px file."""
    path = tmp_path / "s48.h5"
    assert gen.main([*_TINY, "--workers", "1", "--image-size", "48", "--out", str(path)]) == 0
    small, ref = _arrays(path), _arrays(tiny)
    assert small.keys() == ref.keys()
    for key in ref:
        if key.endswith("workspace"):
            assert small[key].shape == (ref[key].shape[0], 48, 48)
        else:
            np.testing.assert_array_equal(small[key], ref[key], err_msg=key)  # NaN pads match
    with h5py.File(path) as f:
        assert f.attrs["image_size"] == 48
    for split in ("train", "val"):
        for i, (polys, count) in enumerate(zip(small[f"{split}/obstacles"],
                                               small[f"{split}/n_obstacles"])):
            raster = render.raster_workspace(Scene.from_padded(polys, int(count)), 48)
            # a pixel centre on an edge may go either way in the render (docs/spec.md §5): a few at most
            assert (raster != small[f"{split}/workspace"][i]).sum() <= 2, (split, i)


_BAD_GEN = [
    (["--bins", "3"], r"bins must be an integer >= 4, got '3'"),
    (["--bins", "x"], r"bins must be an integer >= 4, got 'x'"),
    (["--bins", "4.5"], r"bins must be an integer >= 4"),
    (["--train", "-1"], r"sizes must be an integer >= 0, got '-1'"),
    (["--test", "lots"], r"sizes must be an integer >= 0"),
    (["--shard", "2/2"], r"shard must be K/N with 0 <= K < N, got '2/2'"),
    (["--shard=-1/2"], r"shard must be K/N"),
    (["--shard", "one"], r"shard must be K/N"),
    (["--workers", "0"], r"workers must be an integer >= 1"),
    (["--image-size", "8"], r"image size must be an integer in 16..1024, got '8'"),
    (["--image-size", "big"], r"image size must be an integer in 16..1024"),
    (["--label", "fuzzy"], r"invalid choice: 'fuzzy'"),
    (["--max-obstacles", "9"], r"max_obstacles must be in 0..n_slots=5"),
    (["--max-obstacles", "0"], r"max_obstacles must be >= 1: all-free C-spaces are not stored"),
    # SeedSequence takes any integer >= 0, the file's int64 attribute 0..2**63-1
    (["--seed", "-1"], r"seed must be an integer in 0..2\*\*63-1, got '-1'"),
    (["--seed", "99999999999999999999999"], r"seed must be an integer in 0..2\*\*63-1"),
    (["--seed", str(2 ** 63)], r"seed must be an integer in 0..2\*\*63-1"),
    (["--seed", "1e3"], r"seed must be an integer"),
    (["--bins", "8", "8"], r"--bins lists 8 more than once"),
    (["--train", "0", "--val", "0", "--test", "0"], r"nothing to generate: --train, --val and --test are all 0"),
    (["--out", ""], r"the output file name is empty"),
    (["--out", "{tmp}/sub/"], r"names a folder; give a file name, e.g. .*/sub/arm2dof.h5"),
    (["--out", "{tmp}/" + "x" * 300 + ".h5"], r"output file name too long \(303 bytes; at most 223\)"),
]


@pytest.mark.parametrize("extra, message", _BAD_GEN)
def test_bad_input_one_line_exit_2(extra, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        gen.main([*_TINY, "--out", str(tmp_path / "x.h5"), *(e.format(tmp=tmp_path) for e in extra)])
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert re.fullmatch(rf"python -m arm_idp.gen: error: .*{message}.*\n", err), err
    assert os.listdir(tmp_path) == []


def test_unwritable_output(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as exc:
        gen.main([*_TINY, "--out", str(blocker / "x.h5")])
    assert exc.value.code == 2
    assert re.fullmatch(r"python -m arm_idp.gen: error: --out .*x.h5: .*a_file is not a directory\n",
                        capsys.readouterr().err)


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux /proc")
def test_output_in_proc_one_line(capsys):
    # /proc exists and passes os.access for root, but no file can be made there
    with pytest.raises(SystemExit) as exc:
        gen.main([*_TINY, "--workers", "1", "--out", "/proc/x.h5"])
    assert exc.value.code == 2
    assert re.fullmatch(r"python -m arm_idp.gen: error: --out /proc/x.h5: cannot write in /proc: .*\n",
                        capsys.readouterr().err)


def test_read_only_output_fails_before_the_work(tmp_path, monkeypatch, capsys):
    # a read-only mount, as root sees it: os.access says yes, creating a file says EROFS
    import tempfile

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(tempfile, "TemporaryFile", read_only)
    monkeypatch.setattr(gen, "generate", lambda *a, **k: pytest.fail("the work started"))
    with pytest.raises(SystemExit) as exc:
        gen.main([*_TINY, "--workers", "1", "--out", str(tmp_path / "x.h5")])
    assert exc.value.code == 2
    assert re.fullmatch(rf"python -m arm_idp.gen: error: --out .*x.h5: cannot write in {tmp_path}: "
                        r"Read-only file system\n", capsys.readouterr().err)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("close_fails_too", [False, True])
def test_full_disk_mid_write_one_line_no_file(close_fails_too, tmp_path, monkeypatch, capsys):
    """ENOSPC as h5py raises it (errno set, the HDF5 stack as text) on the 3rd dataset write; the
    file's close may fail the same way. One line, status 1, nothing left: no file, temp or lock."""
    real_setitem, calls = h5py.Dataset.__setitem__, []

    def full(self, key, value):
        calls.append(1)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "Can't synchronously write data (file write failed: time = "
                                        "..., errno = 28, error message = 'No space left on device')")
        return real_setitem(self, key, value)

    monkeypatch.setattr(h5py.Dataset, "__setitem__", full)
    if close_fails_too:
        def close(self):
            raise OSError(errno.ENOSPC, "Can't close file")
        monkeypatch.setattr(h5py.File, "close", close)
    out = tmp_path / "out"
    assert gen.main([*_TINY, "--workers", "1", "--out", str(out / "x.h5")]) == 1
    assert re.fullmatch(r"python -m arm_idp.gen: error: writing .*x.h5 failed: No space left on device; "
                        r"no file written\n", capsys.readouterr().err)
    assert os.listdir(out) == []


def _spawn_gen(out: Path) -> subprocess.Popen:
    """A real gen of many scenes writing `out`, in its own process."""
    return subprocess.Popen([sys.executable, "-m", "arm_idp.gen", "--train", "100000", "--val", "0",
                             "--test", "0", "--bins", "4", "--workers", "1", "--no-progress",
                             "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait_for(predicate, proc: subprocess.Popen, seconds: float = 120.0) -> None:
    deadline = time.monotonic() + seconds
    while not predicate():
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "the other gen did not start writing"
        time.sleep(0.1)


def test_second_gen_on_the_same_output_fails_and_a_killed_ones_temp_is_removed(tmp_path, capsys):
    """Two gen to one --out: the second fails at once with one line while the first runs. SIGKILL
    of the first leaves its temporary file; the next gen removes it (its owner is dead)."""
    out = tmp_path / "x.h5"
    first = _spawn_gen(out)
    try:
        temps = lambda: [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]  # noqa: E731
        _wait_for(temps, first)
        assert temps()[0].name.startswith(f".x.h5.{first.pid}.")  # the owner's pid in the name
        with pytest.raises(SystemExit) as exc:
            gen.main([*_TINY, "--workers", "1", "--out", str(out)])
        assert exc.value.code == 2
        assert re.fullmatch(rf"python -m arm_idp.gen: error: {out} is being written by another process "
                            rf"\(pid {first.pid}\); wait for it to finish or choose another output\n",
                            capsys.readouterr().err)
        assert first.poll() is None and len(temps()) == 1  # the first one is untouched
    finally:
        first.kill()
        first.wait()
        first.stderr.close()
    assert len(temps()) == 1 and not out.exists()  # what SIGKILL leaves
    assert gen.main([*_TINY, "--workers", "1", "--out", str(out)]) == 0
    assert os.listdir(tmp_path) == ["x.h5"]  # the dead one's temporary file and the lock are gone


@pytest.mark.parametrize("value", ["nonsense", ""])
def test_bad_mujoco_gl_falls_back_to_egl_with_one_line(value, tmp_path):
    """An unknown MUJOCO_GL stops `import mujoco` itself; arm_idp falls back to EGL and says so
    in one line (an empty one means unset: no word)."""
    out = tmp_path / "x.h5"
    env = {**os.environ, "MUJOCO_GL": value}
    proc = subprocess.run([sys.executable, "-m", "arm_idp.gen", *_TINY[:6], "--bins", "4",
                           "--workers", "1", "--no-progress", "--out", str(out)],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if "no GL context" not in line
             and "WorkspaceRenderer" not in line]  # the raster fallback's warning, where no EGL
    if value:
        assert len(lines) == 1 and re.fullmatch(
            r".*RuntimeWarning: MUJOCO_GL='nonsense' is not a valid value \(use egl, osmesa or glfw\); "
            r"using egl", lines[0]), proc.stderr
    else:
        assert lines == [], proc.stderr
    assert "Traceback" not in proc.stderr and out.exists()


def _help(argv: list[str], capsys) -> str:
    from arm_idp.bench import __main__ as bench

    main = bench.main if argv[0] == "bench" else gen.main
    with pytest.raises(SystemExit) as exc:
        main([*argv[1:], "--help"])
    assert exc.value.code == 0
    return " ".join(capsys.readouterr().out.split())  # argparse wraps lines: compare as one


@pytest.mark.parametrize("argv", [["gen"], ["gen", "merge"], ["bench", "gen"], ["bench", "labels"]])
def test_help_cites_nothing_a_user_lacks_and_says_defaults_once(argv, capsys):
    text = _help(argv, capsys)
    assert "usage:" in text
    for bad in ("SPEC", "§", "(default: None)"):
        assert bad not in text
    assert not re.search(r"issue \d", text)
    assert not re.search(r"\(default[^()]*\)\s*\(default", text)


def test_merge_bad_files(tiny, tmp_path, capsys):
    text = tmp_path / "text.h5"
    text.write_text("hello")
    truncated = tmp_path / "trunc.h5"
    truncated.write_bytes(tiny.read_bytes()[:4096])
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = 1
    cases = [(tmp_path / "missing.h5", "no such file"), (text, "not a readable HDF5"),
             (truncated, "not a readable HDF5"), (foreign, "not an arm_idp dataset"),
             (tiny, "is a complete dataset, not a shard")]
    for path, message in cases:
        with pytest.raises(SystemExit) as exc:
            gen.main(["merge", str(tmp_path / "out.h5"), str(path)])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and re.fullmatch(rf"python -m arm_idp.gen merge: error: .*{message}.*\n", err), err
        assert not (tmp_path / "out.h5").exists()


def test_bench_gen_table_and_json(tmp_path, capsys):
    from arm_idp.bench import gen as bench_gen

    out = tmp_path / "b.json"
    assert bench_gen.main(["--scenes", "1", "--e2e-scenes", "2", "--workers", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    stages = {(r["stage"], r["bins"], r["label"]) for r in result["stages"]}
    for key in [("sweep", "18", "swept"), ("sweep", "36", "center"), ("BFS+start/goal", "36", "swept"),
                ("sample+MJCF", "-", "-"), ("write (HDF5)", "18+36", "-"),
                ("duplicate keys", "18+36", "swept")]:
        assert key in stages
    assert all(r["ms_per_scene"] > 0 for r in result["stages"])
    assert result["end_to_end"][0]["workers"] == 1 and result["end_to_end"][0]["scenes_per_s"] > 0
    assert "projected full default dataset" in capsys.readouterr().out


def test_bench_labels_on_a_stored_file(tiny, tmp_path, capsys):
    """The label check reads the file's own scenes: no MuJoCo contact in a swept-free cell, some
    in centre-free cells (the probe can fail), and the stored images are the raster's."""
    from arm_idp.bench import labels as bench_labels

    out = tmp_path / "labels.json"
    assert bench_labels.main(["--data", str(tiny), "--split", "train", "--scenes", "6",
                              "--images", "6", "--per-side", "3", "--no-progress",
                              "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["scenes"] == 6 and r["free_samples"] > 0 and r["free_contacts"] == 0
    assert r["center_free_contacts"] > 0
    assert r["image_iou_pooled"] > 0.97 and 0 < r["occupied_touched"] <= r["occupied_cells"]
    assert "MuJoCo contacts in free cells" in capsys.readouterr().out


@pytest.mark.parametrize("command", ["gen", "labels"])
def test_bench_unwritable_json_fails_before_the_work(command, tiny, tmp_path, monkeypatch, capsys):
    from arm_idp.bench import gen as bench_gen
    from arm_idp.bench import labels as bench_labels

    monkeypatch.setattr(bench_gen, "stage_times", lambda *a: pytest.fail("the work started"))
    monkeypatch.setattr(bench_labels, "check", lambda *a: pytest.fail("the work started"))
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    argv = {"gen": ["--scenes", "1", "--e2e-scenes", "2"], "labels": ["--data", str(tiny)]}[command]
    module = {"gen": bench_gen, "labels": bench_labels}[command]
    for target, message in ((blocker / "r.json", "is not a directory"),
                            (tmp_path, "is a directory")):
        with pytest.raises(SystemExit) as exc:
            module.main([*argv, "--json", str(target)])
        assert exc.value.code == 2
        assert re.fullmatch(rf"python -m arm_idp.bench {command}: error: --json .*{message}.*\n",
                            capsys.readouterr().err)
    assert sorted(os.listdir(tmp_path)) == ["a_file"] and blocker.read_text() == ""


def test_corrupt_attribute_heap_one_line_in_every_reader(tiny, tmp_path, capsys):
    bad = scribble_attribute_heap(tiny, tmp_path / "bad.h5")
    from arm_idp.bench import labels as bench_labels

    with pytest.raises(SystemExit) as exc:
        bench_labels.main(["--data", str(bad), "--no-progress"])
    assert exc.value.code == 2
    assert re.fullmatch(rf"python -m arm_idp.bench labels: error: {bad}: corrupt HDF5 file \(its "
                        r"attributes cannot be read\): .*\n", capsys.readouterr().err)
    with pytest.raises(SystemExit) as exc:
        gen.main(["merge", str(tmp_path / "m.h5"), str(bad)])
    assert exc.value.code == 2
    assert re.fullmatch(rf"python -m arm_idp.gen merge: error: {bad}: corrupt HDF5 file .*\n",
                        capsys.readouterr().err)
    assert sorted(os.listdir(tmp_path)) == ["bad.h5"]


@pytest.mark.parametrize("name, extra", [("val/workspace", ["--scenes", "0", "--images", "3"]),
                                         ("val/8/occupancy", ["--scenes", "3", "--images", "0"]),
                                         ("val/mjcf", ["--scenes", "3", "--images", "0"])])
def test_bench_labels_corrupt_chunk_one_line(name, extra, tiny, tmp_path, capsys):
    from arm_idp.bench import labels as bench_labels

    bad = scribble_chunk(tiny, tmp_path / "bad.h5", name, 1)
    with pytest.raises(SystemExit) as exc:
        bench_labels.main(["--data", str(bad), "--split", "val", *extra, "--no-progress",
                           "--json", str(tmp_path / "r.json")])
    assert exc.value.code == 2
    assert re.fullmatch(rf"python -m arm_idp.bench labels: error: {bad}: cannot read {name} at "
                        r"(index|indices) \d.* \(corrupt file\?\): .+\n", capsys.readouterr().err)
    assert sorted(os.listdir(tmp_path)) == ["bad.h5"]  # no report of a run that failed


@pytest.mark.parametrize("seed", [-1, 2 ** 63, 1.5, True])
def test_gen_config_rejects_seeds_the_file_cannot_hold(seed):
    # the library path too: a negative seed used to fail in the workers, a huge one in HDF5
    with pytest.raises(ValueError, match=r"seed must be an integer in 0..2\*\*63-1"):
        generate.GenConfig(seed=seed)
