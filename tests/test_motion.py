"""arm_idp.motion: path -> joint motion, MuJoCo execution (contacts, clearance, tracking), video."""
import functools

import imageio.v3 as iio
import mujoco
import numpy as np
import pytest

import arm_idp  # noqa: F401  first: it defaults MUJOCO_GL to egl before mujoco is imported
from arm_idp import motion
from arm_idp.world import cspace, expert, scene

_TWO_PI = 2 * np.pi
_N_SCENES = 50        # expert paths execute with zero contacts on at least 50 scenes
_N_DYNAMIC = 12
_DENSE = 16           # substeps per cell step for the contact test

# A tiny arm of the same shape as assets/arm.xml (mujoco's renderer_test style inline fixture)
# with one triangular prism obstacle, built as the stored scenes are: body obstacle0, geom
# obstacle0_part0 (a convex mesh).
_ARM_XML = """
<mujoco model="tiny">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <default class="arm">
      <joint type="hinge" axis="0 0 1" damping="0.1"/>
      <position kp="20" kv="1"/>
      <geom type="capsule" size="0.01" contype="1" conaffinity="0" group="1"/>
    </default>
    <default class="obstacle">
      <geom type="mesh" contype="0" conaffinity="1" group="2"/>
    </default>
  </default>
  <asset><mesh name="tri" vertex="{vertices}"/></asset>
  <worldbody>
    <camera name="top" pos="0 0 2" projection="orthographic" fovy="2"/>
    <body name="link1" childclass="arm">
      <joint name="joint1"/>
      <geom name="link1" fromto="0 0 0 0.42 0 0"/>
      <body name="link2" pos="0.42 0 0">
        <joint name="joint2"/>
        <geom name="link2" fromto="0 0 0 0.42 0 0"/>
        <site name="tip" pos="0.42 0 0"/>
      </body>
    </body>
    <body name="obstacle0"><geom name="obstacle0_part0" class="obstacle" mesh="tri"/></body>
  </worldbody>
  <actuator>
    <position class="arm" name="joint1" joint="joint1"/>
    <position class="arm" name="joint2" joint="joint2"/>
  </actuator>
</mujoco>
"""
_TRIANGLE = [(0.5, 0.3), (0.8, 0.3), (0.65, 0.6)]  # above the +x axis: θ1 ≈ 35°..45° hits it


def _tiny_mjcf(triangle=_TRIANGLE) -> str:
    vertices = " ".join(f"{x} {y} {z}" for z in (-0.05, 0.05) for x, y in triangle)
    return _ARM_XML.format(vertices=vertices)


@functools.lru_cache(maxsize=None)
def _problems(bins: int, count: int, label: str = "swept"):
    """(mjcf, occupancy, start, goal, dist, opt_actions) of `count` sampled scenes (seeded)."""
    out, seed = [], 0
    while len(out) < count:
        rng = np.random.default_rng(seed)
        seed += 1
        sc = scene.sample_scene(rng)
        occ = cspace.sweep(sc, bins, label)
        if (occ == 0).sum() < 2:
            continue
        start, goal = expert.sample_start_goal(occ, rng)
        dist, opt = expert.bfs(occ, goal)
        out.append((sc.to_mjcf(), occ, start, goal, dist, opt))
    return out


@functools.lru_cache(maxsize=None)
def _gl_ok() -> bool:
    try:
        model = mujoco.MjModel.from_xml_string(_tiny_mjcf())
        mujoco.Renderer(model, 16, 16).close()
        return True
    except Exception:  # noqa: BLE001 - any GL failure means no video tests here
        return False


needs_gl = pytest.mark.skipif(not _gl_ok(), reason="no OpenGL context (MUJOCO_GL egl/osmesa)")


# --------------------------------------------------------------------------- path -> motion

