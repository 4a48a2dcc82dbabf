"""Workspace image: MuJoCo segmentation render of the obstacles, analytic raster as check/fallback."""
from __future__ import annotations

import warnings

import mujoco
import numpy as np

from arm_idp.scene import ARM_GROUP, OBSTACLE_GROUP, Scene

WORKSPACE_HALF_WIDTH = 1.0  # the image covers [-1, 1]^2 m (SPEC §5)
DEFAULT_SIZE = 96
METHODS = ("mujoco-segmentation", "analytic-raster")
_CAMERA = "top"


def pixel_centers(size: int = DEFAULT_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Returns (x (size,), y (size,)) float64 metres of pixel-centre columns and rows.

    Row 0 is the +y edge and column 0 the -x edge: x_c = -1 + (c+1/2)*2/size, y_r = 1 - (r+1/2)*2/size.
    """
    step = 2 * WORKSPACE_HALF_WIDTH / size
    centres = -WORKSPACE_HALF_WIDTH + (np.arange(size) + 0.5) * step
    return centres, centres[::-1].copy()


def raster_workspace(scene: Scene, size: int = DEFAULT_SIZE) -> np.ndarray:
    """Analytic obstacle mask: 1 where a pixel centre lies in (or on) a convex piece.

    Returns:
        (size, size) uint8, 1 = obstacle, row 0 = +y edge, column 0 = -x edge (SPEC §5).
    """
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
    """Renders obstacle masks with MuJoCo's segmentation pass, one GL context per instance.

    The arm is hidden by geom group (ARM_GROUP), shadows, reflections and skybox are off. If no GL
    context can be made, `render` falls back to `raster_workspace` (warning once) and `method`
    says so; the dataset records `method`.
    """

    def __init__(self, size: int = DEFAULT_SIZE):
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self.size = size
        self._gl = None
        self.method = METHODS[0]
        try:
            self._gl = mujoco.GLContext(size, size)
            self._gl.make_current()
        except Exception as err:  # any GL failure (no EGL, no display) means: use the raster
            self._gl = None
            self.method = METHODS[1]
            warnings.warn(f"no GL context for MuJoCo rendering ({err}); workspace images fall "
                          "back to the analytic raster", RuntimeWarning, stacklevel=2)
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 0
        self._opt.geomgroup[OBSTACLE_GROUP] = 1
        self._opt.geomgroup[ARM_GROUP] = 0
        self._opt.sitegroup[:] = 0
        self._viewport = mujoco.MjrRect(0, 0, size, size)
        self._rgb = np.zeros((size, size, 3), dtype=np.uint8)

    def render(self, scene: Scene) -> np.ndarray:
        """Returns the (size, size) uint8 obstacle mask of `scene` (1 = obstacle), SPEC §5 layout."""
        if self._gl is None:
            return raster_workspace(scene, self.size)
        model = mujoco.MjModel.from_xml_string(scene.to_mjcf())
        return self.render_model(model)

    def render_model(self, model: mujoco.MjModel) -> np.ndarray:
        """Mask of the OBSTACLE_GROUP geoms of a compiled scene model, (size, size) uint8."""
        if self._gl is None:
            raise RuntimeError("no GL context; use raster_workspace")
        self._gl.make_current()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.size)
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)  # camera poses are not part of mj_kinematics
        con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
        con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        scn = mujoco.MjvScene(model, maxgeom=1000)
        for flag, value in ((mujoco.mjtRndFlag.mjRND_SEGMENT, 1), (mujoco.mjtRndFlag.mjRND_IDCOLOR, 1),
                            (mujoco.mjtRndFlag.mjRND_SHADOW, 0), (mujoco.mjtRndFlag.mjRND_REFLECTION, 0),
                            (mujoco.mjtRndFlag.mjRND_SKYBOX, 0)):
            scn.flags[flag] = value
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = model.camera(_CAMERA).id
        mujoco.mjv_updateScene(model, data, self._opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
        mujoco.mjr_render(self._viewport, scn, con)
        mujoco.mjr_readPixels(self._rgb, None, self._viewport, con)
        con.free()
        # segmentation colours encode (segid + 1) of the scene geom; 0 is background
        seg = (self._rgb[..., 0].astype(np.int32) + (self._rgb[..., 1].astype(np.int32) << 8)
               + (self._rgb[..., 2].astype(np.int32) << 16))
        is_obstacle = np.zeros(scn.ngeom + 2, dtype=bool)  # index 0: background
        for k in range(scn.ngeom):
            g = scn.geoms[k]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                is_obstacle[g.segid + 1] = model.geom_group[g.objid] == OBSTACLE_GROUP
        seg = np.minimum(seg, scn.ngeom + 1)
        return np.flipud(is_obstacle[seg]).astype(np.uint8)  # GL rows run bottom-up

    def close(self) -> None:
        if self._gl is not None:
            self._gl.free()
            self._gl = None
