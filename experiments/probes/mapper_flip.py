"""Probe (not part of the package): does a workspace run's mapper gain from the scene's mirror
symmetry, averaged at test time?

    MUJOCO_GL=egl python experiments/probes/mapper_flip.py --run results/workspace/i32-ws36-b7sdf-e4 \
        --split val --limit 500

Mirroring the workspace in its x axis (y -> -y) maps the joint angles (θ1, θ2) to (-θ1, -θ2): the
image's rows reverse, and the C-space cell (i, j) goes to (n-1-i, n-1-j). The labels follow
exactly (the swept links and sub-cell centres are mirror-symmetric), the lift's link features
follow exactly (pixel centres are symmetric about the base; checked below), but the learned
C-space U-Net is not mirror-equivariant: on a mirrored image it is a second, different guess.
Rotations by 90° give nothing of the kind: the whole mapper commutes with them (kinematic.py).

Reports, per map fed to the planner: %success, %optimal and the pooled IoU of the map
thresholded at 0.5:
- plain: the mapper as trained;
- mirrored: the mapper on the mirrored image, mirrored back;
- averaged: the mean of the two logits.
"""
from __future__ import annotations

import _workspace
import torch

from arm_idp.nets.mapper.kinematic import LINK_CHANNELS


def mirror_cspace(x: torch.Tensor) -> torch.Tensor:
    """(..., n, n) C-space map of a scene -> the map of its mirror image (θ -> -θ on both axes)."""
    return x.flip(-2, -1)


def main() -> None:
    parser = _workspace.parser(__doc__, limit=500, batch=32)
    args = parser.parse_args()
    run, ds = _workspace.load(parser, args)
    loader = _workspace.loader(ds, args)
    scores = _workspace.MapScores(["plain", "mirrored", "averaged"])
    lift_error = 0.0
    with torch.no_grad():
        for batch in loader:
            image = batch["workspace"]
            mirrored_image = image.flip(-2)  # rows run along y
            if hasattr(run.mapper, "lift"):  # the link features must mirror exactly
                f = run.mapper.lift(image)[:, : 2 * LINK_CHANNELS]
                g = run.mapper.lift(mirrored_image)[:, : 2 * LINK_CHANNELS]
                lift_error = max(lift_error, float((mirror_cspace(g) - f).abs().max()))
            plain = run.mapper(image)
            mirrored = mirror_cspace(run.mapper(mirrored_image))
            scores.add(run, batch, [plain, mirrored, (plain + mirrored) / 2])
    print(f"{args.run}, {args.split}, {scores.scenes} scenes, K {run.planner.config.get('k')}; "
          f"largest mismatch of the mirrored lift: {lift_error:.2e}")
    print(scores.table())


if __name__ == "__main__":
    main()
