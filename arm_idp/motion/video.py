"""Video of an execution: MuJoCo frames from camera `top` beside a C-space panel, MP4 / GIF."""
from __future__ import annotations

import contextlib
import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import mujoco
import numpy as np

from arm_idp import palette
from arm_idp.config import replace_when_done
from arm_idp.headless import GL_HINT
from arm_idp.motion.execution import _ARM_GEOMS, _TIP_SITE, Execution, _addresses, obstacle_geoms
from arm_idp.motion.path import _TWO_PI, Plan

_CAMERA = "top"
VIDEO_SUFFIXES = (".mp4", ".gif")
_X264_PRESET = "veryfast"  # ~2x the encode speed of the default "medium" for flat synthetic frames
_GIF_TICKS_PER_S = 100  # GIF frame delays are whole 1/100 s
GIF_MAX_FPS = 50       # viewers play delays under 2/100 s as 10/100 s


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

    @property
    def strip(self) -> int:
        """Height (px, even) of the caption strip under the views: two lines of text."""
        return 2 * _line_height(self.size)


class GLUnavailableError(RuntimeError):
    """No OpenGL context could be made for MuJoCo's renderer."""


# Panel colours (RGB uint8), one per role (arm_idp.palette): the same in the MuJoCo view.
_FREE, _OCCUPIED, _PATH = palette.FREE, palette.OBSTACLE, palette.tint(palette.PATH)
_START, _GOAL, _BLOCKED = palette.START, palette.GOAL, palette.COLLISION
_CURRENT, _GRID, _DOT = palette.tint(palette.ARM), (200, 200, 200), palette.ARM
_ARM_RGBA, _CONTACT_RGBA = palette.rgba(palette.ARM), palette.rgba(palette.COLLISION)
_OBSTACLE_RGBA, _TRACE_RGBA = palette.rgba(palette.OBSTACLE), palette.rgba(palette.PATH)
_START_GHOST_RGBA, _GOAL_GHOST_RGBA = (palette.rgba(c, 0.5) for c in (palette.START, palette.GOAL))
_FLOOR_RGBA, _FLOOR_HALF = (0.94, 0.94, 0.91, 1.0), (1.0, 1.0, 0.001)  # visual backdrop, z = -depth
_HEADLIGHT = {"ambient": 0.45, "diffuse": 0.6}  # brighter than MuJoCo's 0.1 / 0.4: flat top views
_HEADLIGHT_WITH_SHADOWS = {"ambient": 0.35, "diffuse": 0.25}  # dimmer: leaves room for shadows
# With shadows on, a spot light from the upper left casts them onto the backdrop (the stored
# models have no light of their own and the headlight casts none).
_SHADOW_LIGHT = {"pos": (-1.2, 1.2, 2.0), "dir": (0.45, -0.45, -0.77), "diffuse": 0.6,
                 "cutoff": 45.0, "exponent": 10.0, "range": 10.0, "attenuation": (1.0, 0.0, 0.0),
                 "bulbradius": 0.02, "softness": 0.2}  # MuJoCo's <light> defaults, spot type
_VIEW_METRES = 2.0  # camera `top` shows [-1, 1]² (docs/spec.md §5): metres across the view
_MAX_TRACE = 200      # segments drawn; longer traces are subsampled to keep frames fast
_DOT_FRACTION = 60    # dot radius = size / this
_STRIP_RGB, _TEXT_RGB = (255, 255, 255), (20, 20, 20)
_LINE_FRACTION = 16   # caption line height = size / this (30 px at 480)
_MIN_LINE, _MIN_FONT = 10, 7  # px
_FONT_FILE = "fonts/ttf/DejaVuSans.ttf"  # matplotlib's bundled font: has θ (PIL's default lacks it)


