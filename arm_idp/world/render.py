"""Workspace image: MuJoCo segmentation render, analytic raster as check and fallback."""
from __future__ import annotations

import contextlib
import gc
import sys
import warnings

import mujoco
import numpy as np

from arm_idp.world.scene import (
    IMAGE_SIZE,
    OBSTACLE_GROUP,
    Scene,
    SceneConfig,
    mjcf,
    pixel_centers,
    prism_vertices,
)

METHODS = ("mujoco-segmentation", "analytic-raster")
_CAMERA = "top"
FALLBACK_WARNING = "no GL context for MuJoCo rendering"  # how the raster fallback's warning starts


def raster_workspace(scene: Scene, size: int = IMAGE_SIZE) -> np.ndarray:
    """Analytic (size, size) uint8 obstacle mask: 1 where a pixel centre lies in (or on) a convex
    piece; row 0 = +y edge, column 0 = -x edge (docs/spec.md §5)."""
    xs, ys = pixel_centers(size)
    px, py = np.meshgrid(xs, ys)  # (size, size) each, [row, col]
    mask = np.zeros((size, size), dtype=bool)
    for pieces in scene.convex_pieces():
        for tri in pieces:
            inside = np.ones_like(mask)
            for k in range(3):  # CCW triangle: inside iff left of (or on) every edge
                a, b = tri[k], tri[(k + 1) % 3]
                inside &= (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0]) >= 0
            mask |= inside
    return mask.astype(np.uint8)


class WorkspaceRenderer:
    """Renders obstacle masks with MuJoCo's segmentation pass (arm group hidden); one GL context.

    An MjrContext costs ~40 ms, so `render(scene)` keeps one template model (arm.xml plus the
    largest obstacle set seen) whose mesh vertices are overwritten with the scene's prisms and
    re-uploaded; unused pieces move to a hidden group. `render_model` renders any compiled model
    (slow; checks stored MJCF). Without GL, `render` falls back to `raster_workspace` (warning
    once) and `method`, which the dataset records, says so.
    """

    def __init__(self, size: int = IMAGE_SIZE):
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self.size = size
        self._gl = None
        self._template: _Target | None = None
        self._template_key: tuple[int, int] | None = None
        self.method = METHODS[0]
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 0
        self._opt.geomgroup[OBSTACLE_GROUP] = 1  # the mask shows obstacles only (docs/spec.md §5)
        self._opt.sitegroup[:] = 0
        self._viewport = mujoco.MjrRect(0, 0, size, size)
        self._rgb = np.zeros((size, size, 3), dtype=np.uint8)
        reason = _quietly(self._open_gl)
        if reason is not None:  # any GL failure (no EGL, no display) means: use the raster
            self.method = METHODS[1]
            warnings.warn(f"{FALLBACK_WARNING} ({reason}); workspace images fall back to the "
                          "analytic raster", RuntimeWarning, stacklevel=2)

    def _open_gl(self) -> None:
        try:
            self._gl = mujoco.GLContext(self.size, self.size)
            self._gl.make_current()
            # build the usual template now: it also probes the GL stack
            self._get_template((SceneConfig().max_obstacles, _TEMPLATE_PIECES))
        except BaseException:
            with contextlib.suppress(Exception):  # free what was made; the first error is the news
                self.close()
            self._gl, self._template, self._template_key = None, None, None
            raise

    def render(self, scene: Scene) -> np.ndarray:
        """The (size, size) uint8 obstacle mask of `scene` (1 = obstacle), docs/spec.md §5."""
        if self._gl is None:
            return raster_workspace(scene, self.size)
        pieces = scene.convex_pieces()
        key = self._template_key or (0, 0)  # (obstacles, pieces each), grown to fit the scene
        key = (max(key[0], len(pieces)), max([key[1], *(len(p) for p in pieces)]))
        target = self._get_template(key)
        model = target.model
        for i in range(key[0]):
            for j in range(key[1]):
                geom = model.geom(f"obstacle{i}_part{j}")
                used = i < len(pieces) and j < len(pieces[i])
                model.geom_group[geom.id] = OBSTACLE_GROUP if used else _HIDDEN_GROUP
                if used:
                    mesh_id = model.geom_dataid[geom.id]
                    adr = model.mesh_vertadr[mesh_id]
                    model.mesh_vert[adr:adr + _PRISM_VERTICES] = prism_vertices(
                        pieces[i][j], scene.config.half_height)
                    mujoco.mjr_uploadMesh(model, target.con, mesh_id)
        return self._render(target)

    def render_model(self, model: mujoco.MjModel) -> np.ndarray:
        """Mask of the OBSTACLE_GROUP geoms of any compiled scene model, (size, size) uint8."""
        if self._gl is None:
            raise RuntimeError("no GL context; use raster_workspace")
        self._gl.make_current()
        target = _Target(model, self.size)
        try:
            return self._render(target)
        finally:
            target.free()

    def close(self) -> None:
        if self._template is not None:
            self._template.free()
            self._template = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def _get_template(self, key: tuple[int, int]) -> "_Target":
        if self._template_key != key:
            if self._template is not None:
                self._template.free()
            self._gl.make_current()
            placeholder = [_PLACEHOLDER_TRIANGLE] * key[1]
            model = mujoco.MjModel.from_xml_string(mjcf([placeholder] * key[0],
                                                        SceneConfig().half_height))
            # the compiler recentres each mesh and puts the offset in the geom pose; the template
            # takes world-frame vertices instead, so the pose becomes the identity
            obstacle = model.geom_group == OBSTACLE_GROUP
            model.geom_pos[obstacle] = 0.0
            model.geom_quat[obstacle] = (1.0, 0.0, 0.0, 0.0)
            # the renderer also applies each mesh's own frame: the placeholder keeps it the identity
            if not (np.allclose(model.mesh_pos, 0.0, atol=1e-12)
                    and np.allclose(model.mesh_quat, (1.0, 0.0, 0.0, 0.0))):
                raise RuntimeError("template meshes compiled with a non-identity frame")
            self._template, self._template_key = _Target(model, self.size), key
        return self._template

    def _render(self, target: "_Target") -> np.ndarray:
        self._gl.make_current()
        model, scn = target.model, target.scn
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, target.con)
        mujoco.mj_kinematics(model, target.data)
        mujoco.mj_camlight(model, target.data)  # camera poses are not part of mj_kinematics
        mujoco.mjv_updateScene(model, target.data, self._opt, None, target.cam,
                               mujoco.mjtCatBit.mjCAT_ALL, scn)
        mujoco.mjr_render(self._viewport, scn, target.con)
        mujoco.mjr_readPixels(self._rgb, None, self._viewport, target.con)
        # segmentation colours encode (segid + 1) of the scene geom; 0 is background
        seg = (self._rgb[..., 0].astype(np.int32) + (self._rgb[..., 1].astype(np.int32) << 8)
               + (self._rgb[..., 2].astype(np.int32) << 16))
        is_obstacle = np.zeros(scn.ngeom + 2, dtype=bool)  # index 0: background; last: invalid
        for k in range(scn.ngeom):
            g = scn.geoms[k]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                is_obstacle[g.segid + 1] = model.geom_group[g.objid] == OBSTACLE_GROUP
        seg = np.minimum(seg, scn.ngeom + 1)
        return np.flipud(is_obstacle[seg]).astype(np.uint8)  # GL rows run bottom-up


