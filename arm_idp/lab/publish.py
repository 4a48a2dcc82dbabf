"""Publishing: a finished run copied into the repository's results/ (`publish_run`), or a whole
experiment (its tables, figures and each cell's best run: `publish_experiment`).

A published run is a folder with `best.pt` (weights and configs, no optimizer or RNG state: it
evaluates, replays and serves --init-planner; it does not resume), config.json, argv.txt,
metrics.jsonl, test.json, curves.png, every eval-*.json, and data.json: per data file its numbers
were measured on, the gen command that made it, its attributes and a SHA-256 of every array of
each split they read.
"""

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
from arm_idp.evaluation import upgraded
from arm_idp.lab import recipes
from arm_idp.lab.grid import PROG, RUNS_FOLDER, GridError, load_grid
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
    from arm_idp.datafile.format import open_checked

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
    """(file, document) of test.json and every eval-*.json of a run, each in today's schema
    (`evaluation.upgraded`: a document written by an older version reads the same)."""
    config = json.loads((run_dir / runs.CONFIG_FILE).read_text())
    paths = [run_dir / "test.json", *sorted(run_dir.glob("eval-*.json"))]
    return [(p, upgraded(json.loads(p.read_text()), config)) for p in paths]


def data_records(run_dir: str | os.PathLike) -> dict[str, Any]:
    """data.json of a run: per data file its training or evaluations read, the gen command,
    attributes and the digests of the splits they read (what `verify` regenerates and checks).
    The training file's train and val splits are among them, so that a re-training can show it
    saw the same scenes."""
    from arm_idp.datafile.format import file_attrs, open_checked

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
    """Copies a finished run into `dest` for the repository's results/: best.pt without the
    optimizer and RNG state, PUBLISHED_FILES, every eval-*.json, data.json (`data_records`) and,
    for a run a recipe made, its record as recipe.json (`recipes.record_of`).

    Returns:
        The files written, each written atomically.

    Raises:
        RunError: not a finished run (`runs.check_finished`), or a data file it names is gone.
    """
    from arm_idp.datafile.format import DatasetError

    run_dir, dest = Path(run_dir), Path(dest)
    runs.check_finished(run_dir)
    try:
        records = data_records(run_dir)
    except DatasetError as e:
        raise runs.RunError(f"{run_dir}: {e} (publish needs the data its numbers were measured on)"
                            ) from None
    ckpt = runs.read_checkpoint(run_dir / "best.pt")
    dest.mkdir(parents=True, exist_ok=True)
    written = [dest / "best.pt"]
    runs.save_checkpoint({k: v for k, v in ckpt.items() if k not in _TRAINING_STATE}, written[0])
    names = [n for n in PUBLISHED_FILES if (run_dir / n).is_file() and n != "test.json"]
    written += [copy_file(run_dir / name, dest / name) for name in names]
    for path, doc in evaluations(run_dir):  # one schema under results/, whatever wrote them
        atomic_write_text(json.dumps(doc, indent=2) + "\n", dest / path.name)
        written.append(dest / path.name)
    record = recipes.record_of(run_dir)
    if record is not None:  # the recipe and stage that made it
        written.append(copy_file(record, dest / recipes.RECIPE_FILE))
    with replace_when_done(dest / DATA_FILE) as tmp:
        tmp.write_text(json.dumps(records, indent=2) + "\n")
    return [*written, dest / DATA_FILE]


_EXPERIMENT_FILES = ("grid.toml", "results.md", "results.csv", "runs.csv", "sweep.csv")


def publish_experiment(exp: Path, to: Path) -> list[Path]:
    """A finished experiment for results/: collect's tables and figures (made afresh), the grid
    file, and each cell's best run by validation under TO/runs/NAME (`published.publish_run`).

    Raises:
        GridError: a run or an evaluation of the grid is still to do (`run` it first), or one
            was trained with other flags than its grid.toml gives.
    """
    grid = load_grid(exp / "grid.toml", str(exp))
    trains, evals, _, failed = plan_jobs(grid, 1, False)
    if trains or evals:
        todo = [j.name for j in trains + evals]
        raise GridError(f"{exp}: {len(trains)} train and {len(evals)} evaluate jobs still to do "
                        f"(e.g. {todo[0]}): `{PROG} run {exp / 'grid.toml'}` first")
    if failed:
        print(f"note: {len(failed)} failed jobs stay out (the table counts them), e.g. "
              f"{failed[0][1]}", file=sys.stderr)
    with contextlib.redirect_stdout(sys.stderr):
        cells = collect(grid)
    (to / "figures").mkdir(parents=True, exist_ok=True)
    written = [copy_file(exp / name, to / name) for name in _EXPERIMENT_FILES
               if (exp / name).is_file()]
    written += [copy_file(png, to / "figures" / png.name)
                for png in sorted((exp / "figures").glob("*.png"))]
    for name in (c["best_run"] for c in cells if c["best_run"]):
        written += publish_run(exp / name, to / RUNS_FOLDER / name)
    return written


def cmd_publish(run_dirs: list[str], to: Path) -> int:
    """Each run's weights (no optimizer state) and records under TO/NAME (`publish_run`); an
    experiment folder (its grid.toml) is published whole (`publish_experiment`)."""
    try:
        exps = [Path(d) for d in run_dirs if (Path(d) / "grid.toml").is_file()]
        if exps:
            if len(run_dirs) > 1:
                raise GridError(f"publish takes one experiment folder ({exps[0]}) or run "
                                "directories, not both")
            files = publish_experiment(exps[0], to)
            size = sum(f.stat().st_size for f in files)
            print(f"published {exps[0]} -> {to} ({len(files)} files, {size / 1e6:.2f} MB)")
            return 0
        for run_dir in run_dirs:  # every run is checked before any is copied
            runs.check_finished(run_dir)
        for run_dir in run_dirs:
            files = publish_run(run_dir, to / Path(run_dir).name)
            size = sum(f.stat().st_size for f in files)
            print(f"published {run_dir} -> {to / Path(run_dir).name} ({len(files)} files, "
                  f"{size / 1e6:.2f} MB)")
    except runs.RunError as e:
        raise GridError(str(e)) from None
    return 0
