"""python -m arm_idp.replay: plan, execute, video + JSON report; --count; bad input; headless GL."""
import json
import os
import re
import subprocess
import sys

import arm_idp  # noqa: F401  first: it defaults MUJOCO_GL to egl before mujoco is imported
import imageio.v3 as iio
import numpy as np
import pytest

from arm_idp import gen, motion, replay, train
from arm_idp.config import REPO_ROOT

_BINS = 18
_TEST = 6
_SIZE = 64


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
    argv = ["--data", str(tiny), "--bins", "18", "--planner", "vin", "--k", "4", "--hidden", "4",
            "--l-q", "4", "--epochs", "1", "--device", "cpu", "--out", str(out)]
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
    assert frames.shape == (rep["path_length"] * 4 + 1 + 15, _SIZE, 2 * _SIZE, 3)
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
    assert iio.imread(out).shape[1:] == (_SIZE, 2 * _SIZE, 3)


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
    argv = ["--data", str(tiny), "--bins", "18", "--expert", "--count", "50", "--no-progress",
            "--json", str(summary_path)]
    assert replay.main(argv) == 0
    assert re.search(rf"executed success 1\.0000 over {_TEST} test scenes \(kinematic",
                     capsys.readouterr().out)
    summary = json.loads(summary_path.read_text())
    assert summary["n"] == _TEST and summary["collided"] == 0.0 and summary["mean_path_ratio"] == 1.0


def test_evaluate_executed_with_run_and_bad_policy(tiny, run_dir):
    expert = motion.evaluate_executed(tiny, "test", _BINS, dynamic=True)
    assert expert["n"] == _TEST and expert["executed_success"] == 1.0 and expert["policy"] == "expert"
    trained = motion.evaluate_executed(tiny, "val", _BINS, run=str(run_dir))
    assert trained["policy"] == "run" and trained["n"] == 2
    always_north = motion.evaluate_executed(
        tiny, "test", _BINS, actions_fn=lambda batch: np.zeros((len(batch["goal"]), _BINS, _BINS), int))
    assert always_north["executed_success"] < 1.0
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
    (["--data", "{tiny}", "--expert", "--substeps", "0"], r"substeps must be >= 1, got 0"),
])
def test_bad_input_exits_2_with_one_line(tiny, tmp_path, capsys, argv, message):
    argv = [a.format(tiny=tiny, missing=tmp_path / "nope") for a in argv]
    with pytest.raises(SystemExit) as exc:
        replay.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert re.fullmatch(rf"python -m arm_idp\.replay: error: .*{message}.*\n", err), err


def test_no_gl_names_what_to_install(tiny, tmp_path):
    """EGL broken (no vendor library) and no OSMesa: exit 1 and one line naming the packages."""
    env = dict(os.environ, MUJOCO_GL="egl", __EGL_VENDOR_LIBRARY_FILENAMES=str(tmp_path / "none.json"),
               PYOPENGL_PLATFORM="", LD_LIBRARY_PATH=str(tmp_path))
    if _osmesa_present():
        pytest.skip("libOSMesa is installed: the osmesa fallback would succeed")
    probe = subprocess.run([sys.executable, "-c", replay._GL_PROBE], env=env, capture_output=True)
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
