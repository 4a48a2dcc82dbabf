"""Plan on a stored scene, execute the plan in MuJoCo, render a headless video and a JSON report.

    python -m arm_idp.replay --data data/arm2dof.h5 --index 7 --bins 18 --expert --out replay.mp4
    python -m arm_idp.replay --data data/arm2dof.h5 --index 7 --run runs/NAME --dynamic --out r.gif
    python -m arm_idp.replay --data data/arm2dof.h5 --bins 18 --expert --count 200 --dynamic

The plan is a greedy rollout of the trained run's policy (through its mapper when it has one) or
of the BFS expert. The report beside the video (.json) says whether the arm reached the goal
cell's configuration, the contacts (samples kinematic, physics steps dynamic), the minimum
clearance, the path length against the optimal one and the tracking error. A policy that loops,
stalls or hits an obstacle is a result ("status" and "success" say so), not an error. `--count N`
evaluates N scenes without video (arm_idp.motion holds the library). Rendering is headless (egl,
then osmesa); with neither, a video run exits 1 naming what to install; --count goes on.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from arm_idp import config as cfg_lib, headless
from arm_idp.world.expert import MIN_BINS

_DEFAULT_OUT = "videos/replay.mp4"
# MotionConfig fields only mj_step dynamics reads: given without --dynamic they would be ignored
_DYNAMIC_ONLY = ("step_time", "settle_time", "feedforward", "kp", "kv", "force_limit")


def _parse_args(argv: list[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    from arm_idp.dataset import SPLITS
    from arm_idp.motion import MotionConfig  # imports mujoco: call after select_gl_backend
    from arm_idp.motion.video import GIF_MAX_FPS, VIDEO_SUFFIXES

    parser = cfg_lib.OneLineParser(prog="python -m arm_idp.replay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="HDF5 dataset written by arm_idp.gen")
    parser.add_argument("--split", default="test", choices=SPLITS, help="split (default: test)")
    parser.add_argument("--index", type=int, default=0, help="scene index (default: 0)")
    parser.add_argument("--bins", type=int, default=None, help="C-space resolution (default: the "
                        "run's; with --expert the file's smallest). A C-space run plans another "
                        "resolution with its K scaled by bins / trained bins")
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--run", help="trained run directory (runs/NAME)")
    who.add_argument("--expert", action="store_true", help="plan with the BFS expert")
    parser.add_argument("--dynamic", action="store_true", help="drive the position actuators "
                        "with mj_step (default: kinematic)")
    parser.add_argument("--out", help=f"video path, .mp4 or .gif (default: {_DEFAULT_OUT}); the "
                        "report goes beside it as .json. Not with --count")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output")
    parser.add_argument("--size", type=int, default=480, help="frame side, px, even (default: 480)")
    parser.add_argument("--fps", type=int, default=30,
                        help=f"video frames per second; a GIF at most {GIF_MAX_FPS} (default: 30)")
    parser.add_argument("--shadows", action="store_true", help="render shadows (slower)")
    parser.add_argument("--seed", type=int, default=0, help="torch / numpy seed (default: 0)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda (default: auto)")
    parser.add_argument("--threads", type=int, default=cfg_lib.default_threads(),
                        help=f"threads (default: half the cores, {cfg_lib.default_threads()})")
    parser.add_argument("--count", type=int, help="evaluate N scenes from --index on, no video")
    parser.add_argument("--json", help="with --count: write the summary here (fractions 0-1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar with --count")
    cfg_lib.add_dataclass_args(parser, MotionConfig)
    args = parser.parse_args(argv)
    cfg_lib.require_at_least(parser, bins=(args.bins, MIN_BINS), count=(args.count, 1),
                             index=(args.index, 0), threads=(args.threads, 1), fps=(args.fps, 1))
    # Flags that would be ignored are refused, so nobody waits for a file that never comes.
    if args.count is not None and args.out is not None:
        parser.error("--out writes a video, --count writes none: drop --out (--json takes the "
                     "summary)")
    if args.count is None and args.json is not None:
        parser.error("--json needs --count (a video's report goes beside --out as .json)")
    ignored = [f"--{name.replace('_', '-')}" for name in _DYNAMIC_ONLY
               if getattr(args, name) is not None]  # add_dataclass_args: None = not given
    if ignored and not args.dynamic:
        one = len(ignored) == 1
        parser.error(f"{', '.join(ignored)} need{'s' * one} --dynamic (a kinematic replay would "
                     f"ignore {'it' if one else 'them'})")
    if args.size < 16 or args.size % 2:
        parser.error(f"--size must be an even integer >= 16, got {args.size}")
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


def main(argv: list[str] | None = None) -> int:
    tried = "/".join(headless.gl_candidates())  # before the probe changes MUJOCO_GL
    backend = headless.select_gl_backend()  # before anything imports mujoco (parsing imports motion)
    parser, args = _parse_args(argv)
    video = args.count is None
    if video and backend is None:
        print(f"replay: {headless.GL_HINT.format(backend=tried)}", file=sys.stderr)
        return 1
    import numpy as np
    import torch

    from arm_idp import dataset, motion

    cfg_lib.set_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    try:
        motion_cfg = cfg_lib.dataclass_from_args(motion.MotionConfig, args)
        run, args.bins, note = _plan_source(args)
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


def _plan_source(args: argparse.Namespace) -> tuple[Any, int, str]:
    """(run or None for the expert, bins to read, note): a run plans its own resolution, or
    --bins with the same weights and K scaled by bins / trained bins."""
    from arm_idp import dataset, runs

    if not args.run:
        return None, *dataset.choose_bins(args.data, args.bins)
    run = runs.load_run(args.run, cfg_lib.resolve_device(args.device), bins=args.bins)
    bins, _ = dataset.choose_bins(args.data, run.bins)
    if run.bins != run.trained_bins:
        return run, bins, (f"planning {bins}-bin grids with a planner trained at "
                           f"{run.trained_bins} bins, K={run.planner.config['k']}")
    return run, bins, "" if args.bins is not None else f"using the run's {bins} bins"


def _replay_one(args: argparse.Namespace, run: Any, data: Any, motion_cfg: Any) -> int:
    """One scene: plan, execute, video and report, both under temporary names until complete."""
    from arm_idp import dataset, evaluation, motion

    sample = data[args.index]
    _, mjcf = dataset.read_scene(args.data, args.split, args.index)  # DatasetError when damaged
    actions = (motion.expert_actions(sample["opt_actions"].numpy()) if run is None
               else evaluation.predict_actions(run, sample)[0].cpu().numpy())  # (n, n)
    report = motion.replay_video(
        mjcf, sample, actions, args.bins, args.out, dynamic=args.dynamic, motion_cfg=motion_cfg,
        render_cfg=motion.RenderConfig(size=args.size, fps=args.fps, shadows=args.shadows),
        policy="expert" if run is None else Path(args.run).name, data=str(args.data),
        split=args.split, index=args.index, seed=args.seed, threads=args.threads)
    report_path = Path(args.out).with_suffix(".json")
    print(motion.report_line(report, motion_cfg.clearance_max)
          + f"  -> {args.out} ({report['frames']} frames), {report_path}")
    return 0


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
    print(motion.summary_line(summary, args.split)
          + (f" -> {args.json}" if args.json else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
