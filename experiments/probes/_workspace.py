"""What the workspace probes share: the flags that name a run and a split, and loading them."""
from __future__ import annotations

import argparse

import torch

from arm_idp import runs
from arm_idp.dataset import ArmDataset, DatasetError


def parser(doc: str, limit: int) -> argparse.ArgumentParser:
    """A probe's parser with --run, --split, --limit (default `limit` scenes) and --k."""
    p = argparse.ArgumentParser(description=doc.split("\n")[0])
    p.add_argument("--run", required=True, help="a run with a mapper")
    p.add_argument("--split", default="val")
    p.add_argument("--limit", type=int, default=limit, help="scenes")
    p.add_argument("--k", type=int, help="test-time K (default: the trained one)")
    return p


def load(p: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[runs.Run, ArmDataset]:
    """The run (on one CPU thread) and its data file's split, with images."""
    torch.set_num_threads(1)
    try:
        run = runs.load_run(args.run, "cpu", k=args.k)
        if run.mapper is None:
            p.error(f"{args.run} has no mapper")
        return run, ArmDataset(run.config["data"], args.split, run.bins, with_image=True)
    except (runs.RunError, DatasetError) as e:  # one line for a bad run, split or data file
        p.error(str(e))
