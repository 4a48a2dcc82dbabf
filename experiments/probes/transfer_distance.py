"""Probe (not part of the package): where a planner fails when it plans another resolution than
it was trained at, by each start cell's BFS distance to the goal.

    MUJOCO_GL=egl python experiments/probes/transfer_distance.py --run results/fixed-point/i16-n18-k120 \
        --data data/fresh-18-36-72.h5 --bins 36 --k 240 --limit 200

A planner whose recurrence carries the goal a bounded number of cells fails first on the far
cells: success falls with the distance beyond the longest paths of its training grids (18 bins:
median 18, max 32). One whose failures do not grow with distance fails on the map's local shapes
instead (narrow passages are twice as many cells wide at 36 bins). Prints one row per distance
band: start cells, %success, %optimal, and the share of the band's failed cells.
"""
from __future__ import annotations

import argparse

import torch
from torch.utils.data import DataLoader, Subset

from arm_idp import evaluation, runs
from arm_idp.dataset import ArmDataset
from arm_idp.nets.metrics import follow_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--bins", type=int, required=True, help="resolution to plan")
    parser.add_argument("--k", type=int, help="test-time K (default: scaled by bins)")
    parser.add_argument("--limit", type=int, default=200, help="test scenes")
    parser.add_argument("--band", type=int, default=8, help="distance band width (cells)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    run = runs.load_run(args.run, "cpu", k=args.k, bins=args.bins)
    ds = ArmDataset(args.data, "test", args.bins)
    loader = DataLoader(Subset(ds, range(min(args.limit, len(ds)))), batch_size=32)
    counts: dict[int, list[int]] = {}  # band -> [cells, reached, optimal]
    with torch.no_grad():
        for batch in loader:
            chosen = evaluation.choose_actions(run.planner, None, batch)
            cells = follow_policy(chosen["actions"], batch["occupancy"], batch["goal"],
                                  batch["dist"])
            d = cells["dist"]
            for band in torch.unique(d[d > 0] // args.band).tolist():
                at = (d > 0) & (d // args.band == band)
                c = counts.setdefault(band, [0, 0, 0])
                c[0] += int(at.sum())
                c[1] += int((cells["reached"] & at).sum())
                c[2] += int((cells["optimal"] & at).sum())
    failed = sum(c[0] - c[1] for c in counts.values())
    print(f"{args.run} at {args.bins} bins, K {run.planner.config.get('k')}, "
          f"{len(loader.dataset)} scenes")
    print("| distance | cells | %success | %optimal | share of failures |")
    print("|---|---|---|---|---|")
    for band in sorted(counts):
        n, r, o = counts[band]
        print(f"| {band * args.band}-{(band + 1) * args.band - 1} | {n} | {100 * r / n:.2f} | "
              f"{100 * o / n:.2f} | {100 * (n - r) / max(failed, 1):.1f} |")


if __name__ == "__main__":
    main()
