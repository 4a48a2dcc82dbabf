"""`collect`: a grid's tables (results.md, results.csv, runs.csv, sweep.csv) and figures, one row
per run and per cell (mean ± std over seeds and K), and the README's grid table beside the
paper's."""

from __future__ import annotations

import csv
import itertools
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from arm_idp import runs
from arm_idp.config import atomic_write_text, replace_when_done
from arm_idp.lab.grid import (RECIPE_TABLE, RUNS_FOLDER, Grid, GridError, RunSpec,
                              task_name)
from arm_idp.lab.state import (DONE, changed_flags, current_eval, eval_output, failed_marker,
                               log_path, mapper_points, read_json, run_state, sweep_points,
                               tested)

_DIVERGED = 0.2  # the paper marks a cell with any run below 20 % success
_STATUS = {"partial": "incomplete", "stale": "incomplete", "new": "missing"}  # collect's words


def run_row(grid: Grid, spec: RunSpec) -> dict[str, Any]:
    """One run's status and numbers (numbers only for a finished run)."""
    state = run_state(spec)
    row: dict[str, Any] = {"run": spec.name, "task": spec.task, "bins": spec.bins,
                           "label": spec.label, "planner": spec.planner, "k": spec.k,
                           "seed": spec.seed, "status": _STATUS.get(state, state)}
    if state == "failed":
        row["error"] = (read_json(failed_marker(log_path(spec, "train"))) or {}).get("error")
    elif state == "changed":
        row["error"] = ", ".join(changed_flags(spec))
    if state not in DONE:
        return row
    test, metrics = tested(spec) or {}, runs.read_metrics(spec.out)
    if state == "diverged":  # a result: its best checkpoint's numbers, flagged
        row["error"] = test["diverged"]
    steps = [m["train/seconds"] / m["train/steps"] for m in metrics if m.get("train/steps")]
    peaks = [m["train/peak_mb"] for m in metrics if m.get("train/peak_mb") is not None]
    iters = [m["val/fwd_iters"] for m in metrics if m.get("val/fwd_iters") is not None]
    ex = (current_eval(eval_output(grid, spec), spec) or {}).get("executed", {}) \
        if grid.executed else {}
    behind = [current_eval(path, spec) for *_, path in mapper_points(grid, spec)]
    row.update(success=100 * test["success"], optimal=100 * test["optimal"],
               val_success=100 * test["val_success"], best_epoch=test["epoch"],
               epochs=len(metrics),
               s_per_epoch=statistics.median(m["train/seconds"] for m in metrics),
               step_ms=1e3 * statistics.median(steps) if steps else None,
               peak_mb=max(peaks) if peaks else None,
               fwd_iters=iters[-1] if iters else None,  # at the last validation
               executed=None if ex.get("executed_success") is None
               else 100 * ex["executed_success"],
               # the workspace task: the planner behind [evaluate] mapper_from's mapper
               workspace=100 * behind[0]["success"] if behind and behind[0] else None)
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
        done = [r for r in cell if r["status"] in DONE]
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
    """Each cell's best run at each point of the test-time K sweep (`sweep_points`), or missing."""
    if not grid.k_scale:
        return []
    specs, out = {s.name: s for s in grid.runs}, []
    for spec in (specs[c["best_run"]] for c in cells if c["best_run"]):
        for m, k, scale, path in sweep_points(grid, spec):
            doc = current_eval(path, spec)
            row: dict[str, Any] = {
                "task": spec.task, "bins": spec.bins, "label": spec.label, "planner": spec.planner,
                "run": spec.name, "plan_bins": m, "k": k, "k_scale": scale,
                "status": "finished" if doc else "missing"}
            if doc:
                row.update({key: None if doc.get(key) is None else 100 * doc[key]
                            for key in ("success", "optimal", "fwd_converged")},
                           fwd_iters=doc.get("fwd_iters"))
            out.append(row)
    return out


