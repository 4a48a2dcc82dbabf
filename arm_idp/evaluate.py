"""Evaluate a trained run: %success, %optimal, single-episode success (and mapper IoU) on a split.

    python -m arm_idp.evaluate --run runs/id-vin-n18-s0-20260101-120000
    python -m arm_idp.evaluate --run runs/NAME --split val --k 80        # test-time K differs
    python -m arm_idp.evaluate --run runs/NAME --executed 200            # + MuJoCo executed success

Metrics are always measured on the true C-space; a run with a mapper plans from the image (and
also reports `oracle_*`, the planner on the true C-space). The result is printed and written as
JSON (default RUN/eval-{split}-{checkpoint}-k{K}.json).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from arm_idp.config import (
    OneLineParser,
    add_dataclass_args,
    dataclass_from_args,
    resolve_device,
)
from arm_idp.dataset import SPLITS


@dataclass(frozen=True)
class EvalConfig:
    """Flags of `python -m arm_idp.evaluate`."""

    run: str | None = field(default=None, metadata={"help": "run directory (required)"})
    split: str = field(default="test", metadata={"help": f"one of {list(SPLITS)}"})
    k: int | None = field(
        default=None, metadata={"help": "test-time K (forward iterations); None: trained K"}
    )
    checkpoint: str = field(default="best", metadata={"help": "best or last"})
    data: str | None = field(default=None, metadata={"help": "dataset file (default: the run's)"})
    device: str = field(default="auto", metadata={"help": "auto, cpu, cuda"})
    batch_size: int = field(default=64, metadata={"help": "evaluation batch size"})
    limit: int | None = field(
        default=None, metadata={"help": "only the first N samples of the split"}
    )
    executed: int = field(
        default=0,
        metadata={"help": "also execute the first N plans in MuJoCo (arm_idp.motion; 0: off)"},
    )
    dynamic: bool = field(
        default=False, metadata={"help": "executed success with mj_step dynamics"}
    )
    json: str | None = field(default=None, metadata={"help": "output JSON path"})


def _field_help(name: str) -> str:
    return next(f.metadata["help"] for f in fields(EvalConfig) if f.name == name)


def _parse(argv: list[str] | None) -> tuple[argparse.ArgumentParser, EvalConfig]:
    parser = OneLineParser(
        prog="python -m arm_idp.evaluate",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dataclass_args(parser, EvalConfig, skip=("dynamic",))
    parser.add_argument("--dynamic", action="store_true", help=_field_help("dynamic"))
    args = parser.parse_args(argv)
    try:
        cfg = dataclass_from_args(EvalConfig, args)
    except (TypeError, ValueError) as e:
        parser.error(str(e))
    if cfg.run is None:
        parser.error("--run RUN_DIR is required")
    if cfg.split not in SPLITS:
        parser.error(f"unknown split {cfg.split!r}; choose from {list(SPLITS)}")
    if cfg.k is not None and cfg.k < 1:
        parser.error(f"--k must be >= 1, got {cfg.k}")
    if cfg.batch_size < 1 or (cfg.limit is not None and cfg.limit < 1) or cfg.executed < 0:
        parser.error("--batch-size and --limit must be >= 1, --executed >= 0")
    return parser, cfg


def executed_success(
    run: Any, data: str, split: str, count: int, dynamic: bool, device: str
) -> dict[str, Any]:
    """MuJoCo executed success (SPEC §4) of the run's first `count` plans on `split`."""
    from arm_idp import motion  # local: mujoco is only needed with --executed

    return motion.evaluate_executed(
        data, split, run.bins, count=count, run=run, dynamic=dynamic, device=device
    )


def main(argv: list[str] | None = None) -> int:
    parser, cfg = _parse(argv)
    from torch.utils.data import DataLoader, Subset

    from arm_idp import runs
    from arm_idp.dataset import ArmDataset, DatasetError

    try:
        device = resolve_device(cfg.device)
    except ValueError as e:
        parser.error(str(e))
    try:
        run = runs.load_run(cfg.run, device, cfg.checkpoint, k=cfg.k)
    except (runs.RunError, ValueError) as e:
        parser.error(str(e))
    data = cfg.data or run.config["data"]
    try:
        ds = ArmDataset(data, cfg.split, run.bins, with_image=run.mapper is not None)
    except DatasetError as e:
        parser.error(str(e))
    if run.mapper is not None and run.mapper.cfg.image_size != ds.attrs["image_size"]:
        parser.error(
            f"the run's mapper takes {run.mapper.cfg.image_size}-pixel images, {data} holds "
            f"{ds.attrs['image_size']}-pixel ones"
        )
    subset = ds if cfg.limit is None else Subset(ds, range(min(cfg.limit, len(ds))))
    loader = DataLoader(subset, batch_size=cfg.batch_size)
    t0 = time.perf_counter()
    metrics = runs.evaluate_loader(
        run.planner, run.mapper, loader, device, oracle=run.mapper is not None
    )
    seconds = time.perf_counter() - t0
    k = run.planner.config.get("k")
    doc: dict[str, Any] = {
        "run": str(run.path),
        "checkpoint": cfg.checkpoint,
        "epoch": run.checkpoint["epoch"],
        "planner": run.planner.name,
        "bins": run.bins,
        "k": k,
        "trained_k": run.checkpoint["planner_config"].get("k"),
        "data": str(data),
        "split": cfg.split,
        "samples": len(subset),
        "seconds": seconds,
        **{key: runs.finite_or_none(v) for key, v in metrics.items()},
    }
    if cfg.executed:
        doc["executed"] = executed_success(
            run, data, cfg.split, cfg.executed, cfg.dynamic, str(device)
        )
    out = Path(cfg.json) if cfg.json else run.path / f"eval-{cfg.split}-{cfg.checkpoint}-k{k}.json"
    runs.atomic_write_text(json.dumps(doc, indent=2) + "\n", out)
    line = (
        f"{run.planner.name} n{run.bins} K={k} {cfg.split} ({len(subset)} scenes): "
        f"success {doc['success']:.2%} optimal {doc['optimal']:.2%} "
        f"episode {doc['episode_success']:.2%}"
    )
    if doc.get("mapper_iou") is not None:
        line += (
            f" | mapper acc {doc['mapper_accuracy']:.2%} iou {doc['mapper_iou']:.3f} "
            f"| true C-space success {doc['oracle_success']:.2%}"
        )
    if "executed" in doc:
        line += f" | executed {doc['executed'].get('executed_success', float('nan')):.2%}"
    print(line)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
