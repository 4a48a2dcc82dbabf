"""Experiment grids on a tiny generated dataset (8 bins, 48/12/12 scenes): the expansion, each
flag in its run's config.json, skip / resume / failed, printed commands run as printed, collect's
means and stds against a hand computation, and bad grids in one line."""

import csv
import json
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from arm_idp import experiments, gen, learn, runs, train
from arm_idp.lab import grid as lab_grid
from arm_idp.lab import scheduler
from arm_idp.lab import state as lab_state

BINS = 8
_TINY = """
[train]
schedule = "constant"
jac_weight = 0.0
epochs = 2
batch_size = 16
hidden = 4
l_q = 4
val_limit = 8
figure_scenes = 0

[task.cspace]
bins = [8]

[planner.vin]
planner_opt = {{ contract = false }}

[evaluate]
executed = 4
"""


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "tiny.h5"
    argv = ["--bins", str(BINS), "--train", "48", "--val", "12", "--test", "12", "--seed", "0",
            "--out", str(path), "--workers", "1", "--no-progress"]
    assert gen.main(argv) == 0
    return path


def _grid(folder: Path, data: Path, head: str, body: str = _TINY) -> Path:
    path = folder / "grid.toml"
    path.write_text(head + f'\nout = "{folder / "exp"}"\n[data]\nswept = "{data}"\n'
                    + body.format())
    return path


def _spec(grid, name):
    return next(s for s in grid.runs if s.name == name)


def test_grid_expands_as_written(data, tmp_path):
    path = tmp_path / "g.toml"
    path.write_text(f"""
planners = ["vin", "id-vin", "convgppn"]
k = [3, 5]
seeds = [0, 2]
labels = ["swept", "other"]
[data]
swept = "{data}"
other = "{data}"
[train]
epochs = 2
hidden = 4
planner_opt = {{ check_every = 2 }}
[bins.8]
val_limit = 8
[task.cspace]
bins = [8]
[task.ws]
bins = [8]
mapper = "unet"
mapper_epochs = 1
planner_epochs = 0
[family.vin]
l_q = 3
[family.convgppn]
hidden = 5
l_h = 3
[planner.vin]
planner_opt = {{ contract = false }}
""")
    grid = lab_grid.load_grid(path)
    assert grid.out == Path("runs/g") and grid.average_k and grid.executed == 0
    names = [s.name for s in grid.runs]
    expected = [f"{task}-8{'' if label == 'swept' else '-other'}-{p}-k{k}-s{s}"
                for task in ("cspace", "ws") for label in ("swept", "other")
                for p in ("vin", "id-vin", "convgppn") for k in (3, 5) for s in (0, 2)]
    assert names == expected and len(set(names)) == 48
    vin = _spec(grid, "ws-8-other-vin-k5-s2")
    assert (vin.task, vin.bins, vin.label, vin.planner, vin.k, vin.seed) == ("ws", 8, "other",
                                                                            "vin", 5, 2)
    argv = " ".join(vin.argv)
    # planner keys join --planner-opt, settings without a flag --train-opt; later tables win
    for flag in ("--planner vin", "--k 5", "--seed 2", "--bins 8", "--epochs 2",
                 "--train-opt val_limit=8", "--mapper unet", "--mapper-epochs 1",
                 "--planner-opt hidden=4 check_every=2 l_q=3 contract=false",
                 f"--out runs/g/{vin.name}"):
        assert flag in argv, flag
    assert vin.total_epochs == 2 and vin.config.val_limit == 8
    idvin = " ".join(_spec(grid, "cspace-8-id-vin-k3-s0").argv)
    assert "--planner-opt hidden=4 check_every=2 l_q=3 --" in idvin  # no contract
    assert "--mapper" not in idvin
    gppn = " ".join(_spec(grid, "cspace-8-convgppn-k3-s0").argv)
    assert "--planner-opt hidden=5 check_every=2 l_h=3 --" in gppn
    assert lab_grid.load_grid(path, "elsewhere").runs[0].out == Path("elsewhere") / names[0]