def _quietly(open_gl) -> str | None:
    """Runs open_gl(); returns None, or the first line of the Exception it raised. A GLContext
    that fails in __init__ prints an AttributeError from its __del__ when collected: that noise
    alone is dropped, collecting the object before the hook is put back."""
    previous = sys.unraisablehook

    def hook(unraisable) -> None:
        if not (isinstance(unraisable.exc_value, AttributeError)
                and getattr(unraisable.object, "__qualname__", "") == "GLContext.__del__"):
            previous(unraisable)

    sys.unraisablehook = hook
    try:
        try:
            open_gl()
        except Exception as err:
            reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        else:
            return None
        gc.collect()  # the failed context lived in err's traceback: collect it under the hook
        return reason
    finally:
        sys.unraisablehook = previous


_HIDDEN_GROUP = 5  # template pieces a scene does not use (never in a stored MJCF)
# Template pieces until a scene overwrites them: an equilateral triangle centred at the origin has
# the identity mesh frame, so world-frame vertices go straight into mesh_vert.
_PLACEHOLDER_TRIANGLE = 0.05 * np.array([[0.0, 1.0], [-0.75 ** 0.5, -0.5], [0.75 ** 0.5, -0.5]])
_TEMPLATE_PIECES = 12  # triangles per obstacle the first template holds (SceneConfig(): <= 10)
_PRISM_VERTICES = 6
_MAX_SCENE_GEOMS = 1000


class _Target:
    """A compiled model with its MjData, MjrContext (offscreen), MjvScene and the top camera."""

    def __init__(self, model: mujoco.MjModel, size: int):
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self.model = model
        self.data = mujoco.MjData(model)
        self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.scn = mujoco.MjvScene(model, maxgeom=_MAX_SCENE_GEOMS)
        flags = mujoco.mjtRndFlag
        for flag, value in ((flags.mjRND_SEGMENT, 1), (flags.mjRND_IDCOLOR, 1),
                            (flags.mjRND_SHADOW, 0), (flags.mjRND_REFLECTION, 0),
                            (flags.mjRND_SKYBOX, 0)):
            self.scn.flags[flag] = value
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.cam.fixedcamid = model.camera(_CAMERA).id

    def free(self) -> None:
        self.con.free()
