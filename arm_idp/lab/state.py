"""Where each run of a grid stands (`run_state`: new, partial, stale, finished, diverged,
failed), read from its folder and its logs, and which of its evaluations are current."""

from __future__ import annotations

import json
from pathlib import Path

from arm_idp import runs
from arm_idp.lab.grid import Grid, RunSpec


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def log_path(spec: RunSpec, kind: str) -> Path:
    return spec.out.parent / "logs" / f"{spec.name}.{kind}.log"


def failed_marker(log: Path) -> Path:
    """Written beside a job's log when the job failed; `run` does not retry while it is there."""
    return log.with_name(log.name + ".failed")


DONE = ("finished", "diverged")  # states with a result


def changed_flags(spec: RunSpec) -> list[str]:
    """How the flags the run was trained with differ from what the grid gives it now
    ("--lr 0.001 -> 0.0005"); only what a resume may change (--epochs, ...) may differ."""
    from arm_idp.learn import changed_flags, runs_config_from

    saved = read_json(spec.out / runs.CONFIG_FILE) or {}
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
    """changed, diverged, finished, failed, partial, stale or new (docs/experiments.md, "Run
    states"); finished is decided by last.pt's epoch as train decides it."""
    if changed_flags(spec):
        return "changed"
    test = tested(spec)
    if test is not None and test.get("diverged"):
        return "diverged"
    if test is not None and test["epochs_done"] >= spec.total_epochs:
        return "finished"
    if failed_marker(log_path(spec, "train")).is_file():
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
    from arm_idp.evaluation import EvalConfig, default_output

    cfg = EvalConfig(run=str(spec.out), executed=grid.executed, dynamic=grid.dynamic)
    return default_output(spec.out, cfg, final_k(spec), spec.data, spec.data)


def sweep_points(grid: Grid, spec: RunSpec) -> list[tuple[int, int, int, Path]]:
    """(bins, test-time K, its scale, evaluate's JSON) of a best run's test-time K sweep: K x each
    [evaluate] k_scale at its own bins and, for a C-space run (a mapper outputs its own
    resolution), at each [evaluate] bins with K scaled by bins / trained bins."""
    from arm_idp.evaluation import EvalConfig, default_output

    resolutions = [spec.bins] + ([] if spec.has_mapper else
                                 [m for m in grid.eval_bins if m != spec.bins])
    cfg = EvalConfig(run=str(spec.out))
    return [(m, k, s, default_output(spec.out, cfg, k, sweep_data(grid, spec, m), spec.data,
                                     bins=None if m == spec.bins else m))
            for m in resolutions
            for s, k in ((s, runs.scaled_k(final_k(spec), spec.bins, m) * s)
                         for s in grid.k_scale)]


def sweep_data(grid: Grid, spec: RunSpec, bins: int) -> str:
    """The file a run's sweep at `bins` plans: [evaluate] data at another resolution."""
    return grid.eval_data if grid.eval_data and bins != spec.bins else spec.data


def mapper_points(grid: Grid, spec: RunSpec) -> list[tuple[int, str, Path]]:
    """(bins, workspace run, evaluate's JSON) of a C-space run planning behind each [evaluate]
    mapper_from run of its bins (with `executed` as the grid's)."""
    from arm_idp.evaluation import EvalConfig, default_output

    return [(b, m, default_output(spec.out, EvalConfig(
                run=str(spec.out), mapper_from=m, executed=grid.executed, dynamic=grid.dynamic),
                final_k(spec), spec.data, spec.data))
            for b, m in grid.mapper_from if b == spec.bins and not spec.has_mapper]


def current_eval(path: Path, spec: RunSpec) -> dict | None:
    """evaluate's JSON at `path` if it evaluated the run's best.pt as it stands (its epoch is
    test.json's: an extension that found a better epoch makes it stale), else None."""
    doc, test = read_json(path), tested(spec)
    return doc if doc is not None and test is not None and doc.get("epoch") == test["epoch"] \
        else None


def best_of_cell(specs: list[RunSpec]) -> RunSpec | None:
    """The best run with a result by validation %success, once every run has one or failed."""
    states = [run_state(s) for s in specs]
    done = [s for s, state in zip(specs, states) if state in DONE]
    if not done or any(state not in (*DONE, "failed") for state in states):
        return None
    return max(done, key=lambda s: (tested(s) or {})["val_success"])
