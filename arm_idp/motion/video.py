"""Video of an execution: MuJoCo frames from camera `top` beside a C-space panel, MP4 / GIF."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import mujoco
import numpy as np

from arm_idp.motion.execution import _ARM_GEOMS, _TIP_SITE, Execution, _addresses
from arm_idp.motion.path import _TWO_PI, Plan

_CAMERA = "top"
_VIDEO_SUFFIXES = (".mp4", ".gif")
_X264_PRESET = "veryfast"  # ~2x the encode speed of the default "medium" for flat synthetic frames
_MS_PER_S = 1000.0


@dataclass(frozen=True)
class RenderConfig:
    """How an execution becomes video frames."""

    size: int = field(default=480, metadata={"help": "MuJoCo frame height = width (px); even"})
    fps: int = field(default=30, metadata={"help": "video frames per second"})
    shadows: bool = field(default=False, metadata={"help": "shadows and reflections (4-5x slower)"})
    hold_frames: int = field(default=15, metadata={"help": "copies of the last frame at the end"})
    trace_height: float = field(default=0.06, metadata={
        "help": "m; z of the end-effector trace, above the obstacle prisms"})
    trace_width: float = field(default=0.005, metadata={"help": "m; trace line width"})

    def __post_init__(self) -> None:
        if self.size < 16 or self.size % 2:
            raise ValueError(f"size must be an even integer >= 16, got {self.size}")
        if self.fps < 1 or self.hold_frames < 0:
            raise ValueError("fps must be >= 1 and hold_frames >= 0")


class GLUnavailableError(RuntimeError):
    """No OpenGL context could be made for MuJoCo's renderer."""


GL_HINT = ("no headless OpenGL context for MuJoCo (MUJOCO_GL={backend!r}): install libegl1 and "
           "libgl1-mesa-dri for MUJOCO_GL=egl, or libosmesa6 for MUJOCO_GL=osmesa")

# Panel colours (RGB uint8): free, occupied, path, start, goal, current cell, blocked, grid, dot.
_FREE, _OCCUPIED, _PATH = (236, 236, 236), (70, 70, 78), (120, 170, 235)
_START, _GOAL, _CURRENT, _BLOCKED = (60, 170, 80), (215, 60, 60), (250, 200, 40), (245, 130, 20)
_GRID, _DOT = (200, 200, 200), (20, 20, 20)
_ARM_RGBA, _CONTACT_RGBA = (0.95, 0.6, 0.15, 1.0), (0.9, 0.1, 0.1, 1.0)
_GHOST_RGBA, _TRACE_RGBA = (0.2, 0.8, 0.3, 0.45), (0.2, 0.55, 1.0, 1.0)
_FLOOR_RGBA, _FLOOR_HALF = (0.94, 0.94, 0.91, 1.0), (1.0, 1.0, 0.001)  # visual backdrop, z = -depth
_HEADLIGHT = {"ambient": 0.45, "diffuse": 0.6}  # brighter than MuJoCo's 0.1 / 0.4 for flat top views
_HEADLIGHT_WITH_SHADOWS = {"ambient": 0.35, "diffuse": 0.25}  # dimmer: leaves room for shadows
# With shadows on, a spot light from the upper left casts them onto the backdrop (the stored
# models have no light of their own and the headlight casts none).
_SHADOW_LIGHT = {"pos": (-1.2, 1.2, 2.0), "dir": (0.45, -0.45, -0.77), "diffuse": 0.6,
                 "cutoff": 45.0, "exponent": 10.0, "range": 10.0, "attenuation": (1.0, 0.0, 0.0),
                 "bulbradius": 0.02, "softness": 0.2}  # MuJoCo's <light> defaults, spot type
_VIEW_METRES = 2.0  # camera `top` shows [-1, 1]² (SPEC §5): metres across the view
_MAX_TRACE = 200      # segments drawn; longer traces are subsampled to keep frames fast
_DOT_FRACTION = 60    # dot radius = size / this
_TEXT_XY, _TEXT_RGB = (6, 4), (20, 20, 20)


def draw_cspace(occupancy: np.ndarray, cells: np.ndarray, size: int, *, goal: tuple[int, int],
                blocked: tuple[int, int] | None = None, current: np.ndarray | None = None,
                q: np.ndarray | None = None) -> np.ndarray:
    """C-space panel: occupancy, the path's cells, start, goal, current cell and configuration.

    Args:
        occupancy: (n, n) uint8, 1 = occupied; rows (axis 0) are θ1 from 0 at the top, columns θ2.
        cells: (T, 2) int path cells (start first).
        size: panel height = width (px).
        goal, blocked, current: cells to mark; q: (2,) rad configuration drawn as a dot (mod 2π).
    Returns:
        (size, size, 3) uint8 RGB.
    """
    n = occupancy.shape[0]
    grid = np.where(np.asarray(occupancy, bool)[..., None], _OCCUPIED, _FREE).astype(np.uint8)
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    grid[cells[:, 0], cells[:, 1]] = _PATH
    marks = [(tuple(cells[0]), _START), (goal, _GOAL)]
    marks += [(blocked, _BLOCKED)] if blocked is not None else []
    for cell, colour in marks:
        grid[cell[0] % n, cell[1] % n] = colour
    index = np.arange(size) * n // size  # (size,) cell of each pixel row / column
    panel = grid[index[:, None], index[None, :]]  # (size, size, 3)
    edge = np.diff(index, prepend=-1) > 0  # first pixel of each cell
    panel[edge, :] = _GRID
    panel[:, edge] = _GRID
    if current is not None:
        _paint_cell(panel, current, n)
    if q is not None:
        _paint_dot(panel, q)
    return panel


