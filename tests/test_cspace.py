"""Swept C-space (docs/spec.md §3): soundness against MuJoCo itself, tightness, fcl vs numpy, any n >= 4."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from conftest import arm_clearance, cell_samples, mirrored_scene

from arm_idp.world.cspace import LABELS, SweepConfig, cell_centers, pool_any, sweep, sweep_grids
from arm_idp.world.scene import ARM, SHAPES, Scene, SceneConfig, sample_scene

_SOUNDNESS_PER_SIDE = 6  # 6x6 lattice per free cell, edges and corners included
_SOUNDNESS_MIN_SAMPLES = 100_000
_TIGHTNESS_PER_SIDE = 9
_TIGHTNESS_MIN = 0.9
_NUMPY_PER_SIDE = 7


class _MujocoProbe:
    """Arm-obstacle contact flags from plain MuJoCo on a scene's stored MJCF string."""

    def __init__(self, scene: Scene):
        self.model = mujoco.MjModel.from_xml_string(scene.to_mjcf())
        self.data = mujoco.MjData(self.model)
        self.arm = {self.model.geom("link1").id, self.model.geom("link2").id}

    def contacts(self, q: np.ndarray, stop_at_first: bool = False) -> np.ndarray:
        """q (N, 2) joint angles -> (N,) bool, True where MuJoCo reports a contact."""
        model, data = self.model, self.data
        out = np.zeros(len(q), dtype=bool)
        for k, x in enumerate(q):
            data.qpos[:] = x
            mujoco.mj_kinematics(model, data)
            mujoco.mj_collision(model, data)
            if data.ncon:
                for c in data.contact[:data.ncon]:
                    assert (c.geom1 in self.arm) != (c.geom2 in self.arm), "only arm-obstacle pairs"
                out[k] = True
                if stop_at_first:
                    break
        return out


def _mujoco_contacts(scene: Scene, q: np.ndarray, stop_at_first: bool = False) -> np.ndarray:
    return _MujocoProbe(scene).contacts(q, stop_at_first)


@pytest.fixture(scope="module")
def grids(busy_scenes):
    return [sweep_grids(s, (18, 36)) for s in busy_scenes]


def test_swept_free_cells_are_collision_free_in_mujoco(busy_scenes, grids):
    total = 0
    for scene, g in zip(busy_scenes, grids):
        for n in (36, 18):
            free = np.argwhere(g[n] == 0)
            q = cell_samples(n, free, _SOUNDNESS_PER_SIDE).reshape(-1, 2)
            contacts = _mujoco_contacts(scene, q)
            assert not contacts.any(), f"{contacts.sum()} MuJoCo contacts in free {n}-bin cells"
            total += len(q)
    assert total >= _SOUNDNESS_MIN_SAMPLES, total


def test_the_soundness_check_can_fail(busy_scenes):
    """Centre labels are unsound (docs/spec.md §3): the same MuJoCo probe finds contacts in their free cells."""
    scene = busy_scenes[0]
    free = np.argwhere(sweep(scene, 36, label="center") == 0)
    q = cell_samples(36, free, _SOUNDNESS_PER_SIDE).reshape(-1, 2)
    assert _mujoco_contacts(scene, q, stop_at_first=True).any()


def test_tightness_at_36_bins(busy_scenes, grids):
    """Share of occupied cells in which a 9x9 lattice finds a MuJoCo contact. The lattice point of
    least numpy clearance is tried first (a fast route to a contact); MuJoCo decides."""
    found = total = 0
    for scene, g in zip(busy_scenes, grids):
        occupied = np.argwhere(g[36] == 1)
        q = cell_samples(36, occupied, _TIGHTNESS_PER_SIDE)  # (C, 81, 2)
        order = np.argsort(arm_clearance(scene, q.reshape(-1, 2)).reshape(q.shape[:2]), axis=1)
        q = np.take_along_axis(q, order[..., None], axis=1)
        probe = _MujocoProbe(scene)
        for cell in q:
            found += bool(probe.contacts(cell, stop_at_first=True).any())
        total += len(occupied)
    assert found / total >= _TIGHTNESS_MIN, f"tightness {found / total:.3f} ({found}/{total})"


def test_swept_matches_independent_numpy_geometry():
    """fcl sweep vs a from-scratch segment-polygon distance (conftest): sound, and every occupied
    cell comes within the finest inflation (plus lattice spacing) of an obstacle."""
    cfg = SweepConfig()
    l1, l2 = ARM.link_lengths
    rng = np.random.default_rng(7)
    for seed in rng.integers(0, 10_000, size=4):
        scene = sample_scene(int(seed))
        n = 36
        occ = sweep(scene, n)
        cells = np.argwhere(np.ones((n, n)))
        q = cell_samples(n, cells, _NUMPY_PER_SIDE)
        clearance = arm_clearance(scene, q.reshape(-1, 2)).reshape(n, n, -1).min(-1)
        assert not np.any((occ == 0) & (clearance <= 0)), "fcl says free, numpy finds a contact"
        slack = cfg.link2_inflation + (l1 + 2 * l2) * (math.pi / n) / (_NUMPY_PER_SIDE - 1) + 1e-9
        assert np.all(clearance[occ == 1] <= slack), "a cell far from every obstacle is occupied"


def test_center_label_matches_numpy_at_cell_centres():
    for seed in range(12):
        scene = sample_scene(seed)
        for n in (18, 36):
            c = cell_centers(n)
            q = np.stack(np.meshgrid(c, c, indexing="ij"), -1).reshape(-1, 2)
            clearance = arm_clearance(scene, q).reshape(n, n)
            occ = sweep(scene, n, label="center")
            decided = np.abs(clearance) > 1e-9
            np.testing.assert_array_equal(occ[decided], (clearance[decided] < 0).astype(np.uint8))


