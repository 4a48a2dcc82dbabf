"""Scene sampler (docs/spec.md §2), convex decomposition, MJCF export, padding round-trip."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from arm_idp.config import from_dict, to_dict
from arm_idp.world import scene as scene_mod
from arm_idp.world.scene import ARM, SHAPES, Scene, SceneConfig, forward_kinematics, sample_scene

_SEEDS = range(300)


@pytest.fixture(scope="module")
def scenes() -> list[Scene]:
    return [sample_scene(seed) for seed in _SEEDS]


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _origin_distance(poly: np.ndarray) -> float:
    """Distance from the base (origin) to the closed polygon's edges (the polygon excludes it)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(np.sum(-a * ab, 1) / np.sum(ab * ab, 1), 0, 1)
    return float(np.linalg.norm(a + t[:, None] * ab, axis=1).min())


def test_same_seed_same_scene_and_rng_equivalence():
    for seed in (0, 1, 17):
        a, b = sample_scene(seed), sample_scene(np.random.default_rng(seed))
        assert len(a.obstacles) == len(b.obstacles)
        for p, q in zip(a.obstacles, b.obstacles):
            np.testing.assert_array_equal(p, q)
        assert a.to_mjcf() == b.to_mjcf()
    assert sample_scene(3).to_mjcf() != sample_scene(4).to_mjcf()


def test_rng_is_advanced_in_place():
    rng = np.random.default_rng(0)
    first, second = sample_scene(rng), sample_scene(rng)
    assert first.to_mjcf() != second.to_mjcf() or not first.obstacles


def test_count_is_uniform_over_0_to_5(scenes):
    counts = np.bincount([len(s.obstacles) for s in scenes], minlength=7)
    assert counts[6] == 0
    expected = len(scenes) / 6
    assert np.all(np.abs(counts[:6] - expected) < 0.4 * expected), counts


def test_vertex_counts_and_clear_disc(scenes):
    cfg = SceneConfig()
    seen = set()
    for s in scenes:
        for poly in s.obstacles:
            seen.add(len(poly))
            assert cfg.n_vertices[0] <= len(poly) <= cfg.n_vertices[1]
            assert np.linalg.norm(poly, axis=1).min() >= cfg.clear_radius - 1e-6
            assert _origin_distance(poly) >= cfg.clear_radius - 1e-6
    assert seen == set(range(cfg.n_vertices[0], cfg.n_vertices[1] + 1))


def test_slots_are_spread_in_angle_and_radius(scenes):
    cfg = SceneConfig()
    for s in scenes:
        if len(s.obstacles) < 2:
            continue
        centres = np.array([p.mean(0) for p in s.obstacles])
        angles = np.sort(np.arctan2(centres[:, 1], centres[:, 0]))
        # vertex mean is near the slot centre; slot gaps are >= 2*pi*3/23 (~47 deg)
        gaps = np.diff(np.concatenate([angles, [angles[0] + 2 * math.pi]]))
        assert gaps.min() > 0.2
        far = max(np.linalg.norm(p, axis=1).max() for p in s.obstacles)
        assert far <= cfg.slot_radii[1] + (cfg.slot_radii[1] - cfg.clear_radius) + 1e-6


