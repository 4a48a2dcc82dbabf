"""`python -m arm_idp.train` end to end on the tiny dataset (tests/tiny_runs.py): a C-space run,
its resumed twin, a workspace run, --init-planner, DDP (gloo), the failure stops and every bad
input."""

import dataclasses
import errno
import json
import math
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from test_dataset import scribble_attribute_heap  # corrupt-file fixtures
from tiny_runs import (
    _FAST,
    _MAPPER,
    _PLANNER,
    _RESFC,
    BINS,
    RUN_FILES,
    _corrupt_at,
    _no_temporaries,
    _one_error_line,
    _only_line,
    _oscillating,
    _train,
    _tree,
)

from arm_idp import evaluate, evaluation, learn, runs, train
from arm_idp.datafile import generate
from arm_idp.dataset import ArmDataset
from arm_idp.nets.mapper import MAPPERS, build_mapper
from arm_idp.nets.metrics import success_optimal


def _random_policy_success(data, split="val"):
    ds = ArmDataset(data, split, BINS)
    occ = np.stack([ds[i]["occupancy"][0].numpy() for i in range(len(ds))])
    goal = np.stack([ds[i]["goal"].numpy() for i in range(len(ds))])
    acts = np.random.default_rng(0).integers(0, 4, occ.shape)
    return float(success_optimal(acts, occ, goal)[0].mean())


def test_cspace_run_learns_and_is_complete(cspace_run, data):
    for name in RUN_FILES:
        assert (cspace_run / name).is_file(), name
    rows = runs.read_metrics(cspace_run)
    assert [r["epoch"] for r in rows] == [1, 2, 3] and {r["stage"] for r in rows} == {"planner"}
    for key in (
        "train/loss",
        "val/success",
        "val/optimal",
        "train/fwd_iters",
        "train/fwd_residual",
        "train/bwd_iters",
        "train/bwd_residual",
        "train/seconds",
        "train/peak_mb",
        "lr",
        "val/episode_success",
    ):
        assert rows[-1][key] is not None, key
    assert rows[-1]["train/loss"] < rows[0]["train/loss"]
    assert rows[-1]["train/bwd_iters"] > 0  # read after backward, not the −1 placeholder
    best = max(r["val/success"] for r in rows)
    assert best > _random_policy_success(data) + 0.1
    doc = json.loads((cspace_run / "config.json").read_text())
    flags = {f.name for f in dataclasses.fields(learn.TrainConfig)}
    assert flags <= set(doc["train"])
    assert doc["data_attrs"]["bins"] == [BINS] and doc["git_commit"]
    assert doc["planner"]["config"]["k"] == 8 and doc["planner"]["config"]["hidden"] == 4
    test = json.loads((cspace_run / "test.json").read_text())
    cfg = learn.runs_config_from(doc)  # best.pt: the best epoch of the schedule's last phase
    assert test["epoch"] == max((r for r in rows if cfg.chooses_best(r["epoch"] - 1)),
                                key=lambda r: r["val/success"])["epoch"]
    assert [r["best/epoch"] for r in rows][:2] == [None, None]  # 3 epochs: phases 2 : 1
    assert 0 <= test["optimal"] <= test["success"] <= 1


def test_resume_equals_uninterrupted(cspace_run, data, tmp_path):
    """1 epoch (2 loader workers) + resume to 3 (no workers) == 3 uninterrupted epochs, bit for bit."""
    out = tmp_path / "resumed"
    assert _train(data, out, "--epochs", "1", "--train-opt", "workers=2") == 0
    assert _train(data, out, "--epochs", "3", "--resume", "--train-opt", "workers=0") == 0
    a = torch.load(cspace_run / "last.pt", weights_only=False)
    b = torch.load(out / "last.pt", weights_only=False)
    assert a["epoch"] == b["epoch"] == 3 and a["step"] == b["step"]
    for key, tensor in a["planner"].items():
        torch.testing.assert_close(b["planner"][key], tensor, rtol=0, atol=0)
    ra, rb = runs.read_metrics(cspace_run), runs.read_metrics(out)

    def strip(r):  # best/: a 1-epoch run's only epoch is its schedule's last phase, not so at 3
        return {k: v for k, v in _measured(r).items() if not k.startswith("best/")}

    assert [strip(r) for r in ra] == [strip(r) for r in rb]
    doc = json.loads((out / "config.json").read_text())
    assert doc["resumed_at_epochs"] == [1] and doc["train"]["workers"] == 0
    lines = (out / "argv.txt").read_text().splitlines()  # append-only: both commands, in order
    assert len(lines) == 2 and "--train-opt workers=2" in lines[0] and "--resume" in lines[1]
    assert "--resume" not in doc["argv"] and "--resume" in doc["resume_argvs"][0]


def test_the_same_command_twice_trains_the_same_run(cspace_run, data, tmp_path):
    """The fixture's command again, in a fresh interpreter: the same losses and metrics at every
    epoch and the same weights, bit for bit; config.json records the environment it ran in."""
    out = tmp_path / "again"
    argv = ["--data", str(data), "--bins", str(BINS), *_PLANNER, *_FAST, "--out", str(out),
            "--epochs", "3", "--no-progress"]
    subprocess.run([sys.executable, "-m", "arm_idp.train", *argv], check=True,
                   capture_output=True)

    first, again = runs.read_metrics(cspace_run), runs.read_metrics(out)
    assert [r["train/loss"] for r in first] == [r["train/loss"] for r in again]
    assert [_measured(r) for r in first] == [_measured(r) for r in again]
    a, b = (torch.load(d / "best.pt", weights_only=False)["planner"] for d in (cspace_run, out))
    for key, tensor in a.items():
        torch.testing.assert_close(b[key], tensor, rtol=0, atol=0)
    env = json.loads((out / "config.json").read_text())["environment"]
    assert env["cpu"] and env["python"] and env["cpu_count"] >= 1
    for name in ("torch", "numpy", "mujoco", "h5py", "python-fcl", "trimesh"):
        assert env["packages"][name], name


