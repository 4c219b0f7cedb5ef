"""The MuJoCo backend: lifecycle, refusal of unsafe writes, pacing and its drive watchdog."""

from __future__ import annotations

import time

import numpy as np
import pytest

from robot_app.errors import BackendStateError, ConfigError
from robot_app.hal.base import BackendState
from robot_app.hal.mujoco import MujocoBackend
from robot_app.tasks import load_task
from robot_app.types import SafeCommand, seal_command


@pytest.fixture
def reach():
    return load_task("reach")


def test_write_is_refused_unless_the_backend_is_active(reach):
    backend = MujocoBackend(reach, pacing="fast")
    with pytest.raises(BackendStateError, match="connect"):
        backend.read()
    backend.connect()
    assert backend.state == BackendState.INACTIVE
    with pytest.raises(BackendStateError, match="activate"):
        backend.write(seal_command(np.zeros(7)))
    backend.activate()
    backend.write(seal_command(np.zeros(7)))
    assert backend.writes == 1


@pytest.mark.parametrize("command", [np.zeros(7), [0.0] * 7, SafeCommand(np.zeros(7))])
def test_a_command_that_did_not_pass_the_safety_layer_never_reaches_the_arm(reach, command):
    backend = MujocoBackend(reach, pacing="fast")
    backend.connect()
    backend.activate()
    before = backend.read()
    with pytest.raises(TypeError, match="SafeCommand issued by the safety layer"):
        backend.write(command)
    assert backend.writes == 0
    np.testing.assert_array_equal(backend.sim.data.ctrl, np.zeros(7))
    assert backend.read().robot_time == before.robot_time  # nothing was simulated either


def test_fast_pacing_advances_exactly_one_control_period_per_write(reach):
    backend = MujocoBackend(reach, pacing="fast")
    backend.connect()
    backend.activate()
    for _ in range(5):
        backend.write(seal_command(np.full(7, 0.1)))
    assert backend.read().robot_time == pytest.approx(0.5)


def test_realtime_pacing_lets_robot_time_follow_the_wall_clock(reach):
    backend = MujocoBackend(reach, pacing="realtime", time_scale=2.0)
    backend.connect()
    backend.activate()
    start_robot = backend.read().robot_time
    start_wall = time.monotonic()  # after the read: simulating takes wall time too
    time.sleep(0.2)
    end_wall = time.monotonic()
    elapsed_robot = backend.read().robot_time - start_robot
    # Robot time is caught up to the wall clock at the start of each read (to one 2 ms step).
    assert 2.0 * (end_wall - start_wall) - 0.01 <= elapsed_robot <= 2.0 * (time.monotonic() - start_wall) + 0.01


def test_the_drive_watchdog_zeroes_a_held_torque_when_commands_stop(reach):
    backend = MujocoBackend(reach, pacing="realtime", time_scale=4.0, watchdog_s=0.2)
    backend.connect()
    backend.activate()
    backend.write(seal_command(np.array([2.0, 0, 0, 0, 0, 0, 0])))
    time.sleep(0.15)  # 0.6 s of robot time, well past the 0.2 s watchdog
    state = backend.read()
    assert backend.watchdog_trips == 1
    np.testing.assert_array_equal(state.tau, np.zeros(7))


def test_deactivate_zeroes_the_torque_and_teleport_is_refused_while_active(reach):
    backend = MujocoBackend(reach, pacing="fast")
    backend.connect()
    backend.activate()
    backend.write(seal_command(np.full(7, 0.5)))
    with pytest.raises(BackendStateError, match="deactivate"):
        backend.teleport(reach.initial_q)
    backend.deactivate()
    np.testing.assert_array_equal(backend.sim.data.ctrl, np.zeros(7))
    backend.teleport(np.zeros(7))
    np.testing.assert_array_equal(backend.read().q, np.zeros(7))


def test_a_bad_pacing_or_time_scale_is_a_config_error(reach):
    with pytest.raises(ConfigError, match="pacing"):
        MujocoBackend(reach, pacing="slow")
    with pytest.raises(ConfigError, match="time_scale"):
        MujocoBackend(reach, time_scale=0.0)
