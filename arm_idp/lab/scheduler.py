"""Runs a grid: `plan_jobs` (what to train and evaluate, each stage after the one it starts
from), `run_jobs` (at most --jobs `train` / `evaluate` processes at a time, logs under
EXP/logs/), `cmd_run` (lock, progress, summary). Run states: docs/experiments.md."""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from arm_idp import runs
from arm_idp.config import (Interrupted, atomic_write_text, raise_if_interrupted,
                            signals_as_interrupt)
from arm_idp.lab.grid import PROG, Grid, GridError
from arm_idp.lab.recipes import write_records
from arm_idp.lab.state import (DONE, changed_flags, current_eval, eval_output, failed_marker,
                               log_path, mapper_points, read_json, run_state,
                               sweep_points)

_INTERRUPTED = (130, 143, -signal.SIGINT, -signal.SIGTERM)  # train stopped by a signal
_POLL_S = 0.1
_OUTCOMES = ("done", "diverged", "failed", "interrupted", "blocked")  # of a job, by `run_jobs`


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
    common = ["--threads", str(threads), "--no-progress"]
    changed = [(s, flags) for s in grid.runs if (flags := changed_flags(s))]
    if changed:  # never retrain over a result, never report it under flags it was not run with
        spec, flags = changed[0]
        what = f"stage {spec.task} ({spec.out})" if grid.kind == "recipe" else str(spec.out)
        raise GridError(
            f"{grid.path}: {len(changed)} run(s) were trained with other flags than the "
            f"{grid.kind} now gives, e.g. {what}: {', '.join(flags)}; move them aside (or restore "
            f"the {grid.kind}): `run` does not overwrite a trained run")
    states = {}
    for spec in grid.runs:
        log = log_path(spec, "train")
        if retry:
            failed_marker(log).unlink(missing_ok=True)
        state = states[spec.name] = run_state(spec)
        finished += state in DONE
        if state == "failed":
            failed.append(("train", spec.name, log))
        elif state not in DONE:
            blocked = [a for a in spec.after if states[a] in ("failed", "diverged", "blocked")]
            if blocked:  # a stage starts only from a run that trained to its end
                states[spec.name] = "blocked"
                failed.append((f"blocked by {blocked[0]} ({states[blocked[0]]})", spec.name, log))
                continue
            extra = {"partial": ["--resume"], "stale": ["--force"], "new": []}[state]
            trains.append(Job("train", spec.name, [*spec.argv, *common, *extra], log,
                              spec.out / "test.json",
                              {"partial": "resume", "stale": "start over"}.get(state, "new"),
                              after=tuple(a for a in spec.after if states[a] not in DONE)))
    wanted = grid.executed or grid.k_scale or grid.mapper_from
    executed = [*(["--executed", str(grid.executed)] if grid.executed else []),
                *(["--dynamic"] if grid.dynamic else [])]  # MuJoCo's flags, of both jobs below
    pending = {j.name for j in trains}  # a recipe evaluates a last stage once it is trained
    for best in grid.evaluated(pending) if wanted else ():
        points = sweep_points(grid, best)
        todo: list[tuple[Path, Path, list[str], str]] = []  # (log, product, argv, note)
        if grid.executed:
            todo.append((log_path(best, "evaluate"), eval_output(grid, best),
                         ["--run", str(best.out), *executed, *common],
                         "the best run of its cell" if grid.kind == "grid" else "a last stage"))
        for m in dict.fromkeys(m for m, *_ in points):  # one job per resolution, its K sweep
            missing = [(k, path) for b, k, _, path in points
                       if b == m and current_eval(path, best) is None]
            if missing:  # the K an interrupted sweep finished keep their files
                other = [] if m == best.bins else ["--bins", str(m)] + (
                    ["--data", grid.eval_data] if grid.eval_data else [])
                todo.append((log_path(best, f"sweep{m}"), missing[-1][1],
                             ["--run", str(best.out), "--k", *(str(k) for k, _ in missing),
                              *other, *common], f"test-time K sweep at {m} bins"))
        for b, mapper, out in mapper_points(grid, best):
            todo.append((log_path(best, f"mapper{b}"), out,
                         ["--run", str(best.out), "--mapper-from", mapper, *common, *executed],
                         f"behind the mapper of {mapper}"))
        for log, out, argv, note in todo:
            if retry:
                failed_marker(log).unlink(missing_ok=True)
            if failed_marker(log).is_file():
                failed.append(("evaluate", best.name, log))
            elif current_eval(out, best) is None:  # none yet, or of a best.pt since replaced
                stale = out.is_file() or any(p.is_file() for _, _, _, p in points)
                evals.append(Job("evaluate", best.name, [*argv, *["--force"] * stale], log, out,
                                 note, after=(best.name,) if best.name in pending else ()))
    return trains, evals, finished, failed


