"""The CAN backend against simulated drives, over python-can's real `virtual` bus.

Node and driver run in this process (the virtual interface does not cross processes), each
on its own bus instance of a channel unique to the test. Waits poll with a deadline.
"""

from __future__ import annotations

import contextlib
import itertools
import re
import threading
import time

import can
import numpy as np
import pytest

from robot_app.calibration import load_calibration
from robot_app.errors import BackendFault, BackendStateError
from robot_app.hal.base import BackendState
from robot_app.hal.can import CanBackend, frames
from robot_app.hal.can.frames import ArmCommand, DriveFault, MalformedFrame
from robot_app.hal.can.sim_node import SimMotorNode, run_sim_node
from robot_app.paths import calibration_dir
from robot_app.robot.sim import ArmSim
from robot_app.tasks import load_task
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS, seal_command
from support.waiting import wait_until

TASK = load_task("reach")
_channels = itertools.count()


# -- helpers ---------------------------------------------------------------------------------
def calibration(name: str, channel: str, **bus):
    """Calibration `name` on the test's virtual channel. The state timeout defaults to 1 s: the
    shipped 10-50 ms suit a real bus, but a loaded test machine can stall a thread longer, and
    a lockstep read waits up to it for the drives' answer. Tests of staleness set their own."""
    cal = load_calibration(name)
    update = {"interface": "virtual", "channel": channel, "state_timeout_s": 1.0, **bus}
    return cal.model_copy(update={"bus": cal.bus.model_copy(update=update)})


@pytest.fixture
def channel(request):
    return f"test_can_{request.node.name}_{next(_channels)}"


@pytest.fixture
def buses(channel):
    """buses() opens one more bus instance on the test's channel; all are shut down after."""
    opened = []

    def open_bus():
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        opened.append(bus)
        return bus

    yield open_bus
    for bus in opened:
        bus.shutdown()


@pytest.fixture
def rig(buses):
    """rig(cal, mode, **node_kw) -> (node, backend): a started node and a connected backend."""
    stack = contextlib.ExitStack()

    def make(cal, mode, sync_states=None, **node_kw):
        node = stack.enter_context(SimMotorNode(TASK, cal, buses(), mode=mode, **node_kw))
        backend = CanBackend(cal, buses(), sync_states=(mode == "lockstep") if sync_states is None
                             else sync_states)
        stack.callback(backend.disconnect)
        backend.connect()
        return node, backend

    with stack:
        yield make


def command(torques, enable=True):
    return seal_command(np.asarray(torques, dtype=float), enable=enable)


def fresh_read(backend, timeout=10.0):
    return wait_until(lambda: (r := backend.read()).ok and r, timeout, "a read without faults")


def sniff(bus, name, count, timeout=10.0):
    """The first `count` decoded frames of message `name` seen on `bus`."""
    seen, deadline = [], time.monotonic() + timeout
    while len(seen) < count and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.05)
        frame = msg and frames.decode_message(msg)
        if frame and frame.name == name:
            seen.append(frame)
    assert len(seen) == count, f"saw {len(seen)} of {count} {name} frames"
    return seen


# -- the protocol ------------------------------------------------------------------------------
def test_the_dbc_defines_the_four_messages_as_classic_little_endian_frames_with_units():
    db = frames.DATABASE
    layout = {m.name: (m.frame_id, m.length) for m in db.messages}
    assert layout == {"JointCommand": (0x200, 4), "JointState": (0x280, 8),
                      "ArmControl": (0x010, 1), "Heartbeat": (0x011, 1)}
    assert all(s.byte_order == "little_endian" for m in db.messages for s in m.signals)
    assert not any(m.is_extended_frame or m.is_fd for m in db.messages)
    units = {(m.name, s.name): s.unit for m in db.messages for s in m.signals if s.unit}
    assert units == {("JointCommand", "torque"): "Nm", ("JointState", "position"): "rad",
                     ("JointState", "velocity"): "rad/s", ("JointState", "torque"): "Nm"}
    assert frames.signal_range("JointState", "position") == (-838.8608, 838.8607)
    assert (frames.COMMAND_TORQUE_STEP, frames.STATE_POSITION_STEP, frames.STATE_VELOCITY_STEP,
            frames.STATE_TORQUE_STEP) == (0.001, 1e-4, 0.01, 0.001)
    assert dict(db.get_message_by_name("ArmControl").get_signal_by_name("command").choices) == {
        c.value: c.name.lower() for c in ArmCommand}