def _num(value: float | None, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _pm(mean: float | None, std: float | None) -> str:
    return _num(mean) + ("" if std is None else f" ± {std:.2f}")


def md_table(header: Sequence[str], rows: list[list[str]]) -> list[str]:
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


def by_planner(rows: list[dict]) -> dict[str, dict[str, list[float]]]:
    """A recipe's runs with a result as {planner: {column: per-seed %success}}, the columns
    cspace-BINS (its test.json) and workspace-BINS (behind [evaluate] mapper_from's mapper)."""
    done = sorted((r for r in rows if r["status"] in DONE), key=lambda r: int(r["seed"]))
    stages: dict[tuple, set[str]] = {}
    for r in done:
        stages.setdefault((r["planner"], r["bins"]), set()).add(r["task"])
    out: dict[str, dict[str, list[float]]] = {}
    for r in done:  # two stages of one planner and bins: a row each, named by its stage
        label = r["planner"] + ("" if len(stages[r["planner"], r["bins"]]) == 1
                                else f" ({r['task']})")
        for kind, key in (("cspace", "success"), ("workspace", "workspace")):
            if r.get(key) not in (None, ""):
                out.setdefault(label, {}).setdefault(f"{kind}-{r['bins']}", []).append(
                    float(r[key]))
    return out


def planner_table(values: dict[str, dict[str, list[float]]], paper: dict[str, dict[str, str]],
                  seeds: bool = False) -> list[str]:
    """`by_planner`'s table: per column, mean ± sample std over seeds (`seeds`: each seed's
    value too) beside `paper[column][planner]` (no paper columns when `paper` is empty)."""
    columns = sorted({c for v in values.values() for c in v},
                     key=lambda c: (c.startswith("workspace"), int(c.rsplit("-", 1)[1])))

    def text(v: list[float]) -> str:
        mean, std = _mean_std(v)
        return _pm(mean, std) + (f" ({', '.join(f'{x:.2f}' for x in v)})" if seeds else "")

    beside = ["paper"] if paper else []  # no paper columns when there are no paper numbers
    rows = [[p, *(x for c in columns for x in (text(v[c]) if c in v else "–",
                                               *(paper.get(c, {}).get(p, "–") for _ in beside)))]
            for p, v in values.items()]
    return md_table(["planner", *(x for c in columns for x in (c, *beside))], rows)


def grid_table(folder: Path, paper: dict[str, dict[str, str]],
               rows: dict[str, dict[str, list[float]]] | None = None) -> str:
    """The README's table of a published experiment: its %success beside `paper[task][planner]`
    (a recipe's: `planner_table`, a row per planner, then `rows`: planners measured elsewhere)."""
    if (folder / RECIPE_TABLE).is_file():
        with open(folder / "runs.csv", newline="") as f:
            values = {**by_planner(list(csv.DictReader(f))), **(rows or {})}
        return "\n".join(planner_table(values, paper)) + "\n"
    if rows:
        raise ValueError("[grid] rows are for a published recipe (its recipe.toml)")
    cells = read_cells(folder / "results.csv")
    tasks = list(dict.fromkeys(task_name(c["task"], c["bins"], c["label"]) for c in cells))
    planners = list(dict.fromkeys(c["planner"] for c in cells))
    by = {(task_name(c["task"], c["bins"], c["label"]), c["planner"]): c for c in cells}
    rows = [[p, *(x for t in tasks for x in (success_text(by[t, p]) if (t, p) in by else "–",
                                             paper.get(t, {}).get(p, "–")))]
            for p in planners]
    return "\n".join(md_table(["planner", *(x for t in tasks for x in (t, "paper"))], rows)) + "\n"


def markdown(grid: Grid, cells: list[dict], rows: list[dict], sweep: list[dict]) -> str:
    over = "seeds" + (" and K ∈ {" + ", ".join(str(k) for k in sorted({s.k for s in grid.runs}))
                      + "}" if grid.average_k else "")
    table = []
    for c in cells:
        count = f"{c['finished']}/{c['runs']}" + "".join(
            f", {c[key]} {word}" for key, word in (("failed", "failed"), ("diverged", "diverged"),
                                                   ("below_20", "below 20 %")) if c[key])
        table.append([task_name(c["task"], c["bins"], c["label"]), c["planner"],
                      *([] if grid.average_k else [str(c["k"])]), count, success_text(c),
                      _pm(c["optimal_mean"], c["optimal_std"]), _num(c["executed"]),
                      _num(c["s_per_epoch"], 1), _num(c["fwd_iters"], 1), _num(c["peak_mb"], 0)])
    per_run, ws = [], ["workspace %"] if grid.mapper_from else []
    for r in rows:
        status = r["status"] + (f": {r['error']}".replace("|", "\\|") if r.get("error") else "")
        if r["status"] in DONE:
            per_run.append([r["run"], status, _num(r["success"]), _num(r["optimal"]),
                            _num(r["val_success"]), str(r["epochs"]), _num(r["s_per_epoch"], 1),
                            _num(r["step_ms"], 0), _num(r["fwd_iters"], 1), _num(r["peak_mb"], 0),
                            _num(r["executed"]), *(_num(r["workspace"]) for _ in ws)])
        else:  # a status, never a number
            per_run.append([r["run"], status, r["status"], *["–"] * (8 + len(ws))])
    return "\n".join([
        f"# Results: {grid.out}", "",
        f"Test split, each run's best checkpoint by validation; mean ± sample std over {over}, "
        "of the runs with a result (a failed run is counted, never averaged; a diverged run, "
        "its best checkpoint's numbers, is averaged in, and a cell with a diverged run or one "
        "below 20 % is in italics, as in the paper). executed: "
        + (f"MuJoCo executed success of the cell's best run on {grid.executed} test scenes"
           if grid.executed else "off in this grid ([evaluate] executed = N)")
        + ("; workspace: the run's planner behind the mapper of "
           + ", ".join(f"{run} ({b} bins)" for b, run in grid.mapper_from)
           + " (evaluate --mapper-from), on the test images" if ws else "")
        + ". s/epoch: median per run, mean over runs; fwd it: forward solver iterations per "
        "sample at the last validation (unrolled: K); peak MB: the largest (CPU: resident "
        "set, GPU: CUDA allocated).",
        "", *md_table(["task", "planner", *([] if grid.average_k else ["K"]), "runs",
                       "%success", "%optimal", "executed %", "s/epoch", "fwd it", "peak MB"],
                      table),
        *_sweep_markdown(sweep),
        *(["", "## By planner", "",
            "Test %success, mean ± sample std over seeds (each seed's value in parentheses): "
            "cspace-N on the true N-bin C-space, workspace-N behind [evaluate] mapper_from's "
            "mapper.", "", *planner_table(by_planner(rows), {}, seeds=True)]
          if grid.kind == "recipe" else []),
        "", "## Runs", "",
        *md_table(["run", "status", "%success", "%optimal", "val %success", "epochs",
                   "s/epoch", "step ms", "fwd it", "peak MB", "executed %", *ws], per_run)]) + "\n"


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
            *md_table(["task", "planner", "plans bins", "K", "x K", "%success", "%optimal",
                       "met tol %", "fwd it"], table)]


