"""Dataset generator benchmark: seconds per scene per stage, and end-to-end scenes/s.

    python -m arm_idp.bench gen                      # 30 scenes per stage, 200 end to end (< 1 min)
    python -m arm_idp.bench gen --scenes 100 --e2e-scenes 1000 --json /tmp/bench_gen.json

Stages (per scene, single process): sample+MJCF (sample_scene + to_mjcf), sweep (fcl, per label
and resolution, plus the generator's 18-from-36 sweep_grids path), render (MuJoCo segmentation
through the renderer's reused template model, and the analytic raster), BFS (start/goal + expert
labels), duplicate keys (the torus-translation key of both grids, computed once per sample when a
file is finalised), write (HDF5 writer, finalise included; scenes the generator would redraw for
an all-free C-space are timed but not written). End to end: arm_idp.datafile.generate.generate
with 1 worker and with all cores, and the full default dataset's time projected from the all-core
rate.
"""
from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable

from arm_idp import config as config_lib
from arm_idp.datafile import generate
from arm_idp.bench import write_json
from arm_idp.datafile.duplicates import translation_key
from arm_idp.datafile.writer import DatasetWriter
from arm_idp.world import cspace, expert, render
from arm_idp.world.scene import IMAGE_SIZE, sample_scene

_BINS = (18, 36)
_SEED = 12345
_DEFAULT_TOTAL = sum(generate.DEFAULT_SIZES.values())  # 14000 scenes of the default dataset


