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
from arm_idp.world.expert import MIN_BINS

_DEFAULT_OUT = "videos/replay.mp4"
_OSMESA = "osmesa"
_GL_BACKENDS = ("egl", _OSMESA)
_GL_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"
_GL_PROBE_TIMEOUT = 60  # s; a first context on llvmpipe takes ~1 s
# MotionConfig fields only mj_step dynamics reads: given without --dynamic they would be ignored
_DYNAMIC_ONLY = ("step_time", "settle_time", "feedforward", "kp", "kv", "force_limit")
_GL_INSTALL = ("no headless OpenGL for MuJoCo (tried MUJOCO_GL={tried}): install libegl1 and "
               "libgl1-mesa-dri for egl, or libosmesa6 for osmesa")


def _parse_args(argv: list[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    from arm_idp.dataset import SPLITS
    from arm_idp.motion import MotionConfig  # imports mujoco: call after select_gl_backend
    from arm_idp.motion.video import GIF_MAX_FPS, VIDEO_SUFFIXES

    parser = cfg_lib.OneLineParser(prog="python -m arm_idp.replay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="HDF5 dataset written by arm_idp.gen")
    parser.add_argument("--split", default="test", choices=SPLITS, help="split (default: test)")
    parser.add_argument("--index", type=int, default=0, help="scene index in the split (default: 0)")
    parser.add_argument("--bins", type=int, default=None,
                        help="C-space resolution (default: the run's; with --expert the file's, "
                             "the smallest when it has several). A C-space run plans another "
                             "resolution with its K scaled by bins / trained bins")
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--run", help="trained run directory (runs/NAME)")
    who.add_argument("--expert", action="store_true", help="plan with the BFS expert")
    parser.add_argument("--dynamic", action="store_true",
                        help="drive the position actuators with mj_step (default: kinematic)")
    parser.add_argument("--out", default=None,
                        help=f"video path, .mp4 or .gif (default: {_DEFAULT_OUT}); the report goes "
                             "beside it as .json. Not with --count")
    parser.add_argument("--force", action="store_true",
                        help="overwrite an existing video, report or --json file")
    parser.add_argument("--size", type=int, default=480,
                        help="MuJoCo frame size in px, even (default: 480)")
    parser.add_argument("--fps", type=int, default=30,
                        help=f"video frames per second; a GIF at most {GIF_MAX_FPS} (default: 30)")
    parser.add_argument("--shadows", action="store_true", help="render shadows (slower)")
    parser.add_argument("--seed", type=int, default=0, help="torch / numpy seed (default: 0)")
    parser.add_argument("--device", default="auto",
                        help="auto | cpu | cuda for the run (default: auto)")
    parser.add_argument("--threads", type=int, default=cfg_lib.default_threads(),
                        help="torch intra-op threads (default: half the usable cores, "
                             f"here {cfg_lib.default_threads()})")
    parser.add_argument("--count", type=int, default=None,
                        help="evaluate this many scenes from --index on, no video")
    parser.add_argument("--json", default=None,
                        help="with --count: write the summary here (fractions 0-1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar with --count")
    cfg_lib.add_dataclass_args(parser, MotionConfig)
    args = parser.parse_args(argv)
    if args.bins is not None and args.bins < MIN_BINS:
        parser.error(f"--bins must be an integer >= {MIN_BINS}, got {args.bins}")
    if args.count is not None and args.count < 1:
        parser.error(f"--count must be >= 1, got {args.count}")
    # Flags that would be ignored are refused, so nobody waits for a file that never comes.
    if args.count is not None and args.out is not None:
        parser.error("--out writes a video, --count writes none: drop --out (--json takes the "
                     "summary)")
    if args.count is None and args.json is not None:
        parser.error("--json needs --count (a video's report goes beside --out as .json)")
    if args.index < 0:
        parser.error(f"--index must be >= 0, got {args.index}")
    ignored = [f"--{name.replace('_', '-')}" for name in _DYNAMIC_ONLY
               if getattr(args, name) is not None]  # add_dataclass_args: None = not given
    if ignored and not args.dynamic:
        one = len(ignored) == 1
        parser.error(f"{', '.join(ignored)} need{'s' * one} --dynamic (a kinematic replay would "
                     f"ignore {'it' if one else 'them'})")
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if args.size < 16 or args.size % 2:
        parser.error(f"--size must be an even integer >= 16, got {args.size}")
    if args.fps < 1:
        parser.error(f"--fps must be >= 1, got {args.fps}")
    args.out = args.out if args.out is not None else _DEFAULT_OUT
    suffix = Path(args.out).suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        parser.error(f"--out must end in one of {list(VIDEO_SUFFIXES)}, got {args.out!r}")
    if suffix == ".gif" and args.fps > GIF_MAX_FPS:
        parser.error(f"--fps {args.fps}: a GIF plays at most {GIF_MAX_FPS} fps; use .mp4")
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

    cfg_lib.set_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    try:
        motion_cfg = cfg_lib.dataclass_from_args(motion.MotionConfig, args)
        run = _load_run(args) if args.run else None
        args.bins, note = _choose_bins(args, run)
        data = dataset.ArmDataset(args.data, args.split, args.bins)
    except (dataset.DatasetError, ValueError) as err:
        parser.error(str(err).splitlines()[0])
    if args.index >= len(data):
        parser.error(f"--index {args.index} out of range for {args.split} ({len(data)} scenes)")
    if not video and args.count > len(data) - args.index:
        parser.error(f"--count {args.count} from --index {args.index}: {args.split} has "
                     f"{len(data) - args.index} scenes from there ({len(data)} in all)")
    outputs = [("--json", args.json)] if args.json else []
    if video:  # the report goes beside the video
        outputs += [("--out", args.out), ("report", Path(args.out).with_suffix(".json"))]
    for flag, path in outputs:  # before the work: a refusal costs nothing
        cfg_lib.check_output(parser, path, args.force, flag=flag)
    if note:
        print(note)
    try:
        with cfg_lib.signals_as_interrupt():  # SIGTERM leaves no partial file either
            if not video:
                return _evaluate(args, run, motion_cfg)
            return _replay_one(args, run, data, motion_cfg)
    except dataset.DatasetError as err:  # a corrupt chunk met while working: a fault, not usage
        print(f"replay: error: {str(err).splitlines()[0]}; nothing written", file=sys.stderr)
    except motion.GLUnavailableError as err:
        print(f"replay: {str(err).splitlines()[0]}", file=sys.stderr)
    except OSError as err:  # a full disk or a folder gone read-only: nothing under a final name
        print(f"replay: error: {cfg_lib.os_error_line(err)}; nothing written", file=sys.stderr)
    except KeyboardInterrupt as err:  # Ctrl-C, or SIGTERM as cfg_lib.Interrupted
        return cfg_lib.report_interrupt(err, "nothing written", prog="replay: ")
    return 1


def _choose_bins(args: argparse.Namespace, run: Any) -> tuple[int, str]:
    """(bins, note): the run's resolution (it must be stored in --data), else dataset.choose_bins."""
    from arm_idp import dataset

    if run is None:
        return dataset.choose_bins(args.data, args.bins)
    bins, _ = dataset.choose_bins(args.data, run.bins)
    if run.bins != run.trained_bins:
        k = run.planner.config["k"]
        return bins, (f"planning {bins}-bin grids with a planner trained at {run.trained_bins} "
                      f"bins, K={k}")
    return bins, "" if args.bins is not None else f"using the run's {bins} bins"


def _replay_one(args: argparse.Namespace, run: Any, data: Any, motion_cfg: Any) -> int:
    """One scene: plan, execute, video and report, both under temporary names until complete."""
    import numpy as np

    from arm_idp import dataset, motion

    sample = data[args.index]
    try:
        _, mjcf = dataset.read_scene(args.data, args.split, args.index)
    except OSError as err:  # h5py: a corrupt chunk
        raise dataset.DatasetError(f"{args.data}: cannot read {args.split} scene {args.index}: "
                                   f"{str(err).splitlines()[0]}") from err
    actions = _actions(run, sample)
    plan, execution, report, model = motion.replay_sample(mjcf, sample, actions, args.bins,
                                                          args.dynamic, motion_cfg)
    render_cfg = motion.RenderConfig(size=args.size, fps=args.fps, shadows=args.shadows)
    occupancy = sample["occupancy"].numpy().reshape(args.bins, args.bins).round().astype(np.uint8)
    policy = "expert" if run is None else Path(args.run).name
    caption = f"{policy}, {report['mode']}: {outcome(report)}"
    report_path = Path(args.out).with_suffix(".json")
    with cfg_lib.replace_when_done(args.out) as video, \
            cfg_lib.replace_when_done(report_path) as tmp_report:
        frames = motion.render_video(model, execution, plan, occupancy, video, render_cfg,
                                     caption=caption)
        report.update(policy=policy, data=str(args.data), split=args.split, index=args.index,
                      video=str(args.out), frames=frames, seed=args.seed, threads=args.threads,
                      render=cfg_lib.to_dict(render_cfg), motion=cfg_lib.to_dict(motion_cfg),
                      mujoco_gl=os.environ.get("MUJOCO_GL"), commit=cfg_lib.git_commit())
        tmp_report.write_text(json.dumps(report, indent=2) + "\n")
    print(_one_line(report, motion_cfg.clearance_max)
          + f"  -> {args.out} ({frames} frames), {report_path}")
    return 0


def _load_run(args: argparse.Namespace) -> Any:
    from arm_idp import runs

    # --bins other than the run's plans those grids with the same weights, K scaled by bins
    return runs.load_run(args.run, cfg_lib.resolve_device(args.device), bins=args.bins)


def _actions(run: Any, sample: dict[str, Any]) -> Any:
    """(n, n) actions for one sample: the run's greedy policy or the BFS expert's."""
    import torch

    from arm_idp import evaluation, motion

    if run is None:
        return motion.expert_actions(sample["opt_actions"].numpy())
    with torch.no_grad():
        return evaluation.predict_actions(run, {k: v[None] for k, v in sample.items()})[0].cpu().numpy()


def _evaluate(args: argparse.Namespace, run: Any, motion_cfg: Any) -> int:
    from arm_idp import motion

    summary = motion.evaluate_executed(args.data, args.split, args.bins, args.count, run=run,
                                       dynamic=args.dynamic, config=motion_cfg, first=args.index,
                                       progress=not args.no_progress)
    summary.update(policy="expert" if run is None else Path(args.run).name, data=str(args.data),
                   split=args.split, first=args.index, threads=args.threads, bins=args.bins,
                   trained_bins=None if run is None else run.trained_bins,
                   k=None if run is None else run.planner.config["k"],
                   motion=cfg_lib.to_dict(motion_cfg))
    if args.json:
        with cfg_lib.replace_when_done(args.json) as tmp:
            tmp.write_text(json.dumps(summary, indent=2) + "\n")
    # People read %; the JSON keeps fractions.
    print(f"executed success {100 * summary['executed_success']:.1f} % over {summary['n']} "
          f"{args.split} scenes ({summary['mode']}; plan success "
          f"{100 * summary['plan_success']:.1f} %; failed with contact "
          f"{100 * summary['contact']:.1f} %, missed the goal without contact "
          f"{100 * summary['missed_goal']:.1f} %; max tracking error "
          f"{summary['tracking_error_max']:.4f} rad)"
          + (f" -> {args.json}" if args.json else ""))
    return 0


_OUTCOMES = {"blocked": "failed: the policy moves into an obstacle cell",
             "loop": "failed: the policy loops (revisits a cell)",
             "max_steps": "failed: the policy wanders past the step limit"}


def outcome(report: dict[str, Any]) -> str:
    """A plain-words outcome of a replay report ("reached the goal without contact", ...)."""
    if report["status"] != "reached":
        return _OUTCOMES.get(report["status"], f"failed: {report['status']}")
    contact = ("without contact" if report["contacts"] == 0 else
               f"with contact ({report['contacts']} {_CONTACT_UNIT[report['mode']]})")
    if report["reached"]:
        return f"reached the goal {contact}"
    return f"plan reaches the goal, the arm stops {report['final_error']:.3f} rad off, {contact}"


_CONTACT_UNIT = {"kinematic": "samples", "dynamic": "physics steps"}


def _one_line(report: dict[str, Any], clearance_max: float) -> str:
    clearance = report["min_clearance"]
    # clearance is measured up to clearance_max (mj_geomDistance's distmax): the cap is a bound
    shown = f"≥ {clearance_max:g}" if clearance >= clearance_max else f"{clearance:.4f}"
    return (f"{report['policy']}: {outcome(report)}; status {report['status']}, reached "
            f"{report['reached']}, success {report['success']}, contacts {report['contacts']}, "
            f"min clearance {shown} m, path {report['path_length']} vs optimal "
            f"{report['optimal_length']}, tracking error {report['tracking_error_max']:.4f} rad")


if __name__ == "__main__":
    raise SystemExit(main())