def test_every_message_round_trips_through_cantools_within_one_quantization_step():
    rng = np.random.default_rng(0)
    for message in frames.DATABASE.messages:
        for _ in range(200):
            values = {}
            for sig in message.signals:
                low, high = frames.signal_range(message.name, sig.name)
                values[sig.name] = rng.uniform(low, high) if sig.scale != 1 else int(rng.integers(low, high + 1))
            node = 0x17 if message.name in ("JointCommand", "JointState") else 0
            encoded = frames.encode(message.name, values, node)
            decoded = frames.decode(encoded.arbitration_id, encoded.data)
            assert (decoded.name, decoded.node_id, encoded.saturated) == (message.name, node, ())
            for sig in message.signals:
                assert abs(decoded.signals[sig.name] - values[sig.name]) <= sig.scale / 2 + 1e-9


def test_values_beyond_a_signal_range_are_clamped_and_reported_never_wrapped():
    high = frames.joint_command(1, 40.0, seq=7, enable=True)
    low = frames.joint_state(1, position=-1e4, velocity=500.0, torque=-33.0, seq=3, faults=0)
    assert high.saturated == ("torque",)
    assert set(low.saturated) == {"position", "velocity", "torque"}
    assert frames.decode(high.arbitration_id, high.data).signals["torque"] == pytest.approx(32.767)
    state = frames.decode(low.arbitration_id, low.data).signals
    assert (state["position"], state["velocity"], state["torque"]) == pytest.approx((-838.8608, 327.67, -32.768))


def test_a_frame_in_our_id_range_that_is_not_valid_raises_malformed_frame_and_others_are_not_ours():
    good = frames.joint_state(5, 1.0, 0.0, 0.0, 0, 0)
    for arbitration_id, data in [(good.arbitration_id, good.data[:5]),  # wrong length
                                 (frames.JOINT_STATE_BASE_ID, good.data),  # no node id
                                 (frames.ARM_CONTROL_ID, b"\xff")]:  # not in the VAL_ table
        with pytest.raises(MalformedFrame):
            frames.decode(arbitration_id, data)
    with pytest.raises(MalformedFrame):
        frames.decode(good.arbitration_id, good.data, is_remote_frame=True)
    assert frames.decode(0x123, b"\x00") is None
    assert frames.decode(good.arbitration_id, good.data, is_extended_id=True) is None


# -- driver lifecycle --------------------------------------------------------------------------
def test_write_is_refused_before_activate_and_read_before_any_state_flags_every_joint(channel, buses):
    backend = CanBackend(calibration("sim", channel), buses())
    with pytest.raises(BackendStateError, match="connect"):
        backend.read()
    backend.connect()
    try:
        with pytest.raises(BackendStateError, match="activate"):
            backend.write(command(np.zeros(N_JOINTS)))
        reading = backend.read()
        assert len(reading.faults) == N_JOINTS
        assert all(f.startswith(f"{n}: no state received yet") for n, f in zip(ARM_JOINT_NAMES, reading.faults))
        assert np.isnan(reading.q).all()
        assert backend.counters["commands_sent"] == 0
        cal = backend.calibration  # one drive speaks: the six others are still missing
        buses().send(frames.joint_state(cal.node_ids[0], 0.25, 0.0, 0.0, 0, 0).to_can())
        partial = wait_until(lambda: len((r := backend.read()).faults) == N_JOINTS - 1 and r,
                             what="the first joint's state")
        assert partial.q[0] == pytest.approx(0.25) and np.isnan(partial.q[1:]).all()
        assert [f.split(":")[0] for f in partial.faults] == list(ARM_JOINT_NAMES[1:])
    finally:
        backend.disconnect()
    assert backend.state == BackendState.DISCONNECTED


def test_activate_without_drives_answering_fails_with_a_fault_naming_the_joints(channel, buses):
    backend = CanBackend(calibration("sim", channel), buses(), ready_timeout_s=0.1)
    backend.connect()
    try:
        with pytest.raises(BackendFault, match="drives not ready.*l_wrist_roll_joint: no state received"):
            backend.activate()
        assert backend.state == BackendState.FAULT
    finally:
        backend.disconnect()


