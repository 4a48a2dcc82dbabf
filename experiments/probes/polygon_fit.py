"""Probe (not part of the package): a classical front end, polygons fitted to the image, as the map.

    MUJOCO_GL=egl python experiments/probes/polygon_fit.py --run results/workspace/i32-ws36-b7sdf-e4 \
        --split val --limit 200
    MUJOCO_GL=egl python experiments/probes/polygon_fit.py --run results/workspace/i32-ws36-b7sdf-e4 \
        --split test --limit 2000 --maps true visible mapper

The learned mappers of the 36-bin workspace row stop near IoU 0.95, and the posterior mean of
bench limit's chain (which starts at the true polygons and knows their slots) is worth 98.3 % to
the planner (bayes_map.py). This probe asks how much of that a fit with no such knowledge gets.
Per image: the 0.5 level line of the raster (contourpy, the obstacle on its left), simplified by
Douglas-Peucker (--tol px), the vertices refined by Adam on a logistic loss of every pixel centre
within 2.5 px (its signed distance to the loops over --sigma px against the image's label), and
short edges replaced by the crossing of their neighbours' lines where the image stays as well
explained (the corner the raster cut). The fitted loops are swept (`cspace.sweep`), and bench
limit's chain, started at the fit without slots (uniform prior in the plane, every draw keeps the
fit's raster), gives a posterior mean. The run's planner is fed (--maps): the true C-space, the
true C-space of the obstacles the image shows ("visible": the stored polygons with at least one
pixel; the ceiling of any fit, since an obstacle that covers no pixel centre leaves no trace), the
run's mapper, the fitted C-space, the chain's mean, and their mixtures w * mean + (1 - w) * mapper.
"""
from __future__ import annotations

import time

import _workspace
import contourpy
import numpy as np
import torch
from matplotlib.path import Path

from arm_idp.world.posterior import Raster, sample_consistent, winding
from arm_idp.dataset import read_scene
from arm_idp.nets.metrics import policy_metrics
from arm_idp.world import cspace
from arm_idp.world.scene import Scene, pixel_centers, segment_point_distance

_BAND = 2.5  # px: the pixel centres that pull on the refined loops
MAPS = ("true", "visible", "mapper", "fit", "mean", "mix")
_NAMES = {"true": "the true C-space", "visible": "the true C-space of the visible obstacles",
          "mapper": "the run's mapper", "fit": "the fitted polygons' C-space",
          "mean": "the chain's mean from the fit", "mix 0.3": "0.3 x mean + 0.7 x mapper",
          "mix 0.5": "0.5 x mean + 0.5 x mapper"}


def _winding(loops: list[np.ndarray], points: np.ndarray) -> np.ndarray:
    """(P,) winding numbers of points (P, 2) summed over the loops: a clockwise hole inside a
    counter-clockwise boundary cancels it, which `Raster.image` (a union of loops) cannot do."""
    return sum((winding(loop, points[:, 0], points[:, 1]) for loop in loops),
               np.zeros(len(points), np.int64))


def region(loops: list[np.ndarray], size: int) -> np.ndarray:
    """(size, size) bool: the pixel centres of nonzero total winding."""
    xs, ys = pixel_centers(size)
    px, py = np.meshgrid(xs, ys)
    return (_winding(loops, np.stack([px.ravel(), py.ravel()], 1)) != 0).reshape(size, size)


def _signed_area(loop: np.ndarray) -> float:
    return 0.5 * float(np.sum(loop[:, 0] * np.roll(loop[:, 1], -1)
                              - np.roll(loop[:, 0], -1) * loop[:, 1]))


def bridge_holes(loops: list[np.ndarray]) -> list[np.ndarray]:
    """Splices each clockwise hole into the smallest boundary around it by a zero-width cut
    between their nearest vertices, so that every loop alone is its region (what `Scene` and
    `Raster` take: a union of loops, each by nonzero winding)."""
    boundaries = [loop for loop in loops if _signed_area(loop) > 0]
    for hole in (loop for loop in loops if _signed_area(loop) < 0):
        around = [i for i, b in enumerate(boundaries) if Path(b).contains_point(hole[0])]
        if not around:
            continue  # a hole in nothing explains no pixel
        i = min(around, key=lambda k: _signed_area(boundaries[k]))
        outer = boundaries[i]
        gap = np.linalg.norm(outer[:, None] - hole[None], axis=-1)
        a, b = np.unravel_index(int(np.argmin(gap)), gap.shape)
        boundaries[i] = np.concatenate([outer[:a + 1], np.roll(hole, -b, 0), hole[b:b + 1],
                                        outer[a:]])
    return boundaries