def _paint_cell(panel: np.ndarray, cell: np.ndarray, n: int, colour=_CURRENT) -> None:
    """Fills one cell of a panel in place, leaving its grid lines."""
    index = np.arange(panel.shape[0]) * n // panel.shape[0]
    inner = np.diff(index, prepend=-1) == 0
    rows = np.flatnonzero((index == cell[0] % n) & inner)
    cols = np.flatnonzero((index == cell[1] % n) & inner)
    panel[rows[:, None], cols[None, :]] = colour


def _paint_dot(panel: np.ndarray, q: np.ndarray) -> None:
    """Draws configuration q (mod 2π; row = θ1, column = θ2) as a dot, in place."""
    size = panel.shape[0]
    r, c = np.mod(q, _TWO_PI) / _TWO_PI * size
    radius = max(1.0, size / _DOT_FRACTION)
    rows = np.arange(max(0, int(r - radius)), min(size, int(r + radius) + 2))
    cols = np.arange(max(0, int(c - radius)), min(size, int(c + radius) + 2))
    disc = (rows[:, None] - r) ** 2 + (cols[None, :] - c) ** 2 <= radius ** 2
    block = panel[rows[:, None], cols[None, :]]
    panel[rows[:, None], cols[None, :]] = np.where(disc[..., None], _DOT, block)


def _add_geom(scene: mujoco.MjvScene, kind: int, rgba: tuple[float, ...], size=np.zeros(3),
              pos=np.zeros(3)) -> mujoco.MjvGeom | None:
    """Appends a visual-only geom to the scene (nothing physical); None when the scene is full."""
    if scene.ngeom >= scene.maxgeom:
        return None
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, kind, np.asarray(size, float), np.asarray(pos, float),
                        np.eye(3).ravel(), np.asarray(rgba, np.float32))
    scene.ngeom += 1
    return geom


def _add_segment(scene: mujoco.MjvScene, a: np.ndarray, b: np.ndarray, width: float,
                 rgba: tuple[float, ...], kind: int = mujoco.mjtGeom.mjGEOM_CAPSULE) -> None:
    """A connector from a to b: a capsule of radius `width` m, or a line of `width` px."""
    geom = _add_geom(scene, kind, rgba)
    if geom is not None:
        mujoco.mjv_connector(geom, kind, width, np.asarray(a, float), np.asarray(b, float))


