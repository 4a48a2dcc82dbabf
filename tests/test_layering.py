"""Layers only import downward (STYLE §2): torch-free stages and mujoco-free planners."""
import importlib.util
import subprocess
import sys

import pytest

_BANNED = [
    ("arm_idp.scene", "torch"), ("arm_idp.cspace", "torch"), ("arm_idp.expert", "torch"),
    ("arm_idp.render", "torch"),
    ("arm_idp.solvers", "mujoco"), ("arm_idp.solvers", "h5py"), ("arm_idp.implicit", "mujoco"),
    ("arm_idp.planners", "mujoco"), ("arm_idp.planners", "fcl"), ("arm_idp.planners", "h5py"),
    ("arm_idp.metrics", "mujoco"), ("arm_idp.mapper", "mujoco"), ("arm_idp.motion", "torch"),
]


@pytest.mark.parametrize("module, banned", _BANNED)
def test_module_does_not_import(module, banned):
    if importlib.util.find_spec(module) is None:
        pytest.fail(f"{module} does not exist")
    code = f"import sys, {module}; sys.exit({banned!r} in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0, f"{module} imports {banned}"
