"""The Backend base class: its lifecycle rules and its fault state, on the tests' one mock
backend (support/echo_backend.py; the plumbing under test is the base class; real backends are
tested in tests/sim)."""

from __future__ import annotations

import numpy as np
import pytest

from robot_app.errors import BackendFault, BackendStateError
from robot_app.hal.base import BackendState
from robot_app.types import seal_command
from support.echo_backend import EchoBackend


def test_the_lifecycle_goes_disconnected_inactive_active_and_back():
    backend = EchoBackend()
    assert backend.state == BackendState.DISCONNECTED
    backend.connect()
    assert backend.state == BackendState.INACTIVE
    backend.activate()
    backend.write(seal_command(np.ones(7)))
    np.testing.assert_array_equal(backend.read().tau, np.ones(7))
    backend.disconnect()
    assert backend.state == BackendState.DISCONNECTED and not backend.enabled
    np.testing.assert_array_equal(backend.torque, np.zeros(7))


def test_activate_before_connect_is_refused_with_what_to_do():
    with pytest.raises(BackendStateError, match="connect"):
        EchoBackend().activate()


def test_an_error_inside_the_backend_drives_it_to_fault_with_zero_torque():
    backend = EchoBackend()
    backend.connect()
    backend.activate()
    backend.write(seal_command(np.ones(7)))
    backend.fail_read = True
    with pytest.raises(OSError):
        backend.read()
    assert backend.state == BackendState.FAULT and "bus went away" in backend.fault_reason
    np.testing.assert_array_equal(backend.torque, np.zeros(7))
    with pytest.raises(BackendFault, match="deactivate"):
        backend.write(seal_command(np.ones(7)))
    backend.fail_read = False
    backend.deactivate()  # the only way out of FAULT
    backend.activate()
    assert backend.state == BackendState.ACTIVE


def test_a_reading_that_carries_faults_puts_an_active_backend_in_fault():
    backend = EchoBackend(faults=("l_wrist_roll_joint: state 0.2 s old",))
    backend.connect()
    backend.activate()
    assert backend.read().faults
    assert backend.state == BackendState.FAULT and "0.2 s old" in backend.fault_reason