def test_seam_crossing_moves_by_delta_not_two_pi_minus_delta():
    n = 18
    delta = _TWO_PI / n
    path = [(0, 3), (17, 3), (17, 2), (17, 3), (0, 3), (1, 3), (1, 2), (1, 1), (1, 0), (1, 17)]
    q = motion.unwrap_path(np.array(path), n)
    steps = np.diff(q, axis=0)
    np.testing.assert_allclose(np.abs(steps).sum(axis=1), delta)  # one joint by exactly Δ each step
    np.testing.assert_allclose(steps[0], [-delta, 0])              # 0 -> 17 on θ1 is −Δ
    np.testing.assert_allclose(steps[-1], [0, -delta])             # 0 -> 17 on θ2 is −Δ
    np.testing.assert_allclose(q[0], [0.5 * delta, 3.5 * delta])   # start at the cell centre
    np.testing.assert_allclose(np.mod(q, _TWO_PI), (np.array(path) + 0.5) * delta, atol=1e-12)
    up = motion.unwrap_path(np.array([(17, 5), (0, 5)]), n)
    np.testing.assert_allclose(up[1] - up[0], [delta, 0])          # 17 -> 0 is +Δ


def test_unwrap_rejects_a_jump():
    with pytest.raises(ValueError, match="not a move to a neighbouring cell"):
        motion.unwrap_path(np.array([(0, 0), (2, 0)]), 18)
    with pytest.raises(ValueError, match="not a move"):
        motion.unwrap_path(np.array([(0, 0), (1, 1)]), 18)


def test_interpolate_hits_waypoints_and_spacing():
    wp = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, -1.0]])
    q = motion.interpolate(wp, 4)
    assert q.shape == (9, 2)
    np.testing.assert_allclose(q[::4], wp)
    np.testing.assert_allclose(np.abs(np.diff(q, axis=0)).sum(1), 0.25)
    smooth = motion.interpolate(wp, 4, "min-jerk")
    np.testing.assert_allclose(smooth[::4], wp)
    assert np.all(np.diff(smooth[:5, 0]) > 0)
    with pytest.raises(ValueError, match="linear"):
        motion.interpolate(wp, 4, "cubic")


def test_min_jerk_reference_derivatives_match_finite_differences():
    wp = np.array([[0.0, 0.0], [0.3, 0.0], [0.3, 0.3]])
    q, dq, ddq = motion.min_jerk_reference(wp, 400)
    h = 1 / 400
    np.testing.assert_allclose(np.gradient(q, h, axis=0)[1:-1], dq[1:-1], atol=2e-3)
    np.testing.assert_allclose(np.gradient(dq, h, axis=0)[2:-2], ddq[2:-2], atol=2e-2)


def test_expert_actions_take_lowest_optimal_bit():
    opt = np.array([[0b0100, 0b1010], [0, 0b0001]])
    np.testing.assert_array_equal(motion.expert_actions(opt), [[2, 1], [0, 0]])


def test_cspace_panel_rows_are_theta1():
    n, size = 6, 60
    occ = np.zeros((n, n), np.uint8)
    occ[1, 4] = 1
    panel = motion.draw_cspace(occ, np.array([[3, 0], [3, 1]]), size, goal=(3, 1))
    cell = size // n
    assert panel.shape == (size, size, 3) and panel.dtype == np.uint8
    np.testing.assert_array_equal(panel[int(1.5 * cell), int(4.5 * cell)], motion.video._OCCUPIED)
    np.testing.assert_array_equal(panel[int(4.5 * cell), int(1.5 * cell)], motion.video._FREE)
    np.testing.assert_array_equal(panel[int(3.5 * cell), int(0.5 * cell)], motion.video._START)
    np.testing.assert_array_equal(panel[int(3.5 * cell), int(1.5 * cell)], motion.video._GOAL)


