"""The E-STOP and the run's stop act on every command, resets included, and a fault of the arm
stays latched across episode boundaries until the operator resets it (issue 14, items 1, 2
and 12). Real MuJoCo physics, and the real CAN driver against simulated drives."""

from __future__ import annotations

import numpy as np
import pytest

from robot_app.control.operator import ArmWatch
from robot_app.env import PR2Env
from robot_app.errors import FaultLatched, RunStopped
from robot_app.hal.base import BackendState
from robot_app.hal.can.faults import FaultSpec
from robot_app.hal.can.simulated import simulated_can_arm
from robot_app.kinematics import target_points
from robot_app.learning.steps import collect_episode
from robot_app.live import EstopFlag
from robot_app.tasks import load_task
from support.waiting import wait_until

TASK = load_task("reach")


def pushed_away(env: PR2Env, steps: int = 8) -> None:
    """Leave the arm away from its start, so that the next physical reset has to move it."""
    push = np.zeros(7)
    push[:4] = 0.6 * TASK.torque_limits[:4]
    for _ in range(steps):
        env.step(push)


class CommandCounter:
    """A loop guard registered after the ArmWatch: runs `action` before command number `at`
    (counted from 1 after `arm()`), and remembers how many commands the loop sent."""

    def __init__(self, at: int, action) -> None:
        self.at, self.action, self.count, self.armed = at, action, 0, False

    def __call__(self) -> None:
        if self.armed:
            self.count += 1
            if self.count == self.at:
                self.action()


def commands_since(env: PR2Env, n: int) -> list[tuple[float, ...]]:
    return [entry.tau_sent for entry in list(env.loop.recorder.entries)[-n:]]


@pytest.fixture
def physical_env():
    env = PR2Env(TASK, reset_mode="physical")
    env.reset(seed=0)
    yield env
    env.close()


def test_an_estop_pressed_during_a_physical_reset_zeroes_the_arm_at_the_next_command(
        physical_env, tmp_path):
    env = physical_env
    flag = EstopFlag.open(tmp_path)
    watch = ArmWatch(env.loop, target_points(TASK), estop_flag=flag)
    counter = CommandCounter(at=4, action=lambda: flag.set("pressed mid-reset", who="test"))
    env.loop.add_guard(counter)
    pushed_away(env)
    counter.armed = True
    env.reset(seed=1)  # the PD move back; the flag is set before its 4th command
    sent = commands_since(env, counter.count)
    assert any(np.any(tau) for tau in sent[:3]), "the reset did not move the arm at all"
    # The 4th command's guard ran the ArmWatch first (flag still clear), then set the flag: the
    # 5th command is the first the watch saw it for, and it and everything after are zero.
    assert counter.count >= 5, "the move ended before the e-stop could be seen"
    assert all(not np.any(tau) for tau in sent[4:]), sent[4:]
    assert counter.count <= 6, f"the move went on after the e-stop ({counter.count} commands)"
    assert env.safety.estopped and "pressed mid-reset" in env.safety.reason
    assert watch.loop is env.loop


def test_the_runs_stop_during_a_physical_reset_abandons_the_move_at_zero_torque(physical_env):
    env = physical_env
    stop = {"now": False}
    ArmWatch(env.loop, target_points(TASK), should_stop=lambda: stop["now"])
    counter = CommandCounter(at=3, action=lambda: stop.update(now=True))
    env.loop.add_guard(counter)
    pushed_away(env)
    counter.armed = True
    with pytest.raises(RunStopped, match="zero torque"):
        env.reset(seed=1)
    # the watch's guard runs first: at the 4th command it saw the stop and sent nothing more
    assert counter.count == 3
    assert env.backend.state == BackendState.INACTIVE  # zero torque, drives disabled
    # collect_episode reports it as a stopped episode, as a stop between steps is
    counter.armed = False
    assert collect_episode(env, lambda obs: np.zeros(7), seed=2) is None


def test_an_action_that_is_not_seven_real_numbers_reaches_the_safety_layer_raw(physical_env):
    env = physical_env
    for bad in (np.ones(7, dtype=bool), ["0.5"] * 7, np.full(7, 0.5 + 0.5j)):
        _, _, terminated, _, info = env.step(bad)
        assert not np.any(info["torque_sent"]), bad  # refused: zero torque, not 1 N·m or 0.5
        assert terminated and env.safety.faulted and "policy torques" in env.safety.reason
        env.reset(seed=3)  # a bad policy output alone: the episode boundary clears it (sim)
        assert not env.safety.faulted


def test_a_nan_action_is_a_hold_that_the_next_episode_clears_in_simulation(physical_env):
    env = physical_env
    _, _, terminated, _, info = env.step(np.full(7, np.nan))
    assert terminated and not np.any(info["torque_sent"]) and env.safety.faulted
    assert not env.safety.hardware_faulted and not env.loop.fault_latched
    env.reset(seed=4)
    assert not env.safety.faulted


