"""The HAL registry: a backend by name (MuJoCo; CAN, with the simulated drives on a virtual
bus), and the gymnasium layer's arm built on it (robot_app.env.make_arm), released on exit."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from robot_app.env import PR2Env, make_arm
from robot_app.errors import ConfigError
from robot_app.hal import backend_names, open_backend, register_backend
from robot_app.hal.base import BackendState
from robot_app.hal.can.driver import CanBackend
from robot_app.hal.mujoco import MujocoBackend
from robot_app.tasks import load_task
from support.waiting import wait_until


def drive_threads() -> int:
    return sum(t.name.startswith("sim-motor-node") for t in threading.enumerate())


def test_the_registry_names_mujoco_and_can():
    assert {"mujoco", "can"} <= set(backend_names())
    with pytest.raises(ConfigError, match="unknown backend 'ethercat': use one of can, mujoco"):
        open_backend("ethercat", load_task("reach"))
    with pytest.raises(ConfigError, match="registered already"):
        register_backend("mujoco", lambda *a, **k: None)


def test_mujoco_by_name_is_a_mujoco_backend_disconnected_on_exit():
    with open_backend("mujoco", load_task("reach"), pacing="fast") as backend:
        assert isinstance(backend, MujocoBackend) and backend.pacing == "fast"
        backend.connect()
        assert backend.read().q.shape == (7,)
    assert backend.state == BackendState.DISCONNECTED


def test_can_on_a_virtual_bus_runs_the_simulated_drives_until_exit():
    before = drive_threads()
    with open_backend("can", load_task("reach"), calibration="sim") as backend:
        assert isinstance(backend, CanBackend)
        assert drive_threads() == before + 1
        # the drives answer: their first states come within a few periods, later on a loaded
        # machine (both cores busy), so wait for them rather than read once
        wait_until(lambda: np.all(np.isfinite(backend.read().q)), timeout_s=30.0,
                   what="the simulated drives' first joint states")
    assert backend.state == BackendState.DISCONNECTED
    assert drive_threads() == before  # stopped with the backend


@pytest.mark.parametrize("options, message", [
    ({}, "needs a calibration"),
    ({"calibration": "sim", "time_scale": 2.0}, "runs in real time"),
])
def test_can_refuses_what_it_cannot_do(options, message):
    with pytest.raises(ConfigError, match=message):
        with open_backend("can", load_task("reach"), **options):
            pass


def test_make_arm_on_can_resets_physically_and_steps_through_the_safety_layer():
    before = drive_threads()
    with make_arm("can", "reach", calibration="sim") as env:
        assert env.reset_mode == "physical" and env.backend.name == "can"
        obs, info = env.reset(seed=0)
        assert info["reset_robot_time_s"] > 0  # a PD move, in robot time
        obs, _, _, _, info = env.step(np.zeros(7))
        assert obs.shape == (23,) and np.all(info["torque_sent"] == 0.0)
    assert drive_threads() == before


def test_pr2_env_given_the_name_can_owns_the_drives_and_close_releases_them():
    before = drive_threads()
    env = PR2Env("reach", backend="can", calibration="sim", reset_mode="physical")
    assert drive_threads() == before + 1
    env.close()
    assert drive_threads() == before
    # a refused env releases what it had started
    with pytest.raises(ConfigError, match="cannot teleport"):
        PR2Env("reach", backend="can", calibration="sim")
    assert drive_threads() == before


def test_make_arm_on_mujoco_teleports():
    with make_arm("mujoco", "reach") as env:
        assert env.reset_mode == "teleport"
        env.reset(seed=0)
    assert env.backend.state == BackendState.DISCONNECTED
