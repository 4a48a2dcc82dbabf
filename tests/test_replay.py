"""python -m arm_idp.replay: plan, execute, video + JSON report; --count; bad input; headless GL."""
import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py

import arm_idp  # noqa: F401  first: it defaults MUJOCO_GL to egl before mujoco is imported
import imageio.v3 as iio
import numpy as np
import pytest

from arm_idp import gen, headless, motion, replay, train
from arm_idp.config import REPO_ROOT

_BINS = 18
_TEST = 6
_SIZE = 64
_STRIP = motion.RenderConfig(size=_SIZE).strip


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "tiny.h5"
    argv = ["--bins", "18", "--train", "4", "--val", "2", "--test", str(_TEST), "--seed", "1",
            "--workers", "1", "--no-progress", "--out", str(path)]
    assert gen.main(argv) == 0
    return path


@pytest.fixture(scope="module")
def run_dir(tiny, tmp_path_factory):
    """A barely trained VIN: its greedy policy mostly loops or walks into obstacles."""
    out = tmp_path_factory.mktemp("runs") / "vin"
    argv = ["--data", str(tiny), "--bins", "18", "--planner", "vin", "--k", "4", "--planner-opt", "hidden=4",
            "--planner-opt", "l_q=4", "--epochs", "1", "--device", "cpu", "--out", str(out)]
    assert train.main(argv) == 0
    return out


def _gl_ok() -> bool:
    try:
        model = motion.load_model(open(REPO_ROOT / "assets" / "arm.xml").read())
        motion.FrameRenderer(model, motion.RenderConfig(size=16)).close()
        return True
    except motion.GLUnavailableError:
        return False


needs_gl = pytest.mark.skipif(not _gl_ok(), reason="no OpenGL context (MUJOCO_GL egl/osmesa)")


@needs_gl
def test_expert_replay_writes_video_and_report(tiny, tmp_path, capsys):
    out = tmp_path / "r.mp4"
    argv = ["--data", str(tiny), "--index", "2", "--bins", "18", "--expert", "--size", str(_SIZE),
            "--substeps", "4", "--out", str(out)]
    assert replay.main(argv) == 0
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["policy"] == "expert" and rep["mode"] == "kinematic" and rep["index"] == 2
    assert rep["success"] and rep["reached"] and rep["contacts"] == 0 and rep["status"] == "reached"
    assert rep["path_length"] == rep["optimal_length"] == len(rep["path"]) - 1
    frames = iio.imread(out)
    assert frames.shape == (rep["path_length"] * 4 + 1 + 15, _SIZE + _STRIP, 2 * _SIZE, 3)
    assert rep["frames"] == len(frames)
    assert "success True" in capsys.readouterr().out


@needs_gl
def test_dynamic_replay_to_gif(tiny, tmp_path):
    out = tmp_path / "r.gif"
    argv = ["--data", str(tiny), "--index", "1", "--bins", "18", "--expert", "--dynamic", "--size",
            str(_SIZE), "--out", str(out)]
    assert replay.main(argv) == 0
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["mode"] == "dynamic" and rep["reached"] and rep["success"]
    assert rep["final_error"] < rep["motion"]["goal_tol"] and rep["gains"]["kp"] > 0
    assert iio.imread(out).shape[1:] == (_SIZE + _STRIP, 2 * _SIZE, 3)


@needs_gl
def test_untrained_run_gives_a_failure_report_and_video(tiny, run_dir, tmp_path):
    """A bad policy (loops, blocked moves) is a result: exit 0, a report that says so, a video."""
    statuses = set()
    for index in range(_TEST):
        out = tmp_path / f"run{index}.mp4"
        argv = ["--data", str(tiny), "--index", str(index), "--bins", "18", "--run", str(run_dir),
                "--size", str(_SIZE), "--substeps", "2", "--device", "cpu", "--out", str(out)]
        assert replay.main(argv) == 0
        rep = json.loads(out.with_suffix(".json").read_text())
        assert rep["success"] == (rep["status"] == "reached" and rep["contacts"] == 0)
        assert rep["frames"] == len(iio.imread(out))
        statuses.add(rep["status"])
    assert statuses - {"reached"}, "the untrained policy never failed: the test proves nothing"