def test_one_colour_per_role_in_panel_view_and_figures():
    """Start, goal, path, obstacle, contact: the panel, the MuJoCo view and the figures agree."""
    from arm_idp import figures, palette

    video = motion.video
    assert video._START == palette.START and video._GOAL == palette.GOAL
    assert video._OCCUPIED == palette.OBSTACLE and video._BLOCKED == palette.COLLISION
    assert video._PATH == palette.tint(palette.PATH)
    assert video._START_GHOST_RGBA[:3] == palette.rgba(palette.START)[:3]  # the start pose ghost
    assert video._GOAL_GHOST_RGBA[:3] == palette.rgba(palette.GOAL)[:3]    # the goal pose ghost
    assert video._TRACE_RGBA == palette.rgba(palette.PATH)
    assert video._CONTACT_RGBA == palette.rgba(palette.COLLISION)
    assert figures._START == palette.rgba(palette.START)
    assert len({c for _, c in palette.LEGEND}) == len(palette.LEGEND)  # distinct colours


@pytest.mark.parametrize("field, value", [
    ("kp", -5.0), ("kv", 0.0), ("force_limit", -1.0), ("goal_tol", float("nan")),
    ("step_time", float("inf")), ("substeps", 0), ("clearance_max", 0.0), ("settle_time", -0.1)])
def test_motion_config_numbers_must_be_positive(field, value):
    with pytest.raises(ValueError, match=rf"{field} must be a finite number"):
        motion.MotionConfig(**{field: value})


def test_motion_config_accepts_zero_settle_and_default_gains():
    assert motion.MotionConfig(settle_time=0.0, kp=None, force_limit=None).settle_time == 0.0


# --------------------------------------------------------------------------- MuJoCo execution

def _straight_cells(n, i0, i1, j):
    return np.array([(i % n, j) for i in range(i0, i1 + 1)])


def _planar_clearance(q: np.ndarray, triangle=_TRIANGLE, radius: float = 0.01) -> float:
    """Exact distance (m) between the arm's capsules and a prism through z = 0 whose section is a
    triangle, for configurations where no link crosses the triangle (independent of MuJoCo)."""
    elbow = 0.42 * np.array([np.cos(q[0]), np.sin(q[0])])
    tip = elbow + 0.42 * np.array([np.cos(q[0] + q[1]), np.sin(q[0] + q[1])])
    tri = np.asarray(triangle)

    def point_segment(p, a, b):
        t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
        return np.linalg.norm(p - a - t * (b - a))

    return min(point_segment(p, c, e) for p, (c, e) in _pairs(elbow, tip, tri)) - radius


def _pairs(elbow, tip, tri):
    """(point, segment) pairs whose distances bound two planar segments' distance to a triangle."""
    for a, b in ((np.zeros(2), elbow), (elbow, tip)):
        for k in range(3):
            edge = (tri[k], tri[k - 1])
            yield a, edge
            yield b, edge
            yield tri[k], (a, b)


def test_kinematic_counts_contacts_and_clearance_is_exact():
    n = 36
    cap = motion.MotionConfig().clearance_max
    model = motion.load_model(_tiny_mjcf())
    # θ2 = 0 (straight arm): sweeping θ1 from 5° to 85° passes through the triangle at ~35°-45°
    wp = motion.unwrap_path(_straight_cells(n, 0, 8, 0), n)
    run = motion.execute_kinematic(model, motion.interpolate(wp, 8), wp[-1])
    assert run.contact_steps > 0 and not run.success and run.reached
    assert run.summary()["max_penetration"] > 0
    assert np.all((run.contacts > 0) == (run.clearance < 0))
    # the reverse side of the arm's circle is clear
    wp_far = motion.unwrap_path(_straight_cells(n, 18, 26, 0), n)
    far = motion.execute_kinematic(model, motion.interpolate(wp_far, 8), wp_far[-1])
    assert far.success and far.contact_steps == 0
    # bent arm passing near the triangle: clearance equals the exact planar distance (capped)
    for j in (3, 33):
        wp = motion.unwrap_path(_straight_cells(n, 0, 12, j), n)
        near = motion.execute_kinematic(model, motion.interpolate(wp, 4), wp[-1])
        checked = 0
        for q, c in zip(near.q, near.clearance):
            if c > 0:
                assert c == pytest.approx(min(_planar_clearance(q), cap), abs=1e-4)
                checked += c < cap
        assert checked >= 5


