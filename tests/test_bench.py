"""Benchmarks as a user runs them: what they print, and their one-line refusals."""
import json
import re

import pytest

from arm_idp import gen
from arm_idp.bench import planners as bench_planners
from arm_idp.bench import stop as bench_stop
from arm_idp.bench import train as bench_train
from arm_idp.config import REPO_ROOT

_I16 = str(REPO_ROOT / "results" / "fixed-point" / "i16-n18-k120")  # a planner at its fixed point


def test_bench_planners_prints_no_profiler_chatter_and_explains_targets(capfd, tmp_path):
    out = tmp_path / "b.json"
    argv = ["--families", "vin", "--bins", "6", "--ks", "30", "80", "--batch-size", "2",
            "--repeats", "1", "--warmup", "0", "--threads", "1", "--device", "cpu",
            "--json", str(out)]
    assert bench_planners.main(argv) == 0
    captured = capfd.readouterr()  # file-descriptor level: the profiler writes from C++
    assert "USDT:" not in captured.err and "profiler_start" not in captured.err
    assert "# vin n=6 k=30:" in captured.err  # the progress lines on stderr are kept
    assert re.search(r"^targets \(IDP against ADP.*process CPU time", captured.out, re.M)
    assert "targets from cpu times" not in captured.out
    assert len(json.loads(out.read_text())["rows"]) == 4


def test_bench_planners_refuses_an_unwritable_json_before_the_work(capsys):
    with pytest.raises(SystemExit) as exc:
        bench_planners.main(["--families", "vin", "--json", "/proc/nope/b.json"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--json /proc/nope/b.json:" in err


def test_bench_train_side_by_side(capsys, tmp_path):
    out = tmp_path / "t.json"
    argv = ["--bins", "6", "--k", "2", "--batch-size", "2", "--steps", "2", "--json", str(out)]
    assert bench_train.main(argv) == 0
    text = capsys.readouterr().out
    assert re.search(r"1 thread\(s\) per run", text)
    assert re.search(r"^alone: +\d+\.\d ms/step$", text, re.M)
    assert len(re.findall(r"^side by side: +\d+\.\d ms/step \(run \d of 2\)$", text, re.M)) == 2
    doc = json.loads(out.read_text())
    assert len(doc["together_s"]) == 2 and doc["ratio"] == pytest.approx(
        max(doc["together_s"]) / doc["alone_s"])


@pytest.mark.parametrize("argv, message", [
    (["--threads", "0"], r"--threads must be >= 1, got 0"),
    (["--steps", "0"], r"--steps must be >= 1, got 0"),
    (["--planner", "nope"], r"unknown planner 'nope'; choose from \["),
])
def test_bench_train_bad_input(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may appear here nor at --json
    with pytest.raises(SystemExit) as exc:
        bench_train.main([*argv, "--json", str(tmp_path / "t.json")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert re.fullmatch(rf"python -m arm_idp\.bench train: error: {message}.*\n", err), err
    assert "Traceback" not in err and list(tmp_path.iterdir()) == []


def test_write_json_failure_is_one_line_and_status_1(tmp_path, capsys):
    from arm_idp.bench import write_json
    from arm_idp.config import OneLineParser

    parser = OneLineParser(prog="python -m arm_idp.bench x")
    assert write_json(parser, tmp_path / "ok.json", {"a": 1}) == 0
    assert json.loads((tmp_path / "ok.json").read_text()) == {"a": 1}
    (tmp_path / "file").write_text("")
    assert write_json(parser, tmp_path / "file" / "b.json", {"a": 1}) == 1
    err = capsys.readouterr().err
    assert re.fullmatch(r"python -m arm_idp.bench x: error: writing .*b.json failed: .+; the "
                        r"table above is all there is\n", err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "ok.json"]


@pytest.fixture(scope="module")
def scenes18(tmp_path_factory):
    path = tmp_path_factory.mktemp("stop") / "s.h5"
    assert gen.main(["--bins", "18", "--train", "16", "--val", "0", "--test", "12", "--seed", "3",
                     "--out", str(path), "--workers", "1", "--no-progress"]) == 0
    return str(path)


def test_bench_stop_side_by_side(scenes18, capsys, tmp_path):
    """Both rules plan the same scenes with the same weights: the same plans and iterations,
    and the per-sample rule computes fewer samples (counted where the step runs)."""
    out = tmp_path / "s.json"
    argv = ["--runs", _I16, "--bins", "18", "--k-factor", "2", "--data", scenes18, "--limit", "12",
            "--batch-size", "12", "--train-data", scenes18, "--epoch-scenes", "16",
            "--device", "cpu", "--json", str(out)]
    assert bench_stop.main(argv) == 0
    text = capsys.readouterr().out
    assert re.search(r"^i16-n18-k120 +18 +240 sample .* \d+\.\d\dx$", text, re.M), text
    assert re.search(r"^training epoch of i16-n18-k120 \(K 120, 16 scenes\):$", text, re.M)
    doc = json.loads(out.read_text())
    batch, sample = doc["evaluation"]
    assert (batch["rule"], sample["rule"]) == ("batch", "sample")
    assert batch["fwd_iters"] == sample["fwd_iters"] and batch["k"] == 240
    assert abs(batch["success"] - sample["success"]) < 0.02
    assert sample["evaluations"] == pytest.approx(sample["fwd_iters"], abs=5)
    assert batch["evaluations"] > sample["evaluations"]
    epoch_batch, epoch_sample = doc["epoch"]
    assert epoch_batch["evaluations"] > epoch_sample["evaluations"] > 0


@pytest.mark.parametrize("argv, message", [
    (["--runs", "results"], r"results: no best.pt"),
    (["--data", "nope.h5"], r"nope.h5: no such data file"),
    (["--k-factor", "0"], r"--k-factor must be > 0, got 0.0"),
    (["--limit", "0"], r"--limit, --batch-size and --threads must be >= 1"),
])
def test_bench_stop_bad_input(argv, message, capsys, tmp_path, monkeypatch, scenes18):
    monkeypatch.chdir(tmp_path)
    base = ["--runs", _I16, "--data", scenes18, "--epoch-scenes", "0"]
    with pytest.raises(SystemExit) as exc:
        bench_stop.main([*base, *argv, "--json", str(tmp_path / "s.json")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert re.fullmatch(rf"python -m arm_idp\.bench stop: error: {message}.*\n", err), err
    assert list(tmp_path.iterdir()) == []