def test_count_mode_prints_executed_success(tiny, tmp_path, capsys):
    summary_path = tmp_path / "s.json"
    argv = ["--data", str(tiny), "--bins", "18", "--expert", "--count", str(_TEST), "--no-progress",
            "--json", str(summary_path)]
    assert replay.main(argv) == 0
    out = capsys.readouterr().out
    # people read %, the JSON keeps fractions
    assert re.search(rf"executed success 100\.0 % over {_TEST} test scenes \(kinematic; plan "
                     r"success 100\.0 %; failed with contact 0\.0 %, missed the goal without "
                     r"contact 0\.0 %", out), out
    assert "using 18 bins from" not in out  # --bins was given
    summary = json.loads(summary_path.read_text())
    assert summary["n"] == _TEST and summary["mean_path_ratio"] == 1.0
    assert summary["contact"] == 0.0 == summary["missed_goal"]
    assert summary["executed_success"] == 1.0


def test_evaluate_executed_with_run_and_bad_policy(tiny, run_dir):
    expert = motion.evaluate_executed(tiny, "test", _BINS, dynamic=True)
    assert expert["n"] == _TEST and expert["executed_success"] == 1.0 and expert["policy"] == "expert"
    trained = motion.evaluate_executed(tiny, "val", _BINS, run=str(run_dir))
    assert trained["policy"] == "run" and trained["n"] == 2
    always_north = motion.evaluate_executed(
        tiny, "test", _BINS, actions_fn=lambda batch: np.zeros((len(batch["goal"]), _BINS, _BINS), int))
    assert always_north["executed_success"] < 1.0
    assert always_north["contact"] + always_north["missed_goal"] == pytest.approx(
        1 - always_north["executed_success"])
    assert always_north["n_failures"] == len(always_north["failures"]) > 0
    assert {f["status"] for f in always_north["failures"]} <= {"loop", "blocked", "max_steps"}