class FrameRenderer:
    """Renders an execution from camera `top` beside its C-space panel; one Renderer reused.

    Frames are (size, 2·size, 3) uint8: the MuJoCo view (arm orange, red while in contact, goal pose
    as a green ghost under the arm, end-effector trace in blue above the obstacles, on a light visual
    backdrop) on the left, the C-space panel (`draw_cspace`) on the right. The model's headlight and
    arm colours are changed at run time (this copy of the model only).
    """

    def __init__(self, model: mujoco.MjModel, config: RenderConfig = RenderConfig()):
        self.model, self.config = model, config
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, config.size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, config.size)
        try:
            self.renderer = mujoco.Renderer(model, config.size, config.size)
        except Exception as err:  # EGL/OSMesa failures surface as several exception types
            backend = os.environ.get("MUJOCO_GL", "")
            raise GLUnavailableError(GL_HINT.format(backend=backend) + f" ({err})") from err
        self.data = mujoco.MjData(model)
        self.arm = [model.geom(name).id for name in _ARM_GEOMS]
        self.qpos, _, _ = _addresses(model)
        headlight = _HEADLIGHT_WITH_SHADOWS if config.shadows else _HEADLIGHT
        model.vis.headlight.ambient[:] = headlight["ambient"]
        model.vis.headlight.diffuse[:] = headlight["diffuse"]

    def close(self) -> None:
        self.renderer.close()

    def _pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(base, elbow, tip) world positions (3,) of configuration q."""
        self.data.qpos[self.qpos] = q
        mujoco.mj_kinematics(self.model, self.data)
        link2 = self.model.body(_ARM_GEOMS[1]).id
        tip = self.data.site_xpos[self.model.site(_TIP_SITE).id]
        return (self.data.xpos[self.model.body(_ARM_GEOMS[0]).id].copy(),
                self.data.xpos[link2].copy(), tip.copy())

    def frames(self, execution: Execution, plan: Plan, occupancy: np.ndarray,
               caption: str = "") -> Iterator[np.ndarray]:
        """Yields len(execution.q) + hold_frames frames of shape (size, 2·size, 3) uint8."""
        cfg, bins = self.config, occupancy.shape[0]
        up = np.array([0.0, 0.0, cfg.trace_height])
        ghost = [p - 0.5 * up for p in self._pose(execution.goal_q)]  # below the arm, no z-fighting
        trace_px = max(1.0, cfg.trace_width * cfg.size / _VIEW_METRES)
        cells = plan.executed_cells(True)
        base = draw_cspace(occupancy, cells, cfg.size, goal=plan.goal, blocked=plan.blocked_cell)
        frame = None
        hits = np.cumsum(execution.contacts > 0)  # samples in contact up to each frame
        for k, q in enumerate(execution.q):
            self.model.geom_rgba[self.arm] = _CONTACT_RGBA if execution.contacts[k] else _ARM_RGBA
            self.data.qpos[self.qpos] = q
            mujoco.mj_forward(self.model, self.data)
            self.renderer.update_scene(self.data, _CAMERA)
            scene = self.renderer.scene
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                scene.flags[flag] = cfg.shadows
            scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
            if cfg.shadows:
                _add_shadow_light(scene)
            _add_geom(scene, mujoco.mjtGeom.mjGEOM_BOX, _FLOOR_RGBA, _FLOOR_HALF, -2 * up)
            _add_segment(scene, ghost[0], ghost[1], cfg.trace_width, _GHOST_RGBA)
            _add_segment(scene, ghost[1], ghost[2], cfg.trace_width, _GHOST_RGBA)
            stride = max(1, k // _MAX_TRACE)
            trace = execution.tip[: k + 1 : stride]
            trace = np.concatenate([trace, execution.tip[k : k + 1]]) if k % stride else trace
            for a, b in zip(trace[:-1], trace[1:]):  # lines: ~10x cheaper than capsules on llvmpipe
                _add_segment(scene, a + up, b + up, trace_px, _TRACE_RGBA,
                             mujoco.mjtGeom.mjGEOM_LINE)
            view = self.renderer.render()
            current = np.floor(np.mod(q, _TWO_PI) / (_TWO_PI / bins)).astype(int)
            panel = base.copy()  # = draw_cspace(..., current=current, q=q), without redrawing
            _paint_cell(panel, current, bins)
            _paint_dot(panel, q)
            text = f"{caption}  {k + 1}/{len(execution.q)}  samples in contact {int(hits[k])}"
            frame = _caption(np.concatenate([view, panel], axis=1), text.strip())
            yield frame
        for _ in range(cfg.hold_frames):
            yield frame


def _add_shadow_light(scene: mujoco.MjvScene) -> None:
    """Appends a shadow-casting spot light to the scene (visual only)."""
    if scene.nlight >= len(scene.lights):
        return
    light = scene.lights[scene.nlight]
    light.type = mujoco.mjtLightType.mjLIGHT_SPOT
    light.castshadow, light.headlight, light.texid = 1, 0, -1
    for key in ("pos", "dir", "attenuation"):
        getattr(light, key)[:] = _SHADOW_LIGHT[key]
    light.diffuse[:] = _SHADOW_LIGHT["diffuse"]
    light.ambient[:], light.specular[:] = 0.0, 0.0
    for key in ("cutoff", "exponent", "range", "bulbradius", "softness"):
        setattr(light, key, _SHADOW_LIGHT[key])
    scene.nlight += 1


def _caption(frame: np.ndarray, text: str) -> np.ndarray:
    """Writes one line of text at the top left (PIL's default bitmap font)."""
    from PIL import Image, ImageDraw  # local: only video frames need it

    image = Image.fromarray(frame)
    ImageDraw.Draw(image).text(_TEXT_XY, text, fill=_TEXT_RGB)
    return np.asarray(image)


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: int) -> int:
    """Streams frames to an MP4 (imageio's ffmpeg, libx264) or a GIF, chosen by extension.

    Args:
        path: output file ending in .mp4 or .gif.
        frames: (H, W, 3) uint8 each, H and W even.
    Returns:
        The number of frames written.
    """
    import imageio.v2 as imageio  # local: only videos need it

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _VIDEO_SUFFIXES:
        raise ValueError(f"unknown video extension {suffix!r}; choose from {list(_VIDEO_SUFFIXES)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".mp4":  # macro_block_size=1 keeps the exact size (even sizes suit yuv420p)
        writer = imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1,
                                    pixelformat="yuv420p", ffmpeg_log_level="error",
                                    output_params=["-preset", _X264_PRESET])
    else:
        writer = imageio.get_writer(path, mode="I", duration=_MS_PER_S / fps, loop=0)
    count = 0
    with writer:
        for frame in frames:
            writer.append_data(frame)
            count += 1
    return count


def render_video(model: mujoco.MjModel, execution: Execution, plan: Plan, occupancy: np.ndarray,
                 path: str | Path, config: RenderConfig = RenderConfig(), caption: str = "") -> int:
    """Renders an execution to a video file; returns the frame count (samples + hold_frames)."""
    renderer = FrameRenderer(model, config)
    try:
        return write_video(path, renderer.frames(execution, plan, occupancy, caption), config.fps)
    finally:
        renderer.close()
