"""GPU check (`make gpu-check`): each planner trains one epoch with --device cuda, a run resumes on
CUDA, evaluate (with MuJoCo execution) runs on CUDA, and torchrun trains on one process with nccl.
Skipped, in one line, where CUDA is absent."""

import json
import subprocess
import sys

import pytest
import torch

from arm_idp import evaluate, gen, runs, train
from arm_idp.nets.planners import PLANNERS

if not torch.cuda.is_available():
    pytest.skip("GPU check: no CUDA device here", allow_module_level=True)
pytestmark = pytest.mark.gpu
_SMALL = ["--planner-opt", "hidden=4", "--planner-opt", "l_q=4", "--planner-opt", "l_h=4", "--k", "6", "--batch-size", "8",
          "--train-opt", "figure_scenes=0", "--no-progress", "--device", "cuda"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "gpu.h5"
    assert gen.main(["--bins", "8", "--train", "32", "--val", "8", "--test", "8", "--seed", "0",
                     "--out", str(path), "--workers", "1", "--no-progress"]) == 0
    return path


def _config(out) -> dict:
    return json.loads((out / runs.CONFIG_FILE).read_text())


@pytest.mark.parametrize("planner", sorted(PLANNERS))
def test_each_planner_trains_an_epoch_on_cuda(planner, data, tmp_path):
    out = tmp_path / planner
    assert train.main(["--data", str(data), "--bins", "8", "--planner", planner, *_SMALL,
                       "--epochs", "1", "--out", str(out)]) == 0
    assert _config(out)["device"].startswith("cuda")
    assert runs.read_metrics(out)[0]["train/peak_mb"] > 0  # CUDA allocations


def test_a_cuda_run_resumes_on_cuda_and_evaluates(data, tmp_path):
    out = tmp_path / "resumed"
    argv = ["--data", str(data), "--bins", "8", "--planner", "id-convgppn", *_SMALL,
            "--out", str(out)]
    assert train.main([*argv, "--epochs", "1"]) == 0
    assert train.main([*argv, "--epochs", "2", "--resume"]) == 0
    assert [r["epoch"] for r in runs.read_metrics(out)] == [1, 2]
    assert evaluate.main(["--run", str(out), "--device", "cuda", "--executed", "4",
                          "--no-progress"]) == 0
    (doc,) = [json.loads(p.read_text()) for p in out.glob("eval-*-executed4.json")]
    assert 0 <= doc["success"] <= 1 and doc["executed"]["n"] == 4


def test_torchrun_trains_with_nccl_on_one_process(data, tmp_path):
    out = tmp_path / "ddp"
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                           "--nproc-per-node", "1", "-m", "arm_idp.train", "--data", str(data),
                           "--bins", "8", "--planner", "id-vin", *_SMALL, "--epochs", "1",
                           "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    config = _config(out)
    assert config["backend"] == "nccl" and config["world_size"] == 1, config