# -- lockstep ----------------------------------------------------------------------------------
def test_a_lockstep_write_moves_the_sim_arm_and_the_next_read_shows_it(channel, rig):
    node, backend = rig(calibration("sim", channel), "lockstep")
    backend.activate()
    before = backend.read()
    assert before.ok
    np.testing.assert_allclose(before.q, TASK.initial_q, atol=frames.STATE_POSITION_STEP)
    torques = np.array([3.0, -2.0, 1.5, 1.0, 0.5, -0.4, 0.3])
    backend.write(command(torques))
    after = backend.read()
    assert after.ok, after.faults
    assert node.counters["steps"] == 1
    assert np.all(np.abs(after.q - before.q) > 1e-4)  # every joint moved
    np.testing.assert_allclose(after.q, node.q, atol=frames.STATE_POSITION_STEP)
    np.testing.assert_allclose(after.tau, torques, atol=frames.COMMAND_TORQUE_STEP + frames.STATE_TORQUE_STEP)
    assert backend.counters["commands_sent"] == N_JOINTS and backend.counters["dropped"] == 0


def test_joint_units_round_trip_through_node_and_driver_with_directions_and_gear_ratios(channel, rig, buses):
    cal = calibration("pr2_left_arm.example", channel)
    assert set(cal.directions) == {-1.0, 1.0} and cal.gear_ratios.min() > 30
    node, backend = rig(cal, "lockstep")
    backend.activate()
    sniffer = buses()  # from here on: the frames that follow the teleport
    q = np.array([0.5, 0.3, -0.8, -1.2, 1.0, -0.6, 0.4])
    qd = np.array([0.2, -0.1, 0.3, -0.2, 0.5, -0.4, 0.1])
    node.reset(q, qd)
    states = {f.node_id: f.signals for f in sniff(sniffer, "JointState", N_JOINTS)}
    wire = np.array([states[n]["position"] for n in cal.node_ids])  # what the drives put on the bus
    np.testing.assert_allclose(wire, cal.joint_to_motor_position(q), atol=frames.STATE_POSITION_STEP)
    reading = wait_until(lambda: (r := backend.read()).ok and np.allclose(r.q, q, atol=1e-3) and r,
                         what="the teleported state")
    g = cal.gear_ratios
    assert np.all(np.abs(reading.q - q) <= frames.STATE_POSITION_STEP / 2 / g + 1e-12)
    assert np.all(np.abs(reading.qd - qd) <= frames.STATE_VELOCITY_STEP / 2 / g + 1e-12)
    torques = np.array([2.0, -2.0, 1.5, -1.0, 0.5, -0.3, 0.2])
    backend.write(command(torques))
    sent = {f.node_id: f.signals["torque"] for f in sniff(sniffer, "JointCommand", N_JOINTS)}
    np.testing.assert_allclose([sent[n] for n in cal.node_ids], cal.joint_to_motor_torque(torques),
                               atol=frames.COMMAND_TORQUE_STEP / 2)
    measured = backend.read()
    assert measured.ok, measured.faults
    # Two quantizations (command, then state), each at most half a motor step, times the gear.
    assert np.all(np.abs(measured.tau - torques) <= (frames.COMMAND_TORQUE_STEP + frames.STATE_TORQUE_STEP) / 2 * g + 1e-9)


def test_a_lockstep_step_over_can_lands_where_mujoco_lands_with_the_same_torques(channel, rig):
    cal = calibration("pr2_left_arm.example", channel)
    node, backend = rig(cal, "lockstep")
    backend.activate()
    q0 = TASK.initial_q
    torques = np.array([2.0, -1.5, 1.0, 1.2, -0.5, 0.4, -0.2])
    direct = ArmSim(TASK)
    direct.reset(q0)
    for _ in range(5):
        backend.write(command(torques))
        reading = backend.read()
        assert reading.ok, reading.faults
        # The drives receive the torque quantized to the command step, motor side.
        step = frames.COMMAND_TORQUE_STEP
        direct.step(cal.motor_to_joint_torque(np.round(cal.joint_to_motor_torque(torques) / step) * step))
        np.testing.assert_allclose(reading.q, direct.q, atol=frames.STATE_POSITION_STEP / 2 / cal.gear_ratios.min() + 1e-12)
        np.testing.assert_array_equal(node.q, direct.q)  # the same physics, bit for bit
    assert node.counters["steps"] == 5 and node.counters["saturated"] == 0


