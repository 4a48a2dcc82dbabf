"""arm_idp: 2-DOF arm motion planning with implicit differentiable planners."""
import os

# MuJoCo reads MUJOCO_GL once, at import time; every submodule is imported through this
# package first, so this is the one place that can default it to headless EGL (SPEC §5).
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
