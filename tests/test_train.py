"""Training and evaluation end to end on a tiny generated dataset (8 bins, 64/16/16 scenes).

Runs: a C-space run (3 epochs), its resumed twin, a three-stage workspace run, an
--init-planner run, a 2-process DDP run (gloo), the failure stops and every bad input.
"""

import json
import os
import re
import shutil
import socket

import h5py
import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from arm_idp import evaluate, gen, runs, train, training
from arm_idp.dataset import ArmDataset
from arm_idp.metrics import success_optimal

BINS = 8
_SIZES = ("--train", "64", "--val", "16", "--test", "16")
_PLANNER = ["--planner", "id-vin", "--k", "8", "--hidden", "4", "--l-q", "4"]
_FAST = ["--batch-size", "8", "--lr", "1e-2", "--seed", "0", "--figure-scenes", "1"]
_MAPPER = [
    "--mapper",
    "unet",
    "--mapper-opt",
    "width=4",
    "levels=3",
    "hidden=32",
    "grid=4",
    "dec_channels=8",
    "dec_blocks=1",
]
RUN_FILES = (
    "config.json",
    "argv.txt",
    "metrics.jsonl",
    "best.pt",
    "last.pt",
    "test.json",
    "curves.png",
    "scenes.png",
)


@pytest.fixture(scope="session")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "tiny.h5"
    assert (
        gen.main(
            [
                "--bins",
                str(BINS),
                *_SIZES,
                "--seed",
                "0",
                "--out",
                str(path),
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    return path


def _train(data, out, *extra):
    return train.main(
        ["--data", str(data), "--bins", str(BINS), *_PLANNER, *_FAST, "--out", str(out), *extra]
    )


@pytest.fixture(scope="module")
def cspace_run(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "cspace"
    assert _train(data, out, "--epochs", "3") == 0
    return out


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
        "lr",
        "val/episode_success",
    ):
        assert rows[-1][key] is not None, key
    assert rows[-1]["train/loss"] < rows[0]["train/loss"]
    assert rows[-1]["train/bwd_iters"] > 0  # read after backward, not the −1 placeholder
    best = max(r["val/success"] for r in rows)
    assert best > _random_policy_success(data) + 0.1
    doc = json.loads((cspace_run / "config.json").read_text())
    flags = {f.name for f in train.dataclasses.fields(train.TrainConfig)}
    assert flags <= set(doc["train"])
    assert doc["data_attrs"]["bins"] == [BINS] and doc["git_commit"]
    assert doc["planner"]["config"]["k"] == 8 and doc["planner"]["config"]["hidden"] == 4
    test = json.loads((cspace_run / "test.json").read_text())
    assert test["epoch"] == max(rows, key=lambda r: r["val/success"])["epoch"]
    assert 0 <= test["optimal"] <= test["success"] <= 1


def test_load_run_predict_and_evaluate(cspace_run, data, capsys, tmp_path):
    run = runs.load_run(cspace_run, "cpu", k=12)
    assert run.planner.config["k"] == 12 and run.mapper is None
    ds = ArmDataset(data, "test", BINS)
    single = runs.predict_actions(run, ds[0])
    assert single.shape == (1, BINS, BINS) and single.dtype == torch.int64
    assert int(single.min()) >= 0 and int(single.max()) <= 3
    out = tmp_path / "eval.json"
    assert evaluate.main(["--run", str(cspace_run), "--k", "12", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["k"] == 12 and doc["trained_k"] == 8 and doc["samples"] == 16
    assert re.search(r"K=12 test \(16 scenes\): success", capsys.readouterr().out)
    # the trained K reproduces test.json exactly
    assert evaluate.main(["--run", str(cspace_run), "--json", str(out)]) == 0
    test = json.loads((cspace_run / "test.json").read_text())
    assert json.loads(out.read_text())["success"] == pytest.approx(test["success"])


def test_resume_equals_uninterrupted(cspace_run, data, tmp_path):
    """1 epoch (2 loader workers) + resume to 3 (no workers) == 3 uninterrupted epochs, bit for bit."""
    out = tmp_path / "resumed"
    assert _train(data, out, "--epochs", "1", "--workers", "2") == 0
    assert _train(data, out, "--epochs", "3", "--resume", "--workers", "0") == 0
    a = torch.load(cspace_run / "last.pt", weights_only=False)
    b = torch.load(out / "last.pt", weights_only=False)
    assert a["epoch"] == b["epoch"] == 3 and a["step"] == b["step"]
    for key, tensor in a["planner"].items():
        torch.testing.assert_close(b["planner"][key], tensor, rtol=0, atol=0)
    ra, rb = runs.read_metrics(cspace_run), runs.read_metrics(out)

    def strip(r):
        return {k: v for k, v in r.items() if "seconds" not in k}

    assert [strip(r) for r in ra] == [strip(r) for r in rb]
    doc = json.loads((out / "config.json").read_text())
    assert doc["resumed_at_epochs"] == [1] and doc["train"]["workers"] == 0


def test_workspace_task_three_stages(data, tmp_path):
    out = tmp_path / "ws"
    assert (
        _train(
            data, out, *_MAPPER, "--mapper-epochs", "1", "--planner-epochs", "1", "--epochs", "3"
        )
        == 0
    )
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    rows = runs.read_metrics(out)
    assert [r["stage"] for r in rows] == ["mapper", "planner", "joint"]
    assert rows[0]["train/mapper_bce"] is not None and rows[0].get("train/planner_loss") is None
    assert rows[1]["train/planner_loss"] is not None and rows[1].get("train/mapper_bce") is None
    assert rows[2]["train/mapper_bce"] < rows[0]["train/mapper_bce"]  # the BCE keeps falling
    assert rows[2]["train/planner_loss"] < rows[1]["train/planner_loss"]
    for key in ("val/mapper_iou", "val/mapper_accuracy", "val/oracle_success"):
        assert rows[-1][key] is not None
    assert max(r["val/success"] for r in rows) > _random_policy_success(data) + 0.1
    run = runs.load_run(out, "cpu")
    assert run.mapper is not None
    sample = ArmDataset(data, "test", BINS)[0]
    pred = runs.predict(run, sample)
    # the planner saw the mapper's probabilities, not the true C-space
    assert not torch.equal(pred["occupancy_in"][0], sample["occupancy"])
    assert 0 <= float(pred["occupancy_in"].min()) and float(pred["occupancy_in"].max()) <= 1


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
    real = training.action_set_loss

    def poisoned(*args):
        calls["n"] += 1
        loss = real(*args)
        return loss * float("nan") if calls["n"] == 10 else loss  # 8 steps per epoch: epoch 2

    monkeypatch.setattr(training, "action_set_loss", poisoned)
    out = tmp_path / "nan"
    assert _train(data, out, "--epochs", "3", "--val-every", "2") == 1
    err = capsys.readouterr().err
    assert re.search(r"non-finite loss at epoch 2 step 10", err)
    rows = runs.read_metrics(out)
    assert len(rows) == 1 and "val/success" not in rows[0]  # --val-every 2: no validation yet
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["epoch"] == 1 and runs.all_finite(runs.build_planner_from(ck))
    assert not (out / "best.pt").exists()  # best.pt only ever follows a validation


def test_diverging_solve_stops(data, tmp_path, capsys):
    out = tmp_path / "div"
    assert _train(data, out, "--epochs", "1", "--diverge-residual", "1e-12") == 1
    assert re.search(r"forward solve diverged at epoch 1 step 1", capsys.readouterr().err)
    assert not (out / "last.pt").exists() and not (out / "best.pt").exists()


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
    assert json.loads((out / "config.json").read_text())["world_size"] == 2


@pytest.fixture(scope="module")
def no_image_data(data, tmp_path_factory):
    path = tmp_path_factory.mktemp("noimg") / "noimg.h5"
    shutil.copy(data, path)
    with h5py.File(path, "a") as f:
        for split in ("train", "val", "test"):
            del f[split]["workspace"]
    return path


@pytest.mark.parametrize(
    "case, pattern",
    [
        ("missing", r"no such file"),
        ("bins", r"no 18-bin grids; available bins \[8\]"),
        ("planner", r"unknown planner 'id-nope'; choose from \["),
        ("optimizer", r"unknown optimizer 'sgd'; choose from \['rmsprop', 'adam'\]"),
        ("noimage", r"workspace"),
        ("exists", r"exists; pass --force to overwrite or --resume to continue"),
        ("resume", r"--resume: .* holds no last.pt"),
        ("width", r"unknown config key\(s\) \['l_h'\]"),
        ("init", r"--init-planner: checkpoint .*best.pt does not exist"),
        pytest.param(
            "device",
            r"CUDA is not available",
            marks=pytest.mark.skipif(
                torch.cuda.is_available(), reason="needs a machine without CUDA"
            ),
        ),
    ],
)
def test_bad_input_one_line_error(case, pattern, data, no_image_data, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--data", str(data), "--bins", str(BINS), "--out", str(out), "--epochs", "1"]
    if case == "missing":
        argv[1] = str(tmp_path / "nope.h5")
    elif case == "bins":
        argv[3] = "18"
    elif case == "planner":
        argv += ["--planner", "id-nope"]
    elif case == "optimizer":
        argv += ["--optimizer", "sgd"]
    elif case == "noimage":
        argv[1] = str(no_image_data)
        argv += ["--mapper", "unet", "--mapper-epochs", "0", "--planner-epochs", "0"]
    elif case == "exists":
        out.mkdir()
        (out / "metrics.jsonl").write_text("{}\n")
    elif case == "resume":
        argv += ["--resume"]
    elif case == "width":
        argv += ["--planner", "id-vin", "--l-h", "4"]
    elif case == "init":
        argv += [*_MAPPER, "--init-planner", str(tmp_path / "norun"), "--mapper-epochs", "1"]
    elif case == "device":
        argv += ["--device", "cuda"]
    with pytest.raises(SystemExit) as exc:
        train.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert re.search(pattern, last), last
    assert last.startswith("python -m arm_idp.train: error:") and "Traceback" not in err
    assert not (out / "last.pt").exists()


def test_evaluate_bad_input(tmp_path, capsys):
    for argv, pattern in (
        (["--run", str(tmp_path / "nope")], r"run directory .* does not exist"),
        ([], r"--run RUN_DIR is required"),
        (["--run", str(tmp_path), "--split", "dev"], r"unknown split 'dev'"),
    ):
        with pytest.raises(SystemExit) as exc:
            evaluate.main(argv)
        assert exc.value.code == 2
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert re.search(pattern, last) and last.startswith("python -m arm_idp.evaluate: error:"), (
            last
        )
