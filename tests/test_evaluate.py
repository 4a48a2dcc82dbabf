"""`python -m arm_idp.evaluate` on the tiny runs: metrics per K, the mapper + BFS baseline,
MuJoCo execution, and every bad input, fault and interruption in one line."""

import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from test_dataset import scribble_chunk  # corrupt-file fixtures
from tiny_runs import BINS, _corrupt_at, _one_error_line, _only_line

from arm_idp import evaluate, evaluation, runs
from arm_idp.lab import verify
from arm_idp.config import REPO_ROOT
from arm_idp.dataset import ArmDataset


def test_load_run_predict_and_evaluate(cspace_run, data, capsys, tmp_path):
    run = runs.load_run(cspace_run, "cpu", k=12)
    assert run.planner.config["k"] == 12 and run.mapper is None
    ds = ArmDataset(data, "test", BINS)
    single = evaluation.predict_actions(run, ds[0])
    assert single.shape == (1, BINS, BINS) and single.dtype == torch.int64
    assert int(single.min()) >= 0 and int(single.max()) <= 3
    out = tmp_path / "eval.json"
    assert evaluate.main(["--run", str(cspace_run), "--k", "12", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["k"] == 12 and doc["trained_k"] == 8 and doc["samples"] == 16
    assert re.search(r"K=12 test \(16 scenes\): success", capsys.readouterr().out)
    # the trained K reproduces test.json exactly
    assert evaluate.main(["--run", str(cspace_run), "--json", str(out), "--force"]) == 0
    test = json.loads((cspace_run / "test.json").read_text())
    assert json.loads(out.read_text())["success"] == pytest.approx(test["success"])


class _TableMapper(torch.nn.Module):
    """A mapper that looks each image up in a table of (image, logits): a perfect mapper when
    the logits are ±20 from the true C-space, a blind one when they say "all free"."""

    name = "table"

    def __init__(self, data, split, blind=False):
        super().__init__()
        ds = ArmDataset(data, split, BINS, with_image=True)
        self.table = {}
        for i in range(len(ds)):
            occ = ds[i]["occupancy"]
            logits = torch.full_like(occ, -20.0) if blind else 40.0 * occ - 20.0
            self.table[ds[i]["workspace"].numpy().tobytes()] = logits
        self.config = {"image_size": int(ds.attrs["image_size"])}

    def forward(self, image):
        return torch.stack([self.table[im.cpu().numpy().tobytes()] for im in image])


def test_test_json_and_an_evaluation_are_one_document(cspace_run, tmp_path):
    """train's test.json and evaluate's JSON come from one writer (evaluation.document): the
    same keys in the same order (test.json adds val_success and epochs_done), the same values
    for the same checkpoint, K and data."""
    out = tmp_path / "eval.json"
    assert evaluate.main(["--run", str(cspace_run), "--json", str(out), "--no-progress"]) == 0
    ev, test = (json.loads(p.read_text()) for p in (out, cspace_run / "test.json"))
    assert list(test) == [*ev, "val_success", "epochs_done"]
    for key in set(ev) - {"seconds", "run"}:
        assert test[key] == pytest.approx(ev[key]) if isinstance(ev[key], float) \
            else test[key] == ev[key], key


def test_a_test_json_of_an_older_version_reads_in_todays_schema(cspace_run):
    """Before one writer, test.json held no run, planner, resolution, tolerance or data, and
    named its checkpoint "best.pt": `upgraded` (what verify and publish read through) fills
    them from config.json as train tested, equal to what train writes today."""
    test = json.loads((cspace_run / "test.json").read_text())
    config = json.loads((cspace_run / "config.json").read_text())
    new_keys = ("run", "policy", "planner", "mapper", "bins", "trained_bins", "trained_k", "tol",
                "data", "limit")
    old = {**{k: v for k, v in test.items() if k not in new_keys}, "checkpoint": "best.pt"}
    assert list(evaluation.upgraded(old, config)) == list(test)
    assert evaluation.upgraded(old, config) == {**test, "run": config["train"]["out"]}
    assert evaluation.upgraded(test, config) == test  # today's document: unchanged


def _evaluate_with_mapper(monkeypatch, ws_run, tmp_path, mapper, *extra):
    """`evaluate --policy bfs` through the real path, the run's mapper replaced by `mapper`."""
    monkeypatch.setattr(runs, "build_mapper_from", lambda ckpt: mapper)
    run = tmp_path / "run"
    shutil.copytree(ws_run, run)
    argv = ["--run", str(run), "--policy", "bfs", "--no-progress", *extra]
    assert evaluate.main(argv) == 0
    (path,) = run.glob("eval-*.json")
    return path, json.loads(path.read_text())


def test_mapper_and_bfs_on_a_perfect_mapper_is_the_expert(ws_run, data, tmp_path, monkeypatch,
                                                          capsys):
    """Mapper + BFS with a perfect map: 100 % success and optimal over every cell, the stored
    episodes, and every plan executed in MuJoCo without contact (the expert's own scores)."""
    perfect = _TableMapper(data, "test")
    path, doc = _evaluate_with_mapper(monkeypatch, ws_run, tmp_path, perfect, "--executed", "16")
    assert path.name == "eval-test-best-bfs-executed16.json"  # the policy is in the name
    assert doc["policy"] == "bfs" and doc["k"] is None and doc["samples"] == 16
    assert doc["success"] == doc["optimal"] == doc["episode_success"] == 1.0
    assert doc["mapper_iou_pooled"] == doc["mapper_iou_per_scene"] == doc["mapper_accuracy"] == 1
    assert "loss" not in doc and doc.get("oracle_success") is None  # no planner ran
    ex = doc["executed"]
    assert ex["policy"] == "run-bfs" and ex["n"] == 16 and ex["executed_success"] == 1.0
    assert ex["contact"] == ex["missed_goal"] == 0.0
    out = capsys.readouterr().out
    assert re.search(r"table mapper \+ BFS n8 test \(16 scenes\): success 100\.00% optimal "
                     r"100\.00% .*iou pooled 1\.000 per-scene 1\.000.*executed 100\.00%", out)


def test_mapper_and_bfs_plans_on_the_mappers_map_not_the_truth(ws_run, data, tmp_path,
                                                               monkeypatch):
    """A blind mapper (everything free): BFS walks straight into obstacles the map lacks, so
    the policy reads the mapper's map and is scored on the true C-space."""
    blind = _TableMapper(data, "test", blind=True)
    _, doc = _evaluate_with_mapper(monkeypatch, ws_run, tmp_path, blind)
    assert doc["success"] < 1.0 and doc["mapper_iou_pooled"] == 0.0
    run = runs.load_run(ws_run, "cpu")  # the real mapper: the same path gives a valid score
    sample = ArmDataset(data, "test", BINS, with_image=True)[0]
    acts = evaluation.predict_actions(run, sample, "bfs")
    assert acts.shape == (1, BINS, BINS) and acts.dtype == torch.int64


def test_mapper_from_puts_a_workspace_runs_mapper_in_front_of_a_cspace_planner(
        cspace_run, ws_run, tmp_path, capsys):
    """--mapper-from: the C-space run's planner plans on the workspace run's map. The mapper
    scores are the workspace run's own, the true C-space score is the C-space run's own; the
    file says whose mapper. A C-space run as the source, or a mapper of other bins, is one line."""
    out, own_ws, own_c = (tmp_path / f"{n}.json" for n in ("borrowed", "ws", "c"))
    for argv in (["--run", str(cspace_run), "--mapper-from", str(ws_run), "--json", str(out)],
                 ["--run", str(ws_run), "--json", str(own_ws)],
                 ["--run", str(cspace_run), "--json", str(own_c)]):
        assert evaluate.main([*argv, "--no-progress"]) == 0
    doc, ws, c = (json.loads(p.read_text()) for p in (out, own_ws, own_c))
    assert doc["mapper_run"] == str(ws_run) and doc["mapper"] == ws["mapper"]
    assert doc["planner"] == c["planner"] and doc["run"] == str(cspace_run)
    for key in ("mapper_iou_pooled", "mapper_accuracy", "mapper_bce"):
        assert doc[key] == pytest.approx(ws[key]), key
    assert doc["oracle_success"] == pytest.approx(c["success"])
    # verify redoes it behind the same mapper: its command gives the same numbers
    copy = tmp_path / "published"
    shutil.copytree(cspace_run, copy)
    (copy / "eval-test-best-mapper.json").write_text(out.read_text())
    (check,) = [c for c in verify.plan_checks(copy, {doc["data"]: Path(doc["data"])})
                if c.path.name == "eval-test-best-mapper.json"]
    assert check.argv[check.argv.index("--mapper-from") + 1] == str(ws_run)
    again = tmp_path / "again.json"
    assert evaluate.main([*check.argv, "--json", str(again), "--no-progress"]) == 0
    assert json.loads(again.read_text())["success"] == doc["success"]
    cfg = evaluation.EvalConfig(run=str(cspace_run), mapper_from=str(ws_run))
    name = evaluation.default_output(cspace_run, cfg, 8, "d.h5", "d.h5").name
    assert name == f"eval-test-best-k8-mapper-{ws_run.name}.json"
    capsys.readouterr()
    before = sorted(p.name for p in cspace_run.iterdir())
    for extra, message in (([str(cspace_run)], r"is a C-space run: it has no mapper"),
                           ([str(ws_run), "--bins", str(2 * BINS)],
                            rf"maps {BINS}-bin C-spaces; .* plans {2 * BINS}-bin grids")):
        with pytest.raises(SystemExit) as exc:
            evaluate.main(["--run", str(cspace_run), "--mapper-from", *extra])
        assert exc.value.code == 2
        _one_error_line(capsys.readouterr().err, message)
    assert sorted(p.name for p in cspace_run.iterdir()) == before  # nothing written


def test_policy_bfs_without_a_mapper_is_refused_in_one_line(cspace_run, capsys):
    before = sorted(p.name for p in cspace_run.iterdir())
    with pytest.raises(SystemExit) as exc:
        evaluate.main(["--run", str(cspace_run), "--policy", "bfs"])
    assert exc.value.code == 2
    _one_error_line(capsys.readouterr().err,
                    r"^python -m arm_idp\.evaluate: error: --policy bfs plans on a mapper's "
                    r"C-space and .*cspace has no mapper")
    assert sorted(p.name for p in cspace_run.iterdir()) == before  # nothing written


def test_evaluate_bad_input(tmp_path, capsys):
    for argv, pattern in (
        (["--run", str(tmp_path / "nope")], r"run directory .* does not exist"),
        ([], r"the following arguments are required: --run"),
        (["--run", str(tmp_path), "--split", "dev"], r"unknown split 'dev'"),
        (["--run", str(tmp_path), "--dynamic"], r"--dynamic needs --executed N"),
        (["--run", str(tmp_path), "--threads", "0"], r"--threads must be >= 1, got 0"),
        (["--run", str(tmp_path), "--planner-opt", "x"], r"unrecognized arguments: --planner-opt"),
        (["--run", str(tmp_path), "--policy", "astar"],
         r"unknown policy 'astar'; choose from \['planner', 'bfs'\]"),
        (["--run", str(tmp_path), "--policy", "bfs", "--k", "5"],
         r"--k sets the planner's iterations; --policy bfs does not use the planner"),
    ):
        with pytest.raises(SystemExit) as exc:
            evaluate.main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        _only_line(err, pattern)
        assert err.startswith("python -m arm_idp.evaluate: error: "), err
        assert list(tmp_path.iterdir()) == []  # no eval JSON, nothing else


def test_corrupt_sample_stops_evaluate_with_one_line(cspace_run, monkeypatch, capsys, tmp_path):
    _corrupt_at(monkeypatch, "test", 3)
    out = tmp_path / "e.json"
    assert evaluate.main(["--run", str(cspace_run), "--json", str(out), "--no-progress"]) == 1
    _one_error_line(capsys.readouterr().err, r"^error: .*test index 3: corrupt chunk.*; nothing "
                                             r"written$")
    assert list(tmp_path.iterdir()) == []


def _evaluate_cli(*argv, **kwargs):
    """`python -m arm_idp.evaluate ARGV` as a user runs it (stderr whole: HDF5's own prints too)."""
    return subprocess.run([sys.executable, "-m", "arm_idp.evaluate", *map(str, argv)],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=300, **kwargs)


def test_corrupt_mjcf_chunk_stops_evaluate_executed_in_one_line(cspace_run, data, tmp_path):
    bad = scribble_chunk(data, tmp_path / "bad.h5", "test/mjcf", 1)
    before = sorted(p.name for p in cspace_run.iterdir())
    done = _evaluate_cli("--run", cspace_run, "--data", bad, "--executed", 16, "--no-progress",
                         "--json", tmp_path / "e.json", "--threads", 1)
    assert done.returncode == 1, done.stderr  # a fault met while working, not a usage error
    _only_line(done.stderr, rf"^error: {re.escape(str(bad))}: cannot read test scene \d+: .+; "
                            r"nothing written$")
    assert os.listdir(tmp_path) == ["bad.h5"]  # no eval JSON, no temporary
    assert sorted(p.name for p in cspace_run.iterdir()) == before


def test_evaluate_refuses_more_executions_than_the_split(cspace_run, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # as replay --count: never clamped behind one's back
        evaluate.main(["--run", str(cspace_run), "--executed", "17", "--json",
                       str(tmp_path / "e.json")])
    assert exc.value.code == 2
    _only_line(capsys.readouterr().err,
               r"^python -m arm_idp\.evaluate: error: --executed 17: test has 16 scenes$")
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_stops_evaluate_with_one_line_and_no_json(cspace_run, tmp_path, monkeypatch,
                                                         capsys):
    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluation, "executed_success", ctrl_c)
    out = tmp_path / "e.json"
    assert evaluate.main(["--run", str(cspace_run), "--executed", "2", "--json", str(out),
                          "--no-progress"]) == 130
    _only_line(capsys.readouterr().err, r"^interrupted \(SIGINT\): nothing written$")
    assert list(tmp_path.iterdir()) == []


def test_sigterm_stops_evaluate_executed_with_one_line_and_no_json(cspace_run, tmp_path):
    started, out = tmp_path / "started", tmp_path / "e.json"
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_EVALUATE, str(started), "--run", str(cspace_run),
         "--executed", "16", "--no-progress", "--threads", "1", "--json", str(out)],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not started.exists():  # executing the plans, inside signals_as_interrupt
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err
    _only_line(err, r"^interrupted \(SIGTERM\): nothing written$")
    assert os.listdir(tmp_path) == ["started"]  # no JSON under the final name, no temporary


def test_evaluate_full_disk_and_read_only_json(cspace_run, tmp_path, monkeypatch, capsys,
                                               readonly_dir):
    with pytest.raises(SystemExit) as exc:  # read-only: refused before the work
        evaluate.main(["--run", str(cspace_run), "--json", str(readonly_dir / "e.json")])
    assert exc.value.code == 2
    _one_error_line(capsys.readouterr().err, r"^python -m arm_idp.evaluate: error: cannot write "
                                             r".*e.json: cannot write in ")
    real_fdopen = os.fdopen

    class Full:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, text):
            self.f.write(text[: len(text) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(runs.os, "fdopen", lambda fd, *a, **k: Full(real_fdopen(fd, *a, **k)))
    out = tmp_path / "full.json"
    assert evaluate.main(["--run", str(cspace_run), "--json", str(out), "--no-progress"]) == 1
    _one_error_line(capsys.readouterr().err, r"^error: No space left on device; nothing written$")
    assert list(tmp_path.iterdir()) == []  # no half JSON under the final name, no temporary


def test_evaluate_names_each_input_and_overwrites_only_with_force(cspace_run, data, tmp_path,
                                                                  capsys):
    run = tmp_path / "run"
    shutil.copytree(cspace_run, run)
    other = tmp_path / "other.h5"
    shutil.copy(data, other)
    base = ["--run", str(run), "--no-progress"]
    assert evaluate.main(base) == 0
    assert evaluate.main([*base, "--limit", "4"]) == 0
    assert evaluate.main([*base, "--data", str(other)]) == 0
    names = sorted(p.name for p in run.glob("eval-*.json"))
    assert names == ["eval-test-best-k8-data-other.json", "eval-test-best-k8-limit4.json",
                     "eval-test-best-k8.json"]
    assert json.loads((run / "eval-test-best-k8-limit4.json").read_text())["samples"] == 4
    before = (run / "eval-test-best-k8.json").read_text()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        evaluate.main(base)
    assert exc.value.code == 2
    _one_error_line(capsys.readouterr().err, r"eval-test-best-k8.json exists; pass --force")
    assert (run / "eval-test-best-k8.json").read_text() == before
    assert evaluate.main([*base, "--force"]) == 0


def test_evaluate_threads_and_progress(cspace_run, tmp_path, capsys, monkeypatch):
    """A progress bar on a terminal; to a file or pipe, only the one summary line (a job log
    would otherwise fill with the bar's redraws)."""
    out = tmp_path / "e.json"
    argv = ["--run", str(cspace_run), "--json", str(out), "--threads", "1", "--force"]
    assert evaluate.main(argv) == 0  # pytest's captured stderr is not a terminal
    assert torch.get_num_threads() == 1
    captured = capsys.readouterr()
    assert "evaluate test:" not in captured.err and captured.out.count("\n") == 1
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert evaluate.main(argv) == 0
    assert re.search(r"evaluate test: .*\d+/\d+", capsys.readouterr().err)  # a progress bar


# Runs evaluate with each scene's execution slowed, after touching argv[1] (work has started).
_SLOW_EVALUATE = """
import sys, time
from pathlib import Path
from arm_idp import evaluate
from arm_idp.motion import evaluation
real = evaluation.replay_sample
def slow(*args, **kwargs):
    Path(sys.argv[1]).touch()
    time.sleep(0.5)
    return real(*args, **kwargs)
evaluation.replay_sample = slow
raise SystemExit(evaluate.main(sys.argv[2:]))
"""
