"""Plan on a stored scene, execute the plan in MuJoCo, render a headless video and a JSON report.

    python -m arm_idp.replay --data data/arm2dof.h5 --split test --index 7 --bins 18 --expert \\
        --out replay.mp4
    python -m arm_idp.replay --data data/arm2dof.h5 --index 7 --bins 18 --run runs/NAME --dynamic \\
        --out replay.gif --size 240
    python -m arm_idp.replay --data data/arm2dof.h5 --bins 18 --expert --count 200 --dynamic

The plan is a greedy rollout (policy.rollout) of the trained run's policy (through its mapper when it
has one) or of the BFS expert (first optimal action). The report (written beside the video, same name
with .json) says whether the arm reached the goal cell's configuration, how many samples (kinematic)
or physics steps (dynamic) had an arm-obstacle contact, the minimum clearance, the path length
against the optimal one and the tracking error. A policy that loops, stalls or hits an obstacle is a
result ("status" and "success" say so), not an error. `--count N` evaluates N scenes without video.

Rendering is headless: MUJOCO_GL defaults to egl (arm_idp/__init__.py). Before mujoco is imported,
the backend is probed in a subprocess (egl, then osmesa); when neither makes a context, a video run
exits with status 1 and one line naming what to install (libegl1 + libgl1-mesa-dri, or libosmesa6),
while --count (no rendering) goes on with MUJOCO_GL=disable.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from arm_idp import config as cfg_lib
from arm_idp.expert import MIN_BINS

_VIDEO_SUFFIXES = (".mp4", ".gif")
_OSMESA = "osmesa"
_GL_BACKENDS = ("egl", _OSMESA)
_GL_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"
_GL_PROBE_TIMEOUT = 60  # s; a first context on llvmpipe takes ~1 s
_GL_INSTALL = ("no headless OpenGL for MuJoCo (tried MUJOCO_GL={tried}): install libegl1 and "
               "libgl1-mesa-dri for egl, or libosmesa6 for osmesa")


def _parse_args(argv: list[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    from arm_idp.dataset import SPLITS
    from arm_idp.motion import MotionConfig  # imports mujoco: call after select_gl_backend

    parser = cfg_lib.OneLineParser(prog="python -m arm_idp.replay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="HDF5 dataset (SPEC §6)")
    parser.add_argument("--split", default="test", choices=SPLITS, help="split (default: test)")
    parser.add_argument("--index", type=int, default=0, help="scene index in the split (default: 0)")
    parser.add_argument("--bins", type=int, default=18, help="C-space resolution (default: 18)")
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--run", help="trained run directory (runs/NAME)")
    who.add_argument("--expert", action="store_true", help="plan with the BFS expert")
    parser.add_argument("--dynamic", action="store_true",
                        help="drive the position actuators with mj_step (default: kinematic)")
    parser.add_argument("--out", default="videos/replay.mp4",
                        help="video path, .mp4 or .gif; the report goes beside it as .json")
    parser.add_argument("--size", type=int, default=480,
                        help="MuJoCo frame size in px, even (default: 480)")
    parser.add_argument("--fps", type=int, default=30, help="video frames per second (default: 30)")
    parser.add_argument("--shadows", action="store_true", help="render shadows (slower)")
    parser.add_argument("--seed", type=int, default=0, help="torch / numpy seed (default: 0)")
    parser.add_argument("--device", default="auto",
                        help="auto | cpu | cuda for the run (default: auto)")
    parser.add_argument("--count", type=int, default=None,
                        help="evaluate this many scenes from --index on, no video")
    parser.add_argument("--json", default=None, help="with --count: write the summary here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar with --count")
    cfg_lib.add_dataclass_args(parser, MotionConfig)
    args = parser.parse_args(argv)
    if args.bins < MIN_BINS:
        parser.error(f"--bins must be an integer >= {MIN_BINS}, got {args.bins}")
    if args.count is not None and args.count < 1:
        parser.error(f"--count must be >= 1, got {args.count}")
    if args.index < 0:
        parser.error(f"--index must be >= 0, got {args.index}")
    if args.size < 16 or args.size % 2:
        parser.error(f"--size must be an even integer >= 16, got {args.size}")
    if args.fps < 1:
        parser.error(f"--fps must be >= 1, got {args.fps}")
    if Path(args.out).suffix.lower() not in _VIDEO_SUFFIXES:
        parser.error(f"--out must end in one of {list(_VIDEO_SUFFIXES)}, got {args.out!r}")
    if not Path(args.data).is_file():
        parser.error(f"--data {args.data}: no such file")
    if args.run is not None and not Path(args.run).is_dir():
        parser.error(f"--run {args.run}: no such run directory")
    return parser, args


def select_gl_backend() -> str | None:
    """Sets MUJOCO_GL to the first backend that makes a context: the current one, egl, osmesa.

    MuJoCo fixes its backend when first imported (and a backend whose libraries are missing can
    fail the import itself), so each one is probed in a subprocess before this process imports
    mujoco. When none works MUJOCO_GL becomes "disable" (everything but rendering still works).

    Returns:
        The backend chosen, or None when none works (or mujoco was already imported with a backend
        that could not be checked, in which case the renderer reports its own failure).
    """
    if "mujoco" in sys.modules:
        return os.environ.get("MUJOCO_GL")
    for backend in dict.fromkeys((os.environ.get("MUJOCO_GL", _GL_BACKENDS[0]), *_GL_BACKENDS)):
        env = dict(os.environ, MUJOCO_GL=backend)
        if backend == _OSMESA:
            env["PYOPENGL_PLATFORM"] = _OSMESA
        try:
            ok = subprocess.run([sys.executable, "-c", _GL_PROBE], env=env, capture_output=True,
                                timeout=_GL_PROBE_TIMEOUT).returncode == 0
        except (OSError, subprocess.SubprocessError):
            ok = False
        if ok:
            os.environ.update({k: env[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM") if k in env})
            return backend
    os.environ["MUJOCO_GL"] = "disable"
    return None


def main(argv: list[str] | None = None) -> int:
    tried = os.environ.get("MUJOCO_GL", _GL_BACKENDS[0])
    backend = select_gl_backend()  # before anything imports mujoco (parsing imports motion)
    parser, args = _parse_args(argv)
    video = args.count is None
    if video and backend is None:
        tried = "/".join(dict.fromkeys((tried, *_GL_BACKENDS)))
        print(f"replay: {_GL_INSTALL.format(tried=tried)}", file=sys.stderr)
        return 1
    import numpy as np
    import torch

    from arm_idp import dataset, motion

    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    try:
        motion_cfg = cfg_lib.dataclass_from_args(motion.MotionConfig, args)
        data = dataset.ArmDataset(args.data, args.split, args.bins)
        if args.index >= len(data):
            parser.error(f"--index {args.index} out of range for {args.split} ({len(data)} scenes)")
        run = _load_run(args) if args.run else None
    except (dataset.DatasetError, ValueError) as err:
        parser.error(str(err).splitlines()[0])
    if not video:
        return _evaluate(args, run, motion_cfg)
    sample = data[args.index]
    _, mjcf = dataset.read_scene(args.data, args.split, args.index)
    actions = _actions(run, sample)
    plan, execution, report, model = motion.replay_sample(mjcf, sample, actions, args.bins,
                                                          args.dynamic, motion_cfg)
    render_cfg = motion.RenderConfig(size=args.size, fps=args.fps, shadows=args.shadows)
    occupancy = sample["occupancy"].numpy().reshape(args.bins, args.bins).round().astype(np.uint8)
    policy = "expert" if run is None else Path(args.run).name
    try:
        frames = motion.render_video(model, execution, plan, occupancy, args.out, render_cfg,
                                     caption=f"{policy} {report['status']}")
    except motion.GLUnavailableError as err:
        print(f"replay: {str(err).splitlines()[0]}", file=sys.stderr)
        return 1
    report.update(policy=policy, data=str(args.data), split=args.split, index=args.index,
                  video=str(args.out), frames=frames, seed=args.seed,
                  render=cfg_lib.to_dict(render_cfg), motion=cfg_lib.to_dict(motion_cfg),
                  mujoco_gl=os.environ.get("MUJOCO_GL"), commit=cfg_lib.git_commit())
    report_path = Path(args.out).with_suffix(".json")
    report_path.write_text(json.dumps(report, indent=2) + "\n")
    print(_one_line(report) + f"  -> {args.out} ({frames} frames), {report_path}")
    return 0


def _load_run(args: argparse.Namespace) -> Any:
    from arm_idp import runs

    return runs.load_run(args.run, cfg_lib.resolve_device(args.device))


def _actions(run: Any, sample: dict[str, Any]) -> Any:
    """(n, n) actions for one sample: the run's greedy policy or the BFS expert's."""
    import torch

    from arm_idp import motion, runs

    if run is None:
        return motion.expert_actions(sample["opt_actions"].numpy())
    with torch.no_grad():
        return runs.predict_actions(run, {k: v[None] for k, v in sample.items()})[0].cpu().numpy()


def _evaluate(args: argparse.Namespace, run: Any, motion_cfg: Any) -> int:
    from arm_idp import motion

    summary = motion.evaluate_executed(args.data, args.split, args.bins, args.count, run=run,
                                       dynamic=args.dynamic, config=motion_cfg, first=args.index,
                                       progress=not args.no_progress)
    summary.update(policy="expert" if run is None else Path(args.run).name, data=str(args.data),
                   split=args.split, first=args.index, motion=cfg_lib.to_dict(motion_cfg))
    print(f"executed success {summary['executed_success']:.4f} over {summary['n']} {args.split} "
          f"scenes ({summary['mode']}; plan success {summary['plan_success']:.4f}, "
          f"collided {summary['collided']:.4f}, max tracking error "
          f"{summary['tracking_error_max']:.4f} rad)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    return 0


def _one_line(report: dict[str, Any]) -> str:
    clearance = report["min_clearance"]
    return (f"{report['policy']}: status {report['status']}, reached {report['reached']}, "
            f"success {report['success']}, contacts {report['contacts']}, min clearance "
            f"{clearance:.4f} m, path {report['path_length']} vs optimal {report['optimal_length']}, "
            f"tracking error {report['tracking_error_max']:.4f} rad")


if __name__ == "__main__":
    raise SystemExit(main())