def test_center_is_contained_in_swept():
    for seed in range(10):
        scene = sample_scene(seed)
        assert np.all(sweep(scene, 36, "center") <= sweep(scene, 36, "swept"))


@pytest.mark.parametrize("n", [4, 5, 7, 10])
def test_any_n_at_least_4_is_sound(n):
    for seed in range(3):
        scene = sample_scene(seed + 100)
        occ = sweep(scene, n)
        assert occ.shape == (n, n) and occ.dtype == np.uint8
        free = np.argwhere(occ == 0)
        if len(free):
            q = cell_samples(n, free, 12).reshape(-1, 2)
            assert arm_clearance(scene, q).min() > 0


@pytest.mark.parametrize("bad", [3, 0, -36, 4.0, "36", True, None])
def test_bad_bins_raise(bad):
    with pytest.raises(ValueError, match="bins must be an integer >= 4"):
        sweep(Scene([]), bad)
    with pytest.raises(ValueError, match="bins must be an integer >= 4"):
        sweep_grids(Scene([]), [36, bad])


def test_bad_label_lists_the_valid_ones():
    with pytest.raises(ValueError, match="swept.*center"):
        sweep(Scene([]), 8, label="corners")
    assert LABELS == ("swept", "center")


def test_axes_and_cells_on_a_known_obstacle(tiny_scene):
    """Square at x in [0.5, 0.7], |y| <= 0.1. Axis 0 is θ1, cell (i, j) starts at (iΔ, jΔ)."""
    n = 36
    for label in LABELS:
        occ = sweep(tiny_scene, n, label)
        assert occ[0, 0] == 1 and occ[n - 1, 0] == 1 and occ[0, n - 1] == 1  # arm straight along +x
        assert occ[n // 2, 0] == 0  # arm straight along -x
        assert occ[0, n // 2] == 0  # link 2 folded back over link 1
    # θ1 slightly positive, θ2 sweeping: the rows near θ1 = 0 are hit, the row at θ1 = 90° is not
    occ = sweep(tiny_scene, n)
    assert occ[n // 4].sum() < occ[0].sum()
    np.testing.assert_array_equal(cell_centers(4), np.array([0.5, 1.5, 2.5, 3.5]) * math.pi / 2)


def test_a_new_shape_needs_no_sweep_change(monkeypatch):
    """SceneConfig.shape picks a sampler from scene.SHAPES; the sweep only sees polygons."""
    def square(rng, centre, size, cfg):
        half = 0.5 * size * rng.uniform(0.5, 1.0)
        return centre + half * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) / math.sqrt(2)

    monkeypatch.setitem(SHAPES, "square", square)
    scene = sample_scene(5, SceneConfig(shape="square"))
    occ = sweep(scene, 12)
    assert occ.any()
    q = cell_samples(12, np.argwhere(occ == 0), 12).reshape(-1, 2)
    assert arm_clearance(scene, q).min() > 0


def test_obstacle_over_the_base_is_rejected():
    square = np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]])
    for poly in (square, square + [0.1, 0.0]):  # base inside; base on an edge
        with pytest.raises(ValueError, match="covers the arm base"):
            sweep(Scene([poly]), 8)
    assert sweep(Scene([square + [0.5, 0.0]]), 8).any()


def test_empty_scene_is_free():
    for label in LABELS:
        assert not sweep(Scene([]), 6, label).any()


def test_pool_any_by_hand():
    fine = np.zeros((8, 8), np.uint8)
    fine[5, 7] = fine[0, 0] = 1  # fine cells (5, 7) and (0, 0) lie in coarse (2, 3) and (0, 0)
    expected = np.zeros((4, 4), np.uint8)
    expected[2, 3] = expected[0, 0] = 1
    np.testing.assert_array_equal(pool_any(fine, 4), expected)


def test_18_from_36_pool_is_sound_and_equals_a_direct_sweep(busy_scenes, grids):
    """sweep_grids stores the 2x2 any-pool of 36 as 18. Both resolutions refine to the same finest
    grid (288 bins per axis), so a direct 18-bin sweep decides the same finest sub-cells: equal."""
    for scene, g in zip(busy_scenes, grids):
        np.testing.assert_array_equal(g[18], sweep(scene, 18))  # independent of the pool
        free = np.argwhere(g[18] == 0)
        q = cell_samples(18, free, 10).reshape(-1, 2)
        assert arm_clearance(scene, q).min() > 0
    with pytest.raises(ValueError, match="divide"):
        pool_any(np.zeros((36, 36), np.uint8), 10)


def test_center_grids_are_swept_directly():
    scene = sample_scene(2)
    g = sweep_grids(scene, [36, 18], label="center")
    np.testing.assert_array_equal(g[18], sweep(scene, 18, "center"))
    assert list(g) == [36, 18]


def test_deterministic():
    scene = sample_scene(11)
    np.testing.assert_array_equal(sweep(scene, 36), sweep(sample_scene(11), 36))


@pytest.mark.parametrize("label", LABELS)
def test_the_mirrored_scene_has_the_mirrored_labels(busy_scenes, label):
    # an exact symmetry (probes/mapper_flip.py relies on it): cell i -> n-1-i on both axes
    for scene in busy_scenes[:2]:
        for n in (18, 36):
            np.testing.assert_array_equal(sweep(mirrored_scene(scene), n, label),
                                          sweep(scene, n, label)[::-1, ::-1])
