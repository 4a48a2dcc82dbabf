"""Publishing: a finished run copied into the repository's results/ (`publish_run`), or a whole
experiment (its tables, figures and each cell's best run: `publish_experiment`). What a published
folder holds: docs/cli.md (`publish`)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any

from arm_idp import runs
from arm_idp.config import atomic_write_text, replace_when_done
from arm_idp.datafile.format import DatasetError, file_attrs, open_checked
from arm_idp.evaluation import upgraded
from arm_idp.lab import recipes
from arm_idp.lab.grid import (PROG, RECIPE_TABLE, RUNS_FOLDER, GridError,
                              experiment_file, load)
from arm_idp.lab.report import collect
from arm_idp.lab.scheduler import plan_jobs

DATA_FILE = "data.json"
# what a published run keeps (besides best.pt): every file a reader needs to re-check its numbers
PUBLISHED_FILES = (runs.CONFIG_FILE, "argv.txt", runs.METRICS_FILE, "test.json", "curves.png")
_TRAINING_STATE = ("optimizer", "rng")  # a published checkpoint plans, it does not resume
GEN_COMMAND = ("python", "-m", "arm_idp.gen")


class VerifyError(ValueError):
    """A folder, checkpoint or data file verify cannot work with (one-line message: exit 2)."""


def split_digests(path: str | os.PathLike, split: str) -> dict[str, str]:
    """SHA-256 of every array of `split` in a dataset file, by its name within the split."""
    out: dict[str, str] = {}
    with open_checked(path) as f:
        def add(name: str, obj: Any) -> None:
            if not hasattr(obj, "shape"):  # a group
                return
            values = obj[()]
            if getattr(values, "dtype", None) is not None and values.dtype.kind != "O":
                raw = values.tobytes()
            else:  # variable-length strings (MJCF): their bytes, not the object pointers
                items = values.ravel() if hasattr(values, "ravel") else [values]
                raw = b"\0".join(v if isinstance(v, bytes) else str(v).encode() for v in items)
            out[name] = hashlib.sha256(raw).hexdigest()
        f[split].visititems(add)
    return out


def evaluations(run_dir: Path) -> list[tuple[Path, dict[str, Any]]]:
    """(file, document) of a run's test.json and eval-*.json, in today's schema (`upgraded`)."""
    config = json.loads((run_dir / runs.CONFIG_FILE).read_text())
    paths = [run_dir / "test.json", *sorted(run_dir.glob("eval-*.json"))]
    return [(p, upgraded(json.loads(p.read_text()), config)) for p in paths]


def data_records(run_dir: str | os.PathLike) -> dict[str, Any]:
    """data.json of a run, what `verify` regenerates and checks: per data file read, its gen
    command, attributes and split digests (train and val too: a re-training saw the same scenes)."""
    run_dir = Path(run_dir)
    config = json.loads((run_dir / runs.CONFIG_FILE).read_text())
    splits: dict[str, set[str]] = {config["train"]["data"]: {"train", "val"}}
    for _, doc in evaluations(run_dir):
        splits.setdefault(doc["data"], set()).add(doc["split"])
    out = {}
    for data, names in sorted(splits.items()):
        with open_checked(data) as f:
            attrs = file_attrs(f)
        out[data] = {
            "command": attrs.get("command_line", ""),
            "attrs": {k: attrs.get(k) for k in ("format_version", "seed", "sizes", "bins",
                                                "label", "git_commit", "created")},
            "digests": {s: split_digests(data, s) for s in sorted(names)},
        }
    return out


def copy_file(src: Path, dst: Path) -> Path:
    """Copies `src` to `dst` atomically (a reader never sees half a file); returns `dst`."""
    with replace_when_done(dst) as tmp:
        tmp.write_bytes(src.read_bytes())
    return dst


def publish_run(run_dir: str | os.PathLike, dest: str | os.PathLike) -> list[Path]:
    """Copies a finished run into `dest` for results/ (no training state); returns its files."""
    run_dir, dest = Path(run_dir), Path(dest)
    runs.check_finished(run_dir)
    try:
        records = data_records(run_dir)
    except DatasetError as e:
        raise runs.RunError(f"{run_dir}: {e} (publish needs the data its numbers were measured on)"
                            ) from None
    ckpt = runs.read_checkpoint(run_dir / "best.pt")
    written = [dest / "best.pt"]
    runs.save_checkpoint({k: v for k, v in ckpt.items() if k not in _TRAINING_STATE}, written[0])
    written += [copy_file(run_dir / name, dest / name) for name in PUBLISHED_FILES
                if (run_dir / name).is_file() and name != "test.json"]
    for path, doc in evaluations(run_dir):  # one schema under results/, whatever wrote them
        atomic_write_text(json.dumps(doc, indent=2) + "\n", dest / path.name)
        written.append(dest / path.name)
    record = recipes.record_of(run_dir)
    if record is not None:  # the recipe and stage that made it
        written.append(copy_file(record, dest / recipes.RECIPE_FILE))
    atomic_write_text(json.dumps(records, indent=2) + "\n", dest / DATA_FILE)
    return [*written, dest / DATA_FILE]


_EXPERIMENT_FILES = ("grid.toml", "results.md", "results.csv", "runs.csv", "sweep.csv")


def publish_experiment(exp: Path, to: Path) -> list[Path]:
    """A finished experiment for results/: collect's tables and figures (made afresh), the grid
    file (a recipe: as recipe.toml), and each cell's best run by validation under TO/runs/NAME
    (`publish_run`; a recipe's cells are its runs)."""
    path = experiment_file(exp)
    grid = load(path, str(exp))
    trains, evals, _, failed = plan_jobs(grid, 1, False)
    if trains or evals:
        raise GridError(f"{exp}: {len(trains)} train and {len(evals)} evaluate jobs still to do "
                        f"(e.g. {(trains + evals)[0].name}): `{PROG} run {path}` first")
    if failed:
        print(f"note: {len(failed)} failed jobs stay out (the table counts them), e.g. "
              f"{failed[0][1]}", file=sys.stderr)
    with contextlib.redirect_stdout(sys.stderr):
        cells = collect(grid)
    written = [copy_file(exp / name, to / name) for name in _EXPERIMENT_FILES
               if (exp / name).is_file()]
    if grid.kind == "recipe":
        written.append(copy_file(path, to / RECIPE_TABLE))
    written += [copy_file(png, to / "figures" / png.name)
                for png in sorted((exp / "figures").glob("*.png"))]
    for name in (c["best_run"] for c in cells if c["best_run"]):
        written += publish_run(exp / name, to / RUNS_FOLDER / name)
    return written


def cmd_publish(run_dirs: list[str], to: Path) -> int:
    """Each run under TO/NAME (`publish_run`), or one experiment whole (`publish_experiment`)."""
    try:
        exps = [Path(d) for d in run_dirs if experiment_file(Path(d))]
        if exps and len(run_dirs) > 1:
            raise GridError(f"publish takes one experiment folder ({exps[0]}) or run "
                            "directories, not both")
        if exps:
            jobs = [(exps[0], to, publish_experiment)]
        else:
            for run_dir in run_dirs:  # every run is checked before any is copied
                runs.check_finished(run_dir)
            jobs = [(d, to / Path(d).name, publish_run) for d in run_dirs]
        for src, dest, publish in jobs:
            files = publish(src, dest)
            size = sum(f.stat().st_size for f in files)
            print(f"published {src} -> {dest} ({len(files)} files, {size / 1e6:.2f} MB)")
    except runs.RunError as e:
        raise GridError(str(e)) from None
    return 0