def test_dynamic_records_clearance_of_the_current_state():
    n = 36
    cells = _straight_cells(n, 6, 12, 3)  # bent arm moving away from the triangle
    wp = motion.unwrap_path(cells, n)
    run = motion.execute_dynamic(motion.load_model(_tiny_mjcf()), wp, wp[-1])
    assert run.contact_steps == 0 and run.success
    cap = motion.MotionConfig().clearance_max
    for q, c in zip(run.q[::7], run.clearance[::7]):
        assert c == pytest.approx(min(_planar_clearance(q), cap), abs=1e-4)


def test_gains_set_at_run_time():
    model = motion.load_model(_tiny_mjcf(), motion.MotionConfig(kp=80.0, kv=4.0))
    assert motion.actuator_gains(model)["kp"] == 80.0 and motion.actuator_gains(model)["kv"] == 4.0
    default = motion.actuator_gains(motion.load_model(_tiny_mjcf()))
    assert default["kp"] == 20.0 and default["kv"] == 1.0  # the MJCF's
    assert default["force_limit"] == motion.MotionConfig().force_limit
    unlimited = motion.load_model(_tiny_mjcf(), motion.MotionConfig(force_limit=None))
    assert motion.actuator_gains(unlimited)["force_limit"] is None


def test_expert_paths_on_swept_labels_execute_without_contacts():
    bins = 18
    config = motion.MotionConfig(substeps=_DENSE)
    problems = _problems(bins, _N_SCENES)
    n_obstacle_scenes = 0
    for mjcf, occ, start, goal, dist, opt in problems:
        plan = motion.plan_path(motion.expert_actions(opt), occ, start, goal)
        assert plan.status == "reached" and len(plan.cells) - 1 == dist[tuple(start)]
        run, _ = motion.execute_plan(mjcf, plan, bins, config=config)
        assert run.contact_steps == 0, f"expert path collides in {plan.cells.tolist()}"
        assert run.success
        n_obstacle_scenes += bool(occ.any())
    assert n_obstacle_scenes >= _N_SCENES // 2  # the check is not vacuous


def test_dynamic_expert_execution_reaches_goal_within_tolerance():
    bins = 18
    config = motion.MotionConfig()
    for mjcf, occ, start, goal, dist, opt in _problems(bins, _N_SCENES)[:_N_DYNAMIC]:
        plan = motion.plan_path(motion.expert_actions(opt), occ, start, goal)
        run, _ = motion.execute_plan(mjcf, plan, bins, dynamic=True, config=config)
        assert run.reached and run.final_error < config.goal_tol
        assert run.contact_steps == 0
        assert run.tracking_error.max() < 0.25 * _TWO_PI / bins
        np.testing.assert_allclose(np.mod(run.goal_q, _TWO_PI), (np.array(goal) + 0.5) * _TWO_PI / bins)


def test_looping_policy_gives_failure_report():
    mjcf, occ, start, goal, dist, opt = _problems(18, _N_SCENES)[0]
    free = np.zeros_like(occ)
    start, goal = np.array([3, 3]), np.array([9, 9])
    actions = np.full(occ.shape, 3)  # always E: circles θ2 forever, never meets θ1 = goal row
    plan = motion.plan_path(actions, free, start, goal)
    run, _ = motion.execute_plan(_tiny_mjcf([(5, 5), (5.1, 5), (5, 5.1)]), plan, 18)
    rep = motion.report(plan, run, 18, optimal_length=12)
    assert rep["status"] == "loop" and not rep["success"] and not rep["reached"]
    assert rep["path_length"] == 17  # the full θ2 ring before the repeat


