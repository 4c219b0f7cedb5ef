"""A SafeCommand cannot be edited after the safety layer sealed it, and the backend checks the
limits sealed into it again (issue 14: 1e6 N·m reached Backend.write through a writable array
and dataclasses.replace)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from robot_app.hal.mujoco import MujocoBackend
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import load_task
from robot_app.types import JointState, seal_command

TASK = load_task("reach")


@pytest.fixture
def backend():
    backend = MujocoBackend(TASK, pacing="fast")
    backend.connect()
    backend.activate()
    yield backend
    backend.disconnect()


@pytest.fixture
def command():
    """A real command of the safety layer: small torques within the reach task's limits."""
    layer = SafetyLayer(SafetyLimits.from_task(TASK))
    state = JointState(TASK.initial_q, np.zeros(7), np.zeros(7), stamp=0.0, robot_time=0.0)
    sent = layer.filter(np.full(7, 0.01), state, now=0.0)
    assert sent.sealed and not sent.zero_reason
    return sent


def test_the_sealed_torques_cannot_be_written_in_place(command):
    with pytest.raises(ValueError):
        command.torques[0] = 1e6
    with pytest.raises(ValueError):
        command.torques.flags.writeable = True
    assert command.sealed


@pytest.mark.parametrize("edit", [
    {"torques": np.full(7, 1e6)},
    {"torque_limit_nm": np.full(7, 1e9)},
    {"zero_reason": ""},
    {"enable": False},
    {"stages": ()},
])
def test_a_replaced_command_loses_its_seal_and_the_backend_refuses_it(backend, command, edit):
    if all(np.array_equal(getattr(command, k), v) for k, v in edit.items()):
        edit = {**edit, "stages": ("edited",)}  # the edit must change something
    forged = dataclasses.replace(command, **edit)
    assert not forged.sealed
    with pytest.raises(TypeError, match="SafeCommand"):
        backend.write(forged)
    assert backend.writes == 0


def test_a_field_swapped_behind_the_frozen_dataclass_loses_the_seal(backend, command):
    object.__setattr__(command, "torques", np.full(7, 1e6))
    assert not command.sealed
    with pytest.raises(TypeError):
        backend.write(command)


def test_the_backend_rechecks_the_limits_sealed_into_the_command(backend):
    over = seal_command(np.full(7, 2.0), torque_limit_nm=np.ones(7))
    assert over.sealed
    with pytest.raises(TypeError, match="exceed the limits sealed"):
        backend.write(over)
    within = seal_command(np.full(7, 0.5), torque_limit_nm=np.ones(7))
    backend.write(within)
    assert backend.writes == 1


def test_the_safety_layer_seals_its_own_torque_limits(command):
    limits = SafetyLimits.from_task(TASK).torque_limit_nm
    np.testing.assert_array_equal(command.torque_limit_nm, limits)