@pytest.mark.parametrize("argv, message", [
    (["--data", "{missing}", "--expert"], r"--data .*: no such file"),
    (["--data", "{tiny}", "--index", "99", "--expert"], r"--index 99 out of range for test \(6 scenes\)"),
    (["--data", "{tiny}"], r"one of the arguments --run --expert is required"),
    (["--data", "{tiny}", "--expert", "--run", "{tiny}"], r"not allowed with argument"),
    (["--data", "{tiny}", "--expert", "--out", "v.avi"], r"--out must end in one of"),
    (["--data", "{tiny}", "--expert", "--size", "63"], r"--size must be an even integer"),
    (["--data", "{tiny}", "--bins", "20", "--expert"], r"no 20-bin grids"),
    (["--data", "{tiny}", "--run", "{missing}"], r"--run .*: no such run directory"),
    (["--data", "{tiny}", "--split", "dev", "--expert"], r"invalid choice: 'dev'"),
    (["--data", "{tiny}", "--expert", "--substeps", "0"], r"substeps must be a finite number > 0, got 0"),
    (["--data", "{tiny}", "--expert", "--dynamic", "--kp", "-5"], r"kp must be a finite number > 0, got -5"),
    (["--data", "{tiny}", "--expert", "--dynamic", "--kv", "0"], r"kv must be a finite number > 0, got 0"),
    (["--data", "{tiny}", "--expert", "--dynamic", "--force-limit", "nan"],
     r"force_limit must be a finite number"),
    # dynamics-only flags would be ignored by a kinematic replay: refused, naming each
    (["--data", "{tiny}", "--expert", "--kp", "5"], r"--kp needs --dynamic \(a kinematic replay would "
                                                    r"ignore it\)$"),
    (["--data", "{tiny}", "--expert", "--count", "2", "--force-limit", "2", "--settle-time", "0"],
     r"--settle-time, --force-limit need --dynamic"),
    (["--data", "{tiny}", "--expert", "--feedforward", "false"], r"--feedforward needs --dynamic"),
    (["--data", "{tiny}", "--expert", "--count", "100"], r"--count 100 from --index 0: test has 6 scenes"),
    (["--data", "{tiny}", "--expert", "--count", "3", "--index", "4"], r"test has 2 scenes from there"),
    (["--data", "{tiny}", "--expert", "--json", "{out}.json"], r"--json needs --count"),
    (["--data", "{tiny}", "--expert", "--count", "2", "--out", "{out}.mp4"], r"drop --out"),
    (["--data", "{tiny}", "--expert", "--threads", "0"], r"--threads must be >= 1, got 0"),
    (["--data", "{tiny}", "--expert", "--out", "{out}.gif", "--fps", "60"], r"a GIF plays at most 50"),
    (["--data", "{tiny}", "--expert", "--out", "/sys/replay.mp4"], r"cannot write in /sys"),
    (["--data", "{tiny}", "--expert", "--count", "2", "--json", "/sys/s.json"], r"cannot write in /sys"),
])
def test_bad_input_exits_2_with_one_line(tiny, tmp_path, capsys, argv, message):
    argv = [a.format(tiny=tiny, missing=tmp_path / "nope", out=tmp_path / "o") for a in argv]
    with pytest.raises(SystemExit) as exc:
        replay.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert re.fullmatch(rf"python -m arm_idp\.replay: error: .*{message}.*\n", err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # refused before anything was written


def test_no_gl_names_what_to_install(tiny, tmp_path):
    """EGL broken (no vendor library) and no OSMesa: exit 1 and one line naming the packages."""
    env = dict(os.environ, MUJOCO_GL="egl", __EGL_VENDOR_LIBRARY_FILENAMES=str(tmp_path / "none.json"),
               PYOPENGL_PLATFORM="", LD_LIBRARY_PATH=str(tmp_path))
    if _osmesa_present():
        pytest.skip("libOSMesa is installed: the osmesa fallback would succeed")
    probe = subprocess.run([sys.executable, "-c", headless.GL_PROBE], env=env, capture_output=True)
    if probe.returncode == 0:
        pytest.skip("EGL still works without a vendor file here (not glvnd): cannot fake its absence")
    cmd = [sys.executable, "-m", "arm_idp.replay", "--data", str(tiny), "--expert", "--out",
           str(tmp_path / "v.mp4")]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, done.stderr
    assert re.search(r"replay: no headless OpenGL .*libegl1.*libosmesa6", done.stderr)
    assert not (tmp_path / "v.mp4").exists()
    # --count needs no GL: it still runs
    count = subprocess.run([*cmd[:-2], "--count", "2", "--no-progress"], env=env,
                           capture_output=True, text=True, timeout=120)
    assert count.returncode == 0 and "executed success" in count.stdout, count.stderr


def _osmesa_present() -> bool:
    import ctypes.util

    return ctypes.util.find_library("OSMesa") is not None


def _one_error_line(err: str, status_prefix: str = r"(python -m arm_idp\.)?replay: ") -> None:
    assert re.fullmatch(rf"{status_prefix}.+\n", err) and "Traceback" not in err, err


def _ffmpeg_children() -> list[int]:
    """Child processes of this one that run ffmpeg (zombies included: those were not reaped)."""
    pids = []
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        pids += [int(p) for p in (task / "children").read_text().split()]
    return [p for p in pids if b"ffmpeg" in Path(f"/proc/{p}/cmdline").read_bytes()]


@needs_gl
def test_existing_output_is_refused_without_force(tiny, tmp_path, capsys):
    out = tmp_path / "r.mp4"
    out.write_bytes(b"keep me")
    argv = ["--data", str(tiny), "--bins", "18", "--expert", "--size", str(_SIZE), "--substeps",
            "1", "--out", str(out)]
    with pytest.raises(SystemExit) as exc:
        replay.main(argv)
    assert exc.value.code == 2
    assert re.fullmatch(r".*error: --out .*r\.mp4 exists; pass --force to overwrite it\n",
                        capsys.readouterr().err)
    assert out.read_bytes() == b"keep me" and not out.with_suffix(".json").exists()
    out.unlink()
    out.with_suffix(".json").write_text("old report")  # the report beside it counts too
    with pytest.raises(SystemExit):
        replay.main(argv)
    assert "r.json exists" in capsys.readouterr().err and not out.exists()
    assert replay.main(argv + ["--force"]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["frames"] == len(iio.imread(out))


def test_existing_json_is_refused_without_force(tiny, tmp_path, capsys):
    summary = tmp_path / "s.json"
    summary.write_text("old")
    argv = ["--data", str(tiny), "--bins", "18", "--expert", "--count", "2", "--no-progress",
            "--json", str(summary)]
    with pytest.raises(SystemExit) as exc:
        replay.main(argv)
    assert exc.value.code == 2 and "pass --force" in capsys.readouterr().err
    assert summary.read_text() == "old"
    assert replay.main(argv + ["--force"]) == 0 and json.loads(summary.read_text())["n"] == 2


class _FullDisk:
    """An MP4 writer on a full disk: some bytes reach the file, then ENOSPC."""

    def __init__(self, path, fps):
        self.path = path

    def append_data(self, frame):
        Path(self.path).write_bytes(b"\0" * 100)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path))

    def close(self):
        pass


