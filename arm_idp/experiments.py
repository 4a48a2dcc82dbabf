"""Experiment grids and recipes: one TOML file expands into ordinary `train` runs; `collect` makes
the table; `publish`, `verify` and `table` serve results/ (the library: arm_idp.lab).

    python -m arm_idp.experiments run experiments/cpu.toml --jobs 2     # into runs/cpu/
    python -m arm_idp.experiments run recipes/cspace-36.toml --jobs 2   # a recipe's stages in order
    python -m arm_idp.experiments run experiments/paper.toml --print-commands > commands.txt
    python -m arm_idp.experiments collect runs/cpu                       # results.md, figures/
    python -m arm_idp.experiments publish runs/cpu --to results/cpu      # tables + best runs
    python -m arm_idp.experiments verify results/                        # re-check them all
    python -m arm_idp.experiments table results/ --readme README.md --docs docs/results.md

Each run is trained by `python -m arm_idp.train` in a process of its own (log: EXP/logs/); `run`
again skips a finished run, resumes an interrupted one and reports a failed one (retried with
--retry-failed). Grid and recipe files: docs/experiments.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from arm_idp.config import OneLineParser, os_error_line
from arm_idp.lab.grid import PROG, GridError, experiment_file, load
from arm_idp.lab.publish import VerifyError, cmd_publish
from arm_idp.lab.report import cmd_collect
from arm_idp.lab.scheduler import cmd_run
from arm_idp.lab.tables import cmd_table
from arm_idp.lab.verify import verify


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog=PROG, description=__doc__.split("\n")[0], epilog=__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    run = sub.add_parser("run", help="train (and evaluate) every run of a grid")
    run.add_argument("grid", help="grid file (TOML), e.g. experiments/cpu.toml")
    run.add_argument("--out", help="experiment folder (default: the grid's out, else runs/STEM)")
    run.add_argument("--seeds", type=int, nargs="+",
                     help="run these seeds instead of the file's (e.g. --seeds 1 2)")
    run.add_argument("--jobs", type=int, default=1, help="runs at a time (default: 1)")
    run.add_argument("--threads", type=int, default=1, help="threads per run (default: 1)")
    run.add_argument("--print-commands", action="store_true",
                     help="print one train / evaluate command per line instead of running them")
    run.add_argument("--retry-failed", action="store_true", help="run failed runs again")
    run.add_argument("--heartbeat", type=float, default=300.0,
                     help="seconds between progress lines of the running runs (0: none)")
    pub = sub.add_parser("publish", help="copy finished runs into results/ (weights only)")
    pub.add_argument("runs", nargs="+",
                     help="finished run directories, or one experiment folder (its grid.toml, "
                          "or its one recipe): its tables, figures and each cell's best run "
                          "(a recipe's: every run)")
    pub.add_argument("--to", required=True,
                     help="folder that receives one folder per run (an experiment: the tables "
                          "and runs/NAME), e.g. results/fixed-point or results/cpu")
    ver = sub.add_parser("verify", help="re-check published results: regenerate their data, "
                                        "re-evaluate every checkpoint, compare each number")
    ver.add_argument("folder", nargs="+",
                     help="published results, e.g. results/ (every run under each folder)")
    ver.add_argument("--data-dir", default="data/verify",
                     help="where regenerated data files go (default: data/verify)")
    ver.add_argument("--jobs", type=int, default=2, help="evaluations at a time (default: 2)")
    ver.add_argument("--threads", type=int, default=1, help="threads per evaluation (default: 1)")
    ver.add_argument("--record", action="store_true",
                     help="write a number that moved into its JSON (with the commit) instead of "
                          "failing: after a change that moves numbers on purpose")
    tab = sub.add_parser("table", help="the README's results tables from published results")
    tab.add_argument("folder", help="published results holding headline.toml, e.g. results/")
    tab.add_argument("--readme", help="write it between the markers of this file (README.md)")
    tab.add_argument("--docs", help="write the per-target tables (FOLDER/targets.toml) between "
                                    "the markers of this file (docs/results.md)")
    col = sub.add_parser("collect", help="results table (Markdown, CSV) and figures")
    col.add_argument("exp", help="experiment folder (holds the grid.toml that `run` wrote, or "
                                 "the one recipe it ran under recipes/)")
    col.add_argument("--grid", help="grid or recipe file (default: EXP/grid.toml, else "
                                    "EXP/recipes/*.toml when it holds one)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in ("run", "verify") and (args.jobs < 1 or args.threads < 1):
        parser.error("--jobs and --threads must be >= 1")
    try:
        if args.command == "run":
            return cmd_run(load(args.grid, args.out, args.seeds), args)
        if args.command == "publish":
            return cmd_publish(args.runs, Path(args.to))
        if args.command == "table":
            return cmd_table(Path(args.folder), args.readme, args.docs)
        if args.command == "verify":
            return verify([Path(f) for f in args.folder], Path(args.data_dir), args.jobs,
                          args.threads, args.record)
        grid_path = Path(args.grid) if args.grid else experiment_file(Path(args.exp))
        if grid_path is None or not grid_path.is_file():
            parser.error(f"{grid_path or Path(args.exp) / 'grid.toml'} does not exist (run the "
                         "grid first, or pass --grid)")
        return cmd_collect(load(grid_path, args.exp))
    except (GridError, VerifyError) as e:  # one line, exit 2
        parser.error(str(e))
    except OSError as e:  # an unwritable experiment folder, a full disk
        print(f"{PROG}: error: {os_error_line(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
