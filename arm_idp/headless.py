"""Headless OpenGL for MuJoCo's renderer: which backend makes a context here (`select_gl_backend`,
probed in subprocesses before this process imports mujoco) and what to install when none does
(`GL_HINT`). arm_idp/__init__.py defaults MUJOCO_GL to egl; a CLI that renders calls this first."""
from __future__ import annotations

import os
import subprocess
import sys

_OSMESA = "osmesa"
GL_BACKENDS = ("egl", _OSMESA)
GL_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"
GL_PROBE_TIMEOUT = 60  # s; a first context on llvmpipe takes ~1 s
GL_HINT = ("no headless OpenGL context for MuJoCo (MUJOCO_GL={backend}): install libegl1 and "
           "libgl1-mesa-dri for MUJOCO_GL=egl, or libosmesa6 for MUJOCO_GL=osmesa")


def gl_candidates() -> tuple[str, ...]:
    """The backends `select_gl_backend` tries, in order: MUJOCO_GL as set, then egl, osmesa."""
    return tuple(dict.fromkeys((os.environ.get("MUJOCO_GL", GL_BACKENDS[0]), *GL_BACKENDS)))


def select_gl_backend() -> str | None:
    """Sets MUJOCO_GL to the first backend that makes a context (`gl_candidates`); returns it.

    MuJoCo fixes its backend when first imported (a backend with missing libraries can fail the
    import itself), so each is probed in a subprocess. When none works MUJOCO_GL becomes "disable"
    and None is returned. Once mujoco is imported: MUJOCO_GL as set, unchecked (the renderer
    reports its own failure).
    """
    if "mujoco" in sys.modules:
        return os.environ.get("MUJOCO_GL")
    for backend in gl_candidates():
        env = dict(os.environ, MUJOCO_GL=backend)
        if backend == _OSMESA:
            env["PYOPENGL_PLATFORM"] = _OSMESA
        try:
            ok = subprocess.run([sys.executable, "-c", GL_PROBE], env=env, capture_output=True,
                                timeout=GL_PROBE_TIMEOUT).returncode == 0
        except (OSError, subprocess.SubprocessError):
            ok = False
        if ok:
            os.environ.update({k: env[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM") if k in env})
            return backend
    os.environ["MUJOCO_GL"] = "disable"
    return None
