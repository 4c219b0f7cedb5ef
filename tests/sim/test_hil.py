"""HIL in one process: the CAN driver, the safety layer and the control loop against simulated
drives over python-can's real `virtual` bus (threads, no mocks; faults injected at the wire).

Every wait polls with a generous deadline; realtime sessions are 1.5-2 s of wall time. Nothing
here depends on how fast the CPU is: timing numbers are checked for existence and order only,
counts of injected faults need only a few frames, and state timeouts that are not the subject
are generous (a loaded machine stalls threads; bench_control measures round trips and jitter).
"""

from __future__ import annotations

import gc
import json
import logging
import math
import re

import can
import numpy as np
import pytest

from robot_app.calibration import load_calibration
from robot_app.control import ControlLoop
from robot_app.hal.base import BackendState
from robot_app.hal.can import frames
from robot_app.hal.can.driver import COUNTER_NAMES
from robot_app.hal.can.faults import FAULT_KINDS, FaultSpec
from robot_app.hal.can.simulated import SIM_STATE_TIMEOUT_FLOOR_S, simulated_can_arm
from robot_app.hal.mujoco import MujocoBackend
from robot_app.hil import SwayPolicy, run_hil_session
from robot_app.kinematics import ArmKinematics
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import load_task
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS
from support.waiting import wait_until

pytestmark = pytest.mark.timeout(30)

TASK = load_task("reach")
CALIBRATIONS = ("sim", "pr2_left_arm.example")
GENEROUS_STATE_TIMEOUT_S = 1.0  # s; where staleness is not the subject, a stall is not a fault


def control_loop(backend, paced=True):
    limits = SafetyLimits.from_task(TASK, backend.calibration)
    return ControlLoop(backend, ArmKinematics.from_task(TASK), SafetyLayer(limits),
                       rate_hz=TASK.control.rate_hz, paced=paced)


def sway_policy():
    return SwayPolicy(TASK, np.full(N_JOINTS, 0.1), half_period_ticks=5)


def quantized_sinusoids(cal, periods=30):
    """(periods, 7) joint N·m: a smooth sinusoid per joint, well inside the reach limits, each
    value a whole number of motor command steps so the command quantization is exact."""
    amplitude = np.array([2.0, 2.0, 0.6, 0.6, 0.05, 0.1, 0.05])  # N·m; light joints move fast
    frequency = np.array([0.5, 0.4, 0.6, 0.7, 0.8, 0.9, 1.0])  # Hz
    t = np.arange(periods)[:, None] * TASK.control_period_s
    joint = amplitude * np.sin(2 * np.pi * frequency * t + np.arange(N_JOINTS))
    steps = np.round(cal.joint_to_motor_torque(joint) / frames.COMMAND_TORQUE_STEP)
    return cal.motor_to_joint_torque(steps * frames.COMMAND_TORQUE_STEP)


# -- equivalence -------------------------------------------------------------------------------
@pytest.mark.parametrize("calibration_name", CALIBRATIONS)
def test_the_same_torques_give_the_same_trajectory_in_mujoco_and_over_can_in_lockstep(calibration_name):
    cal = load_calibration(calibration_name)
    gear = cal.gear_ratios
    torques = quantized_sinusoids(cal)
    assert np.all(np.abs(torques) <= TASK.torque_limits) and np.abs(torques).max(axis=0).min() > 0
    direct = MujocoBackend(TASK, pacing="fast")
    direct.connect()
    direct.activate()
    with simulated_can_arm(TASK, cal, mode="lockstep",
                           state_timeout_s=GENEROUS_STATE_TIMEOUT_S) as (backend, node):
        assert backend.calibration.node_ids == cal.node_ids  # a real-arm calibration, simulated
        backend.activate()
        safety_direct = SafetyLayer(SafetyLimits.from_task(TASK, cal))
        safety_can = SafetyLayer(SafetyLimits.from_task(TASK, cal))
        state_can, state_direct = backend.read(), direct.read()
        for tau in torques:
            command_direct = safety_direct.filter(tau, state_direct)
            command_can = safety_can.filter(tau, state_can)
            assert command_direct.stages == () and command_can.stages == ()  # sent unchanged
            direct.write(command_direct)
            backend.write(command_can)
            # the CAN read first: it waits for the drives' answer, which a loaded machine can
            # delay beyond the safety layer's state age limit, and the direct state is read
            # after it, so neither state is old when its command is built
            state_can, state_direct = backend.read(), direct.read()
            assert state_can.ok, state_can.faults
            # Rounding to the DBC's state steps (half a motor step each) is the only difference.
            position_error = np.abs(state_can.q - state_direct.q)
            velocity_error = np.abs(state_can.qd - state_direct.qd)
            assert np.all(position_error <= frames.STATE_POSITION_STEP / 2 / gear + 1e-12)
            assert np.all(velocity_error <= frames.STATE_VELOCITY_STEP / 2 / gear + 1e-12)
        assert np.all(np.abs(state_direct.q - TASK.initial_q) > 0.05)  # the arm really moved
        np.testing.assert_array_equal(node.q, direct.sim.q)  # the same physics, bit for bit
        assert node.counters["steps"] == len(torques) and backend.counters["saturated"] == 0
    direct.disconnect()