def _last_line(log: Path) -> str:
    lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    return ([ln for ln in lines if ln.startswith("error:")] or lines or ["(empty log)"])[-1]


def _took(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def run_jobs(jobs: list[Job], n: int, threads: int, heartbeat: float) -> dict[str, list[Job]]:
    """Runs `jobs`, n at a time, each its own process (session) with its log; prints progress."""
    out: dict[str, list[Job]] = {key: [] for key in _OUTCOMES}
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    pending, running, beat = list(jobs), [], time.monotonic()
    try:
        while pending or running:
            done = {j.name for j in out["done"]}
            ended = {j.name for key in _OUTCOMES[1:] for j in out[key]}
            for job in [j for j in pending if ended.intersection(j.after)]:
                pending.remove(job)  # it would start from a run that did not train to its end
                out["blocked"].append(job)
                print(f"blocked {job.kind} {job.name}: it starts from "
                      f"{sorted(ended.intersection(job.after))[0]}, which did not finish",
                      flush=True)
            # evaluations first: short, of a run already done, their numbers come before the
            # next long training's
            ready = sorted((j for j in pending if done.issuperset(j.after)),
                           key=lambda j: j.kind != "evaluate")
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
            for job, proc, start, log in [r for r in running if r[1].poll() is not None]:
                running.remove((job, proc, start, log))
                log.close()
                out[_finished(job, proc.returncode, time.monotonic() - start)].append(job)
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
    from arm_idp.learn import DIVERGED_EXIT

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
        doc = read_json(job.product) or {}
        ex = doc.get("executed", {}).get("executed_success")
        what = (f"executed success {100 * ex:.2f} %" if ex is not None else
                f"test success {100 * doc.get('success', float('nan')):.2f} %")
        print(f"done {job.kind} {job.name} in {_took(seconds)}: {what}", flush=True)
        return "done"
    if rc in _INTERRUPTED:
        print(f"stopped {job.kind} {job.name} by a signal; `run` again resumes it", flush=True)
        return "interrupted"
    error = _last_line(job.log)
    atomic_write_text(json.dumps({"rc": rc, "error": error}) + "\n", failed_marker(job.log))
    print(f"FAILED {job.kind} {job.name} (exit {rc}) after {_took(seconds)}: {error}; "
          f"log {job.log}", flush=True)
    return "failed"


def _check_eval_bins(grid: Grid) -> None:
    """Before any training: [evaluate] bins missing from their data, mapper_from without best.pt."""
    from arm_idp.datafile.format import DatasetError, file_attrs, open_checked

    for run in dict(grid.mapper_from).values():
        if not (Path(run) / "best.pt").is_file():
            raise GridError(f"{grid.path}: [evaluate] mapper_from {run} holds no best.pt (a "
                            "workspace run: train --mapper)")
    files = [grid.eval_data] if grid.eval_data else {s.data for s in grid.runs if not s.has_mapper}
    for data in sorted(files) if grid.eval_bins else ():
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
    else:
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
    print(f"{grid.kind} {grid.path} in {grid.out}: {len(grid.runs)} runs, {finished} finished "
          f"before, {len(earlier)} failed before, {len(trains)} to train, {args.jobs} at a time, "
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
            error = (read_json(failed_marker(log)) or {}).get("error")
            print(f"  {kind} {name}: {error}; log {log}")
    print(f"table: {PROG} collect {grid.out}")
    return 1 if failed or stopped else 0
