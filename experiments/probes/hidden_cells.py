"""Probe (not part of the package): what the occupied cells the raster hides cost a workspace run.

    MUJOCO_GL=egl python experiments/probes/hidden_cells.py --run results/workspace/i32-ws36-b7sdf-e4 \
        --split val --limit 2000

A cell is hidden when it is occupied and no obstacle pixel centre lies within 2 px (RINGS[-1]) of
its inflated links (`subpixel_sdf.hidden_cells`): every feature of the kinematic lift reads "clear"
there. Such cells are obstacle slivers, mostly sharp tips, that pass between pixel centres. Feeds
the run's planner these maps and reports %success:

- the true C-space, and the same with its hidden cells marked free (a mapper perfect on what the
  image shows);
- the run's mapper, and the same with the truth at the occupied cells with no obstacle pixel
  centre within t px, for each t of --within (what finding them is worth; t = 2: the hidden ones).

It also counts, for the mapper's map, the cells where plans collide ("blocking": some failing
start's path stops against them), and how many of them are hidden.
"""
from __future__ import annotations

import _workspace
import torch
from subpixel_sdf import hidden_cells

from arm_idp.nets.mapper.kinematic import RINGS
from arm_idp.nets.metrics import follow_policy, neighbour_table, policy_metrics


def blocking_cells(actions: torch.Tensor, occupancy: torch.Tensor, goal: torch.Tensor,
                   dist: torch.Tensor | None = None) -> torch.Tensor:
    """(B, n, n) bool: occupied cells that some failing start's greedy path runs into and stops
    at (the metrics' rule: a blocked move stays)."""
    b, n, _ = actions.shape
    cells = follow_policy(actions, occupancy, goal, dist)
    occ = occupancy.reshape(b, n * n) > 0.5
    here = torch.arange(n * n).expand(b, -1)
    nxt = neighbour_table(n, actions.device)[actions.reshape(b, -1), here]  # (B, n²)
    failing = (cells["dist"].reshape(b, -1) > 0) & ~cells["reached"].reshape(b, -1)
    stuck = cells["end"]  # where each cell's path is after n² steps
    out = torch.zeros(b, n * n, dtype=torch.bool)
    for i in range(b):
        ends = stuck[i][failing[i]]
        ends = ends[occ[i].gather(0, nxt[i][ends])]  # paths that stop against an obstacle
        out[i, nxt[i][ends]] = True
    return out.view(b, n, n)


def main() -> None:
    parser = _workspace.parser(__doc__, limit=500, batch=64)
    parser.add_argument("--within", type=float, nargs="+", default=[2.0, 1.5, 1.0],
                        help="px, at most 2 (default: 2 1.5 1)")
    args = parser.parse_args()
    if not all(0 < t <= RINGS[-1] for t in args.within):
        parser.error(f"--within takes px in (0, {RINGS[-1]}], got {args.within}")
    run, ds = _workspace.load(parser, args)
    names = ["the true C-space", "the true C-space, its hidden cells free", "the run's mapper",
             *(f"the run's mapper, the truth where no obstacle pixel is within {t:g} px"
               for t in args.within)]
    success = dict.fromkeys(names, 0.0)
    scenes = occupied = hidden_count = blocking = blocking_hidden = 0
    with torch.no_grad():
        for batch in _workspace.loader(ds, args):
            occ, image = batch["occupancy"], batch["workspace"]
            unseen = {t: hidden_cells(image[:, 0], occ[:, 0], run.bins, t)[:, None]
                      for t in {RINGS[-1], *args.within}}  # each reach once
            hidden = unseen[RINGS[-1]]
            p = torch.sigmoid(run.mapper(image))
            maps = [occ, torch.where(hidden, 0.0, occ), p,
                    *(torch.where(unseen[t], occ, p) for t in args.within)]
            for name, m in zip(names, maps):
                out, _ = run.planner(m, batch["goal_map"])
                actions = out.argmax(1)
                pm = policy_metrics(actions, occ, batch["goal"], start=batch["start"],
                                    dist=batch["dist"])
                success[name] += float(pm["success"].sum())
                if m is p:
                    block = blocking_cells(actions, occ[:, 0], batch["goal"], batch["dist"])
                    blocking += int(block.sum())
                    blocking_hidden += int((block & hidden[:, 0]).sum())
            scenes += len(occ)
            occupied += int(occ.sum())
            hidden_count += int(hidden.sum())
    print(f"{args.run}, {args.split}, {scenes} scenes, K {run.planner.config.get('k')}: "
          f"{hidden_count} of {occupied} occupied cells hidden "
          f"({100 * hidden_count / max(occupied, 1):.2f} %); plans through the mapper's map stop "
          f"at {blocking} cells, {blocking_hidden} of them hidden")
    print("| map fed to the planner | %success |")
    print("|---|---|")
    for name, s in success.items():
        print(f"| {name} | {100 * s / scenes:.2f} |")


if __name__ == "__main__":
    main()