@pytest.fixture(scope="module")
def exp(data, tmp_path_factory):
    """`run --jobs 2` over four runs: one finished, one interrupted after epoch 1 of 2, one whose
    --out is a file (train fails), one new."""
    folder = tmp_path_factory.mktemp("exp")
    path = _grid(folder, data, 'planners = ["vin", "id-vin"]\nk = [3]\nseeds = [0, 1]\n')
    grid = lab_grid.load_grid(path)
    done, cut, bad, _ = (_spec(grid, f"cspace-8-{p}-k3-s{s}") for p in ("vin", "id-vin")
                         for s in (0, 1))
    quiet = ["--threads", "1", "--no-progress"]
    assert train.main([*done.argv, *quiet]) == 0
    assert train.main([*cut.argv, *quiet, "--epochs", "1"]) == 0
    (cut.out / "test.json").unlink()  # what SIGTERM in epoch 2 of 2 leaves: last.pt of epoch 1
    config = json.loads((cut.out / "config.json").read_text())
    config["stage_epochs"]["planner"] = config["train"]["epochs"] = 2
    (cut.out / "config.json").write_text(json.dumps(config))
    bad.out.parent.mkdir(parents=True, exist_ok=True)
    bad.out.write_text("not a run directory\n")
    before = {"done": (done.out / "last.pt").stat().st_mtime_ns,
              "cut": (cut.out / "metrics.jsonl").read_text()}
    proc = _cli("run", str(path), "--jobs", "2")
    return {"path": path, "grid": grid, "before": before, "proc": proc, "folder": folder}


def _cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "arm_idp.experiments", *argv],
                          capture_output=True, text=True, timeout=300)


