"""JointMove, the physical reset's controller: its torque gives the arm, over one held 10 Hz
period of MuJoCo physics, the velocity change it was designed for (an exact discretization),
where the plain computed torque M a + B qd falls short on the light, damped wrist joints."""

from __future__ import annotations

import numpy as np
import pytest

from robot_app.control.pd import JointMove
from robot_app.kinematics import ArmKinematics
from robot_app.robot.sim import ArmSim
from robot_app.tasks import load_task
from robot_app.types import OBS_DIM


def _one_period(sim: ArmSim, q, qd, torques) -> np.ndarray:
    sim.reset(q, qd)
    sim.step(torques)  # one control period (0.1 s), the torque held
    return sim.qd


def test_one_held_period_gives_the_designed_velocity_change_on_every_joint():
    task = load_task("reach")
    kinematics, sim = ArmKinematics.from_task(task), ArmSim(task)
    rng = np.random.default_rng(0)
    q_goal = task.initial_q
    plain_worst, exact_worst = 0.0, 0.0
    for _ in range(20):
        # a small error and speed, so that no torque limit scales the command down
        q = q_goal + rng.uniform(-0.004, 0.004, 7)
        qd = rng.uniform(-0.02, 0.02, 7)
        move = JointMove(task, q_goal, kinematics)
        observation = np.zeros(OBS_DIM)
        observation[:7], observation[7:14] = q, qd
        torques = move(observation)
        assert np.all(np.abs(torques) < task.torque_limits)  # not scaled, not clipped
        designed = move.period_s * (move.kp * (q_goal - q) - move.kd * qd)  # rad/s
        got = _one_period(sim, q, qd, torques) - qd
        inertia = kinematics.mass_matrix(q)
        plain = inertia @ (designed / move.period_s) + move.damping * qd
        got_plain = _one_period(sim, q, qd, plain) - qd
        scale = np.max(np.abs(designed))  # rad/s, the largest change asked of any joint
        exact_worst = max(exact_worst, float(np.max(np.abs(got - designed)) / scale))
        plain_worst = max(plain_worst, float(np.max(np.abs(got_plain - designed)) / scale))
    # Pinocchio's and MuJoCo's inertias differ by under 1 % on reach (no held object).
    assert exact_worst < 0.03
    assert plain_worst > 0.15  # why W is there: the damping eats up to 74 % of it (measured)


def test_a_torque_limited_move_scales_its_whole_torque_and_never_pushes_a_joint_along():
    """The shoulder pan at its top speed away from the goal (1 rad/s: its damping alone takes
    the whole 10 N·m limit) while the forearm roll spins away from its goal: the command is
    the designed torque scaled down as a whole, so the forearm roll is braked, not pushed on
    along its motion (the controller before 2026-12-25 sent it +0.025 N·m, along the spin)."""
    task = load_task("shape_matching")
    kinematics = ArmKinematics.from_task(task)
    q_goal = task.initial_q
    move = JointMove(task, q_goal, kinematics)
    q = q_goal + np.array([-0.5, 0.3, 1.0, 0.2, 0.5, 0.1, 0.1])  # rad
    qd = np.array([-1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0])  # rad/s, both joints moving away
    observation = np.zeros(OBS_DIM)
    observation[:7], observation[7:14] = q, qd
    torques = move(observation)
    inertia = kinematics.mass_matrix(q)
    designed = (inertia @ (move._hold_gain(inertia) @ (move.kp * (q_goal - q) - move.kd * qd))
                + move.damping * qd)  # N·m, unlimited
    scale = np.max(np.abs(designed) / task.torque_limits)
    assert scale > 1.0  # torque-limited: the case this test is about
    np.testing.assert_allclose(torques, designed / scale, rtol=1e-9, atol=1e-12)
    assert np.all(np.abs(torques) <= task.torque_limits + 1e-12)
    assert torques[4] < 0.0  # the forearm roll (moving at +2 rad/s) is braked


def _move_from(task_name: str, offset, velocity, timeout_s: float = 10.0):
    """The reset move on the MuJoCo arm (no safety layer: this is the controller alone) from
    the task's start + offset (rad) at velocity (rad/s). Returns (robot seconds until every
    joint is within 0.02 rad and 0.05 rad/s of the start, as PR2Env's reset ends it, or None
    at the timeout; the furthest any joint went past its goal, rad)."""
    task = load_task(task_name)
    kinematics, sim = ArmKinematics.from_task(task), ArmSim(task)
    q_goal = task.initial_q
    sim.reset(q_goal + np.asarray(offset), np.asarray(velocity))
    move = JointMove(task, q_goal, kinematics)
    side = np.sign(np.asarray(offset))
    past = 0.0
    for period in range(round(timeout_s / move.period_s)):
        if np.max(np.abs(sim.q - q_goal)) < 0.02 and np.max(np.abs(sim.qd)) < 0.05:
            return period * move.period_s, past
        observation = np.zeros(OBS_DIM)
        observation[:7], observation[7:14] = sim.q, sim.qd
        sim.step(move(observation))
        past = max(past, float(np.max(-(sim.q - q_goal) * side)))
    return None, past


# Where untrained policies leave the arm in a run's first trajectories (rad, rad/s): the rolls
# spun 1.8-2.5 rad, the forearm roll still turning at up to 2 rad/s.
SPUN_ARMS = {
    "upper-arm roll and forearm roll spun": ([0.27, 0.01, 2.29, 0.18, -1.77, 0.09, -0.58],
                                             [0.5, -0.5, 1.0, 0.5, -1.4, 0.5, 0.5]),
    "every joint off, the wrist spinning": ([-0.5, 0.4, -0.6, 0.5, 2.5, 0.5, 2.0],
                                            [1.0, 0.0, -1.0, 0.0, 2.0, 1.0, -3.0]),
}


@pytest.mark.parametrize("task_name", ["shape_matching", "lego_stacking"])
@pytest.mark.parametrize("arm", list(SPUN_ARMS))
def test_the_reset_move_brings_a_spun_arm_to_its_start_without_swinging_past_it(task_name, arm):
    """Measured: 3.6-4.1 s of robot time, at most 0.55 rad past the goal. The controller
    before 2026-12-25 took 5.2-5.3 s from the first arm; from the second it swung the forearm
    roll up to 3.3 rad past and was still 1.1-4.7 rad away at the 10 s timeout."""
    offset, velocity = SPUN_ARMS[arm]
    seconds, past = _move_from(task_name, offset, velocity)
    assert seconds is not None, "not at the start after 10 s"
    assert seconds <= 4.8
    assert past < 0.7