def test_a_command_beyond_the_dbc_range_is_clamped_counted_and_the_drive_reports_its_limit(channel, rig):
    cal = calibration("sim", channel)  # gear ratio 1: 40 N·m joint = 40 motor N·m > 32.767
    node, backend = rig(cal, "lockstep")
    backend.activate()
    backend.write(command([40.0, 0, 0, 0, 0, 0, 0]))
    assert backend.counters["saturated"] == 1
    reading = backend.read()
    limit = cal.torque_limits[0]
    assert reading.tau[0] == pytest.approx(limit, abs=frames.STATE_TORQUE_STEP)  # clamped, not wrapped negative
    assert node.drive_faults()["l_shoulder_pan_joint"] == DriveFault.LIMIT
    assert reading.faults == ("l_shoulder_pan_joint: drive fault 0x2 (torque limit/overcurrent)",)
    assert backend.state == BackendState.FAULT


# -- realtime ----------------------------------------------------------------------------------
def test_the_node_watchdog_zeroes_torque_and_sets_bit0_when_commands_stop(channel, rig):
    cal = calibration("sim", channel)
    node, backend = rig(cal, "realtime", watchdog_s=0.2)
    backend.activate()
    torques = np.full(N_JOINTS, 0.5)
    last_command = time.monotonic()
    backend.write(command(torques))
    wait_until(lambda: np.allclose(node.applied_torques, torques), what="the torque to be applied")
    wait_until(lambda: all(DriveFault.WATCHDOG in f for f in node.drive_faults().values()),
               what="the watchdog to trip")
    assert time.monotonic() - last_command >= 0.2  # not before its time (how soon after: a latency)
    np.testing.assert_array_equal(node.applied_torques, np.zeros(N_JOINTS))
    reading = wait_until(lambda: (r := backend.read()).faults and "watchdog" in r.faults[0] and r)
    assert reading.faults[0].startswith("l_shoulder_pan_joint: drive fault 0x9 (watchdog tripped")
    assert backend.state == BackendState.FAULT
    wait_until(lambda: np.all(np.abs(backend.read().tau) < 1e-9), what="zero measured torque")


def test_an_estop_broadcast_makes_the_node_zero_torque_and_report_bit2_until_reactivated(channel, rig):
    cal = calibration("sim", channel)
    node, backend = rig(cal, "realtime")
    backend.activate()
    torques = np.full(N_JOINTS, 1.0)
    backend.write(command(torques))
    wait_until(lambda: np.allclose(node.applied_torques, torques), what="the torque to be applied")
    backend.estop()
    assert backend.state == BackendState.FAULT  # the host knows at once
    wait_until(lambda: all(DriveFault.ESTOP in f for f in node.drive_faults().values()), what="bit2")
    np.testing.assert_array_equal(node.applied_torques, np.zeros(N_JOINTS))
    # the 7 drives' states arrive one frame at a time: wait for all of them
    reading = wait_until(lambda: len((r := backend.read()).faults) == N_JOINTS and r,
                         what="every drive to report the e-stop")
    assert all("e-stop" in f for f in reading.faults)
    backend.deactivate()
    backend.activate()  # the operator's explicit re-enable clears the latched e-stop
    assert fresh_read(backend).ok and backend.state == BackendState.ACTIVE


