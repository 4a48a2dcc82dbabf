"""Probe (not part of the package): how a workspace run's success depends on the mapper's
calibration, by shifting its logits before the planner sees them.

    MUJOCO_GL=egl python experiments/probes/mapper_bias.py --run results/workspace/i32-ws36-b7sdf-e4 \
        --split val --limit 300 --bias -1 0 1 2

The planner sees sigmoid(mapper logits + b) (with --hard also that map thresholded at 0.5):
b > 0 marks uncertain cells occupied (a cautious map: fewer plans through an obstacle the mapper
missed, more detours), b < 0 marks them free.
Also reports, per b, the map's errors: the share of truly occupied cells it calls free (p < 0.5:
the errors a plan can collide through) and of free cells it calls occupied. Choose b on the
validation split, never the test split.
"""
from __future__ import annotations

import _workspace
import torch

from arm_idp.nets.metrics import policy_metrics


def main() -> None:
    parser = _workspace.parser(__doc__, limit=300, batch=64)
    parser.add_argument("--bias", type=float, nargs="+", default=[-1.0, 0.0, 1.0, 2.0])
    parser.add_argument("--hard", action="store_true",
                        help="also feed each shifted map thresholded at 0.5 (a binary map, as in "
                             "the planner's own training)")
    args = parser.parse_args()
    run, ds = _workspace.load(parser, args)
    loader = _workspace.loader(ds, args)
    rows = [(b, hard) for b in args.bias for hard in ((False, True) if args.hard else (False,))]
    sums = {r: {"success": 0.0, "optimal": 0.0, "missed": 0.0, "phantom": 0.0} for r in rows}
    occupied = free = scenes = 0
    with torch.no_grad():
        for batch in loader:
            logits = run.mapper(batch["workspace"])
            occ = batch["occupancy"] > 0.5
            occupied += int(occ.sum())
            free += int((~occ).sum())
            scenes += len(occ)
            for b, hard in rows:
                p = torch.sigmoid(logits + b)
                out, _ = run.planner((p >= 0.5).float() if hard else p, batch["goal_map"])
                pm = policy_metrics(out.argmax(1), batch["occupancy"], batch["goal"],
                                    start=batch["start"], dist=batch["dist"])
                s = sums[(b, hard)]
                s["success"] += float(pm["success"].float().sum())
                s["optimal"] += float(pm["optimal"].float().sum())
                s["missed"] += int((occ & (p < 0.5)).sum())
                s["phantom"] += int((~occ & (p >= 0.5)).sum())
    print(f"{args.run}, {args.split}, {scenes} scenes, K {run.planner.config.get('k')}")
    print("| bias | map | %success | %optimal | occupied called free | free called occupied |")
    print("|---|---|---|---|---|---|")
    for (b, hard), s in sums.items():
        print(f"| {b:g} | {'binary' if hard else 'probabilities'} | "
              f"{100 * s['success'] / scenes:.2f} | {100 * s['optimal'] / scenes:.2f} | "
              f"{100 * s['missed'] / occupied:.2f} % | {100 * s['phantom'] / free:.2f} % |")


if __name__ == "__main__":
    main()
