"""Evaluate a trained run: %success, %optimal, single-episode success (and mapper IoU) on a split.

    python -m arm_idp.evaluate --run runs/id-vin-n18-s0-20260101-120000
    python -m arm_idp.evaluate --run runs/NAME --split val --k 80        # test-time K differs
    python -m arm_idp.evaluate --run runs/NAME --k 60 120 240            # a K sweep: one JSON each
    python -m arm_idp.evaluate --run runs/NAME --bins 36                 # an 18-bin planner, K x 2
    python -m arm_idp.evaluate --run runs/NAME --executed 200            # + MuJoCo executed success
    python -m arm_idp.evaluate --run runs/NAME --policy bfs --executed 200   # mapper + BFS baseline

Metrics are always measured on the true C-space (a run with a mapper plans from the image);
`--bins M` plans M-bin grids with K scaled by M / trained bins unless --k is given. The result is
printed and written as JSON to RUN/eval-...json, named by every setting that changes it; each flag,
key and exit status: docs/cli.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any

from arm_idp import evaluation
from arm_idp.config import (OneLineParser, add_dataclass_args, atomic_write_text,
                            check_writable_dir, dataclass_from_args, default_threads,
                            os_error_line, report_interrupt, require_at_least, resolve_device,
                            set_threads, signals_as_interrupt)
from arm_idp.dataset import SPLITS, DatasetError
from arm_idp.evaluation import POLICIES, EvalConfig
from arm_idp.world.expert import MIN_BINS

_SWITCHES = ("dynamic", "force", "no_progress")


def _field_help(name: str) -> str:
    return next(f.metadata["help"] for f in fields(EvalConfig) if f.name == name)


def _parse(argv: list[str] | None) -> tuple[argparse.ArgumentParser, EvalConfig]:
    parser = OneLineParser(prog="python -m arm_idp.evaluate", description=__doc__.split("\n")[0],
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_args(parser, EvalConfig, skip=_SWITCHES)
    for name in _SWITCHES:  # on/off flags without a value
        parser.add_argument("--" + name.replace("_", "-"), action="store_true",
                            help=_field_help(name))
    args = parser.parse_args(argv)
    try:
        cfg = dataclass_from_args(EvalConfig, args)
    except (TypeError, ValueError) as e:
        parser.error(str(e))
    if cfg.split not in SPLITS:
        parser.error(f"unknown split {cfg.split!r}; choose from {list(SPLITS)}")
    require_at_least(parser, k=(min(cfg.k, default=None), 1), bins=(cfg.bins, MIN_BINS),
                    batch_size=(cfg.batch_size, 1), limit=(cfg.limit, 1),
                    executed=(cfg.executed, 0), threads=(cfg.threads, 1))
    if len(set(cfg.k)) != len(cfg.k):
        parser.error(f"--k {' '.join(map(str, cfg.k))}: a value repeats")
    if cfg.json is not None and len(cfg.k) > 1:
        parser.error("--json names one file; several --k values write one RUN/eval-...json each")
    if cfg.tol is not None and not cfg.tol >= 0:
        parser.error(f"--tol must be >= 0, got {cfg.tol}")
    if cfg.policy not in POLICIES:
        parser.error(f"unknown policy {cfg.policy!r}; choose from {list(POLICIES)}")
    for flag, value in (("--k", cfg.k), ("--tol", cfg.tol)):
        if cfg.policy == "bfs" and value not in ((), None):  # a flag that would change nothing
            parser.error(f"{flag} sets the planner's iterations; --policy bfs does not use the "
                         "planner")
    if cfg.dynamic and not cfg.executed:
        parser.error("--dynamic needs --executed N (it chooses how the plans are executed)")
    return parser, cfg


def main(argv: list[str] | None = None) -> int:
    parser, cfg = _parse(argv)
    from torch.utils.data import DataLoader, Subset
    from arm_idp import runs
    from arm_idp.dataset import ArmDataset

    set_threads(cfg.threads or default_threads())
    try:
        device = resolve_device(cfg.device)
    except ValueError as e:
        parser.error(str(e))
    ks: tuple[int | None, ...] = cfg.k or (None,)
    try:  # one Run per K: a planner's K is part of its config (the weights are shared)
        sweep = [_load(cfg, device, k) for k in ks]
    except (runs.RunError, ValueError) as e:
        parser.error(str(e))
    run = sweep[0]
    if cfg.mapper_from is not None:
        try:
            mapper = _borrowed_mapper(cfg, run, device)
        except runs.RunError as e:
            parser.error(str(e))
        for r in sweep:
            r.mapper = mapper
    if cfg.policy == "bfs" and run.mapper is None:
        parser.error(f"--policy bfs plans on a mapper's C-space and {cfg.run} has no mapper (a "
                     "C-space run: BFS on the true C-space is the expert itself)")
    data = cfg.data or run.config["data"]
    try:
        ds = ArmDataset(data, cfg.split, run.bins, with_image=run.mapper is not None)
    except DatasetError as e:
        parser.error(f"{e} (the run plans on {run.bins}-bin grids)" if "bin" in str(e) else str(e))
    if len(ds) == 0:
        parser.error(f"{data}: the {cfg.split} split is empty")
    if cfg.executed > len(ds):  # refused, not clamped: the file name would claim N executions
        parser.error(f"--executed {cfg.executed}: {cfg.split} has {len(ds)} scenes")
    # `.config` is every mapper's rebuild contract (mapper.build_mapper); `.cfg` is not
    if run.mapper is not None and run.mapper.config["image_size"] != ds.attrs["image_size"]:
        parser.error(f"the run's mapper takes {run.mapper.config['image_size']}-pixel images, "
                     f"{data} holds {ds.attrs['image_size']}-pixel ones")
    other_bins = run.bins if run.bins != run.trained_bins else None
    outs = []
    for r in sweep:
        k = r.planner.config.get("k")
        out = Path(cfg.json) if cfg.json else evaluation.default_output(
            run.path, cfg, k, data, run.config["data"], bins=other_bins)
        if out.exists() and not cfg.force:  # checked before the work, not after it
            parser.error(f"{out} exists; pass --force to replace it or --json PATH to write "
                         "elsewhere")
        if out.is_dir():
            parser.error(f"--json {out} is a directory")
        outs.append(out)
    try:
        check_writable_dir(outs[0].parent)
    except OSError as e:
        parser.error(f"cannot write {outs[0]}: {e}")
    subset = ds if cfg.limit is None else Subset(ds, range(min(cfg.limit, len(ds))))
    loader = DataLoader(subset, batch_size=cfg.batch_size)
    docs = []
    try:
        with signals_as_interrupt():  # SIGTERM too: each JSON is committed only when complete
            for r, out in zip(sweep, outs):
                doc = evaluation.evaluate_run(cfg, r, data, loader, device)
                atomic_write_text(json.dumps(doc, indent=2) + "\n", out)
                docs.append(doc)
                print(evaluation.summary_line(doc, r), flush=True)
                print(f"wrote {out}", file=sys.stderr)
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM as config.Interrupted
        return report_interrupt(e, _written(docs, outs))
    except DatasetError as e:  # a corrupt chunk met mid-way: the message names file, split, index
        print(f"error: {e}; {_written(docs, outs)}", file=sys.stderr)
        return 1
    except OSError as e:  # a full disk: atomic_write_text leaves nothing under the final name
        print(f"error: {os_error_line(e)}; {_written(docs, outs)}", file=sys.stderr)
        return 1
    if len(docs) > 1:
        print(evaluation.sweep_table(docs))
    return 0


def _load(cfg: EvalConfig, device: Any, k: int | None) -> Any:
    """The run, its planner built for test-time `k` (and --bins, --tol)."""
    from arm_idp import runs

    overrides = {} if cfg.tol is None else {"tol": cfg.tol}
    run = runs.load_run(cfg.run, device, cfg.checkpoint, k=k, bins=cfg.bins, **overrides)
    if overrides and not run.planner.implicit:
        raise ValueError(f"--tol is the forward tolerance of an id- planner; {cfg.run} holds "
                         f"{run.planner.name!r}, which runs exactly K steps")
    return run


def _borrowed_mapper(cfg: EvalConfig, run: Any, device: Any) -> Any:
    """The mapper of the workspace run --mapper-from (its best.pt), for `run`'s planner: it
    must output the grids that planner plans."""
    from arm_idp import runs

    source = runs.load_run(cfg.mapper_from, device, "best")
    if source.mapper is None:
        raise runs.RunError(f"--mapper-from {cfg.mapper_from} is a C-space run: it has no mapper")
    if source.bins != run.bins:
        raise runs.RunError(f"--mapper-from {cfg.mapper_from} maps {source.bins}-bin C-spaces; "
                            f"{cfg.run} plans {run.bins}-bin grids here (--bins)")
    return source.mapper


def _written(docs: list[dict[str, Any]], outs: list[Path]) -> str:
    """What an interrupted sweep leaves: nothing, or the evaluations that finished."""
    if not docs:
        return "nothing written"
    return f"wrote {', '.join(str(o) for o in outs[:len(docs)])} (the other K: nothing)"


if __name__ == "__main__":
    raise SystemExit(main())
