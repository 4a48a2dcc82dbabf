"""Dataset generation, the library half of `python -m arm_idp.gen`: scenes -> swept C-space,
workspace image, expert labels -> one HDF5 file (`generate`).

Determinism: sample `index` of split `s` draws everything (scene, then goal and start at each
resolution in ascending order) from its own stream SeedSequence([seed, SPLIT_IDS[s], index]), so
the arrays depend neither on the worker count nor on sharding; only the duplicate redraws depend
on the other splits' sizes (more train scenes replace more val/test ones). A scene is redrawn
from the same stream when its C-space is all free at some resolution or has no usable (start,
goal) pair. A val/test sample that repeats an earlier C-space up to translation is replaced when
the file is finalised by a scene from SeedSequence([seed, split id, index, REDRAW_STREAM,
attempt]) (`SceneRedraw`, for arm_idp.datafile.duplicates).

Workers are 'spawn' processes (no inherited GL or fcl state) with their own renderer and fcl
caches; the parent writes results in index order.
"""
from __future__ import annotations

import contextlib
import functools
import json
import multiprocessing
import os
import signal
import sys
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from arm_idp import config as config_lib
from arm_idp.datafile.format import SPLIT_IDS, SPLITS
from arm_idp.world import cspace, expert, render
from arm_idp.world.scene import ARM, IMAGE_SIZE, Scene, SceneConfig, sample_scene

DEFAULT_BINS = (18, 36)
DEFAULT_SIZES = {"train": 10000, "val": 2000, "test": 2000}
REDRAW_STREAM = 2  # fourth SeedSequence word of val/test scenes redrawn for repeating train
MAX_SCENE_DRAWS = 1000  # redraws of an all-free or unusable scene before giving up
_POOL_CHUNK = 4  # tasks per worker message
_HIST_BAR = 40  # characters of the widest histogram bar in the summary
# The seed goes into SeedSequence (any integer >= 0) and into an int64 file attribute.
SEED_MAX = 2 ** 63 - 1


@dataclass(frozen=True)
class GenConfig:
    """Everything the arrays of a dataset depend on (sizes and sharding aside)."""

    bins: tuple[int, ...] = field(default=DEFAULT_BINS, metadata={"help": "C-space resolutions"})
    seed: int = field(default=0, metadata={"help": "dataset seed"})
    label: str = field(default="swept", metadata={"help": f"C-space label mode {cspace.LABELS}"})
    image_size: int = field(default=IMAGE_SIZE, metadata={"help": "workspace image side"})
    scene: SceneConfig = field(default_factory=SceneConfig, metadata={"help": "obstacle distribution"})

    def __post_init__(self) -> None:
        if self.label not in cspace.LABELS:
            raise ValueError(f"unknown label {self.label!r}; choose from {list(cspace.LABELS)}")
        for n in self.bins:
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < expert.MIN_BINS:
                raise ValueError(f"bins must be integers >= {expert.MIN_BINS}, got {n!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) \
                or not 0 <= self.seed <= SEED_MAX:
            raise ValueError(f"seed must be an integer in 0..2**63-1, got {self.seed!r}")
        if self.scene.max_obstacles < 1:
            raise ValueError("max_obstacles must be >= 1: all-free C-spaces are not stored")

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> GenConfig:
        """The configuration a file (or shard) was written with, from its attributes."""
        return cls(bins=tuple(int(n) for n in attrs["bins"]), seed=int(attrs["seed"]),
                   label=attrs["label"], image_size=int(attrs["image_size"]),
                   scene=config_lib.from_dict(SceneConfig, json.loads(attrs["scene_config"])))

    @property
    def obstacles_shape(self) -> tuple[int, int]:
        """(max obstacles, max vertices) of the padded polygon array: (5, 7) for docs/spec.md §2."""
        return self.scene.max_obstacles, self.scene.n_vertices[1]


def scene_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The stream of sample `index` of `split`: everything that sample draws comes from it."""
    return np.random.default_rng(np.random.SeedSequence([seed, SPLIT_IDS[split], index]))


def draw_sample(cfg: GenConfig, split: str, index: int, rng: np.random.Generator | None = None
                ) -> tuple[Scene, dict[int, np.ndarray], dict]:
    """(scene, grids {n: (n, n) uint8}, labels {n: `expert.sample_task`'s (start, goal, dist,
    opt_actions)}) of one sample (no image), from `rng` or else the sample's own stream."""
    rng = scene_rng(cfg.seed, split, index) if rng is None else rng
    for _ in range(MAX_SCENE_DRAWS):
        scene = sample_scene(rng, cfg.scene)
        grids = cspace.sweep_grids(scene, cfg.bins, label=cfg.label)
        if not all(g.any() for g in grids.values()):
            continue  # all free: redraw from the same stream
        try:
            labels = {n: expert.sample_task(grids[n], rng) for n in sorted(cfg.bins)}
        except expert.NoStartGoalError:
            continue
        return scene, grids, labels
    raise RuntimeError(f"{split}[{index}]: no scene with an obstacle in reach and a usable "
                       f"start/goal in {MAX_SCENE_DRAWS} draws")