def _winding(poly: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Winding number of the closed loop `poly` around each of `points` (m, 2), brute force."""
    a, b = poly, np.roll(poly, -1, axis=0)
    w = np.zeros(len(points), dtype=int)
    for p, q in zip(a, b):
        left = (q[0] - p[0]) * (points[:, 1] - p[1]) - (q[1] - p[1]) * (points[:, 0] - p[0])
        w += ((p[1] <= points[:, 1]) & (q[1] > points[:, 1]) & (left > 0)).astype(int)
        w -= ((p[1] > points[:, 1]) & (q[1] <= points[:, 1]) & (left < 0)).astype(int)
    return w


def _in_triangles(triangles: list[np.ndarray], points: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(points), dtype=bool)
    for t in triangles:
        ok = np.ones(len(points), dtype=bool)
        for k in range(3):
            p, q = t[k], t[(k + 1) % 3]
            ok &= (q[0] - p[0]) * (points[:, 1] - p[1]) - (q[1] - p[1]) * (points[:, 0] - p[0]) >= 0
        inside |= ok
    return inside


_BOWTIE = np.array([[0.5, 0.0], [0.7, 0.2], [0.7, 0.0], [0.5, 0.2]])  # crosses itself at (0.6, 0.1)
# sorted angles around (0.6, 0) with a gap over pi: the loop leaves its own centre outside
_GAP = np.array([0.6, 0.0]) + np.array([[0.2 * math.cos(t), 0.2 * math.sin(t)] for t in
                                        (0.1, 0.9, 1.4, 2.9)]) * np.array([[1.0], [0.3], [1.0], [0.9]])


@pytest.mark.parametrize("loop", ["sampled", "bowtie", "gap"])
def test_pieces_are_the_nonzero_winding_region(scenes, loop):
    """The triangles cover exactly the points the loop winds around, without overlapping."""
    polys = {"sampled": [p for s in scenes[:60] for p in s.obstacles], "bowtie": [_BOWTIE],
             "gap": [_GAP]}[loop]
    rng = np.random.default_rng(0)
    for poly in polys:
        pieces = scene_mod._slab_pieces(poly)
        assert all(_area(t) > 0 for t in pieces)  # counter-clockwise, not degenerate
        lo, hi = poly.min(0) - 0.01, poly.max(0) + 0.01
        points = rng.uniform(lo, hi, (20000, 2))
        expected = _winding(poly, points) != 0
        np.testing.assert_array_equal(_in_triangles(pieces, points), expected)
        area = sum(_area(t) for t in pieces)  # no overlap: the areas add up to the region's
        assert area == pytest.approx(expected.mean() * np.prod(hi - lo), rel=0.05)
        if loop == "sampled" and len(pieces) and abs(_area(poly)) > 0:
            simple = all(scene_mod._crossing_x(poly[e], poly[(e + 1) % len(poly)], poly[f],
                                               poly[(f + 1) % len(poly)]) is None
                         for e in range(len(poly)) for f in range(e + 2, len(poly)))
            if simple:  # a simple loop's region is its polygon: exact area
                assert area == pytest.approx(abs(_area(poly)), rel=1e-9)


def test_vertex_angles_are_not_redrawn(scenes):
    """The reference's shapes: sorted uniform angles, so a gap over pi (a loop that leaves its slot
    centre outside) is as frequent as for k free points on a circle, k / 2^(k-1), ~28 % here."""
    cfg = SceneConfig()
    wide, total, expected = 0, 0, 0.0
    for seed in range(1500):
        rng = np.random.default_rng(seed)
        centre = np.array([0.8, 0.0])
        poly = SHAPES["star"](rng, centre, 0.3, cfg)
        angles = np.mod(np.arctan2(*(poly - centre).T[::-1]), 2 * math.pi)
        gaps = np.diff(np.concatenate([angles, [angles[0] + 2 * math.pi]]))
        assert np.all(gaps > 0)  # counter-clockwise around the centre
        wide += gaps.max() > math.pi
        total += 1
        expected += len(poly) / 2 ** (len(poly) - 1)
    assert abs(wide - expected) < 4 * math.sqrt(expected), (wide, expected)


def test_vertex_radii_span_their_fraction_of_the_slot_size(monkeypatch):
    """Vertices lie at U(0.3, 1) * size from their slot centre, size = slot radius - clear
    radius, and fill that range (the sampler's own centre and size are recorded on the way)."""
    cfg = SceneConfig()
    star, drawn = SHAPES["star"], []

    def recording(rng, centre, size, config):
        poly = star(rng, centre, size, config)
        drawn.append((centre, size, poly))
        return poly

    monkeypatch.setitem(SHAPES, "star", recording)
    for seed in range(200):
        sample_scene(seed, cfg)
    lo, hi = cfg.vertex_radius_fraction
    fractions = []
    for centre, size, poly in drawn:
        assert size == pytest.approx(np.linalg.norm(centre) - cfg.clear_radius)
        fractions += list(np.linalg.norm(poly - centre, axis=1) / size)
    fractions = np.array(fractions)
    assert len(fractions) > 1000
    assert lo - 1e-9 <= fractions.min() < lo + 0.01 and hi - 0.01 < fractions.max() <= hi + 1e-9
    # uniform in between: each tenth of the range holds about a tenth of the vertices
    counts = np.histogram(fractions, bins=10, range=(lo, hi))[0]
    assert np.all(np.abs(counts / len(fractions) - 0.1) < 0.03), counts


def test_center_label_occupancy_is_the_references():
    """Mean occupancy of non-empty centre-label 18-bin C-spaces is the reference's density scaled
    by our capsules, 0.171 (docs/studies/pipeline.md; ~0.003 standard error on 800 draws): a guard against the
    obstacle distribution drifting."""
    from arm_idp.world import cspace

    occupancy, seed = [], 0
    while len(occupancy) < 800:
        occ = cspace.sweep(sample_scene(seed), 18, "center")
        seed += 1
        if occ.any():
            occupancy.append(occ.mean())
    assert abs(np.mean(occupancy) - 0.171) < 0.015, np.mean(occupancy)


def test_to_mjcf_is_self_contained_and_matches_pieces(scenes):
    for s in scenes[:40]:
        xml = s.to_mjcf()
        assert "<include" not in xml and "file=" not in xml
        model = mujoco.MjModel.from_xml_string(xml)  # plain mujoco, no package code
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        pieces = s.convex_pieces()
        assert model.nbody == 3 + len(pieces)
        for i, tris in enumerate(pieces):
            assert model.body(f"obstacle{i}").id > 0
            for j, tri in enumerate(tris):
                g = model.geom(f"obstacle{i}_part{j}")
                mesh = g.dataid[0]
                verts = model.mesh_vert[model.mesh_vertadr[mesh]:][:model.mesh_vertnum[mesh]]
                world = verts @ data.geom_xmat[g.id].reshape(3, 3).T + data.geom_xpos[g.id]
                np.testing.assert_allclose(world[:3, :2], tri, atol=1e-6)
                np.testing.assert_allclose(world[:, 2], [-0.05] * 3 + [0.05] * 3, atol=1e-6)


def test_padded_round_trip_is_exact(scenes):
    for s in scenes[:60]:
        padded, n = s.padded()
        assert padded.shape == (5, 7, 2) and padded.dtype == np.float32
        assert np.isnan(padded[n:]).all()
        back = Scene.from_padded(padded, n)
        assert back.to_mjcf() == s.to_mjcf()


def test_padded_rejects_overflow():
    poly = np.array([[0.5, 0.0], [0.6, 0.0], [0.6, 0.1], [0.5, 0.1]])
    with pytest.raises(ValueError, match="max_obstacles"):
        Scene([poly] * 6).padded()


def test_config_validation_and_json_round_trip():
    with pytest.raises(ValueError, match="star"):
        SceneConfig(shape="blob")
    with pytest.raises(ValueError, match="max_obstacles"):
        SceneConfig(max_obstacles=6)
    with pytest.raises(ValueError, match="clear_radius"):
        SceneConfig(clear_radius=0.0)
    with pytest.raises(ValueError, match="slot_radii"):
        SceneConfig(slot_radii=(0.3, 1.0))
    cfg = SceneConfig(max_obstacles=3)
    assert from_dict(SceneConfig, to_dict(cfg)) == cfg
    with pytest.raises(TypeError):
        from_dict(SceneConfig, {**to_dict(cfg), "bogus": 1})


def test_config_numbers_drive_the_sampler():
    cfg = SceneConfig(max_obstacles=2, n_vertices=(4, 4), clear_radius=0.45)
    scenes = [sample_scene(seed, cfg) for seed in range(60)]
    assert max(len(s.obstacles) for s in scenes) == 2
    for s in scenes:
        assert all(len(p) == 4 for p in s.obstacles)
        assert all(np.linalg.norm(p, axis=1).min() >= 0.45 - 1e-6 for p in s.obstacles)


def test_new_shape_plugs_in_through_the_registry(monkeypatch):
    def square(rng, centre, size, cfg):
        half = 0.5 * size * rng.uniform(0.5, 1.0)
        return centre + half * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) / math.sqrt(2)

    monkeypatch.setitem(SHAPES, "square", square)
    s = sample_scene(5, SceneConfig(shape="square"))
    assert s.obstacles and all(len(p) == 4 for p in s.obstacles)
    mujoco.MjModel.from_xml_string(s.to_mjcf())