def test_run_skips_finished_resumes_interrupted_and_reports_failed(exp):
    proc, grid = exp["proc"], exp["grid"]
    out = proc.stdout
    assert proc.returncode == 1, proc.stderr  # a failed run: not a clean experiment
    assert "4 runs, 1 finished before, 0 failed before, 3 to train" in out
    assert "start train cspace-8-vin-k3-s0" not in out  # finished: skipped
    assert (grid.runs[0].out / "last.pt").stat().st_mtime_ns == exp["before"]["done"]
    assert re.search(r"start train cspace-8-vin-k3-s1 \(resume\)", out)  # interrupted: resumed
    rows = [json.loads(ln) for ln in (grid.runs[1].out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2] and (grid.runs[1].out / "test.json").is_file()
    assert json.dumps(rows[0]) == exp["before"]["cut"].splitlines()[0]  # epoch 1 not retrained
    assert re.search(r"FAILED train cspace-8-id-vin-k3-s0 \(exit 2\) .*exists and is not a "
                     r"directory; log \S+cspace-8-id-vin-k3-s0.train.log", out)
    assert (exp["folder"] / "exp/logs/cspace-8-id-vin-k3-s0.train.log.failed").is_file()
    assert re.search(r"done train cspace-8-id-vin-k3-s1 .*: test success", out)
    # both cells are complete (finished or failed): each best run is executed in MuJoCo
    assert len(re.findall(r"done evaluate .*: executed success", out)) == 2
    vin = max(grid.runs[:2], key=lambda s: _test(s)["val_success"])
    for spec in grid.runs:
        assert lab_state.eval_output(grid, spec).is_file() == (spec in (vin, grid.runs[3]))
    assert "summary: 4 done now, 1 skipped (finished before), 1 failed" in out
    again = _cli("run", str(exp["path"]))  # nothing left to do; the failure is not retried
    assert again.returncode == 1 and "start" not in again.stdout
    assert "0 done now, 3 skipped (finished before), 1 failed" in again.stdout
    assert re.search(r"train cspace-8-id-vin-k3-s0: .*exists and is not a directory",
                     again.stdout)


def _test(spec) -> dict:
    return json.loads((spec.out / "test.json").read_text())


def test_each_flag_reaches_its_runs_config_json(exp):
    grid = exp["grid"]
    for spec in (grid.runs[0], grid.runs[1], grid.runs[3]):
        doc = json.loads((spec.out / "config.json").read_text())
        t = doc["train"]
        assert (t["planner"], t["k"], t["seed"], t["bins"], t["data"]) == (
            spec.planner, spec.k, spec.seed, BINS, spec.data)
        assert (t["epochs"], t["batch_size"], t["val_limit"]) == (2, 16, 8)
        assert (doc["planner"]["config"]["hidden"], doc["planner"]["config"]["l_q"]) == (4, 4)
        assert doc["planner"]["config"]["contract"] is (spec.planner != "vin")
        assert t["planner_opt"] == ["hidden=4", "l_q=4",
                                    *(["contract=false"] if spec.planner == "vin" else [])]
        assert doc["data_attrs"]["label"] == spec.label == "swept"
        assert t["out"] == str(spec.out)


def test_collect_means_by_hand_and_a_failed_run_is_never_a_number(exp):
    grid = exp["grid"]
    proc = _cli("collect", str(grid.out))
    assert proc.returncode == 0, proc.stderr
    tests = [_test(grid.runs[i]) for i in (0, 1, 3)]
    with open(grid.out / "results.csv") as f:
        cells = {r["planner"]: r for r in csv.DictReader(f)}
    vin = cells["vin"]
    a, b = 100 * tests[0]["success"], 100 * tests[1]["success"]
    assert float(vin["success_mean"]) == pytest.approx((a + b) / 2)
    assert float(vin["success_std"]) == pytest.approx(abs(a - b) / 2 ** 0.5)  # sample std, n = 2
    opt = [100 * t["optimal"] for t in tests[:2]]
    assert float(vin["optimal_std"]) == pytest.approx(statistics.stdev(opt))
    assert (vin["runs"], vin["finished"], vin["failed"]) == ("2", "2", "0")
    idvin = cells["id-vin"]  # one finished, one failed: the mean is the finished one's
    assert (idvin["finished"], idvin["failed"]) == ("1", "1")
    assert float(idvin["success_mean"]) == pytest.approx(100 * tests[2]["success"])
    assert idvin["success_std"] == ""
    md = (grid.out / "results.md").read_text()
    assert md in proc.stdout
    row = next(ln for ln in md.splitlines() if ln.startswith("| cspace-8-id-vin-k3-s0 |"))
    cols = [c.strip() for c in row.strip("|").split("|")]
    assert cols[1].startswith("failed: ") and cols[2] == "failed"
    assert not any(re.search(r"\d", c) for c in cols[2:]), row  # never a number
    # a cell with a run below 20 % is in italics, as the paper marks it
    low = tests[2]["success"] < 0.2
    assert re.search(r"\| cspace-8 \| id-vin \| 1/2, 1 failed[^|]* \| "
                     + (r"\*\d+\.\d\d\*" if low else r"\d+\.\d\d") + r" \|", md)
    mean, std = f"{(a + b) / 2:.2f}", f"{abs(a - b) / 2 ** 0.5:.2f}"
    star = "\\*" if min(a, b) < 20 else ""
    assert re.search(rf"\| cspace-8 \| vin \| 2/2[^|]* \| {star}{mean} ± {std}{star} \|", md)
    with open(grid.out / "runs.csv") as f:
        failed = next(r for r in csv.DictReader(f) if r["run"] == "cspace-8-id-vin-k3-s0")
    assert failed["status"] == "failed" and failed["success"] == ""
    for name in ("success_vs_k", "cost_vs_k", "curves"):
        assert (grid.out / "figures" / f"{name}.png").stat().st_size > 1000
    # forward iterations per sample: the last validation's, as metrics.jsonl has them
    last = runs.read_metrics(grid.runs[0].out)[-1]["val/fwd_iters"]
    assert float(vin["fwd_iters"]) == pytest.approx(
        statistics.mean(runs.read_metrics(grid.runs[i].out)[-1]["val/fwd_iters"] for i in (0, 1)))
    assert f"| {last:.1f} |" in next(ln for ln in md.splitlines()
                                     if ln.startswith(f"| {grid.runs[0].name} |"))


def test_an_experiment_is_published_whole_and_tabled_beside_the_paper(exp, tmp_path, capsys):
    grid, to = exp["grid"], tmp_path / "results" / "tiny"
    assert experiments.main(["publish", str(grid.out), "--to", str(to)]) == 0
    assert "1 failed jobs stay out" in capsys.readouterr().err
    for name in ("grid.toml", "results.md", "results.csv", "runs.csv"):
        assert (to / name).read_bytes() == (grid.out / name).read_bytes(), name
    assert {p.name for p in (to / "figures").iterdir()} >= {"success_vs_k.png", "curves.png"}
    vin = max(grid.runs[:2], key=lambda s: _test(s)["val_success"])
    assert sorted(p.name for p in (to / "runs").iterdir()) == sorted([vin.name,
                                                                      grid.runs[3].name])
    ckpt = runs.read_checkpoint(to / "runs" / vin.name / "best.pt")
    assert "optimizer" not in ckpt and (to / "runs" / vin.name / "data.json").is_file()
    assert (to / "runs" / vin.name / lab_state.eval_output(grid, vin).name).is_file()
    tables = (to / "results.md").read_text()  # collect there would table the others as missing
    with pytest.raises(SystemExit) as e:
        experiments.main(["collect", str(to)])
    assert e.value.code == 2 and "is a published experiment" in capsys.readouterr().err
    assert (to / "results.md").read_text() == tables
    # the README's grid table: %success as results.md prints it, beside the paper's figure
    root = to.parent
    (root / "headline.toml").write_text(
        '[[row]]\ntask = "t"\nplanner = "p"\nmeasured = { success = "1.00" }\n'
        '[grid]\nfolder = "tiny"\n[grid.paper.cspace-8]\nvin = "89.65"\n')
    capsys.readouterr()
    assert experiments.main(["table", str(root)]) == 0
    out = capsys.readouterr().out
    md = (to / "results.md").read_text()
    for planner, paper in (("vin", "89.65"), ("id-vin", "–")):
        ours = next(ln for ln in md.splitlines() if ln.startswith(f"| cspace-8 | {planner} |")
                    ).split(" | ")[3]  # the %success column of results.md
        assert f"| {planner} | {ours} | {paper} |" in out, out
    assert "| planner | cspace-8 | paper |" in out
    # an experiment with a run still to train is refused in one line, nothing written
    todo = _grid(tmp_path, exp["grid"].runs[0].data, 'planners = ["vin"]\nk = [3]\nseeds = [7]\n')
    assert experiments.main(["run", str(todo), "--print-commands"]) == 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        experiments.main(["publish", str(tmp_path / "exp"), "--to", str(tmp_path / "nope")])
    assert e.value.code == 2 and "1 train and 0 evaluate jobs still to do" in \
        capsys.readouterr().err
    assert not (tmp_path / "nope").exists()


def test_a_ready_evaluation_starts_before_a_ready_training(tmp_path, capsys):
    """run_jobs: of the jobs ready to start, evaluations first (short, of runs already done: their
    numbers should not wait for every training still to come)."""
    product = tmp_path / "p.json"
    product.write_text("{}")
    jobs = [scheduler.Job(kind, name, ["--help"], tmp_path / f"{name}.log", product, "new")
            for kind, name in (("train", "t1"), ("train", "t2"), ("evaluate", "e1"))]
    out = scheduler.run_jobs(jobs, 1, 1, 0)
    assert [j.name for j in out["done"]] == ["e1", "t1", "t2"]
    starts = [ln.split()[2:4] for ln in capsys.readouterr().out.splitlines() if "start" in ln]
    assert starts == [["evaluate", "e1"], ["train", "t1"], ["train", "t2"]]


def test_printed_commands_run_as_printed(data, tmp_path):
    path = _grid(tmp_path, data, 'planners = ["id-vin"]\nk = [3]\nseeds = [0]\n')
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    printed = _cli("run", str(path), "--print-commands")
    assert printed.returncode == 0, printed.stderr
    assert "print again when they are done, for the MuJoCo evaluations" in printed.stderr
    (line,) = printed.stdout.splitlines()
    assert line.startswith("python -m arm_idp.train --data ") and "--threads 1" in line
    ran = subprocess.run(line, shell=True, env=env, capture_output=True, text=True, timeout=300)
    assert ran.returncode == 0, ran.stderr
    grid = lab_grid.load_grid(path)
    assert lab_state.run_state(grid.runs[0]) == "finished"
    (line,) = _cli("run", str(path), "--print-commands").stdout.splitlines()  # its cell is done
    assert line == (f"python -m arm_idp.evaluate --run {grid.runs[0].out} --executed 4 "
                    "--threads 1 --no-progress")
    assert (grid.out / "grid.toml").read_text() == path.read_text()  # what collect reads


@pytest.mark.parametrize("body, pattern", [
    ("planners = [", r"not valid TOML"),
    ("seed = 1", r"unknown key\(s\) \['seed'\]; a grid holds"),
    ("[train]\nepoch = 3", r"\[train\]: unknown train flag 'epoch' \(did you mean 'epochs'\?\)"),
    ("[train]\nseed = 3", r"\[train\]: seed is set by the grid itself"),
    ("[train]\nepochs = \"many\"", r"cspace-8-vin-k3-s0: argument --epochs: invalid int value"),
    ("[train]\noptimizer = \"sgd\"", r"unknown --train-opt optimizer 'sgd'"),
    ("[planner.id-vin]\nplanner_opt = { contract = false }",
     r"cspace-8-id-vin-k3-s0: planner 'id-vin' needs contract=true"),
    ("[planner.id-vim]\nepochs = 1", r"\[planner.id-vim\] names no planner"),
    ("[family.vin]\nplanner_opt = \"contract=false\"", r"planner_opt must be a table"),
    ("[bins.x]\nepochs = 1", r"\[bins.x\] names no bin count of the grid's tasks; choose "
                             r"from \[8\]"),
    ("[bins.008]\nepochs = 1", r"\[bins.008\] names no bin count .* \(written as \[bins.8\]\)"),
    ("[bins.36]\nepochs = 1", r"\[bins.36\] names no bin count of the grid's tasks"),
    ('[data]\nswept = "x.h5"\n[task.ws]\nbins = [8]\nmapper = "unet"\n'
     'mapper_opt = { widht = 4 }', r"ws-8-vin-k3-s0: mapper_opt of the unet mapper: .*'widht' \(its keys: .*width"),
    ('labels = ["swept", "id"]\n[data]\nswept = "x.h5"\nid = "y.h5"\n[task.cspace]\nbins = [8]',
     r"two runs would share the directory cspace-8-id-vin-k3-s0 \(label 'swept' planner "
     r"'id-vin', and label 'id' planner 'vin'\); rename a label"),
    ("[evaluate]\nexecuted = -1", r"\[evaluate\] takes executed = N >= 0"),
])
def test_bad_grid_is_one_line(body, pattern, data, tmp_path, capsys):
    text = f'planners = ["vin", "id-vin"]\nk = [3]\nseeds = [0]\n{body}\n'
    if "[task." not in body:
        text += f'[data]\nswept = "{data}"\n[task.cspace]\nbins = [8]\n'
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SystemExit) as exc:
        experiments.main(["run", str(path), "--print-commands"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith("python -m arm_idp.experiments: error: ") and re.search(pattern, err)


@pytest.mark.parametrize("head, pattern", [
    ('planners = ["vin", "gppn"]\nk = [3]\nseeds = [0]', r"unknown planner 'gppn'; choose from"),
    ('planners = ["vin"]\nk = []\nseeds = [0]', r"k must be a non-empty list of distinct ints"),
    ('planners = ["vin"]\nk = [3]\nseeds = [0]\nlabels = ["center"]', r"\[data\] needs center ="),
])
def test_bad_axes_are_one_line(head, pattern, data, tmp_path, capsys):
    path = _grid(tmp_path, data, head)
    with pytest.raises(SystemExit) as exc:
        experiments.main(["run", str(path), "--print-commands"])
    assert exc.value.code == 2 and re.search(pattern, capsys.readouterr().err)


def test_missing_dataset_and_collect_without_a_grid_are_one_line(data, tmp_path, capsys):
    copy = tmp_path / "gone.h5"
    shutil.copy(data, copy)
    path = _grid(tmp_path, copy, 'planners = ["vin"]\nk = [3]\nseeds = [0]\n')
    copy.unlink()
    for argv, pattern in ((["run", str(path)], r"no dataset .*gone.h5 \(python -m arm_idp.gen"),
                          (["collect", str(tmp_path / "nowhere")], r"grid.toml does not exist"),
                          (["run", str(path), "--jobs", "0"], r"--jobs and --threads must be")):
        with pytest.raises(SystemExit) as exc:
            experiments.main(argv)
        assert exc.value.code == 2 and re.search(pattern, capsys.readouterr().err)


def test_sigterm_stops_the_runs_and_the_same_command_resumes_them(data, tmp_path):
    body = _TINY.replace("epochs = 2", "epochs = 6").replace("executed = 4", "executed = 0")
    path = _grid(tmp_path, data, 'planners = ["id-vin"]\nk = [3]\nseeds = [0]\n', body)
    spec = lab_grid.load_grid(path).runs[0]
    proc = subprocess.Popen([sys.executable, "-m", "arm_idp.experiments", "run", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = spec.out / "metrics.jsonl"
    while proc.poll() is None and not (metrics.is_file() and metrics.read_text().count("\n")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "interrupted by SIGTERM" in err, (out, err)
    assert "stopped train cspace-8-id-vin-k3-s0 by a signal" in out
    assert lab_state.run_state(spec) == "partial"  # its last.pt kept, no failure marker
    log = (tmp_path / "exp/logs/cspace-8-id-vin-k3-s0.train.log").read_text()
    assert "interrupted by SIGTERM" in log and "resume with" in log
    # a train process stopped by a signal that `run` did not send: not a clean experiment
    proc = subprocess.Popen([sys.executable, "-m", "arm_idp.experiments", "run", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while proc.poll() is None and (pid := _train_pid(spec.out)) is None:
        time.sleep(0.05)
    os.kill(pid, signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, (out, err)
    assert "stopped train cspace-8-id-vin-k3-s0 by a signal" in out
    assert "1 stopped by a signal (the same command resumes them), 0 failed" in out
    again = _cli("run", str(path), "--heartbeat", "0")
    assert again.returncode == 0 and "(resume)" in again.stdout, again.stdout
    assert lab_state.run_state(spec) == "finished"


def _train_pid(out: Path) -> int | None:
    """The pid of the `train` process writing run directory `out` (Linux /proc), or None."""
    for proc in Path("/proc").iterdir():
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:  # not a process, or gone
            continue
        if b"arm_idp.train" in argv and str(out).encode() in argv:
            return int(proc.name)
    return None


def _collected(grid, *argv: str) -> dict[str, dict]:
    """runs.csv of `collect` (EXP/grid.toml, or --grid FILE), by run name."""
    assert _cli("collect", str(grid.out), *argv).returncode == 0
    with open(grid.out / "runs.csv") as f:
        return {r["run"]: r for r in csv.DictReader(f)}


def test_an_extended_run_is_finished_only_when_tested_again(data, tmp_path):
    """A finished 1-epoch grid raised to 3 epochs and stopped after epoch 2 (last.pt of epoch 2,
    config.json saying 3, test.json of epoch 1) is partial, never finished with the old numbers;
    `run` resumes it and redoes an evaluation of a best.pt since replaced; a run trained with
    other flags than the grid now gives is refused in one line."""
    path = _grid(tmp_path, data, 'planners = ["vin"]\nk = [3]\nseeds = [0]\n',
                 _TINY.replace("epochs = 2", "epochs = 1"))
    assert _cli("run", str(path)).returncode == 0
    spec = lab_grid.load_grid(path).runs[0]
    old_test = (spec.out / "test.json").read_text()
    assert lab_state.run_state(spec) == "finished" and json.loads(old_test)["epochs_done"] == 1
    path.write_text(path.read_text().replace("epochs = 1", "epochs = 3"))
    grid = lab_grid.load_grid(path)
    spec = grid.runs[0]
    assert lab_state.run_state(spec) == "partial"  # asked for more: not finished
    assert train.main([*spec.argv, "--threads", "1", "--no-progress", "--resume",
                       "--epochs", "2"]) == 0
    (spec.out / "test.json").write_text(old_test)  # what a stop in epoch 3 leaves
    config = json.loads((spec.out / "config.json").read_text())
    config["train"]["epochs"] = config["stage_epochs"]["planner"] = 3
    (spec.out / "config.json").write_text(json.dumps(config))
    assert lab_state.run_state(spec) == "partial"
    row = _collected(grid)[spec.name]
    assert row["status"] == "incomplete" and row.get("success", "") == ""  # no old numbers
    trains, evals, finished, _ = scheduler.plan_jobs(grid, 1, False)
    assert [j.note for j in trains] == ["resume"] and not evals and finished == 0
    legacy = json.loads(old_test)  # a test.json from before epochs_done: older than last.pt
    del legacy["epochs_done"]
    (spec.out / "test.json").write_text(json.dumps(legacy))
    last = (spec.out / "last.pt").stat().st_mtime_ns
    os.utime(spec.out / "test.json", ns=(last - 10**9, last - 10**9))  # written before last.pt
    assert runs.current_test(spec.out) is None and lab_state.run_state(spec) == "partial"
    proc = _cli("run", str(path))
    assert proc.returncode == 0 and "(resume)" in proc.stdout, proc.stdout
    test = json.loads((spec.out / "test.json").read_text())
    assert test["epochs_done"] == 3 and lab_state.run_state(spec) == "finished"
    assert float(_collected(grid)[spec.name]["success"]) == pytest.approx(100 * test["success"])
    evaluation = lab_state.eval_output(grid, spec)
    doc = json.loads(evaluation.read_text())
    assert doc["epoch"] == test["epoch"]  # of the best.pt that stands
    doc["epoch"] = test["epoch"] + 7  # an evaluation of another best.pt is redone, replaced
    evaluation.write_text(json.dumps(doc))
    (job,) = scheduler.plan_jobs(grid, 1, False)[1]
    assert job.product == evaluation and "--force" in job.argv
    path.write_text(path.read_text().replace("[train]\n", "[train]\nlr = 0.0005\n"))
    proc = _cli("run", str(path))
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert re.search(r"1 run\(s\) were trained with other flags than the grid now gives, e.g. "
                     r"\S+cspace-8-vin-k3-s0: --lr 0.001 -> 0.0005; move them aside", proc.stderr)
    grid = lab_grid.load_grid(path)
    assert lab_state.run_state(grid.runs[0]) == "changed"
    assert _collected(grid)[spec.name]["status"] == "finished"  # under the grid it ran
    row = _collected(grid, "--grid", str(path))[spec.name]
    assert row["status"] == "changed" and row.get("success", "") == "" and "--lr" in row["error"]


def test_a_diverged_run_is_a_result_averaged_into_its_cell(data, tmp_path, monkeypatch, capsys):
    path = _grid(tmp_path, data, 'planners = ["id-vin"]\nk = [3]\nseeds = [0, 1]\n',
                 _TINY.replace("executed = 4", "executed = 0"))
    grid = lab_grid.load_grid(path)
    calm, wild = grid.runs
    quiet = ["--threads", "1", "--no-progress"]
    assert train.main([*calm.argv, *quiet]) == 0
    real = learn.train_epoch

    def diverging_in_epoch_2(cfg, stage, epoch, *args, **kwargs):
        if epoch >= 1:  # every forward solve of epoch 2 "does not settle"
            monkeypatch.setattr(learn.loop, "_divergence", lambda cfg, info: (1.0, 1.0))
        return real(cfg, stage, epoch, *args, **kwargs)

    monkeypatch.setattr(learn.loop, "train_epoch", diverging_in_epoch_2)
    assert train.main([*wild.argv, *quiet]) == train.DIVERGED_EXIT
    err = capsys.readouterr().err
    assert "forward solve diverged at epoch 2 step 4" in err and "flagged diverged" in err
    test = _test(wild)
    assert test["diverged"].startswith("forward solve diverged at epoch 2")
    assert test["epochs_done"] == 1 and test["epoch"] == 1
    assert lab_state.run_state(wild) == "diverged"
    assert train.main([*wild.argv, *quiet, "--resume"]) == 0  # its result stands
    assert "diverged after 1 epochs" in capsys.readouterr().out
    job = scheduler.Job("train", wild.name, [], tmp_path / "log", wild.out / "test.json", "new")
    assert scheduler._finished(job, train.DIVERGED_EXIT, 1.0) == "diverged"
    proc = _cli("run", str(path))
    assert proc.returncode == 0 and "2 finished before" in proc.stdout, proc.stdout
    rows = _collected(grid)
    assert rows[wild.name]["status"] == "diverged"
    assert float(rows[wild.name]["success"]) == pytest.approx(100 * test["success"])
    with open(grid.out / "results.csv") as f:
        (cell,) = csv.DictReader(f)
    both = [100 * _test(s)["success"] for s in grid.runs]
    assert float(cell["success_mean"]) == pytest.approx(statistics.mean(both))  # averaged in
    assert (cell["finished"], cell["diverged"], cell["failed"]) == ("2", "1", "0")
    md = (grid.out / "results.md").read_text()
    assert re.search(rf"\| cspace-8 \| id-vin \| 2/2, 1 diverged[^|]* \| "
                     rf"\*{statistics.mean(both):.2f} ± [\d.]+\* \|", md)  # italics


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["collect", "--help"]])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        experiments.main(argv)
    text = capsys.readouterr().out
    assert exc.value.code == 0 and "SPEC" not in text and "(default: None)" not in text
    if argv == ["run", "--help"]:
        assert "--print-commands" in text and "--jobs" in text and "--retry-failed" in text


@pytest.mark.parametrize("grid_file", sorted(p.name for p in
                                             (Path(__file__).parents[1] / "experiments").glob("*.toml")))
def test_every_grid_file_of_the_repository_resolves(grid_file, tmp_path, monkeypatch, capsys):
    """Each experiments/*.toml loads and every run's config resolves (`--print-commands`, in a
    folder without runs or data: the default image size stands in for a missing file)."""
    path = Path(__file__).parents[1] / "experiments" / grid_file
    monkeypatch.chdir(tmp_path)
    assert experiments.main(["run", str(path), "--print-commands"]) == 0
    out = capsys.readouterr()
    commands = [ln for ln in out.out.splitlines() if ln.startswith("python -m arm_idp.train")]
    assert commands and re.search(rf"# {len(commands)} train and 0 evaluate commands", out.out + out.err)