def stage_times(scenes: int) -> list[dict[str, Any]]:
    """Returns rows {stage, bins, label, ms_per_scene} averaged over `scenes` scenes."""
    totals: dict[tuple[str, str, str], float] = defaultdict(float)

    def timed(stage: str, bins: str, label: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        out = fn()
        totals[stage, bins, label] += time.perf_counter() - t0
        return out

    renderer = render.WorkspaceRenderer(IMAGE_SIZE)
    cfg = generate.GenConfig(bins=_BINS)
    records = []
    try:
        # warm-up: the renderer builds its template model
        renderer.render(sample_scene(generate.scene_rng(_SEED, "val", 0), cfg.scene))
        for i in range(scenes):
            rng = generate.scene_rng(_SEED, "train", i)
            scene = timed("sample+MJCF", "-", "-", lambda: sample_scene(rng, cfg.scene))
            mjcf = timed("sample+MJCF", "-", "-", scene.to_mjcf)
            for label in cspace.LABELS:
                for n in _BINS:
                    timed("sweep", str(n), label, lambda: cspace.sweep(scene, n, label))
                grids = timed("sweep_grids", "18+36", label,
                              lambda: cspace.sweep_grids(scene, _BINS, label))
                if label == "swept":
                    swept = grids  # the generator's labels, used below
            image = timed("render", "-", renderer.method, lambda: renderer.render(scene))
            timed("render", "-", "analytic-raster (check)",
                  lambda: render.raster_workspace(scene, IMAGE_SIZE))
            timed("duplicate keys", "18+36", "swept",
                  lambda: [translation_key(swept[n]) for n in _BINS])
            record = {"workspace": image, "mjcf": mjcf,
                      "obstacles": scene.padded(*cfg.obstacles_shape)[0],
                      "n_obstacles": len(scene.obstacles)}
            for n in _BINS:
                start, goal, dist, opt = timed("BFS+start/goal", str(n), "swept",
                                               lambda: expert.sample_task(swept[n], rng))
                record.update({f"{n}/occupancy": swept[n], f"{n}/goal": goal, f"{n}/start": start,
                               f"{n}/dist": dist, f"{n}/opt_actions": opt})
            if all(g.any() for g in swept.values()):
                records.append(record)
    finally:
        renderer.close()
    with tempfile.TemporaryDirectory() as tmp:
        def write() -> None:
            count = len(records)
            ranges = {"train": (0, count, count), "val": (0, 0, 0), "test": (0, 0, 0)}
            with DatasetWriter(Path(tmp) / "bench.h5", bins=_BINS, ranges=ranges,
                               attrs={"seed": _SEED}, image_size=IMAGE_SIZE) as w:
                for rec in records:
                    w.write("train", rec)
        timed("write (HDF5)", "18+36", "-", write)
    return [{"stage": k[0], "bins": k[1], "label": k[2], "ms_per_scene": 1e3 * v / scenes}
            for k, v in totals.items()]


def end_to_end(scenes: int, workers: int) -> dict[str, Any]:
    """Runs the generator (swept, bins 18 36, images) on `scenes` train scenes: its timing."""
    sizes = {"train": scenes, "val": 0, "test": 0}
    with tempfile.TemporaryDirectory() as tmp:
        stats = generate.generate(generate.GenConfig(bins=_BINS, seed=_SEED), sizes,
                                  Path(tmp) / "e2e.h5", workers=workers, progress=False)
    steady = stats.seconds - stats.first_result_seconds
    return {"workers": workers, "scenes": scenes, "seconds": stats.seconds,
            "scenes_per_s": scenes / stats.seconds, "startup_s": stats.first_result_seconds,
            "steady_scenes_per_s": (scenes - 1) / steady if steady > 0 else float("nan"),
            "worker_cpu_ms_per_scene": 1e3 * stats.worker_cpu_seconds / scenes,
            "parent_cpu_ms_per_scene": 1e3 * stats.parent_cpu_seconds / scenes}


def main(argv: list[str] | None = None) -> int:
    parser = config_lib.OneLineParser(prog="python -m arm_idp.bench gen", description=__doc__,
                                      formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=30,
                        help="scenes per measurement (default: 30)")
    parser.add_argument("--e2e-scenes", type=int, default=200,
                        help="train scenes per end-to-end run (default: 200)")
    parser.add_argument("--workers", type=config_lib.int_type("workers", 1), default=None,
                        help="the 'all' worker count "
                             f"(default: all cores, here {config_lib.usable_cores()})")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.e2e_scenes < 2:
        parser.error("need --scenes >= 1 and --e2e-scenes >= 2, got "
                     f"{args.scenes}, {args.e2e_scenes}")
    if args.json:  # before the work: the measurements take minutes
        config_lib.check_output(parser, args.json, force=True, flag="--json")
    workers = args.workers or config_lib.usable_cores()
    stages = stage_times(args.scenes)
    runs = [end_to_end(args.e2e_scenes, 1)]
    if workers > 1:
        runs.append(end_to_end(args.e2e_scenes, workers))
    best = max(runs, key=lambda r: r["steady_scenes_per_s"])
    projected = _DEFAULT_TOTAL / best["steady_scenes_per_s"] + best["startup_s"]
    # On a shared machine wall time measures the neighbours too; CPU time spread over the cores
    # is what an idle machine would take (perfect overlap of workers and writer assumed).
    last = runs[-1]
    cpu_ms = last["worker_cpu_ms_per_scene"] + last["parent_cpu_ms_per_scene"]
    projected_idle = _DEFAULT_TOTAL * cpu_ms / 1e3 / last["workers"] + last["startup_s"]
    print(f"arm_idp gen benchmark: stages over {args.scenes} scenes, {os.cpu_count()} CPUs "
          f"({platform.processor() or platform.machine()})")
    print(f"{'stage':<16} {'bins':>6} {'label':<20} {'ms/scene':>9}")
    for row in stages:
        print(f"{row['stage']:<16} {row['bins']:>6} {row['label']:<20} {row['ms_per_scene']:>9.2f}")
    print(f"\n{'workers':>7} {'scenes':>7} {'seconds':>8} {'scenes/s':>9} {'startup s':>10} "
          f"{'steady/s':>9} {'cpu ms/scene (workers+writer)':>30}")
    for r in runs:
        print(f"{r['workers']:>7} {r['scenes']:>7} {r['seconds']:>8.2f} {r['scenes_per_s']:>9.2f} "
              f"{r['startup_s']:>10.2f} {r['steady_scenes_per_s']:>9.2f} "
              f"{r['worker_cpu_ms_per_scene']:>20.1f} + {r['parent_cpu_ms_per_scene']:.1f}")
    print(f"\nprojected full default dataset ({_DEFAULT_TOTAL} scenes): {projected:.0f} s = "
          f"{projected / 60:.1f} min at the measured rate ({best['workers']} workers); "
          f"{projected_idle:.0f} s = {projected_idle / 60:.1f} min from CPU time on "
          f"{last['workers']} idle cores")
    return write_json(parser, args.json, {
        "scenes": args.scenes, "cpus": os.cpu_count(), "stages": stages, "end_to_end": runs,
        "projected_default_s": projected, "projected_default_idle_s": projected_idle})
