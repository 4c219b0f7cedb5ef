"""Model assets tested like code (MuJoCo Menagerie style): every scene compiles, holds still at
zero torque, steps under noisy torques without warnings, and its geometry is what the task says."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from robot_app.kinematics import target_points
from robot_app.robot.assets import TIMESTEP_S, robot_spec, srdf_disabled_collision_pairs
from robot_app.robot.scenes import export_scene, load_scene_model, scene_spec
from robot_app.robot.sim import ArmSim
from robot_app.robot.urdf import arm_joint_limits
from robot_app.tasks import load_task
from robot_app.types import ARM_JOINT_NAMES


def test_the_robot_has_exactly_the_seven_left_arm_joints_each_with_a_torque_motor():
    model = robot_spec().compile()
    assert tuple(model.joint(i).name for i in range(model.njnt)) == ARM_JOINT_NAMES
    assert model.nu == 7
    for name in ARM_JOINT_NAMES:
        actuator = model.actuator(name.removesuffix("_joint"))
        assert model.joint(actuator.trnid[0]).name == name
        effort = arm_joint_limits()[name].effort
        np.testing.assert_allclose(actuator.ctrlrange, [-effort, effort])
        assert actuator.gainprm[0] == 1.0 and actuator.biastype == mujoco.mjtBias.mjBIAS_NONE
    assert model.opt.timestep == TIMESTEP_S == 0.002


def test_the_base_footprint_is_the_world_origin_and_every_moving_body_is_gravity_compensated():
    model = robot_spec().compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_array_equal(data.site("base_footprint").xpos, np.zeros(3))
    moving = [b for b in range(1, model.nbody) if model.body_weldid[b] != 0]
    assert len(moving) >= 7
    assert all(model.body_gravcomp[b] == 1.0 for b in moving)


def test_the_srdf_collision_pairs_are_excluded():
    model = robot_spec().compile()
    # Pairs within one rigid group never collide anyway and are dropped so the static links can
    # be fused; every pair that can move relative to each other must stay.
    assert 300 < model.nexclude < len(srdf_disabled_collision_pairs())
    pairs = {(int(model.exclude_signature[i]) >> 16, int(model.exclude_signature[i]) & 0xFFFF)
             for i in range(model.nexclude)}
    shoulder, upper_arm = model.body("l_shoulder_pan_link").id, model.body("l_shoulder_lift_link").id
    assert (min(shoulder, upper_arm), max(shoulder, upper_arm)) in pairs


def test_every_scene_has_the_object_and_target_sites(task):
    model = load_scene_model(task)
    hand = model.body_weldid[model.body("l_wrist_roll_link").id]
    for i in range(3):
        # The held object is fused into the last arm link: its points move with the hand.
        assert model.body_weldid[model.site(f"object_point_{i}").bodyid] == hand
        assert model.body_weldid[model.site(f"target_point_{i}").bodyid] == 0  # fixed in the world
    sim = ArmSim(task)
    sim.reset(task.initial_q)
    np.testing.assert_allclose(sim.target_points(), target_points(task).ravel(), atol=1e-12)


def test_every_scene_starts_without_contacts(task):
    sim = ArmSim(task)
    sim.reset(task.initial_q)
    assert sim.data.ncon == 0


def test_every_scene_holds_still_at_zero_torque_for_two_seconds(task):
    sim = ArmSim(task)
    sim.reset(task.initial_q)
    for _ in range(20):  # 20 control periods of 0.1 s
        sim.step(np.zeros(7))
    assert sim.time_s == pytest.approx(2.0)
    assert np.max(np.abs(sim.q - task.initial_q)) < 1e-6


def test_every_scene_steps_two_seconds_of_noisy_torques_without_warnings_or_nan(task):
    sim = ArmSim(task)
    rng = np.random.default_rng(0)
    limits = np.array([arm_joint_limits()[n].effort for n in ARM_JOINT_NAMES])
    sim.reset(task.initial_q)
    for _ in range(20):
        sim.step(rng.uniform(-0.3, 0.3, 7) * limits)
        assert np.all(np.isfinite(sim.observation()))
    assert np.all(sim.data.warning.number == 0), sim.data.warning.number


# Geometry is read from the spec, where each geom is in its own body's frame (the fixture's and
# the held object's); the compiled model fuses those bodies into their parents.
def test_the_shape_matching_peg_fits_its_hole_with_at_most_5_mm_clearance():
    task = load_task("shape_matching")
    spec = scene_spec(task)
    bar = spec.geom("peg_bar_x").size  # half sizes (m)
    end = spec.geom("box_end_x+1")
    hole_half_span = end.pos[0] - end.size[0]
    corner = spec.geom("box_corner_+1+1")
    hole_half_width = corner.pos[0] - corner.size[0]
    span_clearance, width_clearance = hole_half_span - bar[0], hole_half_width - bar[1]
    assert 0 < span_clearance <= 0.005 and 0 < width_clearance <= 0.005
    assert span_clearance == pytest.approx(task.scene.clearance_m)


def test_the_lego_brick_seats_over_the_studs_with_at_most_2_mm_clearance():
    spec = scene_spec(load_task("lego_stacking"))
    wall, stud = spec.geom("brick_wall_x+1"), spec.geom("stud_+1+1")
    inner = wall.pos[1] - wall.size[1]
    stud_outer = stud.pos[1] + stud.size[0]
    assert 0 < inner - stud_outer <= 0.002
    assert 2 * wall.size[2] > 2 * stud.size[1]  # the studs fit under the top plate


def test_the_exported_mjcf_compiles_to_the_in_memory_model_up_to_its_rounding(task, tmp_path):
    path = export_scene(task, tmp_path)
    exported = mujoco.MjModel.from_xml_path(str(path))
    exact = load_scene_model(task)
    assert (exported.nbody, exported.ngeom, exported.nu, exported.nsite) == (
        exact.nbody, exact.ngeom, exact.nu, exact.nsite)
    np.testing.assert_allclose(exported.body_pos, exact.body_pos, atol=1e-5)
    np.testing.assert_allclose(exported.site_pos, exact.site_pos, atol=1e-5)
    np.testing.assert_allclose(exported.body_mass, exact.body_mass, atol=1e-4)
    np.testing.assert_array_equal(exported.body_gravcomp[1:], exact.body_gravcomp[1:])