@needs_gl
def test_full_disk_during_the_video_leaves_nothing(tiny, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(motion.video, "_open_writer", _FullDisk)
    out = tmp_path / "r.mp4"
    argv = ["--data", str(tiny), "--bins", "18", "--expert", "--size", str(_SIZE), "--substeps",
            "1", "--out", str(out)]
    assert replay.main(argv) == 1
    err = capsys.readouterr().err
    _one_error_line(err)
    assert "No space left on device" in err
    assert list(tmp_path.iterdir()) == []  # no final name, no temporary left


def test_full_disk_on_the_summary_leaves_no_empty_json(tiny, tmp_path, capsys, monkeypatch):
    summary = tmp_path / "s.json"

    def full(self, *args, **kwargs):
        Path.write_bytes(self, b"")  # the file is created, then the disk is full
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))

    monkeypatch.setattr(Path, "write_text", full)
    argv = ["--data", str(tiny), "--bins", "18", "--expert", "--count", "2", "--no-progress",
            "--json", str(summary)]
    assert replay.main(argv) == 1
    err = capsys.readouterr().err
    _one_error_line(err)
    assert "No space left on device" in err and list(tmp_path.iterdir()) == []


@needs_gl
def test_interrupt_leaves_no_file_and_no_ffmpeg(tiny, tmp_path, capsys, monkeypatch):
    frames = motion.FrameRenderer.frames

    def interrupted(self, *args, **kwargs):
        for k, frame in enumerate(frames(self, *args, **kwargs)):
            if k == 3:
                assert _ffmpeg_children(), "ffmpeg should be running by now"
                raise KeyboardInterrupt
            yield frame

    monkeypatch.setattr(motion.FrameRenderer, "frames", interrupted)
    out = tmp_path / "r.mp4"
    argv = ["--data", str(tiny), "--bins", "18", "--expert", "--size", str(_SIZE), "--out", str(out)]
    assert replay.main(argv) == 130
    _one_error_line(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == [] and _ffmpeg_children() == []


@needs_gl
def test_sigterm_leaves_no_file_and_no_ffmpeg(tiny, tmp_path):
    out = tmp_path / "v" / "r.mp4"
    cmd = [sys.executable, "-m", "arm_idp.replay", "--data", str(tiny), "--bins", "18", "--expert",
           "--size", "128", "--substeps", "400", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not any(p.stat().st_size for p in out.parent.glob(".*.mp4")) if out.parent.exists() \
            else True:  # wait until ffmpeg writes the temporary video
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err
    _one_error_line(err)
    assert list(out.parent.iterdir()) == []
    ffmpeg = [p for p in Path("/proc").glob("[0-9]*")
              if str(tmp_path).encode() in _cmdline(p) and b"ffmpeg" in _cmdline(p)]
    assert ffmpeg == []


def _cmdline(proc: Path) -> bytes:
    try:
        return (proc / "cmdline").read_bytes()
    except OSError:
        return b""


def test_corrupt_mjcf_chunk_names_file_split_and_index(tiny, tmp_path, capsys):
    bad = tmp_path / "bad.h5"
    shutil.copy(tiny, bad)
    with h5py.File(bad, "r") as f:
        info = f["test"]["mjcf"].id.get_chunk_info(0)  # compressed or not, scribbling ruins it
    with open(bad, "r+b") as fh:  # scribble over the first chunk of test/mjcf
        fh.seek(info.byte_offset)
        fh.write(b"\xff" * info.size)
    argv = ["--data", str(bad), "--bins", "18", "--expert", "--count", "2", "--no-progress"]
    # a data fault met while working exits 1, as in train and evaluate (2 is for usage errors)
    assert replay.main(argv) == 1
    err = capsys.readouterr().err
    _one_error_line(err)
    assert re.fullmatch(r"replay: error: .*bad\.h5: cannot read test scene 0: .+; nothing written\n",
                        err), err
    assert os.listdir(tmp_path) == ["bad.h5"]


def test_bins_taken_from_the_file_or_the_run_and_said(tiny, run_dir, capsys):
    assert replay.main(["--data", str(tiny), "--expert", "--count", "1", "--no-progress"]) == 0
    assert "using 18 bins from" in capsys.readouterr().out
    assert replay.main(["--data", str(tiny), "--run", str(run_dir), "--count", "1",
                        "--no-progress", "--device", "cpu"]) == 0
    assert "using the run's 18 bins" in capsys.readouterr().out


def test_progress_bar_counts_scenes(tiny, capsys, monkeypatch):
    motion.evaluate_executed(tiny, "test", _BINS, progress=True, batch_size=4)
    assert capsys.readouterr().err == ""  # not a terminal: no bar's redraws in a log
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    motion.evaluate_executed(tiny, "test", _BINS, progress=True, batch_size=4)
    err = capsys.readouterr().err
    assert f"{_TEST}/{_TEST}" in err and "scene" in err and "batch" not in err


def test_clearance_at_the_cap_is_a_bound():
    report = {"policy": "expert", "status": "reached", "reached": True, "success": True,
              "contacts": 0, "mode": "kinematic", "min_clearance": 0.25, "path_length": 3,
              "optimal_length": 3, "tracking_error_max": 0.0}
    assert "min clearance ≥ 0.25 m" in motion.report_line(report, 0.25)
    assert "min clearance 0.1000 m" in motion.report_line(dict(report, min_clearance=0.1), 0.25)
    assert "reached the goal without contact" in motion.report_line(report, 0.25)


@pytest.mark.parametrize("module", ["arm_idp.replay", "arm_idp.bench replay"])
def test_help_cites_no_spec_or_issue(module):
    done = subprocess.run([sys.executable, "-m", *module.split(), "--help"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and "--" in done.stdout
    assert not re.search(r"SPEC|§|issue", done.stdout), done.stdout


def test_bench_replay_refuses_bad_gains_and_unwritable_json_before_work(capsys):
    from arm_idp.bench import replay as bench_replay

    for argv, message in ((["--kp", "-5"], r"kp must be a finite number > 0"),
                          (["--json", "/sys/b.json"], r"cannot write in /sys")):
        t = time.perf_counter()
        with pytest.raises(SystemExit) as exc:
            bench_replay.main(argv)
        assert exc.value.code == 2 and time.perf_counter() - t < 5  # no benchmark ran first
        err = capsys.readouterr().err
        assert re.fullmatch(rf"python -m arm_idp\.bench replay: error: .*{message}.*\n", err), err


def test_threads_flag_sets_torch_threads_and_is_recorded(tiny, tmp_path):
    import torch

    before = torch.get_num_threads()
    summary = tmp_path / "s.json"
    try:
        assert replay.main(["--data", str(tiny), "--bins", "18", "--expert", "--count", "1",
                            "--no-progress", "--threads", "1", "--json", str(summary)]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert json.loads(summary.read_text())["threads"] == 1