def make_record(cfg: GenConfig, split: str, index: int, renderer: render.WorkspaceRenderer,
                rng: np.random.Generator | None = None) -> dict[str, Any]:
    """One sample as a dict keyed like the HDF5 split group (see arm_idp.datafile.format)."""
    scene, grids, labels = draw_sample(cfg, split, index, rng)
    obstacles, count = scene.padded(*cfg.obstacles_shape)
    record: dict[str, Any] = {"workspace": renderer.render(scene), "mjcf": scene.to_mjcf(),
                              "obstacles": obstacles, "n_obstacles": count}
    for n in cfg.bins:
        start, goal, dist, opt = labels[n]
        record.update({f"{n}/occupancy": grids[n], f"{n}/goal": goal, f"{n}/start": start,
                       f"{n}/dist": dist, f"{n}/opt_actions": opt})
    return record


class SceneRedraw:
    """redraw(split, index, attempt) -> a fresh record from the sample's redraw stream, in the
    writing process; the renderer is made on first use (about 1 % of val/test samples redraw)."""

    def __init__(self, cfg: GenConfig):
        self.cfg = cfg

    @functools.cached_property
    def renderer(self) -> render.WorkspaceRenderer:
        return _new_renderer(self.cfg)

    def __call__(self, split: str, index: int, attempt: int) -> dict[str, Any]:
        rng = np.random.default_rng(np.random.SeedSequence(
            [self.cfg.seed, SPLIT_IDS[split], index, REDRAW_STREAM, attempt]))
        return make_record(self.cfg, split, index, self.renderer, rng)

    def close(self) -> None:
        if "renderer" in self.__dict__:  # made (cached_property stores it there)
            self.__dict__.pop("renderer").close()


# --- worker processes -------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _new_renderer(cfg: GenConfig) -> render.WorkspaceRenderer:
    # one call site: Python shows a warning once per site, so a process warns of a GL fallback once
    return render.WorkspaceRenderer(cfg.image_size)


def _init_worker(cfg: GenConfig, pool_worker: bool = False) -> None:
    if pool_worker:  # Ctrl-C is the parent's to handle: it terminates the pool and deletes the file
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        # the parent has made a renderer first and said it once, not once per worker
        warnings.filterwarnings("ignore", message=render.FALLBACK_WARNING, category=RuntimeWarning)
    _WORKER["cfg"] = cfg
    _WORKER["renderer"] = _new_renderer(cfg)


def _work(task: tuple[str, int]) -> tuple[str, int, dict[str, Any], str, float]:
    split, index = task
    renderer = _WORKER["renderer"]
    cpu = time.process_time()
    record = make_record(_WORKER["cfg"], split, index, renderer)
    return split, index, record, renderer.method, time.process_time() - cpu


def _results(cfg: GenConfig, tasks: list[tuple[str, int]], workers: int) -> Iterator[tuple]:
    """Yields (split, index, record, render method, worker CPU seconds) in task order."""
    if workers <= 1:
        _init_worker(cfg)
        try:
            yield from map(_work, tasks)
        finally:
            _WORKER.pop("renderer").close()
        return
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(cfg, True)) as pool:
        yield from pool.imap(_work, tasks, chunksize=_POOL_CHUNK)


@dataclass
class GenStats:
    """What the closing summary reports."""

    counts: dict[str, int]
    occupancy: dict[int, list[float]]
    n_obstacles: Counter
    render_methods: set[str]
    seconds: float
    first_result_seconds: float
    worker_cpu_seconds: float = 0.0  # CPU time inside make_record, summed over workers
    parent_cpu_seconds: float = 0.0  # CPU time of the writing process (pool start excluded)
    redrawn: dict[str, int] = field(default_factory=dict)  # samples redrawn for repeating a C-space

    @property
    def scenes(self) -> int:
        return sum(self.counts.values())


