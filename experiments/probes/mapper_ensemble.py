"""Probe (not part of the package): do independently trained mappers make different mistakes?

    MUJOCO_GL=egl python experiments/probes/mapper_ensemble.py --run results/workspace/i32-ws36-b7sdf-e4 \
        --with runs/i29-ws36-30k-scratch --split val --limit 500

Feeds --run's planner the map of each mapper (--run's, then each of --with's) and the mean of
their logits. A mirror image's second guess makes the same mistakes (mapper_flip.py); mappers
trained from other seeds or on other scenes may not, and where they do not their mean helps.
Reports %success, %optimal and pooled IoU (>= 0.5) per map.
"""
from __future__ import annotations

import torch

import _workspace
from arm_idp import runs


def main() -> None:
    parser = _workspace.parser(__doc__, limit=500, batch=64)
    parser.add_argument("--with", dest="others", nargs="+", required=True,
                        help="other workspace runs at --run's resolution; their mappers only")
    args = parser.parse_args()
    if len({args.run, *args.others}) < 1 + len(args.others):
        parser.error("--run and --with must name different runs")
    run, ds = _workspace.load(parser, args)
    mappers = [run.mapper]
    for other in args.others:
        try:
            o = runs.load_run(other, "cpu")
        except runs.RunError as e:
            parser.error(str(e))
        if o.mapper is None or o.bins != run.bins:
            parser.error(f"{other} has no mapper at {run.bins} bins")
        mappers.append(o.mapper)
    scores = _workspace.MapScores([args.run, *args.others, "mean of the logits"])
    with torch.no_grad():
        for batch in _workspace.loader(ds, args):
            logits = [m(batch["workspace"]) for m in mappers]
            scores.add(run, batch, logits + [torch.stack(logits).mean(0)])
    print(f"planner of {args.run}, {args.split}, {scores.scenes} scenes, "
          f"K {run.planner.config.get('k')}")
    print(scores.table())


if __name__ == "__main__":
    main()