def draw_cspace(occupancy: np.ndarray, cells: np.ndarray, size: int, *, goal: tuple[int, int],
                blocked: tuple[int, int] | None = None, current: np.ndarray | None = None,
                q: np.ndarray | None = None) -> np.ndarray:
    """(size, size, 3) uint8 RGB C-space panel: `occupancy` (rows θ1 from 0 at the top, columns
    θ2), the path's cells (start first), goal, blocked and current cells, and configuration q
    (2,) rad as a dot (mod 2π)."""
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
    """Renders an execution from camera `top` beside its `draw_cspace` panel, one Renderer reused:
    the arm red while in contact, start and goal ghosts under it, the end-effector trace above the
    obstacles, a caption strip under both. Headlight and geom colours change in this model only.
    """

    def __init__(self, model: mujoco.MjModel, config: RenderConfig = RenderConfig()):
        self.model, self.config = model, config
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, config.size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, config.size)
        try:
            self.renderer = mujoco.Renderer(model, config.size, config.size)
        except Exception as err:  # EGL/OSMesa failures surface as several exception types
            backend = os.environ.get("MUJOCO_GL", "")
            raise GLUnavailableError(GL_HINT.format(backend=repr(backend)) + f" ({err})") from err
        self.data = mujoco.MjData(model)
        self.arm = [model.geom(name).id for name in _ARM_GEOMS]
        model.geom_rgba[obstacle_geoms(model)] = _OBSTACLE_RGBA
        self.qpos, _, _ = _addresses(model)
        for key, value in (_HEADLIGHT_WITH_SHADOWS if config.shadows else _HEADLIGHT).items():
            getattr(model.vis.headlight, key)[:] = value

    def close(self) -> None:
        self.renderer.close()

    def _pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(base, elbow, tip) world positions (3,) of configuration q."""
        self.data.qpos[self.qpos] = q
        mujoco.mj_kinematics(self.model, self.data)
        bodies = [self.model.body(name).id for name in _ARM_GEOMS]  # their frames: base, elbow
        return (*self.data.xpos[bodies], self.data.site_xpos[self.model.site(_TIP_SITE).id].copy())

    def frames(self, execution: Execution, plan: Plan, occupancy: np.ndarray,
               caption: str = "") -> Iterator[np.ndarray]:
        """Yields len(execution.q) + hold_frames frames (size + strip, 2·size, 3) uint8, each
        unlike the one before (the strip counts frames), so a GIF keeps them all."""
        cfg, bins = self.config, occupancy.shape[0]
        up = np.array([0.0, 0.0, cfg.trace_height])
        ghosts = [([p - 0.5 * up for p in self._pose(q)], rgba)  # below the arm, no z-fighting
                  for q, rgba in ((execution.q[0], _START_GHOST_RGBA),
                                  (execution.goal_q, _GOAL_GHOST_RGBA))]
        total = len(execution.q) + cfg.hold_frames
        legend = _legend_strip(2 * cfg.size, _line_height(cfg.size))
        trace_px = max(1.0, cfg.trace_width * cfg.size / _VIEW_METRES)
        cells = plan.executed_cells(True)
        base = draw_cspace(occupancy, cells, cfg.size, goal=plan.goal, blocked=plan.blocked_cell)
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
            for ghost, rgba in ghosts:  # as thick as the arm's capsules
                for a, b in zip(ghost[:-1], ghost[1:]):
                    _add_segment(scene, a, b, self.model.geom_size[self.arm[0], 0], rgba)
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
            touched = f"arm touched an obstacle in {int(hits[k])} of {k + 1} samples so far"
            text = f"{caption}   ·   frame {k + 1} of {total}   ·   {touched}".lstrip(" ·")
            yield _with_strip(np.concatenate([view, panel], axis=1), text, legend)
        for k in range(len(execution.q), total):  # the last view held; the counter tells them apart
            text = f"{caption}   ·   frame {k + 1} of {total}   ·   final pose held".lstrip(" ·")
            yield _with_strip(np.concatenate([view, panel], axis=1), text, legend)


def _add_shadow_light(scene: mujoco.MjvScene) -> None:
    """Appends a shadow-casting spot light to the scene (visual only)."""
    if scene.nlight >= len(scene.lights):
        return
    light = scene.lights[scene.nlight]
    light.type = mujoco.mjtLightType.mjLIGHT_SPOT
    light.castshadow, light.headlight, light.texid = 1, 0, -1
    for key in ("pos", "dir", "attenuation", "diffuse"):
        getattr(light, key)[:] = _SHADOW_LIGHT[key]
    light.ambient[:], light.specular[:] = 0.0, 0.0
    for key in ("cutoff", "exponent", "range", "bulbradius", "softness"):
        setattr(light, key, _SHADOW_LIGHT[key])
    scene.nlight += 1


def _line_height(size: int) -> int:
    return max(_MIN_LINE, size // _LINE_FRACTION)


@functools.lru_cache(maxsize=None)
def _font(px: int) -> Any:
    """A TrueType font of height ~px: matplotlib's DejaVu Sans (has θ), else PIL's default."""
    from PIL import ImageFont  # local: only video frames need it

    try:
        import matplotlib

        return ImageFont.truetype(os.path.join(matplotlib.get_data_path(), _FONT_FILE), px)
    except (ImportError, OSError):
        return ImageFont.load_default(size=px)


def _fit_font(text: str, width: int, line: int) -> Any:
    """The largest font up to 70 % of the line height that fits `text` into `width` px."""
    px = int(0.7 * line)
    while px > _MIN_FONT and _font(px).getlength(text) > width:
        px -= 1
    return _font(px)


def _legend_strip(width: int, line: int) -> np.ndarray:
    """(line, width, 3) uint8 legend: a swatch and a word per role, then the panel's axes."""
    from PIL import Image, ImageDraw  # local: only video frames need it

    axes = "C-space panel: θ1 down the rows, θ2 across"
    px = int(0.7 * line)
    while True:  # the largest font whose swatches, words and axes note fit the width
        font, swatch = _font(px), max(4, int(0.9 * px))
        words = [int(font.getlength(label)) for label, _ in palette.LEGEND]
        used = sum(words) + len(words) * 2 * swatch + swatch + int(font.getlength(axes))
        if used <= width - line // 2 or px <= _MIN_FONT:
            break
        px -= 1
    image = Image.new("RGB", (width, line), _STRIP_RGB)
    draw = ImageDraw.Draw(image)
    x, y = line // 4, line // 2
    for (label, colour), w in zip(palette.LEGEND, words):
        draw.rectangle([x, y - swatch // 2, x + swatch - 1, y + swatch // 2], fill=colour)
        draw.text((x + swatch + swatch // 3, y), label, fill=_TEXT_RGB, font=font, anchor="lm")
        x += 2 * swatch + w
    draw.text((max(x + swatch, width // 2), y), axes, fill=_TEXT_RGB, font=font, anchor="lm")
    return np.asarray(image)


def _with_strip(views: np.ndarray, text: str, legend: np.ndarray) -> np.ndarray:
    """The views above a white strip: one line of caption, then the legend (never over a scene)."""
    from PIL import Image, ImageDraw  # local: only video frames need it

    line, width = legend.shape[0], views.shape[1]
    image = Image.new("RGB", (width, line), _STRIP_RGB)
    font = _fit_font(text, width - line // 2, line)
    ImageDraw.Draw(image).text((line // 4, line // 2), text, fill=_TEXT_RGB, font=font, anchor="lm")
    return np.concatenate([views, np.asarray(image), legend], axis=0)


def gif_durations(count: int, fps: int) -> list[int]:
    """Per-frame GIF delays (ms, whole 1/100 s) whose running sum stays within 5 ms of k/fps:
    30 fps as one delay would play at 33 or 25 fps; mixing 3 and 4 averages to the asked rate."""
    ticks = np.round(np.arange(count + 1) * _GIF_TICKS_PER_S / fps).astype(int)
    return (np.diff(ticks) * (1000 // _GIF_TICKS_PER_S)).tolist()


def _open_writer(path: Path, fps: int) -> Any:
    """An MP4 writer (imageio's ffmpeg, libx264) with append_data / close."""
    import imageio.v2 as imageio  # local: only videos need it

    # macro_block_size=1 keeps the exact size (even sizes suit yuv420p)
    return imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1,
                              pixelformat="yuv420p", ffmpeg_log_level="error",
                              output_params=["-preset", _X264_PRESET])


def _write_gif(path: Path, frames: Iterable[np.ndarray], fps: int) -> int:
    """Writes every frame to a GIF (each quantised on arrival: 1 byte a pixel held) at `fps`."""
    from PIL import Image  # local: only videos need it

    images = [Image.fromarray(f).convert("P", palette=Image.Palette.ADAPTIVE) for f in frames]
    if images:
        images[0].save(path, format="GIF", save_all=True, append_images=images[1:], loop=0,
                       duration=gif_durations(len(images), fps), disposal=1)
    return len(images)


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: int) -> int:
    """Streams frames ((H, W, 3) uint8, H and W even) to an MP4 (imageio's ffmpeg, libx264) or a
    GIF (at most 50 fps), by extension; returns the number written.

    Written under a temporary name and renamed when complete; on any error or interrupt (SIGTERM
    included, as KeyboardInterrupt) ffmpeg is closed and waited for and nothing is left behind.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"unknown video extension {suffix!r}; choose from {list(VIDEO_SUFFIXES)}")
    if suffix == ".gif" and fps > GIF_MAX_FPS:
        raise ValueError(f"a GIF plays at most {GIF_MAX_FPS} fps, got {fps}; use .mp4")
    with replace_when_done(path) as tmp:
        if suffix == ".gif":
            return _write_gif(tmp, frames, fps)
        count, writer = 0, _open_writer(tmp, fps)
        try:
            for frame in frames:
                writer.append_data(frame)
                count += 1
        finally:
            writer.close()  # ends ffmpeg and waits for it (imageio kills it on KeyboardInterrupt)
        return count


def render_video(model: mujoco.MjModel, execution: Execution, plan: Plan, occupancy: np.ndarray,
                 path: str | Path, config: RenderConfig = RenderConfig(), caption: str = "") -> int:
    """Renders an execution to a video file; returns the frame count (samples + hold_frames)."""
    with contextlib.closing(FrameRenderer(model, config)) as renderer:
        return write_video(path, renderer.frames(execution, plan, occupancy, caption), config.fps)