def generate(cfg: GenConfig, sizes: dict[str, int], out: str | os.PathLike, *, workers: int = 1,
             shard: tuple[int, int] | None = None, force: bool = False, command_line: str = "",
             progress: bool = True) -> GenStats:
    """Generates a dataset (or shard `shard` = (K, N)) into `out`; returns its statistics."""
    from tqdm import tqdm

    from arm_idp.datafile.format import shard_range
    from arm_idp.datafile.writer import DatasetWriter

    t0 = time.perf_counter()
    spans = {s: shard_range(sizes[s], *shard) if shard else (0, sizes[s]) for s in SPLITS}
    ranges = {s: (*spans[s], sizes[s]) for s in SPLITS}
    tasks = [(split, i) for split in SPLITS for i in range(*ranges[split][:2])]
    attrs = {"seed": cfg.seed, "label": cfg.label, "scene_config": config_lib.to_json(cfg.scene),
             "arm_config": config_lib.to_json(ARM), "command_line": command_line,
             "duplicate_policy": "no all-free C-space; val/test C-spaces unique up to torus "
                                 "translation (redrawn)"}
    stats = GenStats({s: 0 for s in SPLITS}, {n: [] for n in cfg.bins}, Counter(), set(), 0.0, 0.0)
    shard_name = f"{shard[0]}/{shard[1]}" if shard else None
    redraw = SceneRedraw(cfg)
    with (contextlib.closing(redraw),
          DatasetWriter(out, bins=cfg.bins, ranges=ranges, attrs=attrs, image_size=cfg.image_size,
                        obstacles_shape=cfg.obstacles_shape, shard=shard_name, force=force,
                        redraw=redraw) as writer,
          tqdm(total=len(tasks), unit="scene", disable=not config_lib.show_progress(progress),
               mininterval=0.5, file=sys.stderr) as bar):
        workers = min(workers, max(len(tasks), 1))
        if workers > 1:
            _ = redraw.renderer  # probe GL here, so a fallback is said once, not once per worker
        parent_cpu = time.process_time()
        for split, _, record, method, cpu in _results(cfg, tasks, workers):
            if not stats.render_methods:
                stats.first_result_seconds = time.perf_counter() - t0
                if workers > 1:  # leave the pool's start-up out of the writer's CPU time
                    parent_cpu = time.process_time()
            stats.worker_cpu_seconds += cpu
            writer.write(split, record)
            stats.counts[split] += 1
            stats.render_methods.add(method)
            stats.n_obstacles[int(record["n_obstacles"])] += 1
            for n in cfg.bins:
                stats.occupancy[n].append(float(record[f"{n}/occupancy"].mean()))
            bar.update()
            config_lib.raise_if_interrupted()
        writer.set_attrs(render_method=",".join(sorted(stats.render_methods)) or "none")
    stats.redrawn = writer.redrawn
    stats.parent_cpu_seconds = time.process_time() - parent_cpu
    if workers <= 1:  # one process: its CPU time includes the scenes
        stats.parent_cpu_seconds = max(0.0, stats.parent_cpu_seconds - stats.worker_cpu_seconds)
    stats.seconds = time.perf_counter() - t0
    return stats


def format_summary(stats: GenStats, out: str | os.PathLike, cfg: GenConfig) -> str:
    """Returns the closing summary: scenes, occupancy per bins, obstacle-count histogram, speed."""
    lines = [f"wrote {out}: " + ", ".join(f"{s} {c}" for s, c in stats.counts.items())
             + f" ({stats.scenes} scenes, label {cfg.label}, seed {cfg.seed}, "
             f"render {','.join(sorted(stats.render_methods)) or 'none'})"]
    for n in cfg.bins:
        if not stats.occupancy[n]:
            continue
        occ = np.array(stats.occupancy[n])
        lines.append(f"  occupancy {n:>3} bins: mean {occ.mean():.3f}  std {occ.std():.3f}  "
                     f"min {occ.min():.3f}  max {occ.max():.3f}  all-free {np.mean(occ == 0):.3f}")
    lines.append("  obstacles per scene:")
    peak = max(stats.n_obstacles.values(), default=1)
    for k in range(cfg.scene.max_obstacles + 1):
        c = stats.n_obstacles.get(k, 0)
        lines.append(f"    {k}: {c:>6}  {'#' * round(_HIST_BAR * c / peak)}")
    if stats.redrawn:
        lines.append("  redrawn for repeating an earlier C-space up to translation: "
                     + ", ".join(f"{s} {c}" for s, c in stats.redrawn.items())
                     + " (the figures above are before the redraw)")
    rate = stats.scenes / stats.seconds if stats.seconds > 0 else float("nan")
    lines.append(f"  {stats.seconds:.1f} s, {rate:.1f} scenes/s "
                 f"(first result after {stats.first_result_seconds:.1f} s)")
    if stats.scenes:
        per_scene = 1e3 / stats.scenes
        lines.append(f"  CPU per scene: {per_scene * stats.worker_cpu_seconds:.1f} ms in workers, "
                     f"{per_scene * stats.parent_cpu_seconds:.1f} ms writing")
    return "\n".join(lines)