def test_one_warning_at_the_end_when_the_planner_is_not_at_its_fixed_point(data, tmp_path,
                                                                          capsys):
    """K 2 cannot reach tol: one warning, after the last epoch, naming the share and the K to
    compare; the fixture's K 8 settles: no warning."""
    assert _train(data, tmp_path / "k2", "--epochs", "2", "--k", "2", "--schedule", "constant",
                  "--no-progress") == 0
    err = capsys.readouterr().err
    warnings = [ln for ln in err.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1, err
    assert re.search(r"not at its fixed point: \d+\.\d% of the validation samples missed the "
                     r"forward tolerance within K 2 .*`evaluate --k 2 4`", warnings[0])
    conv = runs.read_metrics(tmp_path / "k2")[-1]["val/fwd_converged"]
    assert f"{1 - conv:.1%}" in warnings[0]
    assert _train(data, tmp_path / "k8", "--epochs", "2", "--schedule", "constant",
                  "--no-progress") == 0
    assert runs.read_metrics(tmp_path / "k8")[-1]["val/fwd_converged"] > 0.9
    assert "warning:" not in capsys.readouterr().err


def test_the_first_line_names_the_stages_ahead_and_each_epoch_its_eta(data, tmp_path, capsys):
    cfg = learn.TrainConfig(epochs=30, mapper="unet", mapper_epochs=4, planner_epochs=22,
                               schedule="fixed-point")
    plan = learn.stage_plan(cfg, 60, 10000, 2000)
    assert [(stage, epochs) for stage, epochs, _ in plan] == [("planner", 22), ("mapper", 4),
                                                               ("joint", 4)]
    planner = [learn.stage_plan(dataclasses.replace(cfg, schedule=s), 60, 10000, 2000)[0][2]
               for s in ("constant", "fixed-point")]
    assert planner[1] == pytest.approx(planner[0] * 24 / 22)  # 2 of 22 epochs at twice K
    text = learn.plan_text(cfg, plan)
    assert text.startswith("stages: planner 22 epochs (the planner on the true C-space); mapper "
                           "4 epochs (the mapper alone (IoU, mapper + planner and mapper + BFS "
                           "success)); joint 4 epochs (mapper and planner together); --schedule "
                           "fixed-point; about ")
    out = tmp_path / "eta"
    assert _train(data, out, *_MAPPER, "--mapper-epochs", "1", "--planner-epochs", "1",
                  "--epochs", "3", "--no-progress") == 0
    lines = capsys.readouterr().out.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith("stages: "))
    assert lines[first].startswith("stages: planner 1 epoch (the planner on the true C-space);")
    epochs = [ln for ln in lines if ln.startswith("epoch ")]
    assert epochs[0].startswith("epoch 1/3 [planner] loss") and "val success (true C-space)" in \
        epochs[0] and "mapper+BFS" not in epochs[0]
    assert "mapper+BFS" in epochs[1] and "iou pooled" in epochs[1]
    assert all(re.search(r", eta \d+ min$", ln) for ln in epochs) and epochs[-1].endswith("eta 0 min")


def test_workspace_task_three_stages(ws_run, data):
    out = ws_run
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    rows = runs.read_metrics(out)
    # the planner first, on the true C-space, so the mapper stage is measured through it
    assert [r["stage"] for r in rows] == ["planner", "mapper", "joint"]
    assert rows[0]["train/planner_loss"] is not None and rows[0].get("train/mapper_bce") is None
    assert rows[0].get("val/mapper_iou_pooled") is None and rows[0].get("val/bfs_success") is None
    assert rows[1]["train/mapper_bce"] is not None and rows[1].get("train/planner_loss") is None
    assert rows[2]["train/mapper_bce"] < rows[1]["train/mapper_bce"]  # the BCE keeps falling
    assert rows[2]["train/planner_loss"] < rows[0]["train/planner_loss"]
    for row in rows[1:]:  # the workspace task: the mapper's maps, by the planner and by BFS
        for key in ("val/mapper_iou_pooled", "val/mapper_iou_per_scene", "val/mapper_accuracy",
                    "val/oracle_success", "val/bfs_success"):
            assert row[key] is not None, key
    # best.pt is one of the workspace epochs, never the planner stage's C-space score
    assert rows[-1]["best/epoch"] in (2, 3)
    assert rows[-1]["best/val_success"] == max(r["val/success"] for r in rows[1:])
    test = json.loads((out / "test.json").read_text())
    assert 0 <= test["mapper_iou_pooled"] <= 1 and 0 <= test["mapper_iou_per_scene"] <= 1
    assert "mapper_iou" not in test and "val/mapper_iou" not in rows[-1]
    assert max(r["val/success"] for r in rows) > _random_policy_success(data) + 0.1
    run = runs.load_run(out, "cpu")
    assert run.mapper is not None
    sample = ArmDataset(data, "test", BINS, with_image=True)[0]
    pred = evaluation.predict(run, sample)
    # at test time the planner plans from sigmoid(mapper(image)) (the training loop: below)
    with torch.no_grad():
        logits = run.mapper(sample["workspace"][None])
    torch.testing.assert_close(pred["occupancy_in"], torch.sigmoid(logits))


