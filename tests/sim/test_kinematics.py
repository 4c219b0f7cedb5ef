"""Pinocchio kinematics against MuJoCo: the same robot, the same points, the same locked pose."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from robot_app.checks import REACH_TOLERANCE_M, solve_target_ik
from robot_app.errors import KinematicsError
from robot_app.kinematics import ArmKinematics, _reduced_arm_model, target_points
from robot_app.robot.sim import ArmSim
from robot_app.types import ARM_JOINT_NAMES


def random_in_limit_configurations(kin: ArmKinematics, n: int, seed: int = 0) -> np.ndarray:
    lower = np.where(np.isfinite(kin.lower), kin.lower, -np.pi)
    upper = np.where(np.isfinite(kin.upper), kin.upper, np.pi)
    return np.random.default_rng(seed).uniform(lower, upper, (n, 7))


def test_pinocchio_and_mujoco_agree_on_the_object_points_to_a_nanometre(task):
    kin, sim = ArmKinematics.from_task(task), ArmSim(task)
    configurations = random_in_limit_configurations(kin, 1000)
    mujoco_points = np.empty((len(configurations), 9))
    for row, q in enumerate(configurations):
        sim.reset(q)
        mujoco_points[row] = sim.object_points()
    assert np.max(np.abs(kin.fk_points(configurations) - mujoco_points)) <= 1e-9


def test_pinocchio_locks_the_same_nominal_pose_as_mujoco_for_the_rest_of_the_robot(task):
    model = _reduced_arm_model()
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    sim = ArmSim(task)
    sim.reset(np.zeros(7))
    for link in ("torso_lift_link", "r_gripper_tool_frame", "head_tilt_link", "l_gripper_tool_frame"):
        pin_pos = data.oMf[model.getFrameId(link)].translation
        np.testing.assert_allclose(pin_pos, sim.data.site(link).xpos, atol=1e-9, err_msg=link)


def test_single_and_batched_fk_give_the_same_points(task):
    kin = ArmKinematics.from_task(task)
    configurations = random_in_limit_configurations(kin, 20, seed=1)
    batch = kin.fk_points(configurations)
    assert batch.shape == (20, 9)
    for q, points in zip(configurations, batch):
        np.testing.assert_allclose(kin.fk_points(q), points, atol=1e-15)


def test_the_jacobian_matches_finite_differences(task):
    kin = ArmKinematics.from_task(task)
    q = task.initial_q
    step = 1e-6
    numeric = np.column_stack([
        (kin.fk_points(q + step * e) - kin.fk_points(q - step * e)) / (2 * step) for e in np.eye(7)
    ])
    jacobian = kin.jacobian(q)
    assert jacobian.shape == (9, 7)
    np.testing.assert_allclose(jacobian, numeric, atol=1e-8)


def test_each_target_is_reachable_within_the_joint_limits(task):
    kin = ArmKinematics.from_task(task)
    q, residual = solve_target_ik(task)
    assert residual <= REACH_TOLERANCE_M
    np.testing.assert_array_less(kin.lower - 1e-12, q)
    np.testing.assert_array_less(q, kin.upper + 1e-12)
    assert np.linalg.norm(kin.fk_points(q) - target_points(task).ravel()) <= REACH_TOLERANCE_M


@pytest.mark.parametrize("bad_q, message", [
    (np.zeros(6), "shape"),
    (np.zeros((2, 3, 7)), "shape"),
    (np.array([0, 0, np.nan, 0, 0, 0, 0.0]), "NaN"),
    (np.array([0, 0, np.inf, 0, 0, 0, 0.0]), "NaN or inf"),
])
def test_bad_joint_angles_raise_a_kinematics_error(bad_q, message):
    from robot_app.tasks import load_task

    kin = ArmKinematics.from_task(load_task("reach"))
    with pytest.raises(KinematicsError, match=message):
        kin.fk_points(bad_q)


def test_an_unknown_parent_frame_is_rejected_with_its_name():
    with pytest.raises(KinematicsError, match="no_such_link"):
        ArmKinematics("no_such_link", pin.SE3.Identity(), np.zeros((3, 3)))


def test_the_reduced_model_keeps_exactly_the_seven_arm_joints():
    model = _reduced_arm_model()
    assert tuple(model.names[1:]) == ARM_JOINT_NAMES
    assert (model.nq, model.nv) == (9, 7)  # two continuous roll joints: (cos, sin) each


def test_the_mass_matrix_matches_mujocos_and_the_damping_is_the_urdfs(task):
    """The physical reset's computed torque uses Pinocchio's M(q); MuJoCo's adds only the
    0.05 kg held object (peg or brick), so the two agree to 2 % of the largest entry."""
    import mujoco

    kin, sim = ArmKinematics.from_task(task), ArmSim(task)
    full = np.empty((sim.model.nv, sim.model.nv))
    for q in random_in_limit_configurations(kin, 50, seed=3):
        sim.reset(q)
        mujoco.mj_fullM(sim.model, sim.data, full)
        expected = full[np.ix_(sim._qvel, sim._qvel)]
        inertia = kin.mass_matrix(q)
        assert inertia.shape == (7, 7)
        np.testing.assert_array_equal(inertia, inertia.T)
        assert np.min(np.linalg.eigvalsh(inertia)) > 0
        assert np.max(np.abs(inertia - expected)) <= 0.02 * np.max(np.abs(expected))
    np.testing.assert_array_equal(kin.joint_damping, sim.joint_damping)
    with pytest.raises(KinematicsError, match="one configuration"):
        kin.mass_matrix(np.zeros((2, 7)))
