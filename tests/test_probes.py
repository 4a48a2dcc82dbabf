"""experiments/probes: what their figures rest on (subpixel_sdf, bayes_map, polygon_fit)."""
import importlib.util
import sys

import numpy as np
import torch

from arm_idp.world.posterior import Raster
from arm_idp.config import REPO_ROOT
from arm_idp.world import cspace
from arm_idp.world.scene import IMAGE_SIZE, Scene, pixel_centers, sample_scene


def _workspace_probe(name: str):
    """A probe that imports its _workspace helper (from its own folder), loaded as a module."""
    folder = REPO_ROOT / "experiments" / "probes"
    spec = importlib.util.spec_from_file_location(name, folder / f"{name}.py")
    sys.path.insert(0, str(folder))
    try:
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.pop(0)
    return module


probe = _workspace_probe("subpixel_sdf")


def test_exact_sdf_of_a_box_by_hand():
    x0, x1, y0, y1 = 0.40, 0.62, -0.21, 0.05
    box = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    raster = Raster(IMAGE_SIZE)
    s = probe.exact_sdf(Scene([box]), raster)
    xs, ys = pixel_centers(IMAGE_SIZE)
    px, py = np.meshgrid(xs, ys)
    dx = np.maximum(np.maximum(x0 - px, px - x1), 0)
    dy = np.maximum(np.maximum(y0 - py, py - y1), 0)
    outside = np.hypot(dx, dy)
    inside = np.minimum.reduce([px - x0, x1 - px, py - y0, y1 - py])
    expected = np.where(outside > 0, outside, -inside) / raster.px
    np.testing.assert_allclose(s, np.clip(expected, -probe.CAP, probe.CAP), atol=1e-4)


def test_lift_of_the_exact_distance_is_sound_against_the_sweep():
    """d + s <= 0 means an obstacle point within the inflated links the swept label checks, so
    such a cell is occupied (up to the grid's rounding, hence the margin)."""
    raster = Raster(IMAGE_SIZE)
    scenes = [sample_scene(seed) for seed in range(40)]
    scenes = [sc for sc in scenes if sc.obstacles][:12]
    sdf = torch.from_numpy(np.stack([probe.exact_sdf(sc, raster) for sc in scenes]))
    reach = probe.lift_min(sdf, 18)
    occupied = torch.from_numpy(np.stack([cspace.sweep(sc, 18) for sc in scenes])).bool()
    assert occupied[reach <= -0.05].all()
    iou, _ = probe.best_iou(reach, occupied)
    assert iou > 0.97  # docs/studies/image-limit.md: 0.994 on 500 validation scenes


def test_the_pixel_rule_is_sound_at_any_image_size_and_finer_images_decide_more():
    """image_size.py's raster rule, "an obstacle pixel centre within tau px of the inflated
    links": at tau 0 such a cell is occupied at 96 and at 192 px (the pixel lists and the raster
    hold at any size), and the finer image gets the better best IoU."""
    scenes = [sc for sc in (sample_scene(seed) for seed in range(40)) if sc.obstacles][:12]
    occupied = torch.from_numpy(np.stack([cspace.sweep(sc, 18) for sc in scenes])).bool()
    best = {}
    for size in (IMAGE_SIZE, 2 * IMAGE_SIZE):
        raster = Raster(size)
        far = torch.from_numpy(np.stack(
            [np.where(raster.image(sc.obstacles), 0.0, probe.CAP) for sc in scenes])).float()
        reach = probe.lift_min(far, 18)
        assert occupied[reach <= -0.05].all()
        best[size] = probe.best_iou(reach, occupied)[0]
    assert best[2 * IMAGE_SIZE] > best[IMAGE_SIZE] + 0.01, best


def test_bayes_map_rebuilds_the_slots_gen_drew():
    """bayes_map.py's posterior rests on each stored scene's slots, which the file does not keep:
    it redraws them from the sample's stream. They must give gen's scene, and contain it."""
    from arm_idp.datafile import generate
    from arm_idp.world.posterior import in_support

    bayes = _workspace_probe("bayes_map")
    cfg = generate.GenConfig(bins=(8, 12), seed=5)
    for index in range(6):  # gen redraws samples 0 and 5 (their first scenes are rejected)
        scene = generate.draw_sample(cfg, "val", index)[0]
        redrawn, slots = bayes.scene_slots(cfg.seed, "val", index, cfg.scene, cfg.label, cfg.bins)
        assert len(redrawn.obstacles) == len(scene.obstacles) == len(slots) > 0
        for a, b, slot in zip(redrawn.obstacles, scene.obstacles, slots):
            np.testing.assert_array_equal(a, b)
            assert in_support(a, slot, cfg.scene.vertex_radius_fraction)


