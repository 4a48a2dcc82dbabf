"""`verify`: re-check published results from scratch: regenerate each data file from its recorded
command (gen is deterministic), re-run each evaluation as its JSON was made and compare each
number at the digits the tables print; exit codes and `--record`: docs/cli.md."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from arm_idp import runs
from arm_idp.config import atomic_write_text, git_commit
from arm_idp.datafile.format import DatasetError
from arm_idp.lab.publish import DATA_FILE, GEN_COMMAND, VerifyError, evaluations, split_digests

# the numbers verify compares, at the digits the tables print them (percent for fractions)
_PERCENT = {"success": 2, "optimal": 2, "episode_success": 2, "episode_optimal": 2,
            "fwd_converged": 1, "mapper_accuracy": 2}
_PLAIN = {"mapper_iou_pooled": 3, "mapper_iou_per_scene": 3, "fwd_iters": 1}
_EXECUTED = {"executed_success": 2, "plan_success": 2}
_EXECUTION_SECONDS = 0.12  # one plan executed in MuJoCo (2,000 of i32-ws36-b7sdf-e4's: ~250 s)


@dataclass
class Check:
    """One published evaluation to redo: its file, its doc and evaluate's flags for it."""

    path: Path
    doc: dict[str, Any]
    argv: list[str]


def published_runs(folder: Path) -> list[Path]:
    """Every published run (a folder with best.pt) under `folder`, sorted, each one complete."""
    if not folder.is_dir():
        raise VerifyError(f"{folder} is not a folder")
    found = sorted(p.parent for p in folder.rglob("best.pt"))
    if not found:
        raise VerifyError(f"{folder} holds no published run (a folder with best.pt, config.json, "
                          f"test.json and {DATA_FILE}: experiments publish makes one)")
    for run in found:
        for name in (runs.CONFIG_FILE, "test.json", DATA_FILE):
            if not (run / name).is_file():
                raise VerifyError(f"{run}: no {name}; not a published result (experiments "
                                  "publish RUN --to DIR writes it)")
    return found


def _gen_argv(command: str, out: Path) -> list[str]:
    """gen's flags from a recorded command line, writing to `out`."""
    words = shlex.split(command)
    if tuple(words[:3]) != GEN_COMMAND or (len(words) > 3 and words[3] == "merge") \
            or any(w.startswith("--shard") for w in words):
        raise ValueError("not a single gen command (a merge of shards is not regenerated)")
    argv, rest = [], iter(words[3:])
    for w in rest:
        if w == "--out":
            next(rest, None)  # its value
        elif not w.startswith("--out="):
            argv.append(w)
    return [*argv, "--out", str(out), "--force", "--no-progress"]


def _matches(path: Path, record: dict[str, Any]) -> list[str]:
    """The arrays of `path` whose digests differ from the record's ([] when all agree)."""
    bad = []
    for split, digests in record["digests"].items():
        now = split_digests(path, split)
        bad += [f"{split}/{name}" for name in sorted(set(digests) | set(now))
                if digests.get(name) != now.get(name)]
    return bad


