"""The physical reset's guard (robot_app.control.reset_move): a move pressed against the scene
is detected, detoured around, and when nothing frees it, its push is ended; a move that only
brakes a joint flung away from its goal is left alone. The guard counts control periods, and
the arms here advance one period per command (MuJoCo, or the CAN drives in lockstep), so no
outcome depends on CPU speed (checked with both cores busy)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from robot_app.control import reset_move
from robot_app.control.pd import JointMove
from robot_app.control.reset_move import StallGuard, move_to_start
from robot_app.kinematics import ArmKinematics
from robot_app.tasks import load_task
from robot_app.types import OBS_DIM

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from bench_reset import WEDGED_UNDER_THE_TABLE_RAD, wedged_reset  # noqa: E402

LIMITS = np.array([10.0, 10.0, 1.0, 1.0, 0.2, 0.2, 0.1])  # N·m, lego stacking's


def _feed(guard: StallGuard, q_path, qd_path, goal, torques) -> tuple[str, int]:
    for period, (q, qd) in enumerate(zip(q_path, qd_path)):
        why = guard.update(q, qd, goal, torques)
        if why:
            return why, period
    return "", len(q_path)


def test_a_joint_held_at_its_limit_that_does_not_turn_stalls_after_one_second():
    goal = np.zeros(7)
    q = np.full(7, 0.5)
    pressed = np.array([2.0, -10.0, 0.3, 0.2, 0.0, 0.0, 0.0])  # the shoulder lift at its limit
    why, period = _feed(StallGuard(LIMITS, 0.1), [q] * 30, [np.zeros(7)] * 30, goal, pressed)
    assert why == reset_move.PRESSED
    assert period == 10  # 1.0 s of 0.1 s periods


def test_braking_a_joint_flung_away_from_its_goal_is_not_a_stall():
    """The usual end of an exploring episode: the shoulder pan still turning away at 1 rad/s,
    its distance growing while the move brakes it at its limit."""
    goal = np.zeros(7)
    q_path, qd_path = [], []
    q, qd = np.full(7, 0.3), np.array([1.0, 0, 0, 0, 0, 0, 0])
    for _ in range(15):  # 1.5 s of braking: the joint slows from 1 rad/s, moving away
        q_path.append(q.copy()), qd_path.append(qd.copy())
        q = q + 0.1 * qd
        qd = qd * 0.85
    braking = np.array([-10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    why, _ = _feed(StallGuard(LIMITS, 0.1), q_path, qd_path, goal, braking)
    assert why == ""


def test_a_move_that_gets_no_closer_for_four_seconds_is_reported_whatever_its_torques():
    goal = np.zeros(7)
    rng = np.random.default_rng(0)
    # wandering around 0.8 rad away, no joint at its limit
    q_path = [np.full(7, 0.8) + rng.uniform(-0.01, 0.01, 7) for _ in range(60)]
    qd_path = [rng.uniform(-0.5, 0.5, 7) for _ in range(60)]
    why, period = _feed(StallGuard(LIMITS, 0.1), q_path, qd_path, goal, 0.5 * LIMITS)
    assert why == reset_move.NO_PROGRESS
    assert period == 40


def _blocked_arm(q):
    """An arm that does not move whatever it is sent (held by the scene); records the torques."""
    observation = np.zeros(OBS_DIM)
    observation[:7] = q
    sent = []

    def step(torques):
        sent.append(np.array(torques))
        return observation.copy()
    return observation, step, sent


def test_a_move_nothing_frees_ends_its_push_early_and_says_so():
    task = load_task("lego_stacking")
    kinematics = ArmKinematics.from_task(task)
    observation, step, sent = _blocked_arm(task.initial_q + np.array([0.4, 0.9, -1.0, -0.6, 0.4,
                                                                      0.1, 0.3]))
    _, outcome, seconds = move_to_start(JointMove, task, kinematics, task.initial_q, observation,
                                        step)
    assert outcome == reset_move.STALLED
    # pressed for 1 s on the straight move and 1 s on the detour, no progress for 4 s on the
    # straight move again, then one period of zero torque: not the 10 s timeout's push
    assert seconds == pytest.approx(6.1)
    assert len(sent) == 61
    np.testing.assert_array_equal(sent[-1], np.zeros(7))  # the push is ended
    assert np.all(np.abs(np.array(sent)) <= task.torque_limits + 1e-12)
    assert outcome in reset_move.AWAY_FROM_START


def test_an_estop_during_the_move_ends_it_as_stopped():
    task = load_task("reach")
    kinematics = ArmKinematics.from_task(task)
    observation = np.zeros(OBS_DIM)
    observation[:7] = task.initial_q + 0.3
    _, outcome, seconds = move_to_start(JointMove, task, kinematics, task.initial_q, observation,
                                        lambda torques: None)
    assert (outcome, seconds) == (reset_move.STOPPED, 0.0)


# Where flailing lego stacking policies left the arm (benchmarks/bench_reset.py): the upper arm
# and the elbow under the table's near edge. The straight move pressed the shoulder lift up into
# the table top at 10 N·m and ended at the 10 s timeout 0.64-0.97 rad from the start (measured
# through PR2Env, from rest); the detour reaches it in 5.9-7.4 s.
@pytest.mark.parametrize("pose", list(WEDGED_UNDER_THE_TABLE_RAD))
def test_an_arm_wedged_under_the_table_is_brought_to_its_start_by_the_detour(pose):
    reset = wedged_reset(WEDGED_UNDER_THE_TABLE_RAD[pose])
    assert reset["outcome"] == reset_move.DETOURED
    assert reset["error_rad"] < 0.02
    assert reset["seconds"] < 8.5  # measured 5.9-7.4 s; the timeout is 10 s
    # every command went through the safety layer to the backend, within the task's limits
    assert len(reset["sent"]) and np.all(np.abs(reset["sent"]) <= reset["limits"] + 1e-9)


def test_without_the_guard_the_straight_move_pushes_into_the_table_until_its_timeout():
    """Why the guard is there (the first pose; the other three measured the same way)."""
    reset = wedged_reset(WEDGED_UNDER_THE_TABLE_RAD["elbow under the edge"], guarded=False)
    assert reset["outcome"] == reset_move.TIMED_OUT
    assert reset["seconds"] == pytest.approx(10.0, abs=0.15)
    assert reset["error_rad"] > 0.5
    # the shoulder lift (joint 1) held at its 10 N·m limit for the last 5 s
    assert np.all(np.abs(reset["sent"][-50:, 1]) > 0.999 * reset["limits"][1])


def test_over_can_a_wedged_arm_is_reset_by_the_detour_through_the_driver_and_the_drives():
    """The whole stack: PR2Env's reset through the safety layer, the CAN driver, the virtual
    bus and the simulated drives (lockstep: the drives' physics advances one period per
    command set, so the move does not depend on CPU speed; it runs paced, in real time)."""
    from robot_app.env import PR2Env
    from robot_app.hal.can.simulated import simulated_can_arm

    task = load_task("lego_stacking")
    with simulated_can_arm(task, "sim", mode="lockstep", state_timeout_s=1.0) as (backend, node):
        node.reset(np.asarray(WEDGED_UNDER_THE_TABLE_RAD["elbow under the edge"]))
        env = PR2Env(task, backend=backend, reset_mode="physical", calibration=backend.calibration)
        try:
            _, info = env.reset(options={"initial_q": task.initial_q})
            assert info["reset_outcome"] == reset_move.DETOURED, info["reset_outcome"]
            assert np.max(np.abs(node.q - task.initial_q)) < 0.03
            assert env.safety.counters["clamp"] == 0  # the move kept to the torque limits
        finally:
            env.close()