def test_policy_walking_into_an_obstacle_reports_the_collision():
    bins = 18
    for mjcf, occ, start, goal, dist, opt in _problems(bins, 10, "center"):
        for action in range(4):  # a constant action; center labels: an occupied centre collides
            plan = motion.plan_path(np.full(occ.shape, action), occ, start, goal)
            if plan.status == "blocked":
                break
        if plan.status == "blocked":
            break
    assert plan.blocked_cell is not None and occ[plan.blocked_cell] == 1
    run, wp = motion.execute_plan(mjcf, plan, bins)
    rep = motion.report(plan, run, bins)
    assert len(wp) == len(plan.cells) + 1  # the attempted move is executed
    assert rep["contacts"] > 0 and not rep["success"] and rep["status"] == "blocked"
    dyn, _ = motion.execute_plan(mjcf, plan, bins, dynamic=True)
    assert dyn.contact_steps > 0 and not dyn.success
    # pushing against the obstacle stays stable (force-limited actuators): no MuJoCo warnings
    assert dyn.sim_warnings == 0 and np.isfinite(dyn.q).all()


def _report(success, reached, contacts, status="reached"):
    """A hand-made per-scene report with the keys `summarize` reads."""
    return {"success": success, "reached": reached, "plan_reached_goal": status == "reached",
            "contacts": contacts, "status": status, "path_length": 4, "optimal_length": 4,
            "min_clearance": 0.1, "tracking_error_max": 0.0}


def test_summary_splits_failures_into_contact_and_missed_goal():
    """Five scenes: 2 successes; a contact on the way to the goal (reached, still a failure);
    a blocked plan that pushed into the obstacle (contact); a loop that never touched anything
    (missed goal). contact = 2/5, missed_goal = 1/5, and together 1 − executed success."""
    reports = [
        _report(True, True, 0), _report(True, True, 0),
        _report(False, True, 7),
        _report(False, False, 3, status="blocked"),
        _report(False, False, 0, status="loop"),
    ]
    s = motion.summarize(reports)
    assert s["executed_success"] == pytest.approx(2 / 5)
    assert s["contact"] == pytest.approx(2 / 5) and s["missed_goal"] == pytest.approx(1 / 5)
    assert s["contact"] + s["missed_goal"] == pytest.approx(1 - s["executed_success"])
    assert "collided" not in s  # one name for the contact share
    assert s["n_failures"] == 3 and s["min_clearance"] == pytest.approx(0.1)


# --------------------------------------------------------------------------- video

@needs_gl
@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_video_reads_back_with_expected_frames_and_size(tmp_path, suffix):
    n, size = 36, 64
    model = motion.load_model(_tiny_mjcf())
    cells = _straight_cells(n, 0, 6, 0)
    plan = motion.Plan(cells, "reached", True, None, tuple(cells[-1]))
    run, _ = motion.execute_plan(_tiny_mjcf(), plan, n, config=motion.MotionConfig(substeps=3))
    cfg = motion.RenderConfig(size=size, fps=10, hold_frames=4)
    occ = np.zeros((n, n), np.uint8)
    path = tmp_path / f"v{suffix}"
    written = motion.render_video(model, run, plan, occ, path, cfg)
    assert written == len(run.q) + cfg.hold_frames == 6 * 3 + 1 + 4
    frames = iio.imread(path)
    assert frames.shape[1:] == (size + cfg.strip, 2 * size, 3) and cfg.strip % 2 == 0
    assert len(frames) == written  # the GIF keeps every frame too (the strip counts frames)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left
    if suffix == ".gif":
        from PIL import Image, ImageSequence

        delays = [f.info["duration"] for f in ImageSequence.Iterator(Image.open(path))]
        assert len(delays) == written and all(d % 10 == 0 for d in delays)  # whole 1/100 s
        assert abs(sum(delays) / written - 1000 / cfg.fps) < 1000 / cfg.fps / written + 1e-9


