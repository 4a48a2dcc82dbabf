"""Workspace image (docs/spec.md §5): pixel convention, MuJoCo segmentation vs analytic raster, fallback."""
from __future__ import annotations

import gc
import os
import subprocess
import sys
import warnings

import mujoco
import numpy as np
import pytest
from conftest import mirrored_scene

from arm_idp.world import render as render_mod
from arm_idp.world.render import METHODS, WorkspaceRenderer, pixel_centers, raster_workspace
from arm_idp.world.scene import ARM_GROUP, OBSTACLE_GROUP, Scene, sample_scene

_IOU_MIN = 0.99


def _gl_available() -> bool:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        renderer = WorkspaceRenderer(8)
    ok = renderer.method == METHODS[0]
    renderer.close()
    return ok


GL = _gl_available()
needs_gl = pytest.mark.skipif(not GL, reason="no OpenGL context (EGL/OSMesa) on this machine")


@pytest.fixture(scope="module")
def renderer():
    r = WorkspaceRenderer(96)
    yield r
    r.close()


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def _box(x0, x1, y0, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _expected_box_mask(size, x0, x1, y0, y1) -> np.ndarray:
    xs, ys = pixel_centers(size)
    cols = (xs >= x0) & (xs <= x1)
    rows = (ys >= y0) & (ys <= y1)
    return (rows[:, None] & cols[None, :]).astype(np.uint8)


def test_pixel_centres_follow_the_spec():
    xs, ys = pixel_centers(96)
    assert xs[0] == pytest.approx(-1 + 1 / 96) and xs[-1] == pytest.approx(1 - 1 / 96)
    assert ys[0] == pytest.approx(1 - 1 / 96) and ys[-1] == pytest.approx(-1 + 1 / 96)  # row 0 = +y


def test_raster_orientation_row0_is_plus_y_col0_is_minus_x():
    # a box in the top-left quadrant (x < 0, y > 0) lands in the top-left of the image
    box = (-0.9, -0.61, 0.52, 0.83)  # edges off the pixel-centre lattice
    mask = raster_workspace(Scene([_box(*box)]), 96)
    np.testing.assert_array_equal(mask, _expected_box_mask(96, *box))
    rows, cols = np.nonzero(mask)
    assert rows.max() < 48 and cols.max() < 48
    assert mask.dtype == np.uint8 and mask.shape == (96, 96)


def test_raster_of_a_star_covers_its_area():
    def tri_area(t):
        (x0, y0), (x1, y1), (x2, y2) = t
        return 0.5 * abs((x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0))

    checked = 0
    for seed in range(60):
        scene = sample_scene(seed)
        if not scene.obstacles or any(np.abs(p).max() > 1 for p in scene.obstacles):
            continue  # part of the scene is outside the image
        area = sum(tri_area(t) for p in scene.convex_pieces() for t in p)
        mask = raster_workspace(scene, 192)
        assert mask.sum() * (2 / 192) ** 2 == pytest.approx(area, rel=0.05)
        checked += 1
    assert checked >= 2


def test_raster_size_parameter():
    assert raster_workspace(sample_scene(1), 8).shape == (8, 8)


@needs_gl
def test_image_size_has_one_home():
    """The default image side lives in arm_idp.world.scene; renderer, generator and mappers take it
    from there (no module but scene assigns the number)."""
    import re
    from pathlib import Path

    from arm_idp.datafile import generate
    from arm_idp.nets.mapper import base
    from arm_idp.world import scene

    assert (base.IMAGE_SIZE == base.MapperConfig().image_size
            == generate.GenConfig().image_size == scene.IMAGE_SIZE)
    assert WorkspaceRenderer().size == raster_workspace(Scene([])).shape[0] == scene.IMAGE_SIZE
    homes = [p.name for p in Path(scene.__file__).parents[1].rglob("*.py")
             if re.search(rf"^\w*SIZE\w* *(: *int *)?= *{scene.IMAGE_SIZE}\b", p.read_text(), re.M)]
    assert homes == ["scene.py"]


def test_mujoco_image_is_pixel_aligned(renderer):
    box = (0.213, 0.577, -0.41, -0.052)
    scene = Scene([_box(*box)])
    np.testing.assert_array_equal(renderer.render(scene), _expected_box_mask(96, *box))
    model = mujoco.MjModel.from_xml_string(scene.to_mjcf())
    np.testing.assert_array_equal(renderer.render_model(model), _expected_box_mask(96, *box))


@needs_gl
def test_mujoco_segmentation_matches_raster(renderer):
    ious = []
    for seed in range(40):
        scene = sample_scene(seed)
        image = renderer.render(scene)
        assert image.dtype == np.uint8 and image.shape == (96, 96) and set(np.unique(image)) <= {0, 1}
        ious.append(_iou(image, raster_workspace(scene, 96)))
    assert min(ious) >= _IOU_MIN, f"min IoU {min(ious):.4f}"


@needs_gl
def test_template_render_equals_stored_mjcf_render(renderer):
    """The fast path (template with re-uploaded meshes) draws what the stored MJCF string draws."""
    for seed in range(8):
        scene = sample_scene(seed)
        model = mujoco.MjModel.from_xml_string(scene.to_mjcf())
        direct = renderer.render_model(model)
        assert np.sum(renderer.render(scene) != direct) <= 2
    # the template must forget the previous scene's pieces
    assert not renderer.render(Scene([])).any()


@needs_gl
def test_arm_is_hidden_and_obstacles_shown(renderer):
    """The home pose puts both links along +x, inside the image. Drawn as an obstacle (its geoms
    moved to OBSTACLE_GROUP) the arm covers the pixels of that segment; in its own group the mask
    stays empty, and with an obstacle present the obstacle, and only it, shows."""
    xml = Scene([]).to_mjcf()
    arm_group = f'contype="1" conaffinity="0" group="{ARM_GROUP}"'
    assert arm_group in xml
    as_obstacle = xml.replace(arm_group, f'contype="1" conaffinity="0" group="{OBSTACLE_GROUP}"')
    drawn = renderer.render_model(mujoco.MjModel.from_xml_string(as_obstacle))
    xs, ys = pixel_centers(96)
    on_arm = (np.abs(ys)[:, None] < 0.01) & (xs[None, :] > 0.02) & (xs[None, :] < 0.82)
    assert drawn[on_arm].all() and drawn.sum() <= 3 * on_arm.sum()
    assert not renderer.render_model(mujoco.MjModel.from_xml_string(xml)).any()
    square = np.array([[0.5, 0.3], [0.7, 0.3], [0.7, 0.5], [0.5, 0.5]])
    scene = Scene([square])
    mask = renderer.render_model(mujoco.MjModel.from_xml_string(scene.to_mjcf()))
    assert not mask[on_arm].any() and _iou(mask, raster_workspace(scene, 96)) > 0.95
    assert renderer.method == "mujoco-segmentation"


def test_falls_back_to_raster_without_gl(monkeypatch):
    def no_gl(*args, **kwargs):
        raise RuntimeError("no display")

    monkeypatch.setattr(render_mod.mujoco, "GLContext", no_gl)
    with pytest.warns(RuntimeWarning, match="analytic raster"):
        renderer = WorkspaceRenderer(32)
    assert renderer.method == "analytic-raster"
    scene = sample_scene(4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once, at construction, not per image
        image = renderer.render(scene)
    np.testing.assert_array_equal(image, raster_workspace(scene, 32))


class GLContext:
    """Like mujoco's osmesa/egl GLContext when the library is missing: __init__ raises before it
    sets its attributes, so __del__ raises AttributeError (printed as "Exception ignored in")."""

    def __init__(self, width, height):
        raise RuntimeError("Attempt to call an undefined function OSMesaCreateContextExt")

    def free(self):
        if self._context:
            pass

    def __del__(self):
        self.free()


def test_gl_fallback_prints_the_warning_only(monkeypatch):
    ignored = []  # what Python would print as "Exception ignored in: ... GLContext.__del__"
    monkeypatch.setattr(sys, "unraisablehook", ignored.append)
    monkeypatch.setattr(render_mod.mujoco, "GLContext", GLContext)
    with pytest.warns(RuntimeWarning, match=r"no GL context .*OSMesaCreateContextExt.*analytic raster"):
        renderer = WorkspaceRenderer(16)
    gc.collect()
    assert renderer.method == "analytic-raster" and ignored == []
    assert sys.unraisablehook == ignored.append  # the renderer put the hook back


def test_gl_fallback_keeps_other_unraisable_errors(monkeypatch):
    """Only the half-made context's AttributeError is dropped; any other one still shows."""
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", seen.append)

    class Other:
        def __del__(self):
            raise ValueError("not the GL context's")

    def no_gl(*args):
        Other()
        raise RuntimeError("no display")

    monkeypatch.setattr(render_mod.mujoco, "GLContext", no_gl)
    with pytest.warns(RuntimeWarning):
        WorkspaceRenderer(16)
    assert [type(u.exc_value) for u in seen] == [ValueError]


def _osmesa_works() -> bool:
    probe = "import mujoco, sys; mujoco.GLContext(8, 8).free()"
    return subprocess.run([sys.executable, "-c", probe], env={**os.environ, "MUJOCO_GL": "osmesa"},
                          capture_output=True).returncode == 0


@pytest.mark.skipif(_osmesa_works(), reason="libosmesa is installed: osmesa does not fail here")
def test_real_osmesa_failure_prints_the_warning_only(tmp_path):
    code = ("import arm_idp.world.render as r; x = r.WorkspaceRenderer(8); "
            "assert x.method == 'analytic-raster'")
    proc = subprocess.run([sys.executable, "-c", code], env={**os.environ, "MUJOCO_GL": "osmesa"},
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr, proc.stderr
    first, *rest = proc.stderr.splitlines()
    assert "RuntimeWarning: no GL context for MuJoCo rendering" in first and len(rest) <= 1  # + source


def test_bad_size():
    with pytest.raises(ValueError, match="size"):
        WorkspaceRenderer(0)


@needs_gl
def test_the_mirrored_scene_has_the_mirrored_image(renderer, busy_scenes):
    # dataset.mirror reverses the image's rows: pixel centres are symmetric about y = 0
    for scene in busy_scenes:
        mirrored = mirrored_scene(scene)
        np.testing.assert_array_equal(raster_workspace(mirrored), raster_workspace(scene)[::-1])
        np.testing.assert_array_equal(renderer.render(mirrored), renderer.render(scene)[::-1])
