"""What the workspace probes share: the flags that name a run and a split, and loading them."""
from __future__ import annotations

import argparse

import torch
from torch.utils.data import DataLoader, Subset

from arm_idp import runs
from arm_idp.dataset import ArmDataset, DatasetError
from arm_idp.nets.metrics import mapper_metrics, policy_metrics, pooled_iou


def parser(doc: str, limit: int, batch: int | None = None) -> argparse.ArgumentParser:
    """A probe's parser with --run, --split, --limit (default `limit` scenes) and --k, and
    --batch (default `batch`) for a probe that plans in batches."""
    p = argparse.ArgumentParser(description=doc.split("\n")[0])
    p.add_argument("--run", required=True, help="a run with a mapper")
    p.add_argument("--split", default="val")
    p.add_argument("--limit", type=int, default=limit, help="scenes")
    p.add_argument("--k", type=int, help="test-time K (default: the trained one)")
    if batch is not None:
        p.add_argument("--batch", type=int, default=batch,
                       help="scenes per planner batch (the implicit planner's forward stops on "
                            "its batch's tolerance, so figures agree only at equal batches; "
                            "evaluate's is 64)")
    return p


def loader(ds: ArmDataset, args: argparse.Namespace) -> DataLoader:
    """The first --limit scenes of the split, in batches of --batch."""
    return DataLoader(Subset(ds, range(min(args.limit, len(ds)))), batch_size=args.batch)


def load(p: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[runs.Run, ArmDataset]:
    """The run (on one CPU thread) and its data file's split, with images."""
    torch.set_num_threads(1)
    for flag in ("limit", "batch"):
        if getattr(args, flag, 1) < 1:
            p.error(f"--{flag} must be >= 1, got {getattr(args, flag)}")
    try:
        run = runs.load_run(args.run, "cpu", k=args.k)
        if run.mapper is None:
            p.error(f"{args.run} has no mapper")
        return run, ArmDataset(run.config["data"], args.split, run.bins, with_image=True)
    except (runs.RunError, DatasetError) as e:  # one line for a bad run, split or data file
        p.error(str(e))


class MapScores:
    """Per named map of the mapper's logits: the run's planner's %success and %optimal on it, and
    its pooled IoU (>= 0.5), summed over batches and printed as one table."""

    def __init__(self, names: list[str]):
        self.sums = {m: {"success": 0.0, "optimal": 0.0, "inter": 0.0, "union": 0.0}
                     for m in names}
        self.scenes = 0

    def add(self, run: runs.Run, batch: dict[str, torch.Tensor],
            logits: list[torch.Tensor]) -> None:
        """One batch: `logits` (B, 1, n, n) per name, in order."""
        self.scenes += len(batch["goal"])
        for name, lg in zip(self.sums, logits):
            out, _ = run.planner(torch.sigmoid(lg), batch["goal_map"])
            pm = policy_metrics(out.argmax(1), batch["occupancy"], batch["goal"],
                                start=batch["start"], dist=batch["dist"])
            mm = mapper_metrics(lg, batch["occupancy"])
            s = self.sums[name]
            s["success"] += float(pm["success"].float().sum())
            s["optimal"] += float(pm["optimal"].float().sum())
            s["inter"] += float(mm["intersection"].sum())
            s["union"] += float(mm["union"].sum())

    def table(self) -> str:
        rows = ["| map | %success | %optimal | pooled IoU |", "|---|---|---|---|"]
        rows += [f"| {name} | {100 * s['success'] / self.scenes:.2f} | "
                 f"{100 * s['optimal'] / self.scenes:.2f} | "
                 f"{pooled_iou(s['inter'], s['union']):.4f} |" for name, s in self.sums.items()]
        return "\n".join(rows)
