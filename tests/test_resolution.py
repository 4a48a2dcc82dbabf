"""One planner, any resolution, judged at its fixed point: `evaluate --k K1 K2 ... --bins M`,
`train --init-planner` from another resolution, and the converged share recounted by hand.

Data: one tiny file with 8- and 16-bin grids; an 8-bin ID-ConvGPPN trained one epoch.
"""

import json
import re

import pytest
import torch

from arm_idp import evaluate, evaluation, gen, runs, train
from arm_idp.dataset import ArmDataset
from arm_idp.lab import grid as lab_grid
from arm_idp.lab import scheduler

_TINY = ["--planner-opt", "hidden=4", "--planner-opt", "l_h=4", "--batch-size", "8", "--lr", "1e-2", "--seed", "0",
         "--train-opt", "figure_scenes=1"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "two.h5"
    assert gen.main(["--bins", "8", "16", "--train", "32", "--val", "8", "--test", "8",
                     "--seed", "3", "--out", str(path), "--workers", "1", "--no-progress"]) == 0
    return path


@pytest.fixture(scope="module")
def run8(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "n8"
    assert train.main(["--data", str(data), "--bins", "8", "--planner", "id-convgppn", "--k", "6",
                       *_TINY, "--epochs", "1", "--jac-weight", "0", "--schedule", "constant",
                       "--out", str(out), "--no-progress"]) == 0  # off its fixed point: a mix
    return out


def _converged_by_hand(run_dir, data, bins: int, k: int) -> float:
    """The share of test samples whose plain iteration z <- f(z) from z0 reaches relative
    residual ||f(z) - z|| / ||f(z)|| < tol within k evaluations of f: computed here sample by
    sample, without the solvers' tracker."""
    run = runs.load_run(run_dir, "cpu", bins=bins, k=k)
    family, tol = run.planner.family, run.planner.config["tol"]
    ds = ArmDataset(data, "test", bins)
    met = 0
    with torch.no_grad():
        for i in range(len(ds)):
            s = ds[i]
            x = family.encode(s["occupancy"][None], s["goal_map"][None])
            z = family.init_state(x)
            for _ in range(k):
                fz = family.step(z, x)
                if float((fz - z).norm() / (fz.norm() + 1e-12)) < tol:
                    met += 1
                    break
                z = fz
    return met / len(ds)


def test_k_sweep_writes_one_file_per_k_and_recounts_the_share(run8, data, capsys):
    ks = (1, 6, 80, 150)
    assert evaluate.main(["--run", str(run8), "--k", *map(str, ks), "--no-progress"]) == 0
    out = capsys.readouterr().out
    shares = []
    for k in ks:
        doc = json.loads((run8 / f"eval-test-best-k{k}.json").read_text())
        assert doc["k"] == k and doc["trained_k"] == 6 and doc["bins"] == doc["trained_bins"] == 8
        assert doc["fwd_converged"] == pytest.approx(_converged_by_hand(run8, data, 8, k))
        assert doc["fwd_iters"] <= k
        shares.append(doc["fwd_converged"])
        assert re.search(rf"^\| {k} \| {100 * doc['success']:.2f} \| {100 * doc['optimal']:.2f} "
                         rf"\| {100 * doc['fwd_converged']:.2f} \|", out, re.M)
    assert shares[0] == 0.0 and 0 < shares[2] < 1 and shares[-1] == 1.0  # both outcomes, and a mix
    assert shares == sorted(shares)
    # one K of the sweep equals the same K evaluated alone
    single = run8 / "single.json"
    assert evaluate.main(["--run", str(run8), "--k", "6", "--json", str(single)]) == 0
    alone = json.loads(single.read_text())
    swept = json.loads((run8 / "eval-test-best-k6.json").read_text())
    assert {k: alone[k] for k in ("success", "optimal", "fwd_converged")} == \
        {k: swept[k] for k in ("success", "optimal", "fwd_converged")}


def test_tol_zero_runs_exactly_k(run8):
    assert evaluate.main(["--run", str(run8), "--k", "5", "--tol", "0", "--no-progress"]) == 0
    doc = json.loads((run8 / "eval-test-best-k5-tol0.json").read_text())
    assert doc["tol"] == 0 and doc["fwd_iters"] == 5 and doc["fwd_converged"] == 0.0


def test_bins_plans_another_resolution_with_k_scaled(run8, data, capsys):
    assert evaluate.main(["--run", str(run8), "--bins", "16", "--no-progress"]) == 0
    doc = json.loads((run8 / "eval-test-best-k12-n16.json").read_text())
    assert doc["bins"] == 16 and doc["trained_bins"] == 8 and doc["k"] == 12  # 6 * 16 / 8
    assert "(trained at n8, K=6)" in capsys.readouterr().out
    # the same weights, on the 16-bin grids: what the run's planner gives when built for n = 16
    run = runs.load_run(run8, "cpu", bins=16)
    assert run.planner.bins == 16 and run.planner.config["k"] == 12
    ds = ArmDataset(data, "test", 16)
    loader = torch.utils.data.DataLoader(ds, batch_size=64)
    metrics = evaluation.evaluate_loader(run.planner, None, loader, torch.device("cpu"))
    assert metrics["success"] == pytest.approx(doc["success"])
    assert evaluate.main(["--run", str(run8), "--bins", "16", "--k", "20", "--no-progress"]) == 0
    assert json.loads((run8 / "eval-test-best-k20-n16.json").read_text())["k"] == 20


def _one_line_exit_2(capsys, call, pattern):
    with pytest.raises(SystemExit) as e:
        call()
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(pattern, err[0]), err


@pytest.mark.parametrize("argv, pattern", [
    (["--bins", "24"], r"24"),
    (["--bins", "3"], r"--bins must be >= 4, got 3"),
    (["--k", "3", "3"], r"a value repeats"),
    (["--k", "3", "6", "--json", "x.json"], r"--json names one file"),
    (["--k", "0"], r"--k must be >= 1, got 0"),
    (["--tol", "-1"], r"--tol must be >= 0"),
])
def test_evaluate_bad_input(run8, capsys, argv, pattern):
    before = sorted(p.name for p in run8.iterdir())
    _one_line_exit_2(capsys, lambda: evaluate.main(["--run", str(run8), *argv]), pattern)
    assert sorted(p.name for p in run8.iterdir()) == before


def test_tol_refused_for_an_unrolled_planner(data, tmp_path, capsys):
    out = tmp_path / "adp"
    assert train.main(["--data", str(data), "--bins", "8", "--planner", "convgppn", "--k", "3",
                       *_TINY, "--epochs", "1", "--out", str(out), "--no-progress"]) == 0
    _one_line_exit_2(capsys, lambda: evaluate.main(["--run", str(out), "--tol", "0"]),
                     r"--tol is the forward tolerance of an id- planner.*'convgppn'")


def test_init_planner_from_another_resolution_fine_tunes_it(run8, data, tmp_path, capsys):
    out = tmp_path / "n16"
    assert train.main(["--data", str(data), "--bins", "16", "--init-planner", str(run8),
                       "--batch-size", "8", "--seed", "0", "--train-opt", "figure_scenes=1", "--epochs", "1",
                       "--lr", "1e-3", "--out", str(out), "--no-progress"]) == 0
    assert "fine-tuning at 16 bins with K=12" in capsys.readouterr().out
    doc = json.loads((out / "config.json").read_text())
    assert doc["planner"]["name"] == "id-convgppn" and doc["planner"]["config"]["k"] == 12
    ck = runs.read_checkpoint(out / "best.pt")
    assert ck["planner_bins"] == 16 and ck["planner_config"]["hidden"] == 4
    # the other form of the family starts from the same parameters
    adp = tmp_path / "adp16"
    assert train.main(["--data", str(data), "--bins", "16", "--init-planner", str(run8),
                       "--planner", "convgppn", "--k", "10", "--batch-size", "8",
                       "--train-opt", "figure_scenes=1", "--epochs", "1", "--out", str(adp),
                       "--no-progress"]) == 0
    assert runs.read_checkpoint(adp / "best.pt")["planner_name"] == "convgppn"


@pytest.mark.parametrize("planner", ["id-vin", "symvin", "nope"])
def test_init_planner_of_another_family_is_refused(run8, data, tmp_path, capsys, planner):
    out = tmp_path / "x"
    _one_line_exit_2(capsys, lambda: train.main(
        ["--data", str(data), "--bins", "16", "--init-planner", str(run8), "--planner", planner,
         "--out", str(out)]),
        rf"--init-planner: .* holds a 'id-convgppn' planner; --planner '{planner}' cannot start "
        r"from it \(choose 'convgppn' or 'id-convgppn'")
    assert not out.exists()


def test_a_mapper_run_plans_only_at_its_resolution(data, tmp_path, capsys):
    out = tmp_path / "ws"
    assert train.main(["--data", str(data), "--bins", "8", "--planner", "id-convgppn", "--k", "4",
                       *_TINY, "--mapper", "unet", "--mapper-epochs", "1", "--planner-epochs",
                       "0", "--epochs", "1", "--out", str(out), "--no-progress"]) == 0
    _one_line_exit_2(capsys, lambda: evaluate.main(["--run", str(out), "--bins", "16"]),
                     r"unet mapper, which outputs 8-bin maps: a run with a mapper plans only "
                     r"at 8 bins")


def test_replay_plans_another_resolution(run8, data, tmp_path, capsys):
    from arm_idp import replay

    out = tmp_path / "r.json"
    assert replay.main(["--data", str(data), "--run", str(run8), "--bins", "16", "--count", "3",
                        "--no-progress", "--device", "cpu", "--json", str(out)]) == 0
    assert "planning 16-bin grids with a planner trained at 8 bins, K=12" in \
        capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert (doc["bins"], doc["trained_bins"], doc["k"], doc["n"]) == (16, 8, 12, 3)
    _one_line_exit_2(capsys, lambda: replay.main(["--data", str(data), "--run", str(run8),
                                                  "--bins", "24", "--count", "1"]), r"24")


def test_experiments_sweep_test_time_k_and_resolutions(data, tmp_path):
    from arm_idp import experiments

    grid_file = tmp_path / "g.toml"
    grid_file.write_text(f"""
out = "{tmp_path / 'exp'}"
planners = ["id-convgppn"]
k = [3]
seeds = [0]
[data]
swept = "{data}"
[train]
epochs = 1
batch_size = 8
hidden = 4
l_h = 4
figure_scenes = 0
[task.cspace]
bins = [8]
[evaluate]
k_scale = [1, 2]
bins = [16]
""")
    assert experiments.main(["run", str(grid_file), "--heartbeat", "0"]) == 0
    run = tmp_path / "exp" / "cspace-8-id-convgppn-k3-s0"
    files = {name: json.loads((run / name).read_text()) for name in
             ("eval-test-best-k3.json", "eval-test-best-k6.json", "eval-test-best-k6-n16.json",
              "eval-test-best-k12-n16.json")}
    assert [(d["bins"], d["k"]) for d in files.values()] == [(8, 3), (8, 6), (16, 6), (16, 12)]
    assert experiments.main(["collect", str(tmp_path / "exp")]) == 0
    text = (tmp_path / "exp" / "results.md").read_text()
    assert "## Test-time K" in text
    for d in files.values():
        row = (f"| cspace-8 | id-convgppn | {d['bins']} | {d['k']} | "
               f"{d['k'] / (3 if d['bins'] == 8 else 6):g} | {100 * d['success']:.2f} | "
               f"{100 * d['optimal']:.2f} | {100 * d['fwd_converged']:.2f} |")
        assert row in text, row
    assert (tmp_path / "exp" / "figures" / "success_vs_test_k.png").stat().st_size > 0
    assert len((tmp_path / "exp" / "sweep.csv").read_text().splitlines()) == 5
    # a second run has nothing left to do
    assert scheduler.plan_jobs(lab_grid.load_grid(grid_file), 1, False)[1] == []


@pytest.mark.parametrize("body, pattern", [
    ("k_scale = [0]", r"\[evaluate\] k_scale must be integers >= 1, got \[0\]"),
    ("bins = [24]", r"\[evaluate\] bins \[24\] are not in .*two.h5 \(it holds \[8, 16\]; gen "
                    r"--bins 8 16 24 makes a file with them\)"),
    ("k_scale = [1, 1]", r"k_scale must be a non-empty list of distinct ints"),
])
def test_experiments_bad_sweep_is_one_line(data, tmp_path, capsys, body, pattern):
    from arm_idp import experiments

    grid_file = tmp_path / "g.toml"
    grid_file.write_text(f'out = "{tmp_path / "exp"}"\nplanners = ["id-vin"]\nk = [3]\n'
                         f'seeds = [0]\n[data]\nswept = "{data}"\n[task.cspace]\nbins = [8]\n'
                         f'[evaluate]\n{body}\n')
    _one_line_exit_2(capsys, lambda: experiments.main(["run", str(grid_file)]), pattern)
    assert not (tmp_path / "exp").exists()


def test_publish_keeps_weights_and_records_and_the_copy_evaluates(run8, data, tmp_path, capsys):
    from arm_idp import experiments

    assert evaluate.main(["--run", str(run8), "--k", "4", "--force", "--no-progress"]) == 0
    assert experiments.main(["publish", str(run8), "--to", str(tmp_path / "results")]) == 0
    copy = tmp_path / "results" / run8.name
    names = {p.name for p in copy.iterdir()}
    assert {"best.pt", "config.json", "metrics.jsonl", "test.json", "eval-test-best-k4.json"} <= names
    ck = torch.load(copy / "best.pt", weights_only=False)
    assert "optimizer" not in ck and "rng" not in ck
    assert (copy / "best.pt").stat().st_size < (run8 / "best.pt").stat().st_size
    # the copy plans exactly as the run: evaluate reproduces the published evaluation
    assert evaluate.main(["--run", str(copy), "--k", "4", "--force", "--no-progress",
                          "--data", str(data)]) == 0
    ours = json.loads((copy / "eval-test-best-k4.json").read_text())
    theirs = json.loads((run8 / "eval-test-best-k4.json").read_text())
    assert ours["success"] == theirs["success"] and ours["optimal"] == theirs["optimal"]
    capsys.readouterr()
    _one_line_exit_2(capsys, lambda: experiments.main(["publish", str(tmp_path), "--to",
                                                       str(tmp_path / "x")]),
                     r"is not a finished run")
