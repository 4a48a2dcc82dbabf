"""Replay benchmark: rendering frames/s, execution speed, and executed success of expert paths.

    python -m arm_idp.bench replay                          # 480x480 frames/s, ms per execution
    python -m arm_idp.bench replay --size 240 --frames 60 --json /tmp/b.json
    python -m arm_idp.bench replay --executed 2000 --bins 18 36 --label swept center

Frames/s is measured on one sampled scene three ways: the MuJoCo view alone (update_scene +
render), the full video frame (view + C-space panel + caption), and full frames encoded to MP4.
Execution speed: the wall time of one expert plan executed kinematically and dynamically.
`--executed N` samples N scenes per (label, bins) directly (no HDF5), executes the expert's path
both ways and reports executed success and how often the arm touched an obstacle (expert paths
should execute with zero contacts).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from arm_idp import config as cfg_lib
from arm_idp import motion
from arm_idp.bench import write_json
from arm_idp.world import cspace, expert, scene

_SCENE_SEED = 0          # first seed tried for the rendering scene (the first with >= 3 obstacles)
_MIN_OBSTACLES = 3
_TIMING_SCENES = 20      # scenes averaged for the execution speed


def _parse_args(argv: list[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    parser = cfg_lib.OneLineParser(prog="python -m arm_idp.bench replay", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=480, help="frame size in px (default: 480)")
    parser.add_argument("--frames", type=int, default=120, help="frames timed (default: 120)")
    parser.add_argument("--shadows", action="store_true", help="time with shadows on")
    parser.add_argument("--executed", type=int, default=0,
                        help="scenes per (label, bins) for executed success (default: 0 = skip)")
    parser.add_argument("--bins", type=int, nargs="+", default=[18, 36], help="(default: 18 36)")
    parser.add_argument("--label", nargs="+", default=["swept"], choices=cspace.LABELS,
                        help="C-space labels for --executed (default: swept)")
    parser.add_argument("--seed", type=int, default=0, help="first scene seed for --executed")
    parser.add_argument("--json", default=None, help="write the results here (overwritten)")
    cfg_lib.add_dataclass_args(parser, motion.MotionConfig)
    args = parser.parse_args(argv)
    if args.size < 16 or args.size % 2:
        parser.error(f"--size must be an even integer >= 16, got {args.size}")
    if args.frames < 1 or args.executed < 0:
        parser.error("--frames must be >= 1 and --executed >= 0")
    try:
        args.motion = cfg_lib.dataclass_from_args(motion.MotionConfig, args)
    except ValueError as err:
        parser.error(str(err))
    if args.json:  # before the work: the measurements take minutes
        cfg_lib.check_output(parser, args.json, force=True, flag="--json")
    return parser, args


def _problem(rng: np.random.Generator, bins: int, label: str
             ) -> tuple[str, motion.Plan, int, np.ndarray] | None:
    """(mjcf, expert plan, optimal length, occupancy) of one sampled scene; None without a task."""
    sc = scene.sample_scene(rng)
    occupancy = cspace.sweep(sc, bins, label)
    if (occupancy == 0).sum() < 2:
        return None
    start, goal, dist, opt = expert.sample_task(occupancy, rng)
    plan = motion.plan_path(motion.expert_actions(opt), occupancy, start, goal)
    return sc.to_mjcf(), plan, int(dist[tuple(start)]), occupancy


def _render_scene(bins: int) -> tuple[str, motion.Plan, np.ndarray]:
    seed = _SCENE_SEED
    while True:
        rng = np.random.default_rng(seed)
        sc = scene.sample_scene(np.random.default_rng(seed))
        problem = _problem(rng, bins, "swept") if len(sc.obstacles) >= _MIN_OBSTACLES else None
        if problem is not None and len(problem[1].cells) > 4:
            return problem[0], problem[1], problem[3]
        seed += 1


def bench_render(size: int, frames: int, shadows: bool, config: motion.MotionConfig,
                 bins: int) -> dict[str, float]:
    """Frames/s of the view alone, the full frame, and full frames encoded to MP4."""
    mjcf, plan, occupancy = _render_scene(bins)
    model = motion.load_model(mjcf, config)
    execution, _ = motion.execute_plan(mjcf, plan, bins, config=config, model=model)
    for name in ("q", "q_ref", "tip", "contacts", "clearance"):  # cycled to `frames` samples
        value = getattr(execution, name)
        setattr(execution, name, np.resize(value, (frames, *value.shape[1:])))
    render_cfg = motion.RenderConfig(size=size, shadows=shadows, hold_frames=0)
    renderer = motion.FrameRenderer(model, render_cfg)
    renderer.renderer.render()  # first render compiles shaders; not part of the steady state
    t = time.perf_counter()
    for qk in execution.q:
        renderer.data.qpos[renderer.qpos] = qk
        mujoco.mj_forward(model, renderer.data)
        renderer.renderer.update_scene(renderer.data, motion.video._CAMERA)
        renderer.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        renderer.renderer.render()
    view = frames / (time.perf_counter() - t)
    t = time.perf_counter()
    for _ in renderer.frames(execution, plan, occupancy):
        pass
    full = frames / (time.perf_counter() - t)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        motion.write_video(Path(tmp) / "b.mp4", renderer.frames(execution, plan, occupancy), 30)
        encoded = frames / (time.perf_counter() - t)
    renderer.close()
    return {"view_fps": view, "frame_fps": full, "mp4_fps": encoded}


def bench_execution(config: motion.MotionConfig, bins: int) -> dict[str, float]:
    """Mean ms per expert execution (kinematic, dynamic) and per model compile (sampled scenes)."""
    rng = np.random.default_rng(_SCENE_SEED)
    problems = []
    while len(problems) < _TIMING_SCENES:
        p = _problem(rng, bins, "swept")
        if p is not None:
            problems.append(p)
    out: dict[str, float] = {}
    t = time.perf_counter()
    models = [motion.load_model(p[0], config) for p in problems]
    out["load_ms"] = (time.perf_counter() - t) / len(problems) * 1e3
    for dynamic in (False, True):
        samples = 0
        t = time.perf_counter()
        for (mjcf, plan, _, _), model in zip(problems, models):
            run, _ = motion.execute_plan(mjcf, plan, bins, dynamic, config, model)
            samples += len(run.q)
        elapsed = time.perf_counter() - t
        key = "dynamic" if dynamic else "kinematic"
        out[f"{key}_ms"] = elapsed / len(problems) * 1e3
        out[f"{key}_samples_per_s"] = samples / elapsed
    out["mean_path_steps"] = float(np.mean([len(p[1].cells) - 1 for p in problems]))
    return out


def bench_executed(count: int, bins: int, label: str, seed: int,
                   config: motion.MotionConfig) -> dict[str, Any]:
    """Executed success of expert paths on `count` sampled scenes, kinematic and dynamic."""
    rng = np.random.default_rng(seed)
    reports: dict[str, list[dict[str, Any]]] = {"kinematic": [], "dynamic": []}
    t = time.perf_counter()
    while len(reports["kinematic"]) < count:
        problem = _problem(rng, bins, label)
        if problem is None:
            continue
        mjcf, plan, optimal, _ = problem
        model = motion.load_model(mjcf, config)
        for mode in reports:
            run, _ = motion.execute_plan(mjcf, plan, bins, mode == "dynamic", config, model)
            reports[mode].append(motion.report(plan, run, bins, optimal))
    out = {mode: motion.summarize(r) for mode, r in reports.items()}
    out["seconds"] = time.perf_counter() - t
    return out


def main(argv: list[str] | None = None) -> int:
    parser, args = _parse_args(argv)
    config = args.motion
    results: dict[str, Any] = {"size": args.size, "frames": args.frames, "shadows": args.shadows,
                               "motion": cfg_lib.to_dict(config), "commit": cfg_lib.git_commit()}
    results["render"] = bench_render(args.size, args.frames, args.shadows, config, args.bins[0])
    results["execution"] = {str(n): bench_execution(config, n) for n in args.bins}
    rows = [(f"view {args.size}x{args.size}", results["render"]["view_fps"], "frames/s"),
            ("full frame (view + panel)", results["render"]["frame_fps"], "frames/s"),
            ("full frame + MP4 encode", results["render"]["mp4_fps"], "frames/s")]
    for n, ex in results["execution"].items():
        rows += [(f"{n} bins: compile model", ex["load_ms"], "ms/scene"),
                 (f"{n} bins: kinematic execution", ex["kinematic_ms"], "ms/scene"),
                 (f"{n} bins: dynamic execution", ex["dynamic_ms"], "ms/scene")]
    if args.executed:
        results["executed"] = {}
        for label in args.label:
            for n in args.bins:
                res = bench_executed(args.executed, n, label, args.seed, config)
                results["executed"][f"{label}-{n}"] = res
                for mode in ("kinematic", "dynamic"):
                    s = res[mode]
                    rows += [(f"{label} {n} bins {mode}: executed success",
                              100 * s["executed_success"], f"% of {s['n']}"),
                             (f"{label} {n} bins {mode}: contact", 100 * s["contact"], "%")]
                rows += [(f"{label} {n} bins dynamic: max tracking error",
                          res["dynamic"]["tracking_error_max"], "rad"),
                         (f"{label} {n} bins dynamic: MuJoCo warnings",
                          100 * res["dynamic"]["unstable"], "% of runs")]
    width = max(len(r[0]) for r in rows)
    print(f"{'measure':<{width}}  {'value':>10}  unit")
    for name, value, unit in rows:
        print(f"{name:<{width}}  {value:>10.4g}  {unit}")
    return write_json(parser, args.json, results)
