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
    # Each read catches robot time up to the wall clock (to one 2 ms step) at some instant
    # inside the read: bracket both reads with the wall clock, so that no bound depends on how
    # long simulating or a descheduled thread takes.
    before_first = time.monotonic()
    start_robot = backend.read().robot_time
    after_first = time.monotonic()
    time.sleep(0.2)
    before_second = time.monotonic()
    elapsed_robot = backend.read().robot_time - start_robot
    after_second = time.monotonic()
    # (lag_s: robot time given up when a read came over MAX_CATCH_UP_S late; 0 unless starved)
    assert 2.0 * (before_second - after_first) - 0.01 - backend.lag_s <= elapsed_robot
    assert elapsed_robot <= 2.0 * (after_second - before_first) + 0.01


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
