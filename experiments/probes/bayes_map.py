"""Probe (not part of the package): the workspace success a mapper at the image's limit would give.

    MUJOCO_GL=egl python experiments/probes/bayes_map.py --run results/workspace/i32-ws36-b7sdf-e4 \
        --split val --limit 300 --thin 20

`python -m arm_idp.bench limit` scores the best IoU any mapper could reach from the image; this
probe asks what that map is worth to the planner. For each scene of the split it rebuilds the
generator's slots (the scene is redrawn from its own stream, `generate.scene_rng`; scenes that gen
replaced as duplicates are skipped), runs bench limit's chain (`sample_consistent`: polygons that
rasterise to the same pixels, under the generator's prior) and feeds the run's planner
P(occupied | image), the mean of the draws' swept C-spaces. Beside it, on the same scenes: the
run's own mapper and the true C-space. The posterior map is an optimistic bound, as bench limit's
figure is (the chain knows each obstacle's slot and vertex count; a chain that has not mixed stays
near the true polygons): a success rate that the posterior map does not reach, no mapper of this
image reaches with this planner.
"""
from __future__ import annotations

import time

import _workspace
import h5py
import numpy as np
import torch

from arm_idp.datafile import generate
from arm_idp.world.posterior import Raster, sample_consistent
from arm_idp.dataset import read_scene
from arm_idp.nets.metrics import policy_metrics
from arm_idp.world import cspace, expert
from arm_idp.world.scene import Scene, SceneConfig, sample_scene_slots


def scene_slots(seed: int, split: str, index: int, cfg: SceneConfig, label: str,
                bins: tuple[int, ...]):
    """The slots of `split[index]`, redrawn as gen draws it (None when gen replaced it)."""
    rng = generate.scene_rng(seed, split, index)
    for _ in range(generate.MAX_SCENE_DRAWS):
        scene, slots = sample_scene_slots(rng, cfg)
        grids = cspace.sweep_grids(scene, bins, label=label)
        if not all(g.any() for g in grids.values()):
            continue
        try:
            for n in sorted(bins):
                expert.sample_task(grids[n], rng)
        except expert.NoStartGoalError:
            continue
        return scene, slots
    return None


def main() -> None:
    parser = _workspace.parser(__doc__, limit=300)
    parser.add_argument("--start", type=int, default=0, help="first scene index")
    parser.add_argument("--draws", type=int, default=20)
    parser.add_argument("--thin", type=int, default=20, help="chain sweeps between draws")
    parser.add_argument("--step", type=float, default=0.4, help="vertex step, pixels")
    parser.add_argument("--seed", type=int, default=0, help="the chains' seed")
    args = parser.parse_args()
    run, ds = _workspace.load(parser, args)
    with h5py.File(run.config["data"]) as f:  # the generator's settings
        seed, label = int(f.attrs["seed"]), str(f.attrs["label"])
        file_bins = tuple(int(b) for b in f.attrs["bins"])
    scene_cfg = read_scene(run.config["data"], args.split, 0)[0].config
    raster, rng = Raster(ds[0]["workspace"].shape[-1]), np.random.default_rng(args.seed)
    names = ("true C-space", "the run's mapper", "posterior mean P(occ | image)",
             "posterior thresholded at 0.5")
    sums = {name: [0.0, 0.0] for name in names}
    used, skipped, t0 = 0, 0, time.time()
    for index in range(args.start, min(args.start + args.limit, len(ds))):
        drawn = scene_slots(seed, args.split, index, scene_cfg, label, file_bins)
        truth = read_scene(run.config["data"], args.split, index)[0]
        if drawn is None or len(drawn[0].obstacles) != len(truth.obstacles) or not all(
                a.shape == b.shape and np.allclose(a, b)
                for a, b in zip(drawn[0].obstacles, truth.obstacles)):
            skipped += 1
            continue
        scene, slots = drawn
        draws, _ = sample_consistent(scene, slots, raster, rng, args.draws, args.thin, args.step)
        p = np.stack([cspace.sweep(Scene(d, scene_cfg), run.bins, label) for d in draws]).mean(0)
        item = ds[index]
        batch = {k: v[None] for k, v in item.items()}
        occ = batch["occupancy"]
        with torch.no_grad():
            maps = {names[0]: occ.float(),
                    names[1]: torch.sigmoid(run.mapper(batch["workspace"])),
                    names[2]: torch.as_tensor(p, dtype=torch.float32).reshape(occ.shape),
                    names[3]: torch.as_tensor(p >= 0.5, dtype=torch.float32).reshape(
                        occ.shape)}
            for name, m in maps.items():
                out, _ = run.planner(m, batch["goal_map"])  # one scene at a time: slow, simple
                pm = policy_metrics(out.argmax(1), occ, batch["goal"], start=batch["start"],
                                    dist=batch["dist"])
                sums[name][0] += float(pm["success"].float().sum())
                sums[name][1] += float(pm["optimal"].float().sum())
        used += 1
        if used % 10 == 0:
            print(f"  {used} scenes ({skipped} skipped), {time.time() - t0:.0f} s: "
                  + ", ".join(f"{n[:12]} {100 * s[0] / used:.2f}" for n, s in sums.items()),
                  flush=True)
    print(f"{args.run}, {args.split}[{args.start}:{args.start + args.limit}], {used} scenes "
          f"({skipped} replaced by gen, skipped), {run.bins} bins, K "
          f"{run.planner.config.get('k')}, {args.draws} draws {args.thin} sweeps apart")
    print("| map fed to the planner | %success | %optimal |")
    print("|---|---|---|")
    for name, (s, o) in sums.items():
        print(f"| {name} | {100 * s / max(used, 1):.2f} | {100 * o / max(used, 1):.2f} |")


if __name__ == "__main__":
    main()
