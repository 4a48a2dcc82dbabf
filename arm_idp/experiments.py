"""Experiment grids: one TOML file expands into ordinary `train` runs; `collect` makes the table.

    python -m arm_idp.experiments run experiments/cpu.toml --jobs 2     # into runs/cpu/
    python -m arm_idp.experiments run experiments/paper.toml --print-commands > commands.txt
    python -m arm_idp.experiments collect runs/cpu                       # results.md, figures/
    python -m arm_idp.experiments publish runs/cpu --to results/cpu      # tables + best runs
    python -m arm_idp.experiments verify results/                        # re-check them all
    python -m arm_idp.experiments table results/ --readme README.md      # the README's table

A grid is planners x tasks x bins x K x seeds x label modes (the top-level lists, each
[task.NAME]'s bins, [data] LABEL = FILE), plus train flags by table, a later one winning:
[train] (every run), [bins.N], [task.NAME], [family.NAME] (vin: vin and id-vin), [planner.NAME];
planner_opt and mapper_opt are tables merged key by key. Each point is a run directory
EXP/{task}-{bins}[-{label}]-{planner}-k{K}-s{seed} (EXP: --out, else the grid's out, else
runs/STEM) trained by `python -m arm_idp.train` in a process of its own (log: EXP/logs/). `run`
again skips a finished run, resumes an interrupted one (its last.pt) and reports a failed one
(EXP/logs/NAME.train.log.failed), retried only with --retry-failed. Then, with [evaluate]
executed = N, the best run of each table cell (by validation %success) is executed in MuJoCo on
the first N test scenes (`python -m arm_idp.evaluate`), once all the cell's runs are finished or
failed. A cell is a task and planner, over seeds and K (average_k = true, the paper's) or per K.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import difflib
import fcntl
import itertools
import json
import os
import shlex
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from arm_idp import runs
from arm_idp.config import (
    Interrupted,
    OneLineParser,
    atomic_write_text,
    os_error_line,
    raise_if_interrupted,
    replace_when_done,
    signals_as_interrupt,
)
from arm_idp.world.expert import MIN_BINS

_PROG = "python -m arm_idp.experiments"
_TOP_KEYS = ("out", "planners", "k", "seeds", "labels", "average_k", "data", "train", "bins",
             "task", "family", "planner", "evaluate")
_RESERVED = ("data", "bins", "planner", "k", "seed", "out", "threads")  # set by the grid itself
_OPT_KEYS = ("planner_opt", "mapper_opt")  # KEY=VALUE lists, written as TOML tables
_DEFAULT_LABEL = "swept"  # the one label mode a run name does not spell out
_INTERRUPTED = (130, 143, -signal.SIGINT, -signal.SIGTERM)  # train stopped by a signal
_POLL_S = 0.1
_DIVERGED = 0.2  # the paper marks a cell with any run below 20 % success
_STATUS = {"partial": "incomplete", "stale": "incomplete", "new": "missing"}  # collect's words


class GridError(ValueError):
    """A grid file that cannot be run as written (one-line message)."""


# ------------------------------------------------------------------------------------------ grid
@dataclass(frozen=True)
class RunSpec:
    """One grid point: a `train` run and its coordinates."""

    name: str
    task: str
    bins: int
    label: str
    planner: str
    k: int
    seed: int
    argv: tuple[str, ...]  # train's flags, --out included
    out: Path
    data: str
    total_epochs: int
    config: Any = field(default=None, compare=False)  # the TrainConfig train will see
    after: tuple[str, ...] = ()  # a recipe's: the runs (names) this one starts from

    @property
    def family(self) -> str:
        return self.planner.removeprefix("id-")

    @property
    def form(self) -> str:
        return "IDP" if self.planner.startswith("id-") else "ADP"

    @property
    def has_mapper(self) -> bool:
        return "--mapper" in self.argv


@dataclass(frozen=True)
class Grid:
    path: Path
    text: str
    out: Path
    runs: tuple[RunSpec, ...]
    average_k: bool
    executed: int
    dynamic: bool
    k_scale: tuple[int, ...] = ()  # test-time K sweep of each cell's best run, x its K
    eval_bins: tuple[int, ...] = ()  # other resolutions its best C-space runs also plan
    kind: str = "grid"  # or "recipe" (`recipes.load_recipe`)
    final: tuple[str, ...] = ()  # a recipe's: the runs evaluated (each seed's last stage)
    records: dict = field(default_factory=dict, compare=False)  # a recipe's, by run name

    def cell(self, spec: RunSpec) -> tuple:
        """The table row a run belongs to (K too unless the grid averages over K)."""
        key = (spec.task, spec.bins, spec.label, spec.planner)
        return key if self.average_k else (*key, spec.k)

    def evaluated(self, pending: set[str] = frozenset()) -> list[RunSpec]:
        """The runs [evaluate] evaluates: a recipe's last stages once they have a result or are
        `pending` (to be trained first), a grid's best run of each cell (once all the cell's
        runs are done)."""
        if self.kind == "recipe":
            return [s for s in self.runs if s.name in self.final
                    and (s.name in pending or run_state(s) in _DONE)]
        cells: dict[tuple, list[RunSpec]] = {}
        for spec in self.runs:
            cells.setdefault(self.cell(spec), []).append(spec)
        return [b for b in map(_best, cells.values()) if b is not None]


def _table(doc: dict, key: str, where: str) -> dict:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise GridError(f"{where}: {key} must be a table")
    return value


def _list(doc: dict, key: str, kind: type, where: str, default: list | None = None) -> list:
    value = doc.get(key, default)
    if not isinstance(value, list) or not value or not all(
            isinstance(v, kind) and not isinstance(v, bool) for v in value) \
            or len(set(value)) != len(value):
        raise GridError(f"{where}: {key} must be a non-empty list of distinct {kind.__name__}s, "
                        f"got {value!r}")
    return value


def _flags(table: dict, where: str, fields: list[str], skip: tuple[str, ...] = (),
           reserved: tuple[str, ...] = _RESERVED) -> dict:
    """A table of train flags (TrainConfig's field names); planner_opt / mapper_opt as tables."""
    out = {}
    for key, value in table.items():
        name = key.replace("-", "_")
        if name in skip:
            continue
        if name in reserved:
            raise GridError(f"{where}: {key} is set by the grid itself (planners, k, seeds, "
                            "[data], [task.NAME] bins), not in a flag table")
        if name not in fields:
            hint = difflib.get_close_matches(name, fields, n=1)
            raise GridError(f"{where}: unknown train flag {key!r}"
                            + (f" (did you mean {hint[0]!r}?)" if hint else ""))
        if name in _OPT_KEYS and not isinstance(value, dict):
            raise GridError(f"{where}: {key} must be a table, e.g. {key} = {{ contract = false }}")
        out[name] = value
    return out


def _argv(*tables: dict) -> list[str]:
    """Train's flags from flag tables, later tables winning (options merged key by key)."""
    merged: dict[str, Any] = {}
    for table in tables:
        for key, value in table.items():
            merged[key] = {**merged.get(key, {}), **value} if key in _OPT_KEYS else value
    argv = []
    for key, value in merged.items():
        if key in _OPT_KEYS:  # KEY=VALUE with JSON values, as train parses them
            value = [f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in value.items()]
        values = value if isinstance(value, list) else [value]
        if values:
            argv += ["--" + key.replace("_", "-"), *map(str, values)]
    return argv


def _train_config(argv: list[str]) -> Any:
    """TrainConfig of train's command line, parsed by train's own parser (what the run will see);
    its one-line complaint becomes a GridError."""
    from arm_idp import train
    from arm_idp.config import dataclass_from_args
    from arm_idp.learn import TrainConfig

    def error(message: str) -> None:
        raise GridError(message)

    parser = train.build_parser()
    parser.error = error  # type: ignore[method-assign]
    try:
        return dataclass_from_args(TrainConfig, parser.parse_args(argv))
    except (TypeError, ValueError) as e:
        raise GridError(str(e)) from None


def _evaluate_table(ev: dict, where: str) -> tuple[int, bool, tuple[int, ...], tuple[int, ...]]:
    """(executed, dynamic, k_scale, bins) of an [evaluate] table."""
    executed, dynamic = ev.get("executed", 0), ev.get("dynamic", False)
    if set(ev) - {"executed", "dynamic", "k_scale", "bins"} or type(executed) is not int \
            or executed < 0 or not isinstance(dynamic, bool):
        raise GridError(f"{where}: [evaluate] takes executed = N >= 0, dynamic = true/false, "
                        "k_scale = [1, 2, 4] and bins = [36, 72]")
    k_scale, eval_bins = ([] if key not in ev else _list(ev, key, int, f"{where} [evaluate]")
                          for key in ("k_scale", "bins"))
    for key, values, low in (("k_scale", k_scale, 1), ("bins", eval_bins, MIN_BINS)):
        if any(v < low for v in values):
            raise GridError(f"{where}: [evaluate] {key} must be integers >= {low}, got {values}")
    if eval_bins and not k_scale:
        k_scale = [1]  # each other resolution at its scaled K
    return executed, dynamic, tuple(k_scale), tuple(eval_bins)


def check_run_config(cfg: Any, data: str, checked: set) -> None:
    """Builds the planner (and mapper) a run's config asks for, as train would, each config once
    (`checked` holds those seen): a refused option fails here, before any training."""
    from arm_idp.learn import check_planner, mapper_kwargs, planner_kwargs
    from arm_idp.nets.mapper import build_mapper, config_cls
    from arm_idp.nets.planners import PLANNERS, build_planner

    key = json.dumps([cfg.planner, cfg.bins, planner_kwargs(cfg)], sort_keys=True)
    if cfg.planner in PLANNERS and key not in checked:
        check_planner(cfg, build_planner(cfg.planner, cfg.bins, **planner_kwargs(cfg)))
        checked.add(key)
    key = json.dumps([cfg.mapper, cfg.bins, cfg.mapper_opt, data])
    if cfg.mapper and key not in checked:
        try:
            build_mapper(name=cfg.mapper, bins=cfg.bins, **mapper_kwargs(cfg, _image_attrs(data)))
        except (TypeError, ValueError) as e:  # a typo'd key: every run would fail
            keys = [f.name for f in dataclasses.fields(config_cls(cfg.mapper))]
            raise GridError(f"mapper_opt of the {cfg.mapper} mapper: {e} (its keys: "
                            f"{', '.join(keys)})") from None
        checked.add(key)


def load_grid(path: str | os.PathLike, out: str | None = None, seeds: list[int] | None = None
              ) -> Grid:
    """Reads and expands a grid file; every run's flags are checked as `train` checks them.

    Raises:
        GridError: bad TOML, an unknown key or flag, a wrong type or value, an unknown planner or
            an option a planner refuses (e.g. contract = false for an id- planner).
    """
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    from arm_idp.learn import TrainConfig
    from arm_idp.nets.planners import PLANNERS

    path, where = Path(path), str(path)
    try:
        text = path.read_text()
        doc = tomllib.loads(text)
    except OSError as e:
        raise GridError(f"cannot read grid {path}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise GridError(f"{where}: not valid TOML: {e}") from None
    unknown = sorted(set(doc) - set(_TOP_KEYS))
    if unknown:
        raise GridError(f"{where}: unknown key(s) {unknown}; a grid holds {list(_TOP_KEYS)}")
    fields = [f.name for f in dataclasses.fields(TrainConfig)]
    planners = _list(doc, "planners", str, where)
    bad = [p for p in planners if p not in PLANNERS]
    if bad:
        raise GridError(f"{where}: unknown planner {bad[0]!r}; choose from {sorted(PLANNERS)}")
    ks, seeds = _list(doc, "k", int, where), seeds or _list(doc, "seeds", int, where)
    labels, data = _list(doc, "labels", str, where, [_DEFAULT_LABEL]), _table(doc, "data", where)
    for label in labels:
        if not isinstance(data.get(label), str):
            raise GridError(f"{where}: [data] needs {label} = \"FILE.h5\", the dataset of label "
                            f"{label!r}")

    def tables(key: str, names: Any = None, skip: tuple[str, ...] = ()) -> dict[str, dict]:
        found = _table(doc, key, where)
        for name, table in found.items():
            if names is not None and name not in names:  # a typo would silently drop its flags
                raise GridError(f"{where}: [{key}.{name}] names no {key}; choose from "
                                f"{sorted(names)}")
            if not isinstance(table, dict):
                raise GridError(f"{where}: {key}.{name} must be a table")
        return {name: _flags(t, f"{where} [{key}.{name}]", fields, skip)
                for name, t in found.items()}

    train = _flags(_table(doc, "train", where), f"{where} [train]", fields)
    tasks = tables("task", skip=("bins",))
    per_bins = tables("bins")
    task_bins = {task: _list(doc["task"][task], "bins", int, f"{where} [task.{task}]")
                 for task in tasks}
    every_bins = sorted({b for bins in task_bins.values() for b in bins})
    for name in per_bins:  # [bins.036] would never match a run's "36": its flags silently lost
        if name not in map(str, every_bins):
            raise GridError(f"{where}: [bins.{name}] names no bin count of the grid's tasks; "
                            f"choose from {every_bins} (written as [bins.{every_bins[0]}])")
    families = tables("family", [p for p in PLANNERS if not p.startswith("id-")])
    per_planner = tables("planner", PLANNERS)
    if not tasks:
        raise GridError(f"{where}: no [task.NAME] table (e.g. [task.cspace] bins = [18])")
    executed, dynamic, k_scale, eval_bins = _evaluate_table(_table(doc, "evaluate", where), where)
    exp = Path(out or doc.get("out") or Path("runs") / path.stem)
    specs, checked = [], set()
    for task, task_flags in tasks.items():
        for label, bins, planner, k, seed in itertools.product(labels, task_bins[task], planners,
                                                               ks, seeds):
            name = f"{task_name(task, bins, label)}-{planner}-k{k}-s{seed}"
            family = planner.removeprefix("id-")
            argv = ["--data", data[label], "--bins", str(bins), "--planner", planner, "--k", str(k),
                    "--seed", str(seed),
                    *_argv(train, per_bins.get(str(bins), {}), task_flags,
                           families.get(family, {}), per_planner.get(planner, {})),
                    "--out", str(exp / name)]
            try:
                cfg = _train_config(argv)
                check_run_config(cfg, data[label], checked)
            except (GridError, TypeError, ValueError) as e:
                raise GridError(f"{where}: {name}: {e}") from None
            specs.append(RunSpec(name, task, bins, label, planner, k, seed, tuple(argv),
                                exp / name, data[label], cfg.total_epochs, cfg))
    seen: dict[str, RunSpec] = {}
    for spec in specs:  # e.g. label "id" with planner "vin" and planner "id-vin"
        other = seen.setdefault(spec.name, spec)
        if other is not spec:
            raise GridError(
                f"{where}: two runs would share the directory {spec.name} (label {other.label!r}"
                f" planner {other.planner!r}, and label {spec.label!r} planner {spec.planner!r});"
                " rename a label")
    return Grid(path, text, exp, tuple(specs), bool(doc.get("average_k", True)), executed,
                dynamic, tuple(k_scale), tuple(eval_bins))


def load(path: str | os.PathLike, out: str | None = None, seeds: list[int] | None = None
         ) -> Grid:
    """A grid file (`load_grid`) or a recipe, a file with [stage.NAME] tables
    (`recipes.load_recipe`)."""
    import tomllib

    from arm_idp import recipes

    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError):
        doc = {}  # load_grid says what is wrong
    if recipes.is_recipe(doc):
        return recipes.load_recipe(path, out, seeds=seeds)
    return load_grid(path, out, seeds)


def _image_attrs(data: str) -> dict[str, Any]:
    """The file attributes a mapper is built for (the default image size when the file is not
    made yet: --print-commands)."""
    from arm_idp.datafile.format import DatasetError, file_attrs, open_checked
    from arm_idp.world.scene import IMAGE_SIZE

    try:
        with open_checked(data) as f:
            return file_attrs(f)
    except DatasetError:
        return {"image_size": IMAGE_SIZE}


# ------------------------------------------------------------------------------------ run state
def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _log(spec: RunSpec, kind: str) -> Path:
    return spec.out.parent / "logs" / f"{spec.name}.{kind}.log"


def _marker(log: Path) -> Path:
    """Written beside a job's log when the job failed; `run` does not retry while it is there."""
    return log.with_name(log.name + ".failed")


_DONE = ("finished", "diverged")  # states with a result


def changed_flags(spec: RunSpec) -> list[str]:
    """How the flags the run was trained with differ from what the grid gives it now
    ("--lr 0.001 -> 0.0005"); only what a resume may change (--epochs, ...) may differ."""
    from arm_idp.learn import runs_config_from
    from arm_idp.train import changed_flags

    saved = _read_json(spec.out / runs.CONFIG_FILE) or {}
    try:
        return [] if "train" not in saved else changed_flags(runs_config_from(saved), spec.config)
    except (TypeError, ValueError):  # a config.json of another version of train
        return ["config.json unreadable as this version's train config"]


def tested(spec: RunSpec) -> dict | None:
    """The run's test.json when it tests the run as it stands (`runs.current_test`), else None."""
    try:
        return runs.current_test(spec.out)
    except runs.RunError:  # an unreadable last.pt: resuming it says what is wrong
        return None


def run_state(spec: RunSpec) -> str:
    """changed (trained with other flags than the grid now gives: `run` refuses), diverged
    (stopped diverging, its best checkpoint tested: a result), finished (tested after every
    asked epoch, decided by last.pt's epoch as train does), failed (by `run`), partial (a
    last.pt to resume: an extended run too, whatever its old test.json says), stale (a
    directory without a checkpoint: start over) or new."""
    if changed_flags(spec):
        return "changed"
    test = tested(spec)
    if test is not None and test.get("diverged"):
        return "diverged"
    if test is not None and test["epochs_done"] >= spec.total_epochs:
        return "finished"
    if _marker(_log(spec, "train")).is_file():
        return "failed"
    if (spec.out / "last.pt").is_file():
        return "partial"
    return "stale" if spec.out.is_dir() and any(spec.out.iterdir()) else "new"


def final_k(spec: RunSpec) -> int:
    """The K a run's planner ends with (and is evaluated at): its K times its --schedule's last
    phase factor (fixed-point: 2)."""
    return spec.k * spec.config.phase(spec.config.total_epochs - 1)[2]


def eval_output(grid: Grid, spec: RunSpec) -> Path:
    """The JSON `evaluate --executed N` writes for a run (evaluate's own naming)."""
    from arm_idp.evaluate import EvalConfig, default_output

    cfg = EvalConfig(run=str(spec.out), executed=grid.executed, dynamic=grid.dynamic)
    return default_output(spec.out, cfg, final_k(spec), spec.data, spec.data)


def sweep_points(grid: Grid, spec: RunSpec) -> list[tuple[int, int, int, Path]]:
    """(bins, test-time K, its scale, evaluate's JSON) of a best run's test-time K sweep
    ([evaluate] k_scale and bins): at its own resolution K x each scale, at another one
    (C-space runs only: a mapper outputs its own resolution) the K scaled by bins / trained
    bins, x each scale."""
    from arm_idp.evaluate import EvalConfig, default_output

    resolutions = [spec.bins] + ([] if spec.has_mapper else
                                 [m for m in grid.eval_bins if m != spec.bins])
    cfg = EvalConfig(run=str(spec.out))
    return [(m, k, s, default_output(spec.out, cfg, k, spec.data, spec.data,
                                     bins=None if m == spec.bins else m))
            for m in resolutions
            for s, k in ((s, runs.scaled_k(final_k(spec), spec.bins, m) * s)
                         for s in grid.k_scale)]


def current_eval(path: Path, spec: RunSpec) -> dict | None:
    """evaluate's JSON at `path` if it evaluated the run's best.pt as it stands (its epoch is
    test.json's: an extension that found a better epoch makes it stale), else None."""
    doc, test = _read_json(path), tested(spec)
    return doc if doc is not None and test is not None and doc.get("epoch") == test["epoch"] \
        else None


def _best(specs: list[RunSpec]) -> RunSpec | None:
    """The best run with a result by validation %success, once every run has one or failed."""
    states = [run_state(s) for s in specs]
    done = [s for s, state in zip(specs, states) if state in _DONE]
    if not done or any(state not in (*_DONE, "failed") for state in states):
        return None
    return max(done, key=lambda s: (tested(s) or {})["val_success"])


@dataclass
class Job:
    kind: str  # "train" or "evaluate": the arm_idp module it runs
    name: str
    argv: list[str]
    log: Path
    product: Path  # the file that says the job is done
    note: str
    after: tuple[str, ...] = ()  # jobs (names) of the same run that must be done first

    def command(self, python: str = "python") -> list[str]:
        return [python, "-m", f"arm_idp.{self.kind}", *self.argv]


def plan_jobs(grid: Grid, threads: int, retry: bool) -> tuple[list[Job], list[Job], int, list]:
    """(train jobs, evaluate jobs of the cells whose runs are all done, finished runs, the
    (kind, name, log) of jobs that failed before and are not retried)."""
    trains, evals, finished, failed = [], [], 0, []
    changed = [(s, changed_flags(s)) for s in grid.runs]
    changed = [(s, c) for s, c in changed if c]
    if changed:  # never retrain over a result, never report it under flags it was not run with
        spec, flags = changed[0]
        what = f"stage {spec.task} ({spec.out})" if grid.kind == "recipe" else str(spec.out)
        raise GridError(
            f"{grid.path}: {len(changed)} run(s) were trained with other flags than the "
            f"{grid.kind} now gives, e.g. {what}: {', '.join(flags)}; move them aside (or restore "
            f"the {grid.kind}): `run` does not overwrite a trained run")
    states = {}
    for spec in grid.runs:
        if retry:
            _marker(_log(spec, "train")).unlink(missing_ok=True)
        state = states[spec.name] = run_state(spec)
        finished += state in _DONE
        if state == "failed":
            failed.append(("train", spec.name, _log(spec, "train")))
        elif state not in _DONE:
            blocked = [a for a in spec.after if states[a] in ("failed", "diverged", "blocked")]
            if blocked:  # a stage starts only from a run that trained to its end
                states[spec.name] = "blocked"
                failed.append((f"blocked by {blocked[0]} ({states[blocked[0]]})", spec.name,
                               _log(spec, "train")))
                continue
            extra = {"partial": ["--resume"], "stale": ["--force"], "new": []}[state]
            trains.append(Job("train", spec.name, [*spec.argv, "--threads", str(threads),
                                                   "--no-progress", *extra],
                              _log(spec, "train"), spec.out / "test.json",
                              {"partial": "resume", "stale": "start over"}.get(state, "new"),
                              after=tuple(a for a in spec.after if states[a] not in _DONE)))
    wanted = grid.executed or grid.k_scale
    pending = {j.name for j in trains}  # a recipe evaluates a last stage once it is trained
    for best in grid.evaluated(pending) if wanted else ():
        common = ["--threads", str(threads), "--no-progress"]
        points = sweep_points(grid, best)
        todo: list[tuple[Path, Path, list[str], str]] = []  # (log, product, argv, note)
        if grid.executed:
            todo.append((_log(best, "evaluate"), eval_output(grid, best),
                         ["--run", str(best.out), "--executed", str(grid.executed), *common,
                          *(["--dynamic"] if grid.dynamic else [])],
                         "the best run of its cell" if grid.kind == "grid" else "a last stage"))
        for m in dict.fromkeys(m for m, *_ in points):  # one job per resolution, its K sweep
            missing = [(k, path) for b, k, _, path in points
                       if b == m and current_eval(path, best) is None]
            if missing:  # the K an interrupted sweep finished keep their files
                todo.append((_log(best, f"sweep{m}"), missing[-1][1],
                             ["--run", str(best.out), "--k", *(str(k) for k, _ in missing),
                              *([] if m == best.bins else ["--bins", str(m)]), *common],
                             f"test-time K sweep at {m} bins"))
        for log, out, argv, note in todo:
            if retry:
                _marker(log).unlink(missing_ok=True)
            if _marker(log).is_file():
                failed.append(("evaluate", best.name, log))
            elif current_eval(out, best) is None:  # none yet, or of a best.pt since replaced
                stale = out.is_file() or any(p.is_file() for _, _, _, p in points)
                evals.append(Job("evaluate", best.name, [*argv, *["--force"] * stale], log, out,
                                 note, after=(best.name,) if best.name in pending else ()))
    return trains, evals, finished, failed


# ---------------------------------------------------------------------------------- local runs
def _last_line(log: Path) -> str:
    lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    return ([ln for ln in lines if ln.startswith("error:")] or lines or ["(empty log)"])[-1]


def _took(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def run_jobs(jobs: list[Job], n: int, threads: int, heartbeat: float) -> dict[str, list[Job]]:
    """Runs `jobs`, n at a time, each its own process (session) with its log; prints progress."""
    out: dict[str, list[Job]] = {"done": [], "diverged": [], "failed": [], "interrupted": [],
                                 "blocked": []}
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    pending, running, beat = list(jobs), [], time.monotonic()
    try:
        while pending or running:
            done = {j.name for j in out["done"]}
            ended = {j.name for key in ("diverged", "failed", "interrupted", "blocked")
                     for j in out[key]}
            for job in [j for j in pending if ended.intersection(j.after)]:
                pending.remove(job)  # it would start from a run that did not train to its end
                out["blocked"].append(job)
                print(f"blocked {job.kind} {job.name}: it starts from "
                      f"{sorted(ended.intersection(job.after))[0]}, which did not finish",
                      flush=True)
            ready = [j for j in pending if done.issuperset(j.after)]
            if not ready and not running:
                break
            while ready and len(running) < n:
                job = ready.pop(0)
                pending.remove(job)
                job.log.parent.mkdir(parents=True, exist_ok=True)
                log = open(job.log, "a")
                log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {shlex.join(job.command())}\n")
                log.flush()
                # a session of its own: a terminal's Ctrl-C reaches only us, and we stop it
                proc = subprocess.Popen(job.command(sys.executable), stdout=log,
                                        stderr=subprocess.STDOUT, env=env, start_new_session=True)
                running.append((job, proc, time.monotonic(), log))
                print(f"[{len(jobs) - len(pending)}/{len(jobs)}] start {job.kind} {job.name} "
                      f"({job.note}); log {job.log}", flush=True)
            time.sleep(_POLL_S)
            raise_if_interrupted()  # a signal whose exception the garbage collector swallowed
            for item in [r for r in running if r[1].poll() is not None]:
                running.remove(item)
                item[3].close()
                out[_finished(item[0], item[1].returncode, time.monotonic() - item[2])].append(
                    item[0])
            if heartbeat and running and time.monotonic() - beat >= heartbeat:
                beat = time.monotonic()
                now = [f"{j.name} ({len(runs.read_metrics(j.product.parent))} epochs done)"
                       if j.kind == "train" else j.name for j, *_ in running]
                print(f"running: {', '.join(now)}; {len(pending)} waiting", flush=True)
    except Interrupted:
        for _, proc, _, _ in running:
            proc.send_signal(signal.SIGTERM)  # train keeps its last.pt and says where it stopped
        for job, proc, _, log in running:
            proc.wait()
            log.close()
            print(f"stopped {job.kind} {job.name} by a signal; `run` again resumes it", flush=True)
        raise
    return out


def _finished(job: Job, rc: int, seconds: float) -> str:
    """Reports a job that ended; returns its outcome (a failure also leaves its marker)."""
    from arm_idp.train import DIVERGED_EXIT

    try:
        test = runs.current_test(job.product.parent) if rc == DIVERGED_EXIT else None
    except runs.RunError:  # its last.pt unreadable: a failure, said below
        test = None
    if job.kind == "train" and test is not None and test.get("diverged"):
        print(f"diverged train {job.name} after {_took(seconds)}: {test['diverged']}; test "
              f"success of its best epoch ({test['epoch']}) {100 * test['success']:.2f} %, "
              "counted in its cell, flagged", flush=True)
        return "diverged"
    if rc == 0 and job.product.is_file():
        doc = _read_json(job.product) or {}
        ex = doc.get("executed", {}).get("executed_success")
        what = (f"executed success {100 * ex:.2f} %" if ex is not None else
                f"test success {100 * doc.get('success', float('nan')):.2f} %")
        print(f"done {job.kind} {job.name} in {_took(seconds)}: {what}", flush=True)
        return "done"
    if rc in _INTERRUPTED:
        print(f"stopped {job.kind} {job.name} by a signal; `run` again resumes it", flush=True)
        return "interrupted"
    error = _last_line(job.log)
    atomic_write_text(json.dumps({"rc": rc, "error": error}) + "\n", _marker(job.log))
    print(f"FAILED {job.kind} {job.name} (exit {rc}) after {_took(seconds)}: {error}; "
          f"log {job.log}", flush=True)
    return "failed"


def _check_eval_bins(grid: Grid) -> None:
    """[evaluate] bins must be stored in every C-space run's data file (before any training)."""
    from arm_idp.datafile.format import DatasetError, file_attrs, open_checked

    for data in sorted({s.data for s in grid.runs if not s.has_mapper}) if grid.eval_bins else ():
        try:
            with open_checked(data) as f:
                stored = [int(b) for b in file_attrs(f)["bins"]]
        except DatasetError as e:
            raise GridError(f"{grid.path}: {e}") from None
        lacking = [m for m in grid.eval_bins if m not in stored]
        if lacking:
            both = " ".join(map(str, sorted(set(stored) | set(lacking))))
            raise GridError(f"{grid.path}: [evaluate] bins {lacking} are not in {data} (it holds "
                            f"{stored}; gen --bins {both} makes a file with them)")


def _keep_file(grid: Grid) -> None:
    """A grid's text as EXP/grid.toml (what `collect` and `publish` read); a recipe's as
    OUT/recipes/STEM.toml (recipes share OUT) with each stage's record."""
    if grid.kind == "grid":
        atomic_write_text(grid.text, grid.out / "grid.toml")
        return
    from arm_idp.recipes import write_records

    atomic_write_text(grid.text, grid.out / "recipes" / grid.path.name)
    write_records(grid)


def cmd_run(grid: Grid, args: argparse.Namespace) -> int:
    trains, evals, finished, earlier = plan_jobs(grid, args.threads, args.retry_failed)
    if args.print_commands:
        for job in trains + evals:
            print(shlex.join(job.command()))
        print(f"# {len(trains)} train and {len(evals)} evaluate commands for {grid.out}"
              + (f"; {len(earlier)} failed jobs left out (--retry-failed)" if earlier else "")
              + ("; print again when they are done, for the MuJoCo evaluations"
                 if grid.executed and trains else ""), file=sys.stderr)
        _keep_file(grid)
        return 0
    missing = sorted({s.data for s in grid.runs if not Path(s.data).is_file()})
    if missing:
        raise GridError(f"{grid.path}: no dataset {missing[0]} (python -m arm_idp.gen makes one)")
    _check_eval_bins(grid)
    grid.out.mkdir(parents=True, exist_ok=True)
    lock = open(grid.out / ".run.lock", "w")  # two `run`s of one folder would train runs twice
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        raise GridError(f"another `run` of {grid.out} is in progress") from None
    _keep_file(grid)
    print(f"{grid.kind} {grid.path} in {grid.out}: {len(grid.runs)} runs, {finished} finished before, "
          f"{len(earlier)} failed before, {len(trains)} to train, {args.jobs} at a time, "
          f"{args.threads} thread(s) each", flush=True)
    try:
        with signals_as_interrupt():
            # a recipe's evaluations wait for their own stage only; a grid's for whole cells
            first = trains + (evals if grid.kind == "recipe" else [])
            result = run_jobs(first, args.jobs, args.threads, args.heartbeat)
            evals = plan_jobs(grid, args.threads, False)[1]  # with the cells finished just now
            if evals:
                print(f"MuJoCo executed success of {len(evals)} cells' best runs", flush=True)
            for key, jobs in run_jobs(evals, args.jobs, args.threads, args.heartbeat).items():
                result[key] += jobs
    except Interrupted as e:
        print(f"interrupted by {e.name}: stopped runs keep their last checkpoint; the same command "
              "resumes them", file=sys.stderr)
        return 128 + e.signum
    finally:
        lock.close()
    failed = [(j.kind, j.name, j.log) for j in result["failed"]] + earlier
    failed += [("blocked by an earlier stage", j.name, j.log) for j in result["blocked"]]
    done, diverged, stopped = (result[k] for k in ("done", "diverged", "interrupted"))
    print(f"summary: {len(done) + len(diverged)} done now"
          + (f" ({len(diverged)} diverged)" if diverged else "")
          + f", {finished} skipped (finished before), "
          + (f"{len(stopped)} stopped by a signal (the same command resumes them), "
             if stopped else "")
          + f"{len(failed)} failed" + (" (rerun with --retry-failed):" if failed else ""))
    for kind, name, log in failed:
        if kind.startswith("blocked"):
            print(f"  {name}: not run, {kind}")
        else:
            print(f"  {kind} {name}: {(_read_json(_marker(log)) or {}).get('error')}; log {log}")
    print(f"table: {_PROG} collect {grid.out}")
    return 1 if failed or stopped else 0


# ---------------------------------------------------------------------------------------- collect
def run_row(grid: Grid, spec: RunSpec) -> dict[str, Any]:
    """One run's status and numbers (numbers only for a finished run)."""
    state = run_state(spec)
    row: dict[str, Any] = {
        "run": spec.name, "task": spec.task, "bins": spec.bins, "label": spec.label,
        "planner": spec.planner, "k": spec.k, "seed": spec.seed,
        "status": _STATUS.get(state, state)}
    if state == "failed":
        row["error"] = (_read_json(_marker(_log(spec, "train"))) or {}).get("error")
    elif state == "changed":
        row["error"] = ", ".join(changed_flags(spec))
    if state not in _DONE:
        return row
    test, metrics = tested(spec) or {}, runs.read_metrics(spec.out)
    if state == "diverged":  # a result: its best checkpoint's numbers, flagged
        row["error"] = test["diverged"]
    steps = [m["train/seconds"] / m["train/steps"] for m in metrics if m.get("train/steps")]
    peaks = [m["train/peak_mb"] for m in metrics if m.get("train/peak_mb") is not None]
    iters = [m["val/fwd_iters"] for m in metrics if m.get("val/fwd_iters") is not None]
    ex = (current_eval(eval_output(grid, spec), spec) or {}).get("executed", {}) \
        if grid.executed else {}
    row.update(success=100 * test["success"], optimal=100 * test["optimal"],
               val_success=100 * test["val_success"], best_epoch=test["epoch"],
               epochs=len(metrics),
               s_per_epoch=statistics.median(m["train/seconds"] for m in metrics),
               step_ms=1e3 * statistics.median(steps) if steps else None,
               peak_mb=max(peaks) if peaks else None,
               fwd_iters=iters[-1] if iters else None,  # at the last validation
               executed=None if ex.get("executed_success") is None
               else 100 * ex["executed_success"])
    return row


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (n - 1; None for fewer than two values)."""
    if not values:
        return None, None
    return statistics.mean(values), statistics.stdev(values) if len(values) > 1 else None


def cell_rows(grid: Grid, rows: list[dict]) -> list[dict]:
    """Per cell: mean and sample std over its runs with a result (finished or diverged: the
    paper averages diverged runs in), counts, the best run's executed."""
    by_cell: dict[tuple, list[dict]] = {}
    for spec, row in zip(grid.runs, rows):
        by_cell.setdefault(grid.cell(spec), []).append(row)
    out = []
    for key, cell in by_cell.items():
        done = [r for r in cell if r["status"] in _DONE]
        best = max(done, key=lambda r: r["val_success"]) if done else {}
        c = dict(zip(("task", "bins", "label", "planner", "k"), key))
        for name in ("success", "optimal"):
            c[f"{name}_mean"], c[f"{name}_std"] = _mean_std([r[name] for r in done])
        peaks = [r["peak_mb"] for r in done if r["peak_mb"] is not None]
        c.update(runs=len(cell), finished=len(done),
                 failed=sum(r["status"] == "failed" for r in cell),
                 diverged=sum(r["status"] == "diverged" for r in cell),
                 below_20=sum(r["success"] < 100 * _DIVERGED for r in done),
                 executed=best.get("executed"), best_run=best.get("run"),
                 s_per_epoch=_mean_std([r["s_per_epoch"] for r in done])[0],
                 fwd_iters=_mean_std([r["fwd_iters"] for r in done
                                      if r["fwd_iters"] is not None])[0],
                 peak_mb=max(peaks) if peaks else None)
        out.append(c)
    return out


def sweep_rows(grid: Grid, cells: list[dict]) -> list[dict]:
    """Each cell's best run at each point of the test-time K sweep (`sweep_points`): %success,
    %optimal, the share of samples whose forward solve met the tolerance, forward iterations;
    a point without its JSON yet shows as missing."""
    specs = {s.name: s for s in grid.runs}
    out = []
    for c in cells:
        spec = specs.get(c["best_run"]) if c["best_run"] else None
        if spec is None or not grid.k_scale:
            continue
        for m, k, scale, path in sweep_points(grid, spec):
            doc = current_eval(path, spec)
            row: dict[str, Any] = {
                "task": spec.task, "bins": spec.bins, "label": spec.label,
                "planner": spec.planner, "run": spec.name, "plan_bins": m, "k": k,
                "k_scale": scale,
                "status": "finished" if doc else "missing"}
            if doc:
                row.update({key: None if doc.get(key) is None else 100 * doc[key]
                            for key in ("success", "optimal", "fwd_converged")},
                           fwd_iters=doc.get("fwd_iters"))
            out.append(row)
    return out


def task_name(task: str, bins: int, label: str) -> str:
    return f"{task}-{bins}" + ("" if label == _DEFAULT_LABEL else f"-{label}")


def _num(value: float | None, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _pm(mean: float | None, std: float | None) -> str:
    return _num(mean) + ("" if std is None else f" ± {std:.2f}")


def _md(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows)]


def success_text(cell: dict) -> str:
    """A cell's %success as the tables print it: mean ± std of the runs with a result, in
    italics when one diverged or scored below 20 % (the paper's mark), else its status."""
    if not cell["finished"]:
        return "failed" if cell["failed"] else "–"
    text = _pm(cell["success_mean"], cell["success_std"])
    return f"*{text}*" if cell["diverged"] or cell["below_20"] else text


def read_cells(path: Path) -> list[dict]:
    """The cells of a results.csv (`cell_rows`, as `collect` wrote them) with their numbers."""
    with open(path, newline="") as f:
        cells = list(csv.DictReader(f))
    for c in cells:
        for key, value in c.items():
            if key in ("runs", "finished", "failed", "diverged", "below_20", "bins"):
                c[key] = int(value)
            elif key.endswith(("_mean", "_std")):
                c[key] = float(value) if value else None
    return cells


def grid_table(folder: Path, paper: dict[str, dict[str, str]]) -> str:
    """The README's table of a published experiment: per planner (rows) and task (columns,
    "cspace-18" as `task_name` writes it) %success from FOLDER/results.csv beside the paper's
    figure for that task and planner (`paper[task][planner]`, "–" where it has none)."""
    cells = read_cells(folder / "results.csv")
    tasks = list(dict.fromkeys(task_name(c["task"], c["bins"], c["label"]) for c in cells))
    planners = list(dict.fromkeys(c["planner"] for c in cells))
    by = {(task_name(c["task"], c["bins"], c["label"]), c["planner"]): c for c in cells}
    rows = [[p, *(x for t in tasks for x in (success_text(by[t, p]) if (t, p) in by else "–",
                                             paper.get(t, {}).get(p, "–")))]
            for p in planners]
    return "\n".join(_md(["planner", *(x for t in tasks for x in (t, "paper"))], rows)) + "\n"


def markdown(grid: Grid, cells: list[dict], rows: list[dict],
             sweep: list[dict] | None = None) -> str:
    over = "seeds" + (" and K ∈ {" + ", ".join(str(k) for k in sorted({s.k for s in grid.runs}))
                      + "}" if grid.average_k else "")
    table = []
    for c in cells:
        count = f"{c['finished']}/{c['runs']}"
        for key, word in (("failed", "failed"), ("diverged", "diverged"),
                          ("below_20", "below 20 %")):
            count += f", {c[key]} {word}" if c[key] else ""
        table.append([task_name(c["task"], c["bins"], c["label"]), c["planner"],
                      *([] if grid.average_k else [str(c["k"])]), count, success_text(c),
                      _pm(c["optimal_mean"], c["optimal_std"]), _num(c["executed"]),
                      _num(c["s_per_epoch"], 1), _num(c["fwd_iters"], 1), _num(c["peak_mb"], 0)])
    per_run = []
    for r in rows:
        if r["status"] in _DONE:
            status = r["status"] + (f": {r['error']}".replace("|", "\\|") if r.get("error")
                                    else "")
            per_run.append([r["run"], status, _num(r["success"]), _num(r["optimal"]),
                            _num(r["val_success"]), str(r["epochs"]), _num(r["s_per_epoch"], 1),
                            _num(r["step_ms"], 0), _num(r["fwd_iters"], 1), _num(r["peak_mb"], 0),
                            _num(r["executed"])])
        else:  # a status, never a number
            error = f": {r['error']}".replace("|", "\\|") if r.get("error") else ""
            per_run.append([r["run"], r["status"] + error, r["status"], *["–"] * 8])
    return "\n".join([
        f"# Results: {grid.out}", "",
        f"Test split, each run's best checkpoint by validation; mean ± sample std over {over}, "
        "of the runs with a result (a failed run is counted, never averaged; a diverged run, "
        "its best checkpoint's numbers, is averaged in, and a cell with a diverged run or one "
        "below 20 % is in italics, as in the paper). executed: "
        + (f"MuJoCo executed success of the cell's best run on {grid.executed} test scenes"
           if grid.executed else "off in this grid ([evaluate] executed = N)")
        + ". s/epoch: median per run, mean over runs; fwd it: forward solver iterations per "
        "sample at the last validation (unrolled: K); peak MB: the largest (CPU: resident "
        "set, GPU: CUDA allocated).",
        "", *_md(["task", "planner", *([] if grid.average_k else ["K"]), "runs", "%success",
                  "%optimal", "executed %", "s/epoch", "fwd it", "peak MB"], table),
        *_sweep_markdown(sweep or []),
        "", "## Runs", "",
        *_md(["run", "status", "%success", "%optimal", "val %success", "epochs", "s/epoch",
              "step ms", "fwd it", "peak MB", "executed %"], per_run)]) + "\n"


def _sweep_markdown(sweep: list[dict]) -> list[str]:
    """The test-time K section: a planner at its fixed point gives the same plans at every K."""
    if not sweep:
        return []
    table = [[task_name(r["task"], r["bins"], r["label"]), r["planner"], str(r["plan_bins"]),
              str(r["k"]), f"{r['k_scale']:g}",
              *((_num(r[key]) for key in ("success", "optimal", "fwd_converged"))
                if r["status"] == "finished" else ["missing", "–", "–"]),
              _num(r.get("fwd_iters"), 1)] for r in sweep]
    return ["", "## Test-time K", "",
            "Each cell's best run evaluated on the test split at other K (x its trained K; at "
            "another resolution x the K scaled by bins / trained bins): an implicit planner at "
            "its fixed point gives the same %success at every K. met tol: % of samples whose "
            "forward solve met its tolerance within K (implicit planners).", "",
            *_md(["task", "planner", "plans bins", "K", "x K", "%success", "%optimal",
                  "met tol %", "fwd it"], table)]


def write_csv(path: Path, rows: list[dict]) -> None:
    with replace_when_done(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)


def figures(grid: Grid, rows: list[dict], folder: Path,
            sweep: list[dict] | None = None) -> list[Path]:
    """success_vs_k.png (test %success vs K, ADP and IDP per family), cost_vs_k.png (step ms and
    peak MB vs K per planner) and curves.png (val %success per epoch, ADP and IDP overlaid per
    family, one line style per K): a row of panels per task, means over finished runs' seeds.
    With a test-time K sweep also success_vs_test_k.png (`sweep_figure`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    done = [(s, r) for s, r in zip(grid.runs, rows) if r["status"] in _DONE]
    tasks = list(dict.fromkeys((s.task, s.bins, s.label) for s in grid.runs))
    families = list(dict.fromkeys(s.family for s in grid.runs))
    planners = list(dict.fromkeys(s.planner for s in grid.runs))
    ks = sorted({s.k for s in grid.runs})
    colour, styles = {"ADP": "tab:orange", "IDP": "tab:blue"}, ["-", "--", ":", "-."]

    def by_k(select: list, key: str) -> tuple[list, list, list]:
        """(K, mean, std) over the selected runs that have `key`."""
        points = []
        for k in ks:
            mean, std = _mean_std([r[key] for s, r in select if s.k == k and r[key] is not None])
            if mean is not None:
                points.append((k, mean, std or 0.0))
        return tuple(map(list, zip(*points))) if points else ([], [], [])  # type: ignore

    def success(ax: Any, at: list, family: str) -> None:
        for form in colour:
            x, mean, std = by_k([(s, r) for s, r in at if (s.family, s.form) == (family, form)],
                                "success")
            ax.errorbar(x, mean, std, marker="o", capsize=3, color=colour[form], label=form)
        ax.set(xlabel="K", ylabel="test %success", xticks=ks)

    def cost(ax: Any, at: list, key: str) -> None:
        for planner in planners:  # one colour per family, IDP dashed
            x, mean, _ = by_k([(s, r) for s, r in at if s.planner == planner], key)
            family = families.index(planner.removeprefix("id-"))
            ax.plot(x, mean, styles[planner.startswith("id-")], color=f"C{family}", marker="o",
                    label=planner)
        ax.set(xlabel="K", ylabel={"step_ms": "ms per training step", "peak_mb": "peak MB"}[key],
               xticks=ks)

    def curves(ax: Any, at: list, family: str) -> None:
        for form, k in itertools.product(colour, ks):
            seeds = [val_curve(s) for s, _ in at if (s.family, s.form, s.k) == (family, form, k)]
            if seeds:
                length = min(map(len, seeds))
                mean = [statistics.mean(c[e] for c in seeds) for e in range(length)]
                ax.plot(range(1, length + 1), mean, styles[ks.index(k) % len(styles)],
                        color=colour[form], label=f"{form} K={k}")
        ax.set(xlabel="epoch", ylabel="val %success")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))

    paths = []
    for name, columns, draw in (("success_vs_k.png", families, success),
                                ("cost_vs_k.png", ["step_ms", "peak_mb"], cost),
                                ("curves.png", families, curves)):
        fig, axes = plt.subplots(len(tasks), len(columns), squeeze=False,
                                 figsize=(4 * len(columns), 3 * len(tasks)))
        for task, ax_row in zip(tasks, axes):
            at = [(s, r) for s, r in done if (s.task, s.bins, s.label) == task]
            for column, ax in zip(columns, ax_row):
                draw(ax, at, column)
                ax.set_title(f"{task_name(*task)}: {column}", fontsize=9)
                if ax.get_legend_handles_labels()[0]:
                    ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(folder / name)
        with replace_when_done(paths[-1]) as tmp:
            fig.savefig(tmp, dpi=110)
        plt.close(fig)
    if sweep:
        paths.append(sweep_figure(sweep, folder / "success_vs_test_k.png"))
    return paths


def sweep_figure(sweep: list[dict], path: Path) -> Path:
    """Test %success of each cell's best run vs test-time K (as a multiple of its K), one panel
    per task, a line per planner and planned resolution: flat lines are fixed points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys((r["task"], r["bins"], r["label"]) for r in sweep))
    fig, axes = plt.subplots(1, len(tasks), squeeze=False, figsize=(4.5 * len(tasks), 3.2))
    for task, ax in zip(tasks, axes[0]):
        at = [r for r in sweep if (r["task"], r["bins"], r["label"]) == task
              and r["status"] == "finished"]
        for i, line in enumerate(dict.fromkeys((r["planner"], r["plan_bins"]) for r in at)):
            points = sorted((r["k_scale"], r["success"]) for r in at
                            if (r["planner"], r["plan_bins"]) == line)
            ax.plot(*zip(*points), "--" if line[1] != task[1] else "-", marker="o",
                    color=f"C{i % 10}", label=f"{line[0]} on {line[1]} bins")
        ax.set(xlabel="test-time K / trained K (scaled by bins)", ylabel="test %success",
               xscale="log", title=task_name(*task))
        ax.set_xticks(sorted({r["k_scale"] for r in at}) or [1])
        ax.set_xticklabels([f"{x:g}" for x in sorted({r["k_scale"] for r in at})] or ["1"])
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    with replace_when_done(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def val_curve(spec: RunSpec) -> list[float]:
    """Validation %success per epoch (an epoch without validation repeats the last value)."""
    out = []
    for row in runs.read_metrics(spec.out):
        value = row.get("val/success")
        out.append(100 * value if value is not None else (out[-1] if out else 0.0))
    return out


def collect(grid: Grid) -> list[dict]:
    """Writes results.md, results.csv, runs.csv, sweep.csv and figures/ into the experiment
    folder and prints the Markdown; returns the cells (`cell_rows`)."""
    rows = [run_row(grid, spec) for spec in grid.runs]
    cells = cell_rows(grid, rows)
    sweep = sweep_rows(grid, cells)
    text = markdown(grid, cells, rows, sweep)
    atomic_write_text(text, grid.out / "results.md")
    write_csv(grid.out / "results.csv", cells)
    write_csv(grid.out / "runs.csv", rows)
    if sweep:
        write_csv(grid.out / "sweep.csv", sweep)
    paths = figures(grid, rows, grid.out / "figures", sweep)
    print(text)
    print(f"wrote {grid.out / 'results.md'}, results.csv, runs.csv, "
          + ", ".join(str(p) for p in paths), file=sys.stderr)
    return cells


def cmd_collect(grid: Grid) -> int:
    # a published experiment holds each cell's best run only (each with data.json): collect would
    # table the others as missing over the tables published
    if any((grid.out / RUNS_FOLDER).glob("*/data.json")):
        raise GridError(f"{grid.out} is a published experiment (each cell's best run, its tables "
                        "as collect made them): collect the experiment it was published from")
    collect(grid)
    return 0


_EXPERIMENT_FILES = ("grid.toml", "results.md", "results.csv", "runs.csv", "sweep.csv")
RUNS_FOLDER = "runs"  # a published experiment's best runs: TO/runs/NAME


def publish_experiment(exp: Path, to: Path) -> list[Path]:
    """A finished experiment for results/: collect's tables and figures (made afresh), the grid
    file, and each cell's best run by validation under TO/runs/NAME (`published.publish_run`).

    Raises:
        GridError: a run or an evaluation of the grid is still to do (`run` it first), or one
            was trained with other flags than its grid.toml gives.
    """
    from arm_idp.published import copy_file, publish_run

    grid = load_grid(exp / "grid.toml", str(exp))
    trains, evals, _, failed = plan_jobs(grid, 1, False)
    if trains or evals:
        todo = [j.name for j in trains + evals]
        raise GridError(f"{exp}: {len(trains)} train and {len(evals)} evaluate jobs still to do "
                        f"(e.g. {todo[0]}): `{_PROG} run {exp / 'grid.toml'}` first")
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
    from arm_idp.published import publish_run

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


def cmd_verify(folders: list[Path], args: argparse.Namespace) -> int:
    """Regenerates the data, re-evaluates every published checkpoint, compares (`published`)."""
    from arm_idp.published import VerifyError, verify

    try:
        return verify(folders, Path(args.data_dir), args.jobs, args.threads, args.record)
    except VerifyError as e:
        raise GridError(str(e)) from None


def readme_tables(folder: Path) -> dict[tuple[str, str], str]:
    """The README's generated blocks, by their markers: the results table (headline.toml's
    rows, `published.results_table`) and, with its [grid], the published experiment's table
    beside the paper's (`grid_table`).

    Raises:
        GridError: headline.toml, a run, or the experiment's results.csv cannot be read.
    """
    from arm_idp.published import (
        GRID_BEGIN,
        GRID_END,
        TABLE_BEGIN,
        TABLE_END,
        VerifyError,
        read_headline,
        results_table,
    )

    try:
        headline = read_headline(folder)
        blocks = {(TABLE_BEGIN, TABLE_END): results_table(folder)}
    except VerifyError as e:
        raise GridError(str(e)) from None
    if "grid" in headline:
        exp = folder / str(headline["grid"].get("folder", ""))
        try:
            blocks[GRID_BEGIN, GRID_END] = grid_table(exp, headline["grid"].get("paper", {}))
        except (OSError, KeyError, TypeError, ValueError) as e:
            raise GridError(f"{folder / 'headline.toml'}: [grid] folder {exp}: cannot table its "
                            f"results.csv ({os_error_line(e) if isinstance(e, OSError) else e})"
                            ) from None
    return blocks


def cmd_table(folder: Path, readme: str | None) -> int:
    """Prints the README's generated tables (`readme_tables`), or writes them in place."""
    from arm_idp.published import VerifyError, write_blocks

    blocks = readme_tables(folder)
    if readme is None:
        print("\n".join(blocks.values()), end="")
        return 0
    try:
        changed = write_blocks(Path(readme), blocks)
    except VerifyError as e:
        raise GridError(str(e)) from None
    print(f"{readme}: results tables {'rewritten' if changed else 'already current'}")
    return 0


# ------------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog=_PROG, description=__doc__.split("\n")[0], epilog=__doc__,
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
                     help="finished run directories, or one experiment folder (its grid.toml): "
                          "its tables, figures and each cell's best run")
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
    col = sub.add_parser("collect", help="results table (Markdown, CSV) and figures")
    col.add_argument("exp", help="experiment folder (holds the grid.toml that `run` wrote)")
    col.add_argument("--grid", help="grid file (default: EXP/grid.toml)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            if args.jobs < 1 or args.threads < 1:
                parser.error("--jobs and --threads must be >= 1")
            return cmd_run(load(args.grid, args.out, args.seeds), args)
        if args.command == "publish":
            return cmd_publish(args.runs, Path(args.to))
        if args.command == "table":
            return cmd_table(Path(args.folder), args.readme)
        if args.command == "verify":
            if args.jobs < 1 or args.threads < 1:
                parser.error("--jobs and --threads must be >= 1")
            return cmd_verify([Path(f) for f in args.folder], args)
        grid_path = Path(args.grid or Path(args.exp) / "grid.toml")
        if not grid_path.is_file():
            parser.error(f"{grid_path} does not exist (run the grid first, or pass --grid)")
        return cmd_collect(load_grid(grid_path, args.exp))
    except GridError as e:
        parser.error(str(e))
    except OSError as e:  # an unwritable experiment folder, a full disk
        print(f"{_PROG}: error: {os_error_line(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    # through the module's importable name: arm_idp.recipes imports arm_idp.experiments, whose
    # GridError a __main__ copy of this file would not catch (a traceback, not one line)
    from arm_idp.experiments import main as _main

    raise SystemExit(_main())