def resolve_data(name: str, record: dict[str, Any], data_dir: Path) -> Path:
    """A local file with the recorded data: `name` itself, data_dir's copy, or regenerated there."""
    for path in (Path(name), data_dir / Path(name).name):
        try:
            if path.is_file() and not _matches(path, record):
                return path
        except DatasetError:
            pass  # unreadable or foreign: regenerate
    out = data_dir / Path(name).name
    try:
        argv = _gen_argv(record["command"], out)
    except ValueError as e:
        raise VerifyError(f"{name}: cannot be regenerated from {record['command']!r}: {e}") \
            from None
    print(f"regenerating {name}: python -m arm_idp.gen {shlex.join(argv)}", flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    # the recorded command, run as typed (a library never drives a CLI in its own process)
    if subprocess.run([sys.executable, "-m", "arm_idp.gen", *argv]).returncode != 0:
        raise VerifyError(f"{name}: python -m arm_idp.gen {shlex.join(argv)} failed")
    bad = _matches(out, record)
    if bad:
        raise VerifyError(f"{name}: regenerated as {out}, but {len(bad)} array(s) differ from the "
                          f"published digests ({', '.join(bad[:3])}): gen no longer makes this "
                          f"data (recorded at commit {record['attrs'].get('git_commit')})")
    return out


def plan_checks(run: Path, data: dict[str, Path]) -> list[Check]:
    """evaluate's flags that redo each of a published run's evaluations."""
    checks = []
    for path, doc in evaluations(run):
        argv = ["--run", str(run), "--split", doc["split"], "--data", str(data[doc["data"]])]
        if doc["policy"] != "planner":
            argv += ["--policy", doc["policy"]]
        elif doc["k"] is not None:
            argv += ["--k", str(doc["k"])]
            if doc["tol"] is not None:  # spelled out: an evaluation at the same K and tolerance
                argv += ["--tol", repr(doc["tol"])]  # shares test.json's evaluate run
        if doc["bins"] != doc["trained_bins"]:
            argv += ["--bins", str(doc["bins"])]
        if doc["limit"] is not None:
            argv += ["--limit", str(doc["limit"])]
        if doc.get("mapper_run"):  # a C-space run's planner behind a published mapper
            argv += ["--mapper-from", doc["mapper_run"]]
        if doc.get("executed"):
            argv += ["--executed", str(doc["executed"]["n"])]
            argv += ["--dynamic"] if doc.get("executed_dynamic") else []
        checks.append(Check(path, doc, argv))
    return checks


def shared_runs(checks: list[Check]) -> list[list[Check]]:
    """The checks grouped by the evaluate run that redoes them: those with the same flags share
    one, and a check without --executed rides along with an executed one of otherwise the same
    flags (MuJoCo runs after the planner's evaluation and changes none of its numbers)."""
    groups: dict[tuple[str, ...], list[Check]] = {}
    for check in checks:
        groups.setdefault(tuple(check.argv), []).append(check)
    for key in [k for k in groups if "--executed" in k]:
        i = key.index("--executed")
        plain = tuple(w for w in key[:i] + key[i + 2:] if w != "--dynamic")
        if plain in groups:
            groups[key] += groups.pop(plain)
    return list(groups.values())


def printed_numbers(doc: dict[str, Any]) -> dict[str, str]:
    """An evaluation's numbers as the tables print them (fractions in %), by key."""
    executed = doc.get("executed") or {}
    out = {}
    for source, keys, scale in ((doc, _PERCENT, 100.0), (doc, _PLAIN, 1.0),
                                (executed, _EXECUTED, 100.0)):
        for key, digits in keys.items():
            if source.get(key) is not None:
                out[key] = f"{scale * source[key]:.{digits}f}"
    return out


def compare(published: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """'KEY PUBLISHED -> NOW' for each published number that differs at its printed digits."""
    old, new = printed_numbers(published), printed_numbers(now)
    return [f"{key} {value} -> {new.get(key)}" for key, value in old.items()
            if new.get(key) != value]


def expected_seconds(doc: dict[str, Any]) -> float:
    """What an evaluation took when recorded: the planner's loop plus its MuJoCo executions (their
    own seconds, or _EXECUTION_SECONDS a plan where the JSON predates them)."""
    executed = doc.get("executed") or {}
    execution = executed.get("seconds", _EXECUTION_SECONDS * executed.get("n", 0))
    return doc.get("seconds", 0.0) + execution


def _evaluate(check: Check, threads: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "eval.json"
        argv = [sys.executable, "-m", "arm_idp.evaluate", *check.argv, "--json", str(out),
                "--threads", str(threads), "--no-progress"]
        proc = subprocess.run(argv, capture_output=True, text=True)
        if proc.returncode != 0:
            lines = (proc.stderr or proc.stdout).strip().splitlines() or ["(no output)"]
            raise VerifyError(f"{check.path}: evaluate failed (exit {proc.returncode}): "
                              f"{lines[-1]}")
        return json.loads(out.read_text())


# what an evaluation measured (what --record rewrites); the rest says what was evaluated
_MEASURED = ("seconds", "success", "optimal", "episode_success", "episode_optimal", "loss",
             "fwd_iters", "fwd_residual", "fwd_converged", "executed")


def record_moved(path: Path, published: dict[str, Any], now: dict[str, Any],
                 moved: list[str]) -> None:
    """Rewrites `path` with `now`'s measured values and a "recorded" entry (commit, `moved`)."""
    doc = dict(published)
    for key, value in now.items():
        if key in doc and (key in _MEASURED or key.startswith(("mapper_", "oracle_"))):
            doc[key] = value
    doc["recorded"] = {"commit": git_commit(), "by": "experiments verify --record",
                       "moved": moved}
    atomic_write_text(json.dumps(doc, indent=2) + "\n", path)


def verify(folders: list[Path], data_dir: Path, jobs: int, threads: int, write: bool) -> int:
    """Re-checks every published run under `folders`: 0 when every number agrees or was recorded."""
    t0 = time.monotonic()
    found = sorted({run for folder in folders for run in published_runs(folder)})
    folder = " ".join(map(str, folders))  # what the summary lines name
    records: dict[str, dict[str, Any]] = {}
    for run in found:
        try:
            runs.read_checkpoint(run / "best.pt")
            for name, record in json.loads((run / DATA_FILE).read_text()).items():
                records.setdefault(name, record)
        except runs.RunError as e:
            raise VerifyError(str(e)) from None
        except (OSError, ValueError, AttributeError) as e:
            raise VerifyError(f"{run / DATA_FILE}: unreadable ({e})") from None
    data = {name: resolve_data(name, record, data_dir) for name, record in records.items()}
    checks = [c for run in found for c in plan_checks(run, data)]
    # longest first, so no long one starts last
    groups = sorted(shared_runs(checks), key=lambda g: -max(expected_seconds(c.doc) for c in g))
    print(f"verify {folder}: {len(found)} runs, {len(checks)} evaluations in {len(groups)} "
          f"evaluate runs, {len(data)} data files; {jobs} at a time", flush=True)
    done = iter(range(1, len(groups) + 1))

    def evaluate(group: list[Check]) -> dict[str, Any]:
        start = time.monotonic()
        now = _evaluate(group[0], threads)
        print(f"[{next(done)}/{len(groups)}] {group[0].path}: {time.monotonic() - start:.0f} s",
              flush=True)
        return now

    with ThreadPoolExecutor(jobs) as pool:  # each evaluate run is its own process
        results = list(pool.map(evaluate, groups))
    mismatches, numbers, recorded = 0, 0, 0
    for group, now in zip(groups, results):
        for check in group:
            numbers += len(printed_numbers(check.doc))
            moved = compare(check.doc, now)
            if write and moved:
                record_moved(check.path, check.doc, now, moved)
                print(f"RECORDED {check.path}: {'; '.join(moved)}", flush=True)
                recorded += len(moved)
                continue
            for line in moved:
                print(f"MISMATCH {check.path}: {line}", flush=True)
                mismatches += 1
    took = (time.monotonic() - t0) / 60
    if recorded:
        print(f"verify {folder}: {recorded} of {numbers} numbers moved and were recorded "
              f"({took:.1f} min)")
        return 0
    if mismatches:
        print(f"verify {folder}: {mismatches} of {numbers} numbers differ ({took:.1f} min)")
        return 1
    print(f"verify {folder}: all {numbers} numbers of {len(checks)} evaluations of {len(found)} "
          f"runs agree ({took:.1f} min)")
    return 0