@pytest.mark.parametrize("fps", [10, 24, 25, 30, 50])
def test_gif_durations_average_to_the_asked_fps(fps):
    delays = motion.gif_durations(300, fps)
    assert len(delays) == 300 and all(d % 10 == 0 and d >= 20 for d in delays)
    assert np.all(np.abs(np.cumsum(delays) - 1000 * np.arange(1, 301) / fps) <= 5 + 1e-9)


def test_gif_over_50_fps_is_refused(tmp_path):
    with pytest.raises(ValueError, match="at most 50 fps"):
        motion.write_video(tmp_path / "v.gif", [], 60)


def test_failed_write_leaves_nothing_under_either_name(tmp_path):
    def frames():
        yield np.zeros((16, 16, 3), np.uint8)
        raise KeyboardInterrupt

    for suffix in (".gif", ".mp4"):
        with pytest.raises(KeyboardInterrupt):
            motion.write_video(tmp_path / f"v{suffix}", frames(), 10)
    assert list(tmp_path.iterdir()) == []


@needs_gl
def test_frames_show_contact_trace_and_panel():
    n, size = 36, 192  # the 1 cm capsules need ~2 px to show
    model = motion.load_model(_tiny_mjcf())
    cells = _straight_cells(n, 0, 6, 0)
    plan = motion.Plan(cells, "reached", True, None, tuple(cells[-1]))
    run, _ = motion.execute_plan(_tiny_mjcf(), plan, n, config=motion.MotionConfig(substeps=3))
    renderer = motion.FrameRenderer(model, motion.RenderConfig(size=size, hold_frames=0))
    frames = list(renderer.frames(run, plan, np.zeros((n, n), np.uint8)))
    renderer.close()
    view = [f[:size, :size] for f in frames]  # the MuJoCo view (the legend strip has a red swatch)
    red = [((v[..., 0] > 150) & (v[..., 1] < 60) & (v[..., 2] < 60)).sum() for v in view]
    hit = np.flatnonzero(run.contacts > 0)
    assert run.contacts[0] == 0 and hit.size  # contact starts mid-way through
    assert red[0] == 0 and min(red[k] for k in hit) > 0  # the arm turns red while in contact
    orange = lambda f: ((f[:size, :size, 0] > 220) & (np.abs(f[:size, :size, 1].astype(int) - 127)  # noqa: E731
                                                   < 30) & (f[:size, :size, 2] < 60)).sum()
    assert orange(frames[-1]) > orange(frames[1])  # the end-effector trace (path colour) grows
    assert frames[0].shape == (size + motion.RenderConfig(size=size).strip, 2 * size, 3)
    np.testing.assert_array_equal(frames[0][:size, size:], motion.draw_cspace(
        np.zeros((n, n), np.uint8), cells, size, goal=plan.goal, current=cells[0], q=run.q[0]))


def test_unknown_video_extension_lists_valid_ones(tmp_path):
    with pytest.raises(ValueError, match=r"\.mp4.*\.gif"):
        motion.write_video(tmp_path / "v.avi", [], 10)


@needs_gl
def test_shadows_option_casts_shadows():
    n, size = 36, 96
    cells = _straight_cells(n, 2, 3, 3)
    plan = motion.Plan(cells, "reached", True, None, tuple(cells[-1]))
    run, _ = motion.execute_plan(_tiny_mjcf(), plan, n, config=motion.MotionConfig(substeps=1))
    dark = []
    for shadows in (False, True):
        renderer = motion.FrameRenderer(motion.load_model(_tiny_mjcf()),
                                        motion.RenderConfig(size=size, hold_frames=0, shadows=shadows))
        view = list(renderer.frames(run, plan, np.zeros((n, n), np.uint8)))[-1][:size, :size]
        renderer.close()
        dark.append(int((view.max(axis=2) < 200).sum()))
    assert dark[1] > dark[0] + size  # the obstacle's and the arm's shadows on the backdrop