def test_forward_kinematics_matches_mujoco():
    model = mujoco.MjModel.from_xml_path(str(scene_mod.ARM_XML))
    data = mujoco.MjData(model)
    q = np.random.default_rng(1).uniform(-4, 4, (20, 2))
    elbow, tip = forward_kinematics(q)
    for k in range(len(q)):
        data.qpos[:] = q[k]
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(data.xpos[model.body("link2").id][:2], elbow[k], atol=1e-12)
        np.testing.assert_allclose(data.site("tip").xpos[:2], tip[k], atol=1e-12)
    assert np.linalg.norm(tip, axis=1).max() <= sum(ARM.link_lengths) + 1e-12


def test_each_slot_is_the_one_its_obstacle_was_drawn_in():
    """sample_scene_slots' slots (what bench limit's support test relies on): the star polygon
    of each obstacle lies around its own slot's centre (sorted angles, radii within the slot's
    size) and the slot sits on the generator's ring. (sample_scene is sample_scene_slots' scene.)"""
    cfg = SceneConfig()
    for seed in range(200):
        scene, slots = scene_mod.sample_scene_slots(seed)
        assert len(slots) == len(scene.obstacles) <= cfg.max_obstacles
        for b, slot in zip(scene.obstacles, slots):
            rel = b - np.asarray(slot.centre)
            assert (np.diff(np.mod(np.arctan2(rel[:, 1], rel[:, 0]), 2 * math.pi)) > 0).all()
            r = np.hypot(*rel.T)
            assert (r <= slot.size * (1 + 1e-6)).all()
            assert (r >= cfg.vertex_radius_fraction[0] * slot.size * (1 - 1e-6)).all()
            radius = math.hypot(*slot.centre)
            assert cfg.slot_radii[0] - 1e-9 <= radius <= cfg.slot_radii[1] + 1e-9
            assert slot.size == pytest.approx(radius - cfg.clear_radius)
