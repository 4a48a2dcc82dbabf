"""assets/arm.xml and sampled scenes: compile, step without warnings, names, groups, geometry."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from arm_idp.config import REPO_ROOT
from arm_idp.world.scene import (
    ARM,
    ARM_GROUP,
    ARM_XML,
    OBSTACLE_GROUP,
    arm_xml_config,
    sample_scene,
)

_STEP_SECONDS = 1.0
_CTRL_NOISE = 1.0  # rad, std of the random position targets


def _models() -> list[tuple[str, mujoco.MjModel]]:
    models = [("arm.xml", mujoco.MjModel.from_xml_path(str(ARM_XML)))]
    for seed in range(6):
        models.append((f"scene{seed}", mujoco.MjModel.from_xml_string(sample_scene(seed).to_mjcf())))
    return models


@pytest.fixture(scope="module")
def models():
    return _models()


def test_scene_xml_compiles():
    model = mujoco.MjModel.from_xml_path(str(REPO_ROOT / "assets" / "scene.xml"))
    assert model.geom("floor").conaffinity == 0 and model.geom("floor").contype == 0


def test_geometry_matches_arm_config():
    model = mujoco.MjModel.from_xml_path(str(ARM_XML))
    l1, l2 = ARM.link_lengths
    np.testing.assert_allclose(model.geom("link1").size[:2], [ARM.link_radius, l1 / 2])
    np.testing.assert_allclose(model.geom("link2").size[:2], [ARM.link_radius, l2 / 2])
    np.testing.assert_allclose(model.body("link2").pos, [l1, 0, 0])
    np.testing.assert_allclose(model.site("tip").pos, [l2, 0, 0])
    np.testing.assert_allclose(model.geom("link1").pos, [l1 / 2, 0, 0])
    assert arm_xml_config() == ARM


def test_joints_actuators_keyframe():
    model = mujoco.MjModel.from_xml_path(str(ARM_XML))
    for name in ("joint1", "joint2"):
        joint = model.joint(name)
        assert joint.type == mujoco.mjtJoint.mjJNT_HINGE
        np.testing.assert_allclose(joint.axis, [0, 0, 1])
        assert not model.jnt_limited[joint.id]
        act = model.actuator(name)
        assert act.trntype == mujoco.mjtTrn.mjTRN_JOINT and act.trnid[0] == joint.id
        assert act.biastype == mujoco.mjtBias.mjBIAS_AFFINE  # position servo: bias -kp*q
        assert act.gainprm[0] > 0 and act.biasprm[1] == -act.gainprm[0]
    np.testing.assert_array_equal(model.key("home").qpos, [0, 0])


def test_top_camera_is_orthographic_looking_down():
    model = mujoco.MjModel.from_xml_path(str(ARM_XML))
    cam = model.camera("top")
    assert model.cam_projection[cam.id] == mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC
    assert model.cam_fovy[cam.id] == pytest.approx(2.0)  # view height (m): covers y in [-1, 1]
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    xmat = data.cam_xmat[cam.id].reshape(3, 3)  # columns: camera x (right), y (up), z (backward)
    np.testing.assert_allclose(xmat[:, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(xmat[:, 1], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(xmat[:, 2], [0, 0, 1], atol=1e-12)
    assert data.cam_xpos[cam.id][2] > 0


def test_every_part_is_named(models):
    for label, model in models:
        for kind, count in (("body", model.nbody), ("joint", model.njnt), ("geom", model.ngeom),
                            ("actuator", model.nu), ("site", model.nsite), ("camera", model.ncam),
                            ("mesh", model.nmesh), ("key", model.nkey)):
            for k in range(1 if kind == "body" else 0, count):  # body 0 is the world
                name = getattr(model, kind)(k).name
                assert name, f"{label}: unnamed {kind} {k}"


def test_groups_and_contact_bits_match_constants(models):
    for label, model in models:
        arm = [model.geom(n).id for n in ("link1", "link2")]
        assert set(model.geom_group[arm]) == {ARM_GROUP}, label
        assert set(model.geom_contype[arm]) == {1} and set(model.geom_conaffinity[arm]) == {0}
        obstacles = [k for k in range(model.ngeom) if model.geom(k).name.startswith("obstacle")]
        assert len(obstacles) + 2 == model.ngeom, label
        if obstacles:
            assert set(model.geom_group[obstacles]) == {OBSTACLE_GROUP}, label
            assert set(model.geom_contype[obstacles]) == {0}
            assert set(model.geom_conaffinity[obstacles]) == {1}
            assert set(model.geom_type[obstacles].tolist()) == {int(mujoco.mjtGeom.mjGEOM_MESH)}


def test_steps_one_second_under_control_noise_without_warnings(models):
    rng = np.random.default_rng(0)
    for label, model in models:
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
        steps = int(round(_STEP_SECONDS / model.opt.timestep))
        for step in range(steps):
            if step % 50 == 0:
                data.ctrl[:] = rng.normal(0.0, _CTRL_NOISE, model.nu)
            mujoco.mj_step(model, data)
        assert all(w.number == 0 for w in data.warning), (label, [w.number for w in data.warning])
        assert np.all(np.isfinite(data.qpos)) and data.time == pytest.approx(_STEP_SECONDS)
        assert np.abs(data.qpos).max() > 0.05, f"{label}: the servos did not move the arm"


def test_stored_mjcf_is_arm_xml_without_its_comments():
    """A scene's MJCF carries arm.xml's elements, not its comments (so editing a comment changes
    no stored file): the same compiled arm, and no "<!--" left."""
    text = sample_scene(0).to_mjcf()
    assert "<!--" not in text and "<!--" in ARM_XML.read_text()
    plain = mujoco.MjModel.from_xml_path(str(ARM_XML))
    stored = mujoco.MjModel.from_xml_string(text)
    np.testing.assert_array_equal(stored.body_pos[:plain.nbody], plain.body_pos)  # the arm first
    for attr in ("jnt_axis", "dof_damping", "actuator_gainprm", "actuator_biasprm"):
        np.testing.assert_array_equal(getattr(stored, attr), getattr(plain, attr))
    assert stored.opt.timestep == plain.opt.timestep and stored.nu == plain.nu == 2
    for name in ("link1", "link2"):
        assert np.array_equal(stored.geom(name).size, plain.geom(name).size)
        assert stored.geom(name).contype == plain.geom(name).contype