def test_malformed_frames_on_the_bus_are_counted_and_do_not_crash_the_driver(channel, rig, buses):
    node, backend = rig(calibration("sim", channel), "realtime")
    fresh_read(backend)
    state_id = frames.JOINT_STATE_BASE_ID + 1
    injector = buses()
    bad = [can.Message(arbitration_id=state_id, data=b"\x13\x37\xbe\xef\x00", is_extended_id=False),
           can.Message(arbitration_id=state_id, data=b"", is_extended_id=False),
           can.Message(arbitration_id=frames.JOINT_STATE_BASE_ID + 0x50, data=bytes(8), is_extended_id=False),
           can.Message(arbitration_id=frames.JOINT_STATE_BASE_ID, data=bytes(8), is_extended_id=False),
           can.Message(arbitration_id=state_id, is_remote_frame=True, dlc=8, is_extended_id=False),
           can.Message(arbitration_id=frames.ARM_CONTROL_ID, data=b"\xff", is_extended_id=False)]
    not_ours = [can.Message(arbitration_id=state_id, data=bytes(8), is_extended_id=True),
                can.Message(arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False)]
    received = backend.counters["frames_received"]
    for msg in bad + not_ours:
        injector.send(msg)
    wait_until(lambda: backend.counters["malformed"] == len(bad), what="6 malformed frames counted")
    # The drives survive them too; a state of an unknown drive is not theirs to judge.
    wait_until(lambda: node.counters["malformed"] == len(bad) - 1, what="the drives to count them")
    assert backend.counters["ignored"] >= len(not_ours) and backend.counters["rx_errors"] == 0
    assert "0x010" in backend.last_malformed  # the newest: ArmControl 0xFF
    assert backend.receiving
    wait_until(lambda: backend.counters["frames_received"] > received + len(bad) + 2 * N_JOINTS,
               what="states to keep arriving")
    assert fresh_read(backend).ok


def test_a_stale_joint_shows_up_in_read_faults_within_state_timeout_and_faults_the_active_backend(channel, rig):
    timeout = 0.1
    node, backend = rig(calibration("sim", channel, state_timeout_s=timeout), "realtime")
    backend.activate()
    backend.write(command(np.zeros(N_JOINTS)))
    assert fresh_read(backend).ok
    node.stop()  # the drives fall silent
    first = wait_until(lambda: (r := backend.read()).faults and r, what="a stale-state fault")
    assert all(f"s old (limit {timeout:g} s)" in f for f in first.faults)
    # flagged by its age, once past the limit (the message rounds it to the ms; how soon after
    # the limit is a latency, not asserted)
    assert all(float(re.search(r"state ([0-9.]+) s old", f).group(1)) >= timeout
               for f in first.faults)
    assert backend.state == BackendState.FAULT and "s old (limit" in backend.fault_reason
    # The 7 states left within microseconds of each other; soon every joint is named.
    everyone = wait_until(lambda: len((r := backend.read()).faults) == N_JOINTS and r,
                          what="all 7 joints stale")
    assert [f.split(":")[0] for f in everyone.faults] == list(ARM_JOINT_NAMES)
    with pytest.raises(BackendFault):
        backend.write(command(np.zeros(N_JOINTS)))


def test_the_heartbeat_beats_every_period_while_the_control_loop_reads_and_stops_when_it_hangs(
        channel, rig):
    """The heartbeat proves the control loop is alive, not only the receive thread: it is sent
    while read()/write() run, withheld once they stop for half the drives' watchdog."""
    period = 0.05
    cal = calibration("sim", channel, heartbeat_period_s=period)
    node, backend = rig(cal, "lockstep")
    start = time.monotonic()
    wait_until(lambda: backend.read() and node.counters["heartbeats_received"] >= 4,
               what="4 heartbeats while the loop reads")
    assert time.monotonic() - start >= 3 * period * 0.9  # periodic, not a burst
    # The loop hangs (no read, no write): the heartbeat stops, so real drives would trip.
    wait_until(lambda: backend.counters["heartbeats_withheld"] >= 2,
               timeout_s=10 + cal.bus.drive_watchdog_s, what="heartbeats withheld")
    count = node.counters["heartbeats_received"]
    withheld = backend.counters["heartbeats_withheld"]
    wait_until(lambda: backend.counters["heartbeats_withheld"] >= withheld + 2,
               what="more periods without the loop")
    assert node.counters["heartbeats_received"] == count
    backend.read()  # the loop is back: so is the heartbeat
    wait_until(lambda: backend.read() and node.counters["heartbeats_received"] > count,
               what="the heartbeat to resume")
    backend.disconnect()
    count = node.counters["heartbeats_received"]
    time.sleep(2 * period)
    assert node.counters["heartbeats_received"] == count