def test_a_simulated_arm_keeps_the_calibration_but_moves_its_bus_and_shuts_every_bus_down(caplog):
    real = load_calibration("pr2_left_arm.example")
    with caplog.at_level(logging.WARNING, logger="can"):
        with simulated_can_arm(TASK, "pr2_left_arm.example", inject="drop=0.5") as arm:
            cal = arm.backend.calibration
            assert (cal.bus.interface, cal.bus.channel) == ("virtual", arm.channel)
            assert cal.bus.state_timeout_s == SIM_STATE_TIMEOUT_FLOOR_S > real.bus.state_timeout_s
            assert cal.node_ids == real.node_ids
            np.testing.assert_array_equal(cal.directions, real.directions)
            np.testing.assert_array_equal(cal.gear_ratios, real.gear_ratios)
            assert arm.node.calibration is cal and arm.backend.receiving
            wait_until(lambda: arm.injected["drop"] > 0, what="frames dropped by the injector")
        backend, node = arm
        assert backend.state == BackendState.DISCONNECTED and not backend.receiving
        assert node.counters["states_sent"] > 0
        del arm, backend, node
        gc.collect()
    assert not [r for r in caplog.records if "not properly shut down" in r.getMessage()]


# -- fault injection -------------------------------------------------------------------------------
def test_dropped_state_frames_are_counted_close_to_what_was_injected_and_the_loop_runs_on():
    report = run_hil_session(seconds=2.0, inject="drop=0.1")
    injected, dropped = report["injected"]["drop"], report["driver"]["dropped"]
    assert report["error"] is None and report["ticks"] > 0  # ran to the end, no ControlLoopError
    assert injected > 2 * N_JOINTS  # enough for the lower bound below to mean something
    # Every drop is a seq gap, except a joint's trailing drops that no later frame reveals.
    assert injected - 2 * N_JOINTS <= dropped <= injected


def test_corrupted_payloads_are_refused_as_malformed_or_flagged_and_never_crash_the_loop():
    report = run_hil_session(seconds=2.0, inject="corrupt=0.05")
    driver = report["driver"]
    assert report["error"] is None and report["ticks"] > 0
    assert report["injected"]["corrupt"] > 5  # half of them truncated (FaultInjectingBus)
    assert 0 < driver["malformed"] <= report["injected"]["corrupt"]  # truncated ones at least
    assert driver["rx_errors"] == 0  # refused, not crashed on
    # A random payload that still decodes carries random fault bits and seq: if it faulted the
    # arm, nothing but zero torque followed.
    assert report["nonzero_after_fault"] == 0


def test_states_delayed_beyond_the_state_timeout_go_stale_latch_safety_and_zero_the_torque():
    report = run_hil_session(seconds=1.5, inject="delay=1.0,delay_s=0.3", fault_onset_s=0.5)
    assert report["error"] is None and report["injected"]["delay"] > 0
    assert report["safety"]["faulted"] and "s old (limit" in report["safety"]["reason"]
    assert report["backend"]["state"] == "FAULT"
    assert report["driver"]["late"] >= 1  # the delayed frames resumed after the gap
    assert report["zero_torque_ticks"] > 0 and report["nonzero_after_fault"] == 0
    assert report["applied_torques_at_end_nm"] == [0.0] * N_JOINTS