def test_a_silent_drive_stays_faulted_across_episodes_until_the_operator_resets_it():
    joint = "l_wrist_flex_joint"
    with simulated_can_arm(TASK, inject=FaultSpec(silence=joint), faults_active=False,
                           state_timeout_s=0.3) as arm:
        env = PR2Env(TASK, backend=arm.backend, reset_mode="physical",
                     calibration=arm.backend.calibration)
        try:
            env.reset(seed=0)
            arm.start_faults()  # the wrist drive falls silent
            wait_until(lambda: env.step(np.zeros(7))[2], timeout_s=30,
                       what="the silent joint to end the episode with a fault")
            assert env.loop.fault_latched and joint in env.safety.reason
            arm._hold_faults()  # the drive talks again: the cause is gone, the latch is not
            commands_before = arm.tap.writes
            for episode in range(2):  # an episode boundary clears nothing
                with pytest.raises(FaultLatched, match="operator's reset"):
                    env.reset(seed=episode)
            assert arm.tap.writes == commands_before  # no command, no enable reached the bus
            assert not np.any(arm.node.applied_torques)
            env.clear_estop()  # the operator's reset
            env.reset(seed=5)
            assert not env.loop.fault_latched and env.backend.state == BackendState.ACTIVE
        finally:
            env.close()


# -- the CAN bus: a second commander, error frames, the drives' own e-stop -----------------------
def intruder(channel: str):
    import can

    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


def test_a_second_commander_on_the_bus_is_a_latched_fault_that_zeroes_our_drives():
    from robot_app.hal.can import frames

    # A state timeout generous enough that no joint goes stale on a loaded machine: the fault
    # under test must be the second commander's.
    with simulated_can_arm(TASK, mode="lockstep", state_timeout_s=0.3) as arm:
        backend = arm.backend
        env = PR2Env(TASK, backend=backend, reset_mode="physical", calibration=backend.calibration)
        other = intruder(arm.channel)
        try:
            env.reset(seed=0)
            node = backend.calibration.node_ids[0]
            other.send(frames.joint_command(node, 5.0, seq=1, enable=True).to_can())
            wait_until(lambda: backend.counters["foreign_commands"] >= 1, what="the foreign frame")
            _, _, terminated, _, info = env.step(np.zeros(7))
            assert terminated and env.loop.fault_latched and not np.any(info["torque_sent"])
            assert any("second commander" in f for f in backend.read().faults)  # latched, named
            assert backend.state == BackendState.FAULT  # zero torque, drives disabled
            with pytest.raises(FaultLatched, match="latched fault"):
                env.reset(seed=1)  # latched: gone only with the operator's reset
            env.clear_estop()
            env.reset(seed=2)
            assert not env.loop.fault_latched
        finally:
            other.shutdown()
            env.close()


def test_an_error_frame_on_the_bus_latches_a_named_fault():
    import can

    with simulated_can_arm(TASK, mode="lockstep") as arm:
        backend = arm.backend
        backend.activate()
        other = intruder(arm.channel)
        try:
            other.send(can.Message(is_error_frame=True, arbitration_id=0x20000004,
                                   data=bytes(8), is_extended_id=True))
            wait_until(lambda: backend.counters["error_frames"] >= 1, what="the error frame")
            faults = backend.read().faults
            assert any("error frame" in f for f in faults), faults
            assert backend.state == BackendState.FAULT
            assert any("error frame" in f for f in backend.read().faults)  # latched
            backend.deactivate()  # the operator's reset
            backend.activate()
            assert backend.read().ok
        finally:
            other.shutdown()


def test_the_operator_estop_also_trips_the_drives_own_latched_estop():
    from robot_app.hal.can.frames import DriveFault

    with simulated_can_arm(TASK, mode="lockstep") as arm:
        backend = arm.backend
        env = PR2Env(TASK, backend=backend, reset_mode="physical", calibration=backend.calibration)
        try:
            env.reset(seed=0)
            env.loop.estop("operator E-STOP")
            wait_until(lambda: all(DriveFault.ESTOP in f for f in arm.node.drive_faults().values()),
                       what="every drive to latch its e-stop")
            assert not np.any(arm.node.applied_torques) and env.safety.estopped
        finally:
            env.close()


def test_a_drive_applying_another_torque_than_commanded_is_a_latched_named_fault():
    # issue 14: "a measured torque that disagrees with the commanded one for more than N
    # periods is a fault". The drives report what they apply in every JointState frame.
    with simulated_can_arm(TASK, mode="lockstep", state_timeout_s=0.3) as arm:
        backend = arm.backend
        env = PR2Env(TASK, backend=backend, reset_mode="physical", calibration=backend.calibration)
        try:
            env.reset(seed=0)
            for _ in range(3):
                assert not env.step(np.zeros(7))[2]  # the drives apply what we command
            periods = env.safety.limits.torque_mismatch_periods
            arm.node.torque_error_nm[1] = 3.0  # the shoulder-lift drive pushes 3 N·m extra
            steps = 0
            while not env.step(np.zeros(7))[2]:
                steps += 1
                assert steps < periods, "the disagreement went on without a fault"
            assert steps + 1 == periods  # one reading per step: the N-th latched it
            assert env.loop.fault_latched and env.safety.fault_kind == "torque_mismatch"
            assert "l_shoulder_lift_joint: measured +3" in env.safety.reason
            wait_until(lambda: not np.any(arm.node.applied_torques),
                       what="the drives at zero torque (output off)")
            with pytest.raises(FaultLatched, match="measured torque disagrees"):
                env.reset(seed=1)  # an episode boundary clears nothing
            arm.node.torque_error_nm[1] = 0.0  # the drive mended
            env.clear_estop()  # the operator's reset
            env.reset(seed=2)
            assert not env.step(np.zeros(7))[2] and not env.loop.fault_latched
        finally:
            env.close()