def test_a_ring_keeps_its_hole_through_the_fit():
    """A ring around the image's centre (the arm's base sits in such a hole when obstacles close
    around it): the level lines are a counter-clockwise boundary and a clockwise hole whose total
    winding is the image, pixel for pixel; the fit bridges the hole in, so its one loop alone
    (what Scene and Raster take: a union of loops) still leaves the hole free."""
    from arm_idp.world.render import raster_workspace

    fit = _workspace_probe("polygon_fit")
    raster = Raster(IMAGE_SIZE)
    image = np.zeros((IMAGE_SIZE, IMAGE_SIZE), np.float32)
    image[30:66, 30:66] = 1
    image[40:56, 40:56] = 0
    loops = fit.level_loops(image)
    area = sorted(fit._signed_area(loop) for loop in loops)
    assert len(loops) == 2 and area[0] < 0 < area[1] and abs(area[0]) < area[1]
    np.testing.assert_array_equal(fit.region(loops, IMAGE_SIZE), image > 0.5)
    fitted = fit.fit_polygons(image, raster)
    assert len(fitted) == 1
    np.testing.assert_array_equal(raster.image(fitted), image > 0.5)
    # the pieces the sweep and MuJoCo collide leave the hole free too
    np.testing.assert_array_equal(raster_workspace(Scene(fitted)), image)


def test_fitted_polygons_explain_the_image_with_few_vertices():
    fit = _workspace_probe("polygon_fit")
    raster = Raster(IMAGE_SIZE)
    scenes = [sc for sc in (sample_scene(seed) for seed in range(30)) if sc.obstacles][:8]
    inter = union = 0
    for sc in scenes:
        image = raster.image(sc.obstacles)
        loops = fit.fit_polygons(image.astype(np.float32), raster)
        assert (raster.image(loops) != image).sum() <= 0.02 * image.sum() + 3
        assert sum(map(len, loops)) < sum(map(len, fit.level_loops(image))) / 3
        got, true = cspace.sweep(Scene(loops), 18).astype(bool), cspace.sweep(sc, 18).astype(bool)
        inter, union = inter + (got & true).sum(), union + (got | true).sum()
    assert inter / union > 0.9  # docs/studies/image-limit.md: 0.95 at 36 bins on 200 validation scenes


def test_a_sliver_between_pixel_centres_is_hidden_and_a_box_is_not():
    """hidden_cells (the probes' "the raster shows nothing near this occupied cell"): a bar a
    fifth of a pixel thick, midway between two rows of pixel centres, covers no centre, so every
    cell it occupies is hidden; a box 10 px wide leaves none hidden."""
    raster = Raster(IMAGE_SIZE)
    _, ys = pixel_centers(IMAGE_SIZE)
    y0, half = (ys[33] + ys[34]) / 2, raster.px / 10
    sliver = np.array([[0.2, y0 - half], [0.7, y0 - half], [0.7, y0 + half], [0.2, y0 + half]])
    box = np.array([[0.3, 0.2], [0.3 + 10 * raster.px, 0.2], [0.3 + 10 * raster.px, 0.4],
                    [0.3, 0.4]])
    for loop, all_hidden in ((sliver, True), (box, False)):
        image = torch.from_numpy(raster.image([loop]).astype(np.float32))[None]
        occ = torch.from_numpy(cspace.sweep(Scene([loop]), 18))[None]
        hidden = probe.hidden_cells(image, occ, 18)
        assert occ.sum() > 0 and (image.sum() == 0) == all_hidden
        assert torch.equal(hidden, occ.bool()) if all_hidden else hidden.sum() == 0
        # a nearer reach hides more (here: all the bar's cells at any reach)
        assert (probe.hidden_cells(image, occ, 18, 1.0) >= hidden).all()


def test_blocking_cells_by_hand():
    """4 x 4 torus, goal (0, 0), (0, 2) occupied; every cell moves W (θ2 − 1) but column 0 moves
    N: only (0, 3) fails, stopped against (0, 2)."""
    probe_cells = _workspace_probe("hidden_cells")
    occ = torch.zeros(1, 4, 4)
    occ[0, 0, 2] = 1
    actions = torch.ones(1, 4, 4, dtype=torch.int64)  # W
    actions[0, :, 0] = 0  # N
    block = probe_cells.blocking_cells(actions, occ, torch.tensor([[0, 0]]), None)
    expected = torch.zeros(1, 4, 4, dtype=torch.bool)
    expected[0, 0, 2] = True
    assert torch.equal(block, expected)