def level_loops(image: np.ndarray) -> list[np.ndarray]:
    """Closed (k, 2) loops in metres along the image's 0.5 level, each with the obstacle on its
    left: boundaries counter-clockwise, holes clockwise (so their total winding is the image)."""
    size = image.shape[-1]
    xs, ys = pixel_centers(size)
    step = xs[1] - xs[0]
    z = np.zeros((size + 2, size + 2))  # a free border closes every line
    z[1:-1, 1:-1] = image > 0.5
    x = np.concatenate([[xs[0] - step], xs, [xs[-1] + step]])
    y = np.concatenate([[ys[0] + step], ys, [ys[-1] - step]])
    lines = contourpy.contour_generator(x, y, z, line_type=contourpy.LineType.Separate).lines(0.5)
    loops = [np.asarray(line[:-1], np.float64) for line in lines if len(line) > 3]
    out = []
    for i, loop in enumerate(loops):  # level lines do not cross: one vertex tells the nesting
        depth = sum(Path(o).contains_point(loop[0]) for j, o in enumerate(loops) if j != i)
        out.append(loop if (_signed_area(loop) > 0) == (depth % 2 == 0) else loop[::-1].copy())
    return out


def douglas_peucker(loop: np.ndarray, tol: float) -> np.ndarray:
    """The closed loop's vertices kept by Douglas-Peucker at tolerance `tol` (its units)."""
    n = len(loop)
    i1 = int(np.argmax(np.linalg.norm(loop - loop[0], axis=1)))
    i0 = int(np.argmax(np.linalg.norm(loop - loop[i1], axis=1)))
    keep = np.zeros(n, bool)
    keep[[i0, i1]] = True
    chains = [(i0, i1), (i1, i0)]
    while chains:  # each chain runs forward from i to j, mod n
        i, j = chains.pop()
        idx = (i + np.arange(1, (j - i) % n)) % n
        if not len(idx):
            continue
        dist = segment_point_distance(loop[i], loop[j], loop[idx])
        far = int(np.argmax(dist))
        if dist[far] > tol:
            keep[idx[far]] = True
            chains += [(i, int(idx[far])), (int(idx[far]), j)]
    return loop[keep]


def refine(loops: list[np.ndarray], image: np.ndarray, steps: int, sigma: float) -> list[np.ndarray]:
    """Moves the vertices so that each nearby pixel centre's signed distance to the loops (px,
    positive inside) agrees with its label: Adam on softplus(-label * distance / sigma)."""
    xs, ys = pixel_centers(image.shape[-1])
    step = xs[1] - xs[0]
    px, py = np.meshgrid(xs, ys)
    centres = torch.tensor(np.stack([px.ravel(), py.ravel()], 1) / step)
    verts = [torch.tensor(loop / step, requires_grad=True) for loop in loops]

    def distance(points: torch.Tensor) -> torch.Tensor:
        a = torch.cat(verts)
        b = torch.cat([torch.roll(v, -1, 0) for v in verts])
        ab, ap = b - a, points[:, None] - a
        t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-18)).clamp(0, 1)
        return (ap - t[..., None] * ab).norm(dim=-1).min(1).values

    with torch.no_grad():
        near = distance(centres) < _BAND
    points = centres[near]
    label = torch.tensor(np.where(image.ravel()[near.numpy()] > 0.5, 1.0, -1.0))
    opt = torch.optim.Adam(verts, lr=0.05)
    for _ in range(steps):
        inside = _winding([v.detach().numpy() for v in verts], points.numpy()) != 0
        signed = torch.where(torch.as_tensor(inside), 1.0, -1.0) * distance(points)
        loss = torch.nn.functional.softplus(-label * signed / sigma).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return [v.detach().numpy() * step for v in verts]


def _line_crossing(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray):
    d1, d2 = p1 - p0, q1 - q0
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(den) < 1e-12:
        return None
    return p0 + d1 * ((q0[0] - p0[0]) * d2[1] - (q0[1] - p0[1]) * d2[0]) / den


def extend_corners(loops: list[np.ndarray], image: np.ndarray, raster: Raster,
                   short_px: float = 2.0, reach_px: float = 5.0) -> list[np.ndarray]:
    """Replaces a short edge by the crossing of its neighbours' lines (within reach_px of it)
    whenever the image's pixels stay as well explained, until none can be."""
    target = image > 0.5
    loops = [loop.copy() for loop in loops]
    best = int((region(loops, len(target)) != target).sum())
    changed = True
    while changed:
        changed = False
        for li, loop in enumerate(loops):
            k = len(loop)
            lengths = np.linalg.norm(np.roll(loop, -1, 0) - loop, axis=1)
            for i in np.argsort(lengths):
                if k <= 3 or lengths[i] > short_px * raster.px:
                    break
                j = (i + 1) % k
                corner = _line_crossing(loop[i - 1], loop[i], loop[(j + 1) % k], loop[j])
                if corner is None or np.linalg.norm(
                        corner - 0.5 * (loop[i] + loop[j])) > reach_px * raster.px:
                    continue
                new = loop.copy()
                new[i] = corner
                trial = loops[:li] + [np.delete(new, j, axis=0)] + loops[li + 1:]
                mismatch = int((region(trial, len(target)) != target).sum())
                if mismatch <= best:
                    loops, best, changed = trial, mismatch, True
                    break
            if changed:
                break
    return loops


