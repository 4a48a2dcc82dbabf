"""arm_idp: 2-DOF arm motion planning with implicit differentiable planners."""
import os
import warnings

# MuJoCo reads MUJOCO_GL once, at import time; every submodule is imported through this
# package first, so this is the one place that can default it to headless EGL (docs/spec.md §5).
# An unknown value would make `import mujoco` itself fail, in every CLI (training included,
# which renders nothing): fall back to EGL and say so. Nothing is lost: the renderer falls back
# to the analytic raster where EGL fails too, and the dataset records which one drew its images.
_GL_BACKENDS = ("egl", "osmesa", "glfw")
# what mujoco accepts besides those on Linux (mujoco/rendering/classic/gl_context.py)
_GL_OTHER = ("glx", "enable", "enabled", "on", "true", "1", "disable", "disabled", "off",
             "false", "0")
if not os.environ.get("MUJOCO_GL", "").strip():  # unset or empty: the headless default
    os.environ["MUJOCO_GL"] = "egl"
_gl = os.environ["MUJOCO_GL"]
if _gl.lower().strip() not in _GL_BACKENDS + _GL_OTHER:
    os.environ["MUJOCO_GL"] = "egl"
    # stacklevel 2 points into the import machinery, so the warning is one line (no source)
    warnings.warn(f"MUJOCO_GL={_gl!r} is not a valid value (use egl, osmesa or glfw); using egl",
                  RuntimeWarning, stacklevel=2)

__version__ = "0.1.0"