def test_duplicated_and_reordered_states_are_counted_and_the_loop_keeps_running():
    # reorder swaps a drive's state frame with that drive's next one (10 ms later at 100 Hz),
    # so the older sequence number arrives second: out of order, but never stale.
    report = run_hil_session(seconds=2.0, inject="duplicate=0.05,reorder=0.05",
                             state_timeout_s=GENEROUS_STATE_TIMEOUT_S)
    injected, driver = report["injected"], report["driver"]
    assert report["error"] is None and report["ticks"] > 0
    assert min(injected["duplicate"], injected["reorder"]) > 0
    assert injected["duplicate"] - 2 <= driver["duplicate"] <= injected["duplicate"]
    assert 0 < driver["out_of_order"] <= injected["reorder"]
    assert driver["malformed"] == 0
    assert not report["safety"]["faulted"]  # reordering within the timeout is not a fault


def test_a_silenced_joint_is_named_within_the_state_timeout_and_the_drives_get_zero_torque():
    joint = "l_wrist_flex_joint"
    # a timeout generous enough for the other joints to stay fresh whatever the machine's load
    with simulated_can_arm(TASK, inject=FaultSpec(silence=joint), faults_active=False,
                           state_timeout_s=0.5) as arm:
        backend, node = arm
        timeout = backend.calibration.bus.state_timeout_s
        loop, policy = control_loop(backend), sway_policy()
        loop.start()
        for _ in range(5):
            loop.tick(policy)
        assert np.any(node.applied_torques != 0) and backend.state == BackendState.ACTIVE
        arm.start_faults()
        # tick on meanwhile (paced): the commands keep the drives' watchdog fed
        state = wait_until(lambda: (r := loop.tick(policy)).state.faults and r.state,
                           what="the silenced joint to be flagged")
        assert [f.split(":")[0] for f in state.faults] == [joint]
        # flagged by its age against the limit, once past it (rounded to the ms in the message;
        # how soon after the limit is a latency of the loaded machine, which no test asserts)
        assert float(re.search(r"state ([0-9.]+) s old", state.faults[0]).group(1)) >= timeout
        assert f"(limit {timeout:g} s)" in state.faults[0]
        assert backend.state == BackendState.FAULT and joint in backend.fault_reason
        for _ in range(3):
            record = loop.tick(policy)  # never raises
            assert not np.any(record.command.torques)
        assert loop.safety.faulted and joint in loop.safety.reason
        wait_until(lambda: not np.any(node.applied_torques), what="the drives at zero torque")
        assert arm.injected["silence"] > 0 and loop.skipped_writes >= 3


def test_stopping_the_drives_mid_run_makes_every_joint_stale_and_safety_stops_the_arm():
    with simulated_can_arm(TASK) as (backend, node):
        loop, policy = control_loop(backend), sway_policy()
        loop.start()
        for _ in range(3):
            loop.tick(policy)
        node.stop()  # the drives fall silent
        records = [loop.tick(policy) for _ in range(5)]  # 0.5 s; never raises
        stale = records[-1].state.faults
        assert [f.split(":")[0] for f in stale] == list(ARM_JOINT_NAMES)
        assert all("s old (limit" in f for f in stale)
        assert backend.state == BackendState.FAULT and loop.safety.faulted
        assert not np.any(records[-1].command.torques) and not records[-1].command.enable
        assert loop.skipped_writes >= 1


# -- the safety layer guards the bus -----------------------------------------------------------------
@pytest.mark.parametrize("calibration_name", CALIBRATIONS)
def test_wild_policy_torques_reach_the_drives_only_within_the_limits_and_the_rate_limit(calibration_name):
    huge = [np.full(N_JOINTS, 1e6), np.full(N_JOINTS, -1e300), np.full(N_JOINTS, 1e300),
            np.array([1e300, -1e300, 5e3, -5e3, 1e9, -1e9, 1e300]), np.full(N_JOINTS, -1e9)]
    wild = huge * 2 + [np.full(N_JOINTS, np.nan), np.full(N_JOINTS, 1e300), np.full(N_JOINTS, -1e6)]
    with simulated_can_arm(TASK, calibration_name, mode="lockstep",
                           state_timeout_s=GENEROUS_STATE_TIMEOUT_S) as arm:
        backend, node = arm
        cal = backend.calibration
        sniffer = can.Bus(interface="virtual", channel=arm.channel, receive_own_messages=False)
        try:
            loop = control_loop(backend, paced=False)
            limits = loop.safety.limits
            tolerance = cal.gear_ratios * frames.COMMAND_TORQUE_STEP / 2 + 1e-9  # N·m
            loop.start()
            before = node.applied_torques
            for tau in wild:
                command = loop.tick(lambda observation, tau=tau: tau).command
                applied = node.applied_torques
                assert np.all(np.abs(applied) <= limits.torque_limit_nm + tolerance)
                if command.enable:  # forced zero (fault) is sent at once, by design
                    assert np.all(np.abs(applied - before) <= limits.max_step_nm + 2 * tolerance)
                before = applied
            assert loop.safety.faulted and "not finite" in loop.safety.reason  # the NaN
            np.testing.assert_array_equal(node.applied_torques, np.zeros(N_JOINTS))
            assert loop.safety.counters["clamp"] > 0 and loop.safety.counters["rate_limit"] > 0
            assert backend.counters["saturated"] == 0  # nothing even reached the DBC's range
            received = []  # every JointCommand sent so far is already queued on the sniffer
            while (msg := sniffer.recv(timeout=0)) is not None:  # heartbeats never stop: no wait
                frame = frames.decode_message(msg)
                if frame is not None and frame.name == frames.JOINT_COMMAND:
                    j = cal.node_ids.index(frame.node_id)
                    motor = frame.signals["torque"]
                    received.append((j, cal.directions[j] * cal.gear_ratios[j] * motor))
            assert len(received) >= N_JOINTS * len(wild)
            assert all(abs(tau) <= limits.torque_limit_nm[j] + tolerance[j] for j, tau in received)
        finally:
            sniffer.shutdown()