def write_csv(path: Path, rows: list[dict]) -> None:
    with replace_when_done(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)


def figures(grid: Grid, rows: list[dict], folder: Path, sweep: list[dict]) -> list[Path]:
    """success_vs_k.png, cost_vs_k.png and curves.png (a row of panels per task, means over the
    finished runs' seeds) and, with a test-time K sweep, success_vs_test_k.png."""
    from arm_idp.figures import pyplot

    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    done = [(s, r) for s, r in zip(grid.runs, rows) if r["status"] in DONE]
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
        paths.append(_save(fig, folder / name))
    if sweep:
        paths.append(sweep_figure(sweep, folder / "success_vs_test_k.png"))
    return paths


def sweep_figure(sweep: list[dict], path: Path) -> Path:
    """Test %success of each cell's best run vs test-time K (as a multiple of its K), one panel
    per task, a line per planner and planned resolution: flat lines are fixed points."""
    from arm_idp.figures import pyplot

    tasks = list(dict.fromkeys((r["task"], r["bins"], r["label"]) for r in sweep))
    fig, axes = pyplot().subplots(1, len(tasks), squeeze=False, figsize=(4.5 * len(tasks), 3.2))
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
        scales = sorted({r["k_scale"] for r in at}) or [1]
        ax.set_xticks(scales, [f"{x:g}" for x in scales])
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    return _save(fig, path)


def _save(fig: Any, path: Path) -> Path:
    from arm_idp.figures import pyplot

    fig.tight_layout()
    with replace_when_done(path) as tmp:
        fig.savefig(tmp, dpi=110)
    pyplot().close(fig)
    return path


def val_curve(spec: RunSpec) -> list[float]:
    """Validation %success per epoch (an epoch without validation repeats the last value)."""
    out = []
    for row in runs.read_metrics(spec.out):
        value = row.get("val/success")
        out.append(100 * value if value is not None else (out[-1] if out else 0.0))
    return out


def collect(grid: Grid) -> list[dict]:
    """Writes results.md, the CSVs and figures/ into the experiment; prints results.md."""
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
    # a published experiment holds only each cell's best run: collect would table the rest missing
    if any((grid.out / RUNS_FOLDER).glob("*/data.json")):
        raise GridError(f"{grid.out} is a published experiment (each cell's best run, its tables "
                        "as collect made them): collect the experiment it was published from")
    collect(grid)
    return 0