@pytest.mark.parametrize("name", sorted(MAPPERS))  # every registered mapper, as each lands
def test_train_every_mapper_end_to_end(name, data, tmp_path):
    """`train --mapper NAME` (the mapper's default architecture) through all three stages, then
    reload, predict and evaluate with both policies."""
    out = tmp_path / name
    assert _train(data, out, "--mapper", name, "--mapper-epochs", "1", "--planner-epochs", "1",
                  "--epochs", "3", "--train-limit", "16", "--train-opt", "val_limit=8", "--threads", "1",
                  "--no-progress") == 0
    for f in RUN_FILES:
        assert (out / f).is_file(), f
    doc = json.loads((out / "config.json").read_text())
    assert doc["mapper"]["name"] == name
    if name == "unet":  # the lift reproduces the file's labels
        assert doc["mapper"]["config"]["label"] == doc["data_attrs"]["label"] == "swept"
    rows = runs.read_metrics(out)
    assert [r["stage"] for r in rows] == ["planner", "mapper", "joint"]
    assert all(math.isfinite(r["train/loss"]) for r in rows)
    test = json.loads((out / "test.json").read_text())
    for key in ("mapper_iou_pooled", "mapper_iou_per_scene", "mapper_accuracy"):
        assert 0 <= test[key] <= 1, key
    run = runs.load_run(out, "cpu")
    assert run.mapper.name == name
    sample = ArmDataset(data, "test", BINS, with_image=True)[0]
    pred = evaluation.predict(run, sample)
    assert pred["mapper_logits"].shape == (1, 1, BINS, BINS)
    assert evaluate.main(["--run", str(out), "--policy", "bfs", "--limit", "4",
                          "--no-progress", "--threads", "1"]) == 0
    assert 0 <= json.loads((out / "eval-test-best-bfs-limit4.json").read_text())["success"] <= 1


def test_diverging_solve_stops_the_run(data, tmp_path, capsys, monkeypatch):
    from arm_idp.nets import planners

    real = planners.build_planner
    monkeypatch.setattr(planners, "build_planner", lambda *a, **k: _oscillating(real(*a, **k)))
    out = tmp_path / "div"
    argv = ["--data", str(data), "--bins", str(BINS), "--planner", "id-convgppn", "--k", "20",
            "--planner-opt", "hidden=4", "--planner-opt", "l_h=4", *_FAST, "--out", str(out), "--epochs", "1"]
    assert train.main(argv) == 1
    assert re.search(r"forward solve diverged at epoch 1 step 1", capsys.readouterr().err)
    assert not (out / "last.pt").exists() and not (out / "best.pt").exists()


def test_unconverged_share_is_counted_and_warned(data, tmp_path, capsys):
    extra = ["--epochs", "2", "--train-opt", "val_limit=4", "--train-opt", "figure_scenes=0"]
    out = tmp_path / "tight"
    assert _train(data, out, "--planner-opt", "tol=1e-12", *extra) == 0  # K = 8 cannot reach 1e-12
    rows = runs.read_metrics(out)
    assert [r["train/fwd_unconverged"] for r in rows] == [1.0, 1.0]
    assert all(r["train/unconverged"] == 1.0 for r in rows)
    assert all(0.0 <= r["train/bwd_unconverged"] <= 1.0 for r in rows)
    captured = capsys.readouterr()
    # said once, after the planner stage's last validation; each epoch line has the share
    assert captured.err.count("warning:") == 1
    assert ("warning: the planner is not at its fixed point: 100.0% of the validation samples "
            "missed the forward tolerance within K 8") in captured.err
    assert re.search(r"epoch 2/2 \[planner\] .* unconv 100.0% val met tol 0.0%", captured.out)
    out = tmp_path / "loose"
    assert _train(data, out, "--planner-opt", "tol=1.5", "--planner-opt", "tol_bwd=1.5", *extra) == 0
    rows = runs.read_metrics(out)
    assert all(r["train/unconverged"] == 0.0 for r in rows)
    assert "warning" not in capsys.readouterr().err


def test_mapper_is_built_for_the_files_image_size(tmp_path, capsys):
    path = tmp_path / "img64.h5"
    generate.generate(generate.GenConfig(bins=(BINS,), seed=0, image_size=64),
                 {"train": 8, "val": 4, "test": 4}, path, workers=1, progress=False)
    out = tmp_path / "ws64"
    argv = ["--data", str(path), "--bins", str(BINS), *_PLANNER, *_FAST, *_MAPPER,
            "--mapper-epochs", "1", "--planner-epochs", "0", "--epochs", "1"]
    assert train.main([*argv, "--out", str(out)]) == 0
    doc = json.loads((out / "config.json").read_text())
    assert doc["mapper"]["config"]["image_size"] == 64 and doc["data_attrs"]["image_size"] == 64
    bad = tmp_path / "bad"
    with pytest.raises(SystemExit) as exc:
        train.main([*argv, "--mapper-opt", "image_size=96", "--out", str(bad)])
    assert exc.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert re.search(r"image_size=96 differs from the dataset's image size 64", last), last
    assert not bad.exists()


def test_tile_and_upsample_train_and_validate_on_longer_paths(data, tmp_path, monkeypatch):
    from arm_idp import dataset

    sizes = []
    original = dataset.LongerPaths.__getitem__

    def recording(self, index):
        item = original(self, index)
        sizes.append(item["occupancy"].shape[-1])
        return item

    monkeypatch.setattr(dataset.LongerPaths, "__getitem__", recording)
    out = tmp_path / "run"
    assert _train(data, out, "--epochs", "1", "--train-opt", "tile=2", "--train-opt", "upsample=2") == 0
    # every training and validation sample, at 2 x 2 x 8 bins; the test split stays plain
    assert sizes == [4 * BINS] * (64 + 16)
    config = json.loads((out / "config.json").read_text())
    assert (config["train"]["tile"], config["train"]["upsample"]) == (2, 2)
    assert json.loads((out / "test.json").read_text())["samples"] == 16