def fit_polygons(image: np.ndarray, raster: Raster, tol: float = 0.7, steps: int = 60,
                 sigma: float = 0.3) -> list[np.ndarray]:
    """Few-vertex loops (metres), holes bridged in, whose union explains the binary image."""
    loops = [douglas_peucker(loop, tol * raster.px) for loop in level_loops(image)]
    loops = [loop for loop in loops if len(loop) >= 3]
    if not loops:
        return []
    return bridge_holes(extend_corners(refine(loops, image, steps, sigma), image, raster))


def main() -> None:
    parser = _workspace.parser(__doc__, limit=200, batch=25)
    parser.add_argument("--start", type=int, default=0, help="first scene index")
    parser.add_argument("--tol", type=float, default=0.7, help="Douglas-Peucker tolerance, px")
    parser.add_argument("--steps", type=int, default=60, help="refinement steps")
    parser.add_argument("--sigma", type=float, default=0.3, help="refinement loss scale, px")
    parser.add_argument("--draws", type=int, default=8, help="chain draws per scene")
    parser.add_argument("--thin", type=int, default=10, help="chain sweeps between draws")
    parser.add_argument("--step", type=float, default=0.4, help="chain vertex step, px")
    parser.add_argument("--seed", type=int, default=0, help="the chains' seed")
    parser.add_argument("--maps", nargs="+", choices=MAPS, default=list(MAPS),
                        help="the maps fed to the planner (mix needs mapper and mean)")
    args = parser.parse_args()
    if "mix" in args.maps and not {"mapper", "mean"} <= set(args.maps):
        parser.error("--maps mix needs mapper and mean")
    run, ds = _workspace.load(parser, args)
    config = read_scene(run.config["data"], args.split, 0)[0].config
    raster, rng = Raster(ds[0]["workspace"].shape[-1]), np.random.default_rng(args.seed)

    def swept(loops: list[np.ndarray]) -> np.ndarray:
        return cspace.sweep(Scene(loops, config), run.bins) if loops else np.zeros(
            (run.bins, run.bins), np.uint8)

    sums: dict[str, list[float]] = {}
    stop = min(args.start + args.limit, len(ds))
    done, t0 = 0, time.time()
    for b0 in range(args.start, stop, args.batch):
        items = [ds[i] for i in range(b0, min(b0 + args.batch, stop))]
        batch = {k: torch.stack([item[k] for item in items]) for k in items[0]}
        occ = batch["occupancy"]
        grids: dict[str, list[np.ndarray]] = {"visible": [], "fit": [], "mean": []}
        for index, item in zip(range(b0, b0 + len(items)), items):
            image = item["workspace"][0].numpy()
            if "visible" in args.maps:
                truth = read_scene(run.config["data"], args.split, index)[0]
                grids["visible"].append(swept([o for o in truth.obstacles
                                                if raster.image([o]).any()]))
            if {"fit", "mean"} & set(args.maps):
                loops = fit_polygons(image, raster, args.tol, args.steps, args.sigma)
                grids["fit"].append(swept(loops))
            if "mean" in args.maps:
                draws, _ = sample_consistent(Scene(loops, config), None, raster, rng, args.draws,
                                             args.thin, args.step)
                grids["mean"].append(np.mean([swept(d) for d in draws], 0))
        with torch.no_grad():
            maps = {"true": occ.float()}
            if "mapper" in args.maps:
                maps["mapper"] = torch.sigmoid(run.mapper(batch["workspace"]))
            for name, g in grids.items():
                if g:
                    maps[name] = torch.as_tensor(np.array(g), dtype=torch.float32).reshape(
                        occ.shape)
            if "mix" in args.maps:
                for w in (0.3, 0.5):
                    maps[f"mix {w}"] = w * maps["mean"] + (1 - w) * maps["mapper"]
            maps = {name: m for name, m in maps.items() if name.split()[0] in args.maps}
            for name, m in maps.items():
                out, _ = run.planner(m, batch["goal_map"])
                pm = policy_metrics(out.argmax(1), occ, batch["goal"], start=batch["start"],
                                    dist=batch["dist"])
                pred, true = m >= 0.5, occ.bool()
                s = sums.setdefault(name, [0.0, 0.0, 0.0, 0.0])
                s[0] += float(pm["success"].float().sum())
                s[1] += float(pm["optimal"].float().sum())
                s[2] += float((pred & true).sum())
                s[3] += float((pred | true).sum())
        done += len(items)
        print(f"  {done} scenes, {time.time() - t0:.0f} s: " + ", ".join(
            f"{n} {100 * s[0] / done:.2f}" for n, s in sums.items()), flush=True)
    print(f"{args.run}, {args.split}[{args.start}:{stop}], {run.bins} bins, K "
          f"{run.planner.config.get('k')}; fit --tol {args.tol} --steps {args.steps} --sigma "
          f"{args.sigma}; chain {args.draws} draws {args.thin} sweeps apart")
    print("| map fed to the planner | %success | %optimal | IoU pooled (>= 0.5) |")
    print("|---|---|---|---|")
    for name, (s, o, i, u) in sums.items():
        print(f"| {_NAMES.get(name, name)} | {100 * s / max(done, 1):.2f} | "
              f"{100 * o / max(done, 1):.2f} | {i / max(u, 1):.4f} |")


if __name__ == "__main__":
    main()
