"""The control loop: its order, its timing, and what it does when something breaks."""

from __future__ import annotations

import numpy as np
import pytest

from robot_app.control import ControlLoop, ControlLoopError
from robot_app.hal.base import BackendState
from robot_app.hal.mujoco import MujocoBackend
from robot_app.kinematics import ArmKinematics
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import load_task


def make_loop(pacing="fast", paced=False, **kw):
    task = load_task("reach")
    backend = MujocoBackend(task, pacing=pacing)
    loop = ControlLoop(backend, ArmKinematics.from_task(task), SafetyLayer(SafetyLimits.from_task(task)),
                       rate_hz=task.control.rate_hz, paced=paced, **kw)
    return task, backend, loop


def test_a_tick_reads_observes_runs_the_policy_filters_and_writes_in_that_order():
    task, backend, loop = make_loop()
    loop.start()
    seen = []

    def policy(observation):
        seen.append(observation.copy())
        return np.full(7, 100.0)  # far above every limit

    record = loop.tick(policy)
    assert record.observation.shape == (23,)
    np.testing.assert_array_equal(seen[0], record.observation)
    np.testing.assert_array_equal(record.observation[:7], record.state.q)
    np.testing.assert_allclose(record.observation[14:], loop.kinematics.fk_points(record.state.q))
    assert record.state.robot_time == 0.0  # read before the write advanced the physics
    assert "clamp" in " ".join(record.command.stages) or "rate" in " ".join(record.command.stages)
    np.testing.assert_array_equal(backend.sim.data.ctrl, record.command.torques)
    assert np.all(np.abs(record.command.torques) <= task.torque_limits)


def test_an_exception_in_the_policy_stops_the_arm_and_carries_the_flight_log():
    _, backend, loop = make_loop()
    loop.start()
    for _ in range(3):
        loop.tick(lambda obs: np.full(7, 0.5))

    def broken(observation):
        raise RuntimeError("policy blew up")

    with pytest.raises(ControlLoopError, match="policy blew up") as info:
        loop.tick(broken)
    assert backend.state == BackendState.INACTIVE
    np.testing.assert_array_equal(backend.sim.data.ctrl, np.zeros(7))
    assert len(info.value.flight_log) == 3
    assert set(info.value.flight_log[-1]) >= {"q", "tau_sent", "safety_stages", "robot_time"}


def test_an_estop_sends_zero_torque_at_once_and_later_writes_stay_zero():
    _, backend, loop = make_loop()
    loop.start()
    for _ in range(5):
        loop.tick(lambda obs: np.full(7, 0.8))
    assert np.any(backend.sim.data.ctrl != 0)
    loop.estop("operator pressed E-STOP")
    np.testing.assert_array_equal(backend.sim.data.ctrl, np.zeros(7))
    record = loop.tick(lambda obs: np.full(7, 0.8))
    np.testing.assert_array_equal(record.command.torques, np.zeros(7))
    assert record.command.zero_reason


def test_the_loop_reports_its_arm_status_and_only_an_explicit_reset_clears_the_estop():
    from robot_app.live import ArmStatus

    _, backend, loop = make_loop(pacing="realtime", paced=True, time_scale=2.0)
    assert loop.arm_status() is ArmStatus.DISCONNECTED
    assert loop.wall_period_s == 0.05  # 0.1 s robot period at twice real time
    loop.start()
    assert loop.arm_status() is ArmStatus.ACTIVE and not loop.estopped
    loop.estop("operator")
    loop.tick(lambda obs: np.full(7, 0.8))
    assert loop.arm_status() is ArmStatus.ESTOP and loop.estopped
    assert loop.clear_estop()["estop"] == "operator"
    assert loop.arm_status() is ArmStatus.ACTIVE
    loop.stop()
    assert loop.arm_status() is ArmStatus.INACTIVE
    assert make_loop()[2].wall_period_s == 0.1  # not paced: the control period


def test_a_paced_loop_holds_its_rate_and_counts_its_periods():
    import time

    _, _, loop = make_loop(pacing="realtime", paced=True, time_scale=10.0)  # 10 ms wall periods
    loop.start()
    started = time.monotonic()
    for _ in range(20):
        loop.tick(lambda obs: np.zeros(7))
    elapsed = time.monotonic() - started
    timing = loop.timing()
    assert timing["ticks"] == 20
    assert elapsed >= 19 * 0.010  # never faster than the rate (jitter figures: bench_control)
    # Its deadlines are absolute: a late wake-up shortens the next period, so where no tick
    # overran its deadline the periods hold the rate. A starved CPU overruns, and says so.
    if timing["overruns"] == 0:
        assert timing["period_ms_median"] == pytest.approx(10.0, abs=3.0)


def test_a_policy_slower_than_the_state_age_limit_gets_zero_torque_for_that_tick():
    import time

    task, backend, loop = make_loop()
    loop.start()
    limit = loop.safety.limits.max_state_age_s

    def slow(observation):  # the state this command is built from ages while it thinks
        time.sleep(1.5 * limit)
        return np.full(7, 0.5)

    record = loop.tick(slow)
    assert record.command.stages == ("stale_state",) and not np.any(record.command.torques)
    assert "stale state" in record.command.zero_reason and not record.command.enable
    assert not loop.safety.faulted and loop.safety.counters["stale_states"] == 1  # a hold
    assert not np.any(backend.sim.data.ctrl)  # zero torque reached the arm


def test_a_late_loop_on_mujoco_trips_its_drive_watchdog_without_a_torque_fault():
    """MuJoCo applies what it is sent, except when its own drive watchdog zeroed a command the
    loop was late to renew: on a loaded machine that is not a drive disagreeing with us, and it
    latched torque_mismatch, which held a headless learning run at zero torque for ever. The
    torque check is for drives that measure their torque (CAN: test_safety_latches)."""
    import time

    task = load_task("reach")
    backend = MujocoBackend(task, pacing="realtime", time_scale=0.5)  # robot s per wall s
    loop = ControlLoop(backend, ArmKinematics.from_task(task),
                       SafetyLayer(SafetyLimits.from_task(task)), rate_hz=task.control.rate_hz,
                       paced=False)
    assert not backend.drives_measure_torque and not backend.physics_waits_for_commands
    loop.start()
    try:
        for _ in range(2 * loop.safety.limits.torque_mismatch_periods):
            state, _ = loop.sense()  # fresh: the command below is built at once from it
            command = loop.act(np.full(7, 0.5))
            assert np.any(command.torques)
            time.sleep(0.6)  # 0.3 s of robot time: past the 0.25 s drive watchdog
        loop.sense()
        assert backend.watchdog_trips >= loop.safety.limits.torque_mismatch_periods
        assert not loop.safety.faulted and loop.safety.counters["torque_mismatches"] == 0
    finally:
        loop.stop()
        backend.disconnect()