# -- driver bookkeeping, with a scripted drive ---------------------------------------------------
def send_states(bus, cal, seqs_of_first_joint, positions):
    """Joint 0 sends states with the given seqs and positions; the others one state each."""
    for seq, position in zip(seqs_of_first_joint, positions):
        bus.send(frames.joint_state(cal.node_ids[0], position, 0.0, 0.0, seq, 0).to_can())
    for node in cal.node_ids[1:]:
        bus.send(frames.joint_state(node, 0.0, 0.0, 0.0, 0, 0).to_can())


def test_dropped_duplicate_and_out_of_order_states_are_counted_and_the_newest_value_kept(channel, buses):
    cal = calibration("sim", channel, state_timeout_s=2.0)
    backend = CanBackend(cal, buses())
    backend.connect()
    try:
        send_states(buses(), cal, [0, 1, 3, 2, 3], [0.1, 0.2, 0.4, 0.3, 0.5])
        wait_until(lambda: backend.counters["frames_received"] == 5 + N_JOINTS - 1, what="all frames")
        counts = backend.counters
        assert (counts["dropped"], counts["out_of_order"], counts["duplicate"]) == (1, 1, 1)
        assert backend.dropped_by_joint["l_shoulder_pan_joint"] == 1
        assert counts["states_received"] == 3 + N_JOINTS - 1
        assert backend.read().q[0] == pytest.approx(0.4)  # seq 3, not the older seq 2
    finally:
        backend.disconnect()


def test_a_state_arriving_after_a_gap_longer_than_state_timeout_is_counted_late(channel, buses):
    cal = calibration("sim", channel, state_timeout_s=0.03)
    backend = CanBackend(cal, buses())
    backend.connect()
    drive = buses()
    try:
        send_states(drive, cal, [0], [0.1])
        wait_until(lambda: backend.counters["states_received"] == N_JOINTS, what="the first states")
        wait_until(lambda: backend.read().faults, what="the states to go stale")
        send_states(drive, cal, [1], [0.2])
        wait_until(lambda: backend.counters["states_received"] == 2 * N_JOINTS, what="the late states")
        assert backend.counters["late"] == N_JOINTS
        assert backend.read().q[0] == pytest.approx(0.2)
    finally:
        backend.disconnect()


def test_deactivate_zeroes_torque_disables_the_drives_and_never_raises(channel, rig, buses):
    node, backend = rig(calibration("sim", channel), "lockstep")
    backend.activate()
    backend.write(command(np.full(N_JOINTS, 2.0)))
    assert backend.read().ok  # sync read: the drives have taken the command
    assert np.allclose(node.applied_torques, 2.0)
    backend.deactivate()
    wait_until(lambda: all(DriveFault.DISABLED in f for f in node.drive_faults().values()),
               what="the drives to disable")
    np.testing.assert_array_equal(node.applied_torques, np.zeros(N_JOINTS))
    assert backend.read().ok  # disabled drives are the normal state while INACTIVE
    backend.activate()
    backend._bus.shutdown()  # the adapter vanishes
    backend.deactivate()  # still returns: zero torque and disable are best effort
    assert backend.state == BackendState.INACTIVE and backend.counters["send_errors"] > 0
    wait_until(lambda: any(f.startswith(f"CAN bus {channel}: receive failed") for f in backend.read().faults),
               what="read() to name the dead bus")


def test_run_sim_node_publishes_every_joint_state_on_the_calibration_bus(channel, buses, tmp_path):
    text = (calibration_dir() / "sim.toml").read_text(encoding="utf-8")
    path = tmp_path / "sim_test.toml"
    path.write_text(text.replace('channel = "robot_app_sim"', f'channel = "{channel}"'), encoding="utf-8")
    listener = buses()
    result = {}
    # 1 s at 100 Hz: the 3 rounds of states awaited need a tenth of it, however loaded the CPU
    thread = threading.Thread(target=lambda: result.update(run_sim_node("reach", str(path), seconds=1.0)))
    thread.start()
    try:
        nodes = {f.node_id for f in sniff(listener, "JointState", 3 * N_JOINTS)}
    finally:
        thread.join(timeout=5)
    assert nodes == set(load_calibration(path).node_ids)
    assert not thread.is_alive() and result["states_sent"] >= 3 * N_JOINTS