# -- the session report ------------------------------------------------------------------------------
def test_a_hil_session_reports_ticks_round_trips_counters_and_finite_timing():
    report = run_hil_session("reach", seconds=1.5)
    json.dumps(report, allow_nan=False)  # JSON-serialisable as it is
    assert {"ticks", "robot_seconds", "timing", "round_trip_ms", "state_latency_ms", "driver",
            "injected", "safety", "zero_torque_ticks", "error"} <= set(report)
    assert report["error"] is None and report["ticks"] > 0 and report["robot_seconds"] > 0
    timing = report["timing"]
    assert timing["ticks"] == report["ticks"] and timing["overruns"] >= 0
    for key in ("period_ms_median", "jitter_ms_median", "jitter_ms_p99", "jitter_ms_max"):
        assert math.isfinite(timing[key]) and timing[key] >= 0
    assert timing["jitter_ms_max"] >= timing["jitter_ms_p99"] >= timing["jitter_ms_median"]
    trip = report["round_trip_ms"]
    assert 0 < trip["answered"] <= trip["writes"]
    assert all(math.isfinite(trip[k]) for k in ("median", "p99", "max"))
    assert trip["max"] >= trip["p99"] >= trip["median"] > 0
    latency = report["state_latency_ms"]
    assert all(math.isfinite(latency[k]) for k in ("median", "p99", "max"))
    assert latency["max"] >= latency["p99"] >= latency["median"] >= 0
    assert set(report["driver"]) == set(COUNTER_NAMES) and report["driver"]["states_received"] > 0
    assert report["injected"] == dict.fromkeys(FAULT_KINDS, 0)
    assert {"faulted", "reason", "zeroed", "commands"} <= set(report["safety"])
    assert report["safety"]["commands"] == report["ticks"]


# -- the E-STOP on the wire (issue 14: request -> first zero-torque frame <= one period) --------
@pytest.mark.parametrize("request_at, channel", [("policy", "signals"), ("between", "flag")])
def test_an_estop_request_makes_the_next_command_set_on_the_bus_zero_torque(request_at, channel):
    from robot_app.hil import estop_latency

    report = estop_latency(trials=2, request=request_at, channel=channel)
    for trial in report["trials"]:
        # counted in frames and ticks: not one non-zero command set reached the bus after the
        # request; a request during a tick zeroes that tick's command, one between two ticks
        # the next one
        assert trial["nonzero_sets_after_request"] == 0, trial
        assert trial["ticks_begun_after_request"] == (0 if request_at == "policy" else 1)
        assert trial["latency_ms"] >= 0


def test_an_estop_at_any_instant_reaches_the_bus_within_one_control_tick():
    from robot_app.hil import estop_latency

    report = estop_latency(trials=3, request="timer", seed=3)
    # at most the command already past its guard when the request came is sent non-zero, and
    # the next tick's is zero: within one control period (bench_control.py measures it in ms)
    assert report["nonzero_sets_after_request"] <= 1
    assert report["ticks_begun_after_request"] <= 1
    assert report["period_ms"] == pytest.approx(TASK.control_period_s * 1e3)