def test_init_planner_starts_from_a_cspace_run(cspace_run, data, tmp_path):
    out = tmp_path / "init"
    # only the mapper stage: the planner must stay exactly the C-space run's best planner
    assert (
        train.main(
            [
                "--data",
                str(data),
                "--bins",
                str(BINS),
                "--init-planner",
                str(cspace_run),
                *_MAPPER,
                *_FAST,
                "--mapper-epochs",
                "1",
                "--epochs",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    src = torch.load(cspace_run / "best.pt", weights_only=False)["planner"]
    got = torch.load(out / "last.pt", weights_only=False)
    assert got["planner_name"] == "id-vin"
    for key, tensor in src.items():
        torch.testing.assert_close(got["planner"][key], tensor, rtol=0, atol=0)
    assert json.loads((out / "config.json").read_text())["stage_epochs"] == {
        "mapper": 1,
        "planner": 0,
        "joint": 0,
    }


def test_nonfinite_loss_stops_with_epoch_and_step(data, tmp_path, monkeypatch, capsys):
    calls = {"n": 0}
    real = learn.loop.action_set_loss

    def poisoned(*args):
        calls["n"] += 1
        loss = real(*args)
        return loss * float("nan") if calls["n"] == 10 else loss  # 8 steps per epoch: epoch 2

    monkeypatch.setattr(learn.loop, "action_set_loss", poisoned)
    out = tmp_path / "nan"
    assert _train(data, out, "--epochs", "3") == 1
    err = capsys.readouterr().err
    assert re.search(r"non-finite loss at epoch 2 step 10", err)
    rows = runs.read_metrics(out)
    assert len(rows) == 1 and rows[0]["epoch"] == 1
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["epoch"] == 1 and runs.all_finite(runs.build_planner_from(ck))
    assert not (out / "best.pt").exists()  # best.pt: from the last phase (epoch 3) only


def test_save_refuses_nan_weights(tmp_path):
    with pytest.raises(runs.RunError, match="not finite"):
        runs.save_checkpoint(
            {"planner": {"w": torch.tensor([1.0, float("nan")])}, "mapper": None}, tmp_path / "x.pt"
        )
    assert list(tmp_path.iterdir()) == []  # no partial or temporary file left


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, argv, codes):
    os.environ.update(
        WORLD_SIZE=str(world),
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    torch.set_num_threads(1)
    codes[rank] = train.main(argv)


def test_ddp_two_cpu_processes(data, tmp_path):
    out = tmp_path / "ddp"
    argv = [
        "--data",
        str(data),
        "--bins",
        str(BINS),
        *_PLANNER,
        *_FAST,
        "--epochs",
        "1",
        "--device",
        "cpu",
        "--out",
        str(out),
    ]
    codes = mp.Manager().dict()
    mp.spawn(_ddp_worker, args=(2, _free_port(), argv, codes), nprocs=2, join=True)
    assert dict(codes) == {0: 0, 1: 0}
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    rows = runs.read_metrics(out)
    assert len(rows) == 1
    assert rows[0]["train/steps"] == 4  # 64 samples / 2 ranks / batch 8
    config = json.loads((out / "config.json").read_text())
    assert (config["world_size"], config["backend"]) == (2, "gloo")


def test_torchrun_with_one_process_starts_the_process_group(data, cspace_run, tmp_path):
    """torchrun's one process still runs the distributed set-up (gloo here; make gpu-check
    tests nccl the same way); a plain process starts none."""
    out = tmp_path / "one"
    codes = mp.Manager().dict()
    argv = ["--data", str(data), "--bins", str(BINS), *_PLANNER, *_FAST, "--epochs", "1",
            "--device", "cpu", "--train-opt", "figure_scenes=0", "--out", str(out)]
    mp.spawn(_ddp_worker, args=(1, _free_port(), argv, codes), nprocs=1, join=True)
    assert dict(codes) == {0: 0}
    config = json.loads((out / "config.json").read_text())
    assert (config["world_size"], config["backend"]) == (1, "gloo")
    assert json.loads((cspace_run / "config.json").read_text())["backend"] is None


@pytest.mark.parametrize(
    "case, pattern",
    [
        ("missing", r"no such file"),
        ("bins", r"no 18-bin grids; available bins \[8\]"),
        ("planner", r"unknown planner 'id-nope'; choose from \["),
        ("optimizer", r"unknown --train-opt optimizer 'sgd'; choose from \['rmsprop', 'adam'\]"),
        ("train_opt_key", r"--train-opt: unknown key\(s\) mirror; choose from lr_decay, "),
        ("train_opt_type", r"--train-opt: tile wants an integer, got 'two'$"),
        ("planner_flag_gone", r"unrecognized arguments: --hidden 4"),
        ("noimage", r"workspace"),
        ("exists", r"exists; pass --force to overwrite or --resume to continue"),
        ("resume", r"--resume: .* holds no last.pt"),
        ("width", r"unknown config key\(s\) \['l_h'\]"),
        ("init", r"--init-planner: checkpoint .*best.pt does not exist"),
        ("damping", r"bad planner config: damping must be a number in \(0.0, 1.0\], got 2.0"),
        ("damping_init", r"bad planner config: damping_bwd must be a number in \(0.0, 1.0\]"),
        ("jac", r"--jac-weight needs an implicit \(id-\) planner"),
        ("opt_type", r"error: --planner-opt: hidden wants an integer, got 'abc'$"),
        ("mapper_opt_type", r"error: --mapper-opt: .*width wants an integer, got 'x'$"),
        ("train_limit0", r"--train-limit must be >= 1, got 0"),
        ("val_limit0", r"--train-opt val_limit must be >= 1, got 0"),
        ("threads0", r"--threads must be >= 1, got 0"),
        ("tile0", r"--train-opt tile must be >= 1, got 0"),
        ("lr_decay", r"unknown --train-opt lr_decay 'step'; choose from \['constant', 'cosine'\]"),
        ("tile_mapper", r"--train-opt tile and upsample reshape the C-space, not the workspace "),
        ("readonly", r"--out .*: cannot write in .*"),
        ("init_mapper_cspace", r"--init-mapper: .* is a C-space run; it holds no mapper$"),
        ("init_mapper_name", r"--init-mapper: .* holds a '[a-z]+' mapper; --mapper 'unet' "
                             r"cannot start from it \(drop --mapper\)$"),
        ("init_mapper_opt", r"--mapper-opt: the mapper's config comes from --init-mapper .*"),
        ("sdf_weight", r"--train-opt sdf_weight must be >= 0, got -1.0"),
        ("sdf_cspace", r"--train-opt sdf_weight trains a mapper's sub-pixel stage: give --mapper "),
        ("sdf_nostage", r"--train-opt sdf_weight needs the unet mapper's sub-pixel stage "
                        r"\(--mapper-opt subpixel=W\); this unet mapper has none$"),
        ("init_mapper_sdf", r"--init-mapper: --train-opt sdf_weight needs the unet mapper's "
                            r"sub-pixel stage .*; this [a-z]+ mapper has none$"),
        pytest.param(
            "device",
            r"CUDA is not available",
            marks=pytest.mark.skipif(
                torch.cuda.is_available(), reason="needs a machine without CUDA"
            ),
        ),
    ],
)
def test_bad_input_one_line_error(case, pattern, data, no_image_data, tmp_path, capsys, request):
    cspace_run = (request.getfixturevalue("cspace_run")
                  if case in ("damping_init", "init_mapper_cspace") else None)
    ws_run = request.getfixturevalue("ws_run") if case.startswith("init_mapper_") else None
    out = tmp_path / "run"
    argv = ["--data", str(data), "--bins", str(BINS), "--out", str(out), "--epochs", "1"]
    if case == "missing":
        argv[1] = str(tmp_path / "nope.h5")
    elif case == "bins":
        argv[3] = "18"
    elif case == "planner":
        argv += ["--planner", "id-nope"]
    elif case == "optimizer":
        argv += ["--train-opt", "optimizer=sgd"]
    elif case == "noimage":
        argv[1] = str(no_image_data)
        argv += ["--mapper", _RESFC, "--mapper-epochs", "0", "--planner-epochs", "0"]
    elif case == "exists":
        out.mkdir()
        (out / "metrics.jsonl").write_text("{}\n")
    elif case == "resume":
        argv += ["--resume"]
    elif case == "width":
        argv += ["--planner", "id-vin", "--planner-opt", "l_h=4"]
    elif case == "init":
        argv += [*_MAPPER, "--init-planner", str(tmp_path / "norun"), "--mapper-epochs", "1"]
    elif case == "device":
        argv += ["--device", "cuda"]
    elif case == "damping":  # a bad solver option, caught at build time
        argv += [*_PLANNER, "--planner-opt", "damping=2.0"]
    elif case == "damping_init":  # the same check on the --init-planner path
        argv += [*_MAPPER, "--init-planner", str(cspace_run), "--mapper-epochs", "1",
                 "--planner-opt", "damping_bwd=0"]
    elif case == "jac":
        argv += ["--planner", "vin", "--jac-weight", "0.1"]
    elif case == "opt_type":
        argv += ["--planner", "id-vin", "--planner-opt", "hidden=abc"]
    elif case == "mapper_opt_type":
        argv += ["--mapper", _RESFC, "--mapper-opt", "width=x", "--mapper-epochs", "0",
                 "--planner-epochs", "0"]
    elif case == "train_limit0":
        argv += ["--train-limit", "0"]
    elif case == "val_limit0":
        argv += ["--train-opt", "val_limit=0"]
    elif case == "threads0":
        argv += ["--threads", "0"]
    elif case == "tile0":
        argv += ["--train-opt", "tile=0"]
    elif case == "train_opt_key":
        argv += ["--train-opt", "mirror=0.5"]
    elif case == "train_opt_type":
        argv += ["--train-opt", "tile=two"]
    elif case == "planner_flag_gone":  # folded into --planner-opt
        argv += ["--hidden", "4"]
    elif case == "lr_decay":
        argv += ["--train-opt", "lr_decay=step"]
    elif case == "tile_mapper":
        argv += ["--mapper", _RESFC, "--train-opt", "upsample=2"]
    elif case == "readonly":
        out = request.getfixturevalue("readonly_dir") / "run"
        argv[5] = str(out)
    elif case == "init_mapper_cspace":
        argv += ["--init-mapper", str(cspace_run)]
    elif case == "init_mapper_name":
        argv += ["--init-mapper", str(ws_run), "--mapper", "unet", "--mapper-epochs", "0",
                 "--planner-epochs", "0"]
    elif case == "init_mapper_opt":
        argv += ["--init-mapper", str(ws_run), "--mapper-opt", "width=8"]
    elif case == "sdf_weight":
        argv += ["--train-opt", "sdf_weight=-1"]
    elif case == "sdf_cspace":
        argv += ["--train-opt", "sdf_weight=0.5"]
    elif case == "sdf_nostage":
        argv += ["--mapper", "unet", "--mapper-opt", "width=4", "--train-opt", "sdf_weight=0.5",
                 "--mapper-epochs", "0", "--planner-epochs", "0"]
    elif case == "init_mapper_sdf":
        argv += ["--init-mapper", str(ws_run), "--train-opt", "sdf_weight=0.5"]
    before = _tree(tmp_path)
    capsys.readouterr()  # what a fixture (cspace_run) printed is not this command's
    with pytest.raises(SystemExit) as exc:
        train.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    _only_line(err, pattern)
    assert err.startswith("python -m arm_idp.train: error: "), err
    assert _tree(tmp_path) == before  # refused before anything was written or removed
    assert case == "exists" or not out.exists()  # one-line errors come before any run directory


def test_full_disk_stops_train_with_one_line_and_no_half_file(data, tmp_path, monkeypatch, capsys):
    real = runs.torch.save

    def full_at_epoch_2(obj, path, *a, **k):
        if obj["epoch"] == 2:
            Path(path).write_bytes(b"half")  # what a full disk leaves in the temporary
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(obj, path, *a, **k)

    monkeypatch.setattr(runs.torch, "save", full_at_epoch_2)
    out = tmp_path / "full"
    assert _train(data, out, "--epochs", "3", "--no-progress") == 1
    line = _one_error_line(
        capsys.readouterr().err,
        r"^error: No space left on device; last.pt holds epoch 1; resume with: "
        r"python -m arm_idp.train --out .* --resume$",
    )
    assert str(out) in line
    assert torch.load(out / "last.pt", weights_only=False)["epoch"] == 1  # the good one is kept
    assert _no_temporaries(out) == [] and not (out / "test.json").exists()
    runs.read_metrics(out)  # every line is whole JSON


def test_full_disk_before_any_checkpoint_leaves_no_run(data, tmp_path, monkeypatch, capsys):
    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(runs.torch, "save", full)
    out = tmp_path / "full0"
    assert _train(data, out, "--epochs", "1", "--no-progress") == 1
    _one_error_line(capsys.readouterr().err, r"No space left on device; no checkpoint yet")
    assert not out.exists()  # nothing half-written under a final name, and the command reruns


def test_torch_save_failure_on_a_full_disk_is_enospc(tmp_path, monkeypatch):
    def failing(obj, path, *a, **k):
        Path(path).write_bytes(b"x")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . file write failed")

    monkeypatch.setattr(runs.torch, "save", failing)
    monkeypatch.setattr(runs.os, "statvfs", lambda p: types.SimpleNamespace(f_bavail=0,
                                                                            f_frsize=4096))
    with pytest.raises(OSError) as exc:
        runs.atomic_torch_save({"a": 1}, tmp_path / "x.pt")
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == str(tmp_path / "x.pt")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("workers", ["0", "2"])
def test_corrupt_sample_stops_train_with_one_line(data, tmp_path, monkeypatch, capsys, workers):
    _corrupt_at(monkeypatch, "train", 5)
    out = tmp_path / "corrupt"
    assert _train(data, out, "--epochs", "1", "--no-progress", "--train-opt",
                  f"workers={workers}") == 1
    _one_error_line(capsys.readouterr().err,
                    r"^error: .*tiny.h5: train index 5: corrupt chunk in 8/dist; no checkpoint yet")
    assert not out.exists()


def test_corrupt_attribute_heap_is_one_line_in_train_and_evaluate(cspace_run, data, tmp_path,
                                                                   capfd):
    bad = scribble_attribute_heap(data, tmp_path / "bad.h5")
    heap = rf"{re.escape(str(bad))}: corrupt HDF5 file \(its attributes cannot be read\)"
    capfd.readouterr()
    for main, argv in ((train.main, ["--data", bad, "--out", tmp_path / "run", "--epochs", "1"]),
                       (evaluate.main, ["--run", cspace_run, "--data", bad, "--executed", "2",
                                        "--json", tmp_path / "e.json"])):
        with pytest.raises(SystemExit) as exc:  # found when the file is opened, before any work
            main([str(a) for a in argv])
        assert exc.value.code == 2
        _only_line(capfd.readouterr().err, rf"^python -m arm_idp\.\w+: error: {heap}")
    assert os.listdir(tmp_path) == ["bad.h5"]


def test_force_keeps_the_old_run_until_the_new_one_has_a_checkpoint(cspace_run, data, tmp_path,
                                                                     monkeypatch, capsys):
    out = tmp_path / "old"
    shutil.copytree(cspace_run, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def killed(*args):
        os.kill(os.getpid(), signal.SIGTERM)  # in the new run's first step

    monkeypatch.setattr(learn.loop, "action_set_loss", killed)
    assert _train(data, out, "--epochs", "2", "--force", "--no-progress") == 143
    _one_error_line(capsys.readouterr().err, r"^interrupted by SIGTERM at epoch 1 step 1; no "
                                             r"checkpoint yet: nothing kept, and the previous run")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert _no_temporaries(tmp_path) == []
    monkeypatch.undo()
    assert _train(data, out, "--epochs", "1", "--force", "--no-progress") == 0
    assert [r["epoch"] for r in runs.read_metrics(out)] == [1]  # the new run replaced the old
    assert not (out / "eval.json").exists() and _no_temporaries(tmp_path) == []


def _sigterm_at_step(n=10):
    """learn.loop.action_set_loss that sends this process SIGTERM on its n-th call (8 steps per
    epoch: 10 is in epoch 2, after epoch 1's checkpoint)."""
    calls = {"n": 0}
    real = learn.loop.action_set_loss

    def term_at_step(*args):
        calls["n"] += 1
        if calls["n"] == n:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(*args)

    return term_at_step


def _measured(row):
    """A metrics row without what the machine measured (times, memory), not the run."""
    return {k: v for k, v in row.items() if "seconds" not in k and "peak_mb" not in k}


def test_sigterm_says_where_and_the_resume_command_reproduces(cspace_run, data, tmp_path,
                                                              monkeypatch, capsys):
    monkeypatch.setattr(learn.loop, "action_set_loss", _sigterm_at_step())
    out = tmp_path / "term"
    assert _train(data, out, "--epochs", "3", "--no-progress") == 143
    line = _one_error_line(capsys.readouterr().err, r"^interrupted by SIGTERM at epoch 2 step 10; "
                           r"last.pt holds epoch 1; resume with: (python -m arm_idp.train .*)$")
    command = shlex.split(re.search(r"resume with: (.*)$", line).group(1))
    assert command[:3] == ["python", "-m", "arm_idp.train"]
    assert train.main(command[3:] + ["--no-progress"]) == 0
    a, b = runs.read_metrics(cspace_run), runs.read_metrics(out)
    assert [_measured(r) for r in a] == [_measured(r) for r in b]


def test_cosine_lr_decay_falls_to_zero_over_the_stage_and_resumes_exactly(data, tmp_path,
                                                                          monkeypatch):
    out = tmp_path / "cos"
    assert _train(data, out, "--epochs", "3", "--train-opt", "lr_decay=cosine", "--schedule", "constant", "--no-progress") == 0
    rows = runs.read_metrics(out)
    n = int(rows[0]["train/steps"])
    # each epoch's row has its last step's rate: step i of 3n runs at lr (1 + cos(pi i / 3n)) / 2
    want = [1e-2 * 0.5 * (1 + math.cos(math.pi * ((e + 1) * n - 1) / (3 * n))) for e in range(3)]
    assert [r["lr"] for r in rows] == pytest.approx(want, rel=1e-12)
    assert rows[-1]["lr"] < 1e-2 * 0.01
    # stopped mid-epoch 2 and resumed with the same command: the same schedule, the same run
    real = learn.loop.action_set_loss
    monkeypatch.setattr(learn.loop, "action_set_loss", _sigterm_at_step())
    cut = tmp_path / "cut"
    assert _train(data, cut, "--epochs", "3", "--train-opt", "lr_decay=cosine", "--schedule", "constant", "--no-progress") == 143
    monkeypatch.setattr(learn.loop, "action_set_loss", real)
    assert _train(data, cut, "--epochs", "3", "--train-opt", "lr_decay=cosine", "--schedule", "constant", "--no-progress",
                  "--resume") == 0
    assert [_measured(r) for r in runs.read_metrics(cut)] == [_measured(r) for r in rows]


def test_a_coarse_to_fine_run_trains_on_pooled_grids_then_the_full_ones(data, tmp_path, capsys):
    out = tmp_path / "c2f"
    assert _train(data, out, "--schedule", "coarse-to-fine", "--epochs", "3", "--no-progress") == 0
    rows = runs.read_metrics(out)
    assert [(r["bins"], r["pooled"], r["k"]) for r in rows] == [(BINS // 2, True, 8)] * 2 + [
        (BINS, False, 32)]
    assert [r["best/epoch"] for r in rows] == [None, None, 3]
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("epoch ")]
    assert lines[0].startswith(f"epoch 1/3 [planner at {BINS // 2} bins]")
    assert lines[2].startswith("epoch 3/3 [planner]")
    test = json.loads((out / "test.json").read_text())
    assert test["k"] == 32 and test["epoch"] == 3  # tested at the full grid and its K


def test_a_scheduled_run_follows_its_phases_and_resumes_on_them(data, tmp_path, monkeypatch):
    """11 epochs: 8 at --lr and K, 2 at a fifth of the rate, 1 at a tenth and 2K; best.pt keeps
    the K of its epoch; stopped and resumed, the same run."""
    out = tmp_path / "phases"
    flags = ["--epochs", "11", "--schedule", "fixed-point", "--no-progress"]
    assert _train(data, out, *flags) == 0
    rows = runs.read_metrics(out)
    assert [r["k"] for r in rows] == [8] * 10 + [16]
    assert [r["lr"] for r in rows] == pytest.approx([1e-2] * 8 + [2e-3] * 2 + [1e-3])
    best = runs.read_checkpoint(out / "best.pt")  # from the last phase: the K the planner keeps
    assert best["epoch"] == 11 and best["planner_config"]["k"] == 16
    real = learn.loop.action_set_loss
    monkeypatch.setattr(learn.loop, "action_set_loss", _sigterm_at_step(9 * 8 + 3))
    cut = tmp_path / "cut"
    assert _train(data, cut, *flags) == 143
    monkeypatch.setattr(learn.loop, "action_set_loss", real)
    assert _train(data, cut, *flags, "--resume") == 0
    assert [_measured(r) for r in runs.read_metrics(cut)] == [_measured(r) for r in rows]


def test_resume_refuses_changed_flags_and_says_a_finished_run_is_done(cspace_run, data, tmp_path,
                                                                      capsys):
    out = tmp_path / "done"
    shutil.copytree(cspace_run, out)
    stamps = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()}
    for extra, pattern in (
        (["--lr", "0.5", "--batch-size", "4", "--bins", "8"],
         r"--resume: --batch-size 8 -> 4, --lr 0.01 -> 0.5 differ from the run in"),
        (["--planner", "vin", "--data", str(tmp_path / "x.h5")],
         r"--resume: --data .*tiny.h5 -> .*x.h5, --planner id-vin -> vin differ"),
    ):
        with pytest.raises(SystemExit) as exc:
            train.main(["--out", str(out), "--resume", *extra])
        assert exc.value.code == 2
        _one_error_line(capsys.readouterr().err, pattern)
    assert train.main(["--out", str(out), "--resume", "--epochs", "3", "--train-opt", "workers=0",
                       "--threads", "1", "--no-progress"]) == 0
    assert re.search(r"is finished: 3 of 3 epochs done and tested; nothing rewritten",
                     capsys.readouterr().out)
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()} == stamps


def test_empty_split_is_refused(data, tmp_path, monkeypatch, capsys):
    real = ArmDataset.__len__
    monkeypatch.setattr(ArmDataset, "__len__",
                        lambda self: 0 if self.split == "val" else real(self))
    out = tmp_path / "empty"
    with pytest.raises(SystemExit) as exc:
        _train(data, out, "--epochs", "1")
    assert exc.value.code == 2
    _one_error_line(capsys.readouterr().err, r"the val split is empty")
    assert not out.exists()


def test_bins_from_the_file_threads_and_run_directory_are_printed(data, tmp_path, capsys):
    out = tmp_path / "nobins"
    argv = ["--data", str(data), *_PLANNER, *_FAST, "--out", str(out), "--epochs", "1",
            "--threads", "1", "--no-progress"]
    assert train.main(argv) == 0  # no --bins: the file's only resolution, said aloud
    assert torch.get_num_threads() == 1
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert re.match(rf"run {re.escape(str(out))} \(new\): id-vin, {BINS} bins, 1 epoch, "
                    r"device \w+, threads 1$", lines[0])
    assert f"using {BINS} bins from {data} (its only resolution" in lines[1]
    assert lines[-1] == f"run directory: {out}"
    assert re.search(r"success \d+\.\d\d% optimal", captured.out)  # people read %
    assert "epoch 1/1 [planner]" not in captured.err  # --no-progress: no bar
    doc = json.loads((out / "config.json").read_text())
    assert doc["train"]["bins"] == BINS and doc["train"]["threads"] == 1
    assert 0 <= json.loads((out / "test.json").read_text())["success"] <= 1  # JSON: fractions


def test_default_threads_is_recorded(cspace_run):
    from arm_idp.config import default_threads

    assert json.loads((cspace_run / "config.json").read_text())["train"]["threads"] == (
        default_threads())


@pytest.mark.parametrize("module", [train, evaluate])
def test_help_lists_choices_and_says_no_internal_references(module, capsys):
    with pytest.raises(SystemExit):
        (module.build_parser().parse_args if module is train else module._parse)(["--help"])
    text = capsys.readouterr().out
    assert "(default: None)" not in text and "SPEC" not in text and "issue" not in text
    for block in re.split(r"\n  (?=-)", text):  # one option's help: one default at most
        assert block.count("(default") <= 1, block
    if module is train:
        assert "'id-convgppn'" in text and "--no-progress" in text and "--threads" in text
    else:
        assert re.search(r"usage: .* --run RUN ", text) and "[--run" not in text


def test_init_mapper_starts_from_the_runs_mapper(data, ws_run, cspace_run, tmp_path):
    """--init-mapper takes the run's mapper (name, config, weights): with a learning rate too
    small to move them, the new run's mapper is the old one, where a fresh mapper would not be."""
    out = tmp_path / "joint"
    assert _train(data, out, "--init-mapper", str(ws_run), "--init-planner", str(cspace_run),
                  "--mapper-epochs", "0", "--epochs", "1", "--lr", "1e-12") == 0
    assert [r["stage"] for r in runs.read_metrics(out)] == ["joint"]
    old, new = runs.load_run(ws_run, "cpu"), runs.load_run(out, "cpu")
    assert new.mapper.name == old.mapper.name and new.mapper.config == old.mapper.config
    for (name, a), b in zip(old.mapper.state_dict().items(), new.mapper.state_dict().values()):
        torch.testing.assert_close(b, a, atol=1e-6, rtol=0, msg=name)
    fresh = build_mapper(name=old.mapper.name, bins=BINS, **old.mapper.config)
    assert any(not torch.allclose(a, b, atol=1e-3) for a, b in
               zip(fresh.state_dict().values(), old.mapper.state_dict().values())
               if a.is_floating_point())
    assert json.loads((out / "config.json").read_text())["train"]["init_mapper"] == str(ws_run)


def test_joint_lr_is_the_joint_stages_rate(data, cspace_run, tmp_path, capsys):
    out = tmp_path / "ws"
    assert _train(data, out, *_MAPPER, "--init-planner", str(cspace_run), "--mapper-epochs", "1",
                  "--epochs", "3", "--lr", "2e-3", "--train-opt", "joint_lr=1e-4") == 0
    rows = runs.read_metrics(out)
    assert [(r["stage"], r["lr"]) for r in rows] == [("mapper", 2e-3), ("joint", 1e-4),
                                                     ("joint", 1e-4)]
    # stopped in the mapper stage and resumed without the flag: the saved --joint-lr still
    # takes over at the joint stage (the checkpoint's optimizer holds the mapper's rate)
    cut = tmp_path / "cut"
    flags = [*_MAPPER, "--init-planner", str(cspace_run), "--mapper-epochs", "1", "--lr", "2e-3"]
    assert _train(data, cut, *flags, "--epochs", "1", "--train-opt", "joint_lr=1e-4") == 0
    assert _train(data, cut, *flags, "--epochs", "3", "--resume") == 0
    assert [(r["stage"], r["lr"]) for r in runs.read_metrics(cut)] == [
        (r["stage"], r["lr"]) for r in rows]
    capsys.readouterr()  # the runs' own output
    with pytest.raises(SystemExit) as exc:
        _train(data, tmp_path / "bad", *_MAPPER, "--train-opt", "joint_lr=0")
    assert exc.value.code == 2
    _only_line(capsys.readouterr().err, r"--train-opt joint_lr must be > 0, got 0\.0$")
    assert not (tmp_path / "bad").exists()
