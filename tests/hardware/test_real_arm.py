"""The real PR2 arm over its real CAN bus: connect -> read -> zero torque -> disconnect.

Opt-in (marker `hardware`): scripts/test.sh and a plain `pytest` deselect it; run it with the
arm powered and its bus up, from the repository root:

    ROBOT_APP_CALIBRATION=calibration/<your_robot_id>.toml .venv/bin/pytest -m hardware

Without ROBOT_APP_CALIBRATION it uses calibration/pr2_left_arm.example.toml (socketcan can0;
placeholder numbers: zero torque is safe with them, positions read through them are not
meaningful). With no bus or no drives there it FAILS with what to check; it never skips.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from robot_app.calibration import load_calibration
from robot_app.errors import BackendError
from robot_app.hal.base import BackendState
from robot_app.hal.can import CanBackend
from robot_app.paths import calibration_dir
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import load_task
from robot_app.types import N_JOINTS
from support.waiting import wait_until

pytestmark = [pytest.mark.hardware, pytest.mark.timeout(60)]

FIRST_STATE_TIMEOUT_S = 5.0  # s for every drive to report once after connect
ZERO_TORQUE_TOLERANCE = 0.05  # of each joint's torque limit: measurement noise of a zero command


def real_calibration():
    """The calibration named by ROBOT_APP_CALIBRATION (a path, or a name in calibration/), else
    the example file; refused if its bus is python-can's in-process `virtual` interface."""
    chosen = os.environ.get("ROBOT_APP_CALIBRATION") or str(
        calibration_dir() / "pr2_left_arm.example.toml")
    cal = load_calibration(Path(chosen) if chosen.endswith(".toml") else chosen)
    if cal.bus.interface == "virtual":
        pytest.fail(f"calibration {chosen} names a virtual bus ({cal.bus.channel}): this test is "
                    "for the real arm; point ROBOT_APP_CALIBRATION at a real arm's calibration "
                    "(the simulated drives are tested in tests/sim)", pytrace=False)
    return chosen, cal


def first_fault_free_state(backend):
    """The first reading with every joint fresh and no fault, or None after the timeout."""
    try:
        return wait_until(lambda: (r := backend.read()).ok and r, FIRST_STATE_TIMEOUT_S,
                          "a fault-free state from every drive")
    except AssertionError:
        return None


def test_the_real_arm_connects_reads_takes_zero_torque_and_disconnects():
    chosen, cal = real_calibration()
    bus = f"{cal.bus.interface}:{cal.bus.channel} at {cal.bus.bitrate} bit/s"
    backend = CanBackend(cal)
    try:
        backend.connect()
        problem = ""
    except BackendError as exc:
        problem = str(exc)
    if problem:  # failed outside the except: the message alone says it all
        pytest.fail(f"no CAN bus for the real arm ({chosen}): {problem}", pytrace=False)
    try:
        # read: every drive reports a fresh, fault-free state
        state = first_fault_free_state(backend)
        if state is None:
            pytest.fail(f"the drives on {bus} did not all report within "
                        f"{FIRST_STATE_TIMEOUT_S:g} s: {'; '.join(backend.read().faults)}. "
                        f"Check drive power (24 V), the e-stop circuit, the CAN wiring and "
                        f"termination, and the node ids in {chosen}", pytrace=False)
        assert np.all(np.isfinite(state.q)) and np.all(np.isfinite(state.qd))

        # zero torque: enable the drives and send zero through the safety layer
        backend.activate()
        safety = SafetyLayer(SafetyLimits.from_task(load_task("reach"), cal))
        command = safety.filter(np.zeros(N_JOINTS), state)
        assert not np.any(command.torques), (
            f"the safety layer changed a zero command ({command.stages}, "
            f"{command.zero_reason}): the arm reads outside its limits; check the zero offsets "
            f"and directions in {chosen}")
        backend.write(command)
        sent_at = backend.read().stamp
        after = wait_until(lambda: (r := backend.read()).robot_time > state.robot_time and r,
                           FIRST_STATE_TIMEOUT_S, "a state after the zero-torque command")
        assert after.ok, after.faults
        assert backend.state == BackendState.ACTIVE and after.stamp >= sent_at
        limit = np.asarray(cal.torque_limits)
        assert np.all(np.abs(after.tau) <= ZERO_TORQUE_TOLERANCE * limit), (
            f"measured torque {np.round(after.tau, 3)} N·m after a zero command")
        assert backend.counters["send_errors"] == 0 and backend.counters["rx_errors"] == 0
    finally:
        backend.disconnect()  # zero torque, disable the drives, close the bus
    assert backend.state == BackendState.DISCONNECTED and not backend.receiving
