"""JointMove, the physical reset's controller: its torque gives the arm, over one held 10 Hz
period of MuJoCo physics, the velocity change it was designed for (an exact discretization),
where the plain computed torque M a + B qd falls short on the light, damped wrist joints."""

from __future__ import annotations

import numpy as np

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
