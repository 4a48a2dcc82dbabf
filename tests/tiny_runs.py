"""The tiny runs the train, evaluate and learn tests share: an 8-bin dataset (64/16/16 scenes,
generated once per module), a 3-epoch C-space run, a three-stage workspace run, the flags that
keep them small, and the one-line-error checks. conftest.py makes the fixtures every module's."""

import os
import re
import shutil
import tempfile
from pathlib import Path

import h5py
import pytest
import torch

from arm_idp import gen, train
from arm_idp.dataset import ArmDataset, DatasetError
from arm_idp.nets.mapper import MAPPERS

BINS = 8
_SIZES = ("--train", "64", "--val", "16", "--test", "16")
_PLANNER = ["--planner", "id-vin", "--k", "8", "--planner-opt", "hidden=4", "--planner-opt", "l_q=4"]
_FAST = ["--batch-size", "8", "--lr", "1e-2", "--seed", "0", "--train-opt", "figure_scenes=1"]


# the present design's tiny options; it is named "resfc" once the real U-Net takes "unet"
_RESFC = "resfc" if "resfc" in MAPPERS else "unet"
_MAPPER = [
    "--mapper",
    _RESFC,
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


@pytest.fixture(scope="module")
def ws_run(data, tmp_path_factory):
    """A three-stage workspace run (planner, mapper, joint: one epoch each)."""
    out = tmp_path_factory.mktemp("runs") / "ws"
    assert (
        _train(
            data, out, *_MAPPER, "--mapper-epochs", "1", "--planner-epochs", "1", "--epochs", "3"
        )
        == 0
    )
    return out


@pytest.fixture(scope="module")
def no_image_data(data, tmp_path_factory):
    path = tmp_path_factory.mktemp("noimg") / "noimg.h5"
    shutil.copy(data, path)
    with h5py.File(path, "a") as f:
        for split in ("train", "val", "test"):
            del f[split]["workspace"]
    return path


def _only_line(err, pattern):
    """stderr is exactly one non-empty line, matching `pattern`, and no traceback."""
    assert err.endswith("\n") and err.count("\n") == 1 and err.strip(), err
    assert "Traceback" not in err and re.search(pattern, err), err


def _tree(root):
    """Every path under `root` with its bytes (None for a folder): the state to compare."""
    return {str(p.relative_to(root)): None if p.is_dir() else p.read_bytes()
            for p in Path(root).rglob("*")}


# ------------------------------------------------------------- faults, overwrites, resume, prints
@pytest.fixture
def readonly_dir(tmp_path):
    """A directory nobody can create files in: chmod 555, or for root (whom chmod does not stop)
    /sys, which refuses new files."""
    if os.geteuid() != 0:
        path = tmp_path / "ro"
        path.mkdir()
        path.chmod(0o555)
        yield path
        path.chmod(0o755)
        return
    probe = "/sys"
    try:
        with tempfile.TemporaryFile(dir=probe):
            pytest.skip("no read-only directory: running as root and /sys accepts files")
    except OSError:
        yield Path(probe)


def _one_error_line(err, pattern):
    """stderr holds exactly one line (besides training's solver warnings), matching `pattern`,
    and no traceback."""
    lines = [ln for ln in err.strip().splitlines() if ln.strip() and not ln.startswith("warning:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.search(pattern, lines[0]), lines[0]
    return lines[0]


def _no_temporaries(directory):
    return [p.name for p in Path(directory).rglob("*") if p.name.endswith(".tmp")
            or ".tmp." in p.name or ".new-" in p.name or ".old-" in p.name]


def _corrupt_at(monkeypatch, split, index):
    real = ArmDataset.__getitem__

    def getitem(self, i):
        if self.split == split and int(i) == index:
            raise DatasetError(f"{self.path}: {split} index {index}: corrupt chunk in 8/dist")
        return real(self, i)

    monkeypatch.setattr(ArmDataset, "__getitem__", getitem)


def _oscillating(planner):
    """Makes an ID-ConvGPPN's step expansive: gates open (z, u ≈ 1) and candidate
    c = tanh(0.1 − 5 h), so h' ≈ tanh(0.1 − 5 h) whose fixed point is unstable (slope ≈ −5):
    the iteration settles into a ±0.99 two-cycle, as a step that lost its contraction does."""
    fam, l_h = planner.family, planner.family.cfg.l_h
    with torch.no_grad():
        fam.gates_x.weight.zero_()
        fam.gates_x.bias[: 2 * l_h] = 10.0  # update and reset gates open
        fam.gates_x.bias[2 * l_h :] = 0.1   # candidate input
        fam.gates_h.weight.zero_()
        fam.cand_h.weight.zero_()
        centre = fam.cfg.kernel // 2
        fam.cand_h.weight[range(l_h), range(l_h), centre, centre] = -5.0
    return planner
