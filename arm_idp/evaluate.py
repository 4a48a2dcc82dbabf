"""Evaluate a trained run: %success, %optimal, single-episode success (and mapper IoU) on a split.

    python -m arm_idp.evaluate --run runs/id-vin-n18-s0-20260101-120000
    python -m arm_idp.evaluate --run runs/NAME --split val --k 80        # test-time K differs
    python -m arm_idp.evaluate --run runs/NAME --k 60 120 240            # a K sweep: one JSON each
    python -m arm_idp.evaluate --run runs/NAME --bins 36                 # an 18-bin planner, K x 2
    python -m arm_idp.evaluate --run runs/NAME --executed 200            # + MuJoCo executed success
    python -m arm_idp.evaluate --run runs/NAME --policy bfs --executed 200   # mapper + BFS baseline

Metrics are always measured on the true C-space; a run with a mapper plans from the image (and
also reports `oracle_*`, the planner on the true C-space, and the mapper's accuracy and IoU of
occupied cells, pooled over the split and averaged per scene). `--policy bfs` replaces the
planner by the classical baseline: the mapper's probabilities thresholded at 0.5, the BFS expert
on that map, its greedy path followed (a run with a mapper only). The grid size is the run's, or
--bins M for a C-space run: the planners are fully convolutional on the torus, so the same weights
plan M-bin grids, with K scaled by M / trained bins unless --k is given (docs/spec.md §7). An implicit
planner is judged at its fixed point: each evaluation reports the share of samples whose forward
solve met its tolerance within K (`fwd_converged`) and the mean iterations (`fwd_iters`); a K
sweep prints them per K. The result is printed (in %) and written as JSON (fractions), by default
to RUN/eval-{split}-{checkpoint}-{k{K} or bfs}[-tol{T}][-n{M}][-data-{stem}][-limit{N}]
[-executed{N}[-dynamic]].json, so that evaluations with another policy, K, resolution, data, fewer
scenes or with execution do not replace each other; an existing file is only replaced with
--force. Ctrl-C or SIGTERM stops with one line (exit 130 / 143) and writes nothing more: each
JSON is written whole when its evaluation ends (a sweep keeps the K it finished).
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
    atomic_write_text,
    check_writable_dir,
    dataclass_from_args,
    default_threads,
    os_error_line,
    report_interrupt,
    resolve_device,
    set_threads,
    show_progress,
    signals_as_interrupt,
)
from arm_idp.dataset import SPLITS, DatasetError
from arm_idp.evaluation import POLICIES
from arm_idp.world.expert import MIN_BINS


@dataclass(frozen=True)
class EvalConfig:
    """Flags of `python -m arm_idp.evaluate`."""

    run: str | None = field(
        default=None, metadata={"help": "run directory (arm_idp.train --out)", "required": True}
    )
    split: str = field(default="test", metadata={"help": f"one of {list(SPLITS)}"})
    k: tuple[int, ...] = field(
        default=(),
        metadata={
            "help": "test-time K, forward iterations; several values sweep K, one JSON each "
            "(default: the trained K, scaled by --bins / trained bins)"
        },
    )
    bins: int | None = field(
        default=None,
        metadata={
            "help": "plan these n-bin grids of --data with a C-space run trained at another "
            "resolution (default: the run's)"
        },
    )
    tol: float | None = field(
        default=None,
        metadata={"help": "forward tolerance of an id- planner (default: the trained one; 0: "
                          "exactly K iterations)"},
    )
    checkpoint: str = field(default="best", metadata={"help": "best or last"})
    policy: str = field(
        default="planner",
        metadata={
            "help": f"one of {list(POLICIES)}: the trained planner, or BFS on the mapper's map "
            "thresholded at 0.5 (runs with a mapper)"
        },
    )
    data: str | None = field(default=None, metadata={"help": "dataset file (default: the run's)"})
    device: str = field(default="auto", metadata={"help": "auto, cpu, cuda"})
    batch_size: int = field(default=64, metadata={"help": "evaluation batch size"})
    limit: int | None = field(
        default=None, metadata={"help": "only the first N samples of the split (default: all)"}
    )
    executed: int = field(
        default=0,
        metadata={"help": "also execute the first N plans in MuJoCo (0: off)"},
    )
    dynamic: bool = field(
        default=False, metadata={"help": "executed success with mj_step dynamics"}
    )
    json: str | None = field(
        default=None,
        metadata={"help": "output JSON path (default: RUN/eval-...json, named by the flags)"},
    )
    force: bool = field(default=False, metadata={"help": "replace an existing output JSON"})
    no_progress: bool = field(default=False, metadata={"help": "no progress bar"})
    threads: int | None = field(
        default=None,
        metadata={
            "help": "torch intra-op threads of this process (default: half the usable cores, "
            f"at least 1; here {default_threads()})"
        },
    )


_SWITCHES = ("dynamic", "force", "no_progress")


def _field_help(name: str) -> str:
    return next(f.metadata["help"] for f in fields(EvalConfig) if f.name == name)


def _parse(argv: list[str] | None) -> tuple[argparse.ArgumentParser, EvalConfig]:
    parser = OneLineParser(
        prog="python -m arm_idp.evaluate",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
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
    bad_k = [k for k in cfg.k if k < 1]
    if bad_k:
        parser.error(f"--k must be >= 1, got {bad_k[0]}")
    if len(set(cfg.k)) != len(cfg.k):
        parser.error(f"--k {' '.join(map(str, cfg.k))}: a value repeats")
    if cfg.json is not None and len(cfg.k) > 1:
        parser.error("--json names one file; several --k values write one RUN/eval-...json each")
    if cfg.bins is not None and cfg.bins < MIN_BINS:
        parser.error(f"--bins must be an integer >= {MIN_BINS}, got {cfg.bins}")
    if cfg.tol is not None and not cfg.tol >= 0:
        parser.error(f"--tol must be >= 0, got {cfg.tol}")
    if cfg.policy not in POLICIES:
        parser.error(f"unknown policy {cfg.policy!r}; choose from {list(POLICIES)}")
    for flag, value in (("--k", cfg.k), ("--tol", cfg.tol)):
        if cfg.policy == "bfs" and value not in ((), None):  # a flag that would change nothing
            parser.error(f"{flag} sets the planner's iterations; --policy bfs does not use the "
                         "planner")
    if cfg.batch_size < 1 or (cfg.limit is not None and cfg.limit < 1) or cfg.executed < 0:
        parser.error("--batch-size and --limit must be >= 1, --executed >= 0")
    if cfg.threads is not None and cfg.threads < 1:
        parser.error(f"--threads must be >= 1, got {cfg.threads}")
    if cfg.dynamic and not cfg.executed:
        parser.error("--dynamic needs --executed N (it chooses how the plans are executed)")
    return parser, cfg


def default_output(run_path: Path, cfg: Any, k: int | None, data: str, run_data: str,
                   bins: int | None = None) -> Path:
    """RUN/eval-{split}-{checkpoint}-{k{K} or policy}[-tol{T}][-n{bins}][-data-{stem}]
    [-limit{N}][-executed{N}[-dynamic]].json.

    Every flag that changes the result is in the name, so one evaluation never silently takes
    another's file (the data file by its stem, when it is not the run's own; `bins` when the
    planner plans another resolution than it was trained at, else None; the tolerance when
    --tol overrides the trained one). A policy other than the planner takes K's place: the
    planner's K does not change its result.
    """
    chooser = f"k{k}" if cfg.policy == "planner" else cfg.policy
    name = f"eval-{cfg.split}-{cfg.checkpoint}-{chooser}"
    if getattr(cfg, "tol", None) is not None:
        name += f"-tol{cfg.tol:g}"
    if bins is not None:
        name += f"-n{bins}"
    if Path(data).resolve() != Path(run_data).resolve():
        name += f"-data-{Path(data).stem}"
    if cfg.limit is not None:
        name += f"-limit{cfg.limit}"
    if cfg.executed:
        name += f"-executed{cfg.executed}" + ("-dynamic" if cfg.dynamic else "")
    return run_path / f"{name}.json"


def executed_success(
    run: Any, data: str, split: str, count: int, dynamic: bool, device: str, progress: bool = False,
    policy: str = "planner",
) -> dict[str, Any]:
    """MuJoCo executed success (docs/spec.md §4) of the run's first `count` plans on `split`, planned by
    `policy` (one of evaluation.POLICIES)."""
    from arm_idp import motion  # local: mujoco is only needed with --executed

    return motion.evaluate_executed(
        data, split, run.bins, count=count, run=run, dynamic=dynamic, device=device,
        progress=progress, run_policy=policy,
    )


def main(argv: list[str] | None = None) -> int:
    parser, cfg = _parse(argv)
    from torch.utils.data import DataLoader, Subset
    from tqdm import tqdm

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
    if cfg.policy == "bfs" and run.mapper is None:
        parser.error(
            f"--policy bfs plans on a mapper's C-space and {cfg.run} has no mapper (a C-space "
            "run: BFS on the true C-space is the expert itself)"
        )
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
        parser.error(
            f"the run's mapper takes {run.mapper.config['image_size']}-pixel images, {data} holds "
            f"{ds.attrs['image_size']}-pixel ones"
        )
    other_bins = run.bins if run.bins != run.trained_bins else None
    outs = []
    for r in sweep:
        k = r.planner.config.get("k")
        out = Path(cfg.json) if cfg.json else default_output(
            run.path, cfg, k, data, run.config["data"], bins=other_bins
        )
        if out.exists() and not cfg.force:  # checked before the work, not after it
            parser.error(
                f"{out} exists; pass --force to replace it or --json PATH to write elsewhere"
            )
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
                doc = _evaluate(cfg, r, data, subset, loader, device, r.planner.config.get("k"),
                                tqdm)
                atomic_write_text(json.dumps(doc, indent=2) + "\n", out)
                docs.append(doc)
                _report(cfg, r, subset, doc, out)
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM as config.Interrupted
        return report_interrupt(e, _written(docs, outs))
    except DatasetError as e:  # a corrupt chunk met mid-way: the message names file, split, index
        print(f"error: {e}; {_written(docs, outs)}", file=sys.stderr)
        return 1
    except OSError as e:  # a full disk: atomic_write_text leaves nothing under the final name
        print(f"error: {os_error_line(e)}; {_written(docs, outs)}", file=sys.stderr)
        return 1
    if len(docs) > 1:
        print(sweep_table(docs))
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


def _written(docs: list[dict[str, Any]], outs: list[Path]) -> str:
    """What an interrupted sweep leaves: nothing, or the evaluations that finished."""
    if not docs:
        return "nothing written"
    return f"wrote {', '.join(str(o) for o in outs[:len(docs)])} (the other K: nothing)"


def _report(cfg: EvalConfig, run: Any, subset: Any, doc: dict[str, Any], out: Path) -> None:
    """The one line per evaluation (stdout) and the file it went to (stderr)."""
    from arm_idp import evaluation

    k = doc["k"]
    who = (
        f"{run.planner.name} n{run.bins} K={k}" if cfg.policy == "planner"
        else f"{run.mapper.name} mapper + BFS n{run.bins}"
    )
    if run.bins != run.trained_bins:
        who += f" (trained at n{run.trained_bins}, K={doc['trained_k']})"
    line = f"{who} {cfg.split} ({len(subset)} scenes): {evaluation.result_text(doc)}"
    if doc.get("fwd_converged") is not None:
        line += (f" | forward solve met tol {doc['tol']:g} in {doc['fwd_converged']:.2%} of "
                 f"samples, {doc['fwd_iters']:.1f} iterations")
    if doc.get("oracle_success") is not None:
        line += f" | true C-space success {doc['oracle_success']:.2%}"
    if "executed" in doc:
        ex, nan = doc["executed"], float("nan")
        line += (
            f" | executed {ex.get('executed_success', nan):.2%} (failed with contact "
            f"{ex.get('contact', nan):.2%}, missed the goal without contact "
            f"{ex.get('missed_goal', nan):.2%})"
        )
    print(line, flush=True)
    print(f"wrote {out}", file=sys.stderr)


def sweep_table(docs: list[dict[str, Any]]) -> str:
    """A Markdown table of a K sweep: per K %success, %optimal, the share of samples whose
    forward solve met the tolerance, and the mean forward iterations (docs/spec.md §7's judgement of an
    implicit planner: at its fixed point the rows agree)."""

    def pct(x: float | None) -> str:
        return "—" if x is None else f"{100 * x:.2f}"

    rows = ["| K | %success | %optimal | met tol | fwd iterations |", "|---|---|---|---|---|"]
    for d in docs:
        iters = "—" if d.get("fwd_iters") is None else f"{d['fwd_iters']:.1f}"
        rows.append(f"| {d['k']} | {pct(d['success'])} | {pct(d['optimal'])} | "
                    f"{pct(d.get('fwd_converged'))} | {iters} |")
    return "\n".join(rows)


def _evaluate(
    cfg: Any, run: Any, data: str, subset: Any, loader: Any, device: Any, k: int | None, tqdm: Any
) -> dict[str, Any]:
    """The metrics document: loader metrics, then (with --executed) MuJoCo execution."""
    from arm_idp import evaluation

    t0 = time.perf_counter()
    with tqdm(
        total=len(loader), desc=f"evaluate {cfg.split}", unit="batch", leave=False,
        disable=not show_progress(not cfg.no_progress), dynamic_ncols=True,
    ) as bar:
        metrics = evaluation.evaluate_loader(
            run.planner, run.mapper, loader, device, oracle=run.mapper is not None, progress=bar,
            policy=cfg.policy,
        )
    doc = evaluation.document(run, metrics, data=data, split=cfg.split, samples=len(subset),
                              seconds=time.perf_counter() - t0, checkpoint=cfg.checkpoint,
                              policy=cfg.policy, limit=cfg.limit)
    if cfg.executed:
        t1 = time.perf_counter()
        doc["executed"] = executed_success(
            run, data, cfg.split, cfg.executed, cfg.dynamic, str(device),
            progress=not cfg.no_progress, policy=cfg.policy,
        )
        doc["executed"]["seconds"] = time.perf_counter() - t1
        doc["executed_dynamic"] = cfg.dynamic
    return doc


if __name__ == "__main__":
    raise SystemExit(main())
