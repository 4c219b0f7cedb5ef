"""Hardware-abstraction layer: one Backend interface (base.py), its implementations, and the
registry that builds a backend by name.

    from robot_app.hal import open_backend
    with open_backend("mujoco", task, pacing="realtime") as backend: ...
    with open_backend("can", task, calibration="sim") as backend: ...   # a virtual bus: the
        ...                                        # simulated drives run in this process too

A name maps to a factory, a context-manager function

    factory(task, *, pacing, time_scale, calibration, can_bus) -> Iterator[Backend]

that yields a Backend (connected or not: the control loop connects it) and, on exit,
disconnects it (zero torque, drives disabled) and releases whatever it started beside it.
Adding a backend is one `register_backend(name, factory)`; everything above the HAL (the
gymnasium env, the data workers, replays) builds arms through `open_backend` only.

The factories import their implementation when called: `import robot_app.hal` (which every
import of robot_app.hal.base runs first) stays light and cannot form an import loop.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING

from robot_app.errors import ConfigError

if TYPE_CHECKING:
    from robot_app.calibration import Calibration
    from robot_app.hal.base import Backend
    from robot_app.tasks import Task

BackendFactory = Callable[..., AbstractContextManager["Backend"]]
_FACTORIES: dict[str, BackendFactory] = {}


def register_backend(name: str, factory: BackendFactory) -> None:
    """Make `open_backend(name, ...)` use factory (see the module docstring for its contract).
    Raises ConfigError for a name already taken (two backends under one name)."""
    if name in _FACTORIES and _FACTORIES[name] is not factory:
        raise ConfigError(f"backend {name!r} is registered already; pick another name")
    _FACTORIES[name] = factory


def backend_names() -> tuple[str, ...]:
    """The registered backend names, sorted."""
    return tuple(sorted(_FACTORIES))


def open_backend(name: str, task: Task, *, pacing: str = "fast", time_scale: float = 1.0,
                 calibration: str | Calibration | None = None,
                 can_bus=None) -> AbstractContextManager[Backend]:
    """The backend `name` for `task`, as a context manager (see the module docstring).

    pacing ("fast" | "realtime") and time_scale (robot s per wall s) are MuJoCo's; calibration
    (a name in calibration/, a path or a Calibration) and can_bus (a python-can bus to use
    instead of the calibration's) are the CAN backend's. Raises ConfigError for an unknown name
    or options the backend cannot take.
    """
    factory = _FACTORIES.get(name)
    if factory is None:
        raise ConfigError(f"unknown backend {name!r}: use one of {', '.join(backend_names())}")
    return factory(task, pacing=pacing, time_scale=time_scale, calibration=calibration,
                   can_bus=can_bus)


def _disconnect(backend: Backend) -> None:
    from robot_app.hal.base import BackendState

    if backend.state != BackendState.DISCONNECTED:
        backend.disconnect()


@contextlib.contextmanager
def _mujoco(task: Task, *, pacing: str, time_scale: float, calibration, can_bus) -> Iterator[Backend]:
    from robot_app.hal.mujoco import MujocoBackend

    if can_bus is not None:
        raise ConfigError("can_bus is for the 'can' backend; the MuJoCo backend has no bus")
    backend = MujocoBackend(task, pacing=pacing, time_scale=time_scale)
    try:
        yield backend
    finally:
        _disconnect(backend)


@contextlib.contextmanager
def _can(task: Task, *, pacing: str, time_scale: float, calibration,
         can_bus) -> Iterator[Backend]:
    from robot_app.calibration import Calibration, load_calibration
    from robot_app.hal.can.driver import CanBackend

    if calibration is None:
        raise ConfigError("backend 'can' needs a calibration (a name in calibration/, e.g. "
                          "'sim' for the simulated drives, or a path)")
    if time_scale != 1.0:
        raise ConfigError(f"the CAN arm runs in real time; time_scale {time_scale:g} applies to "
                          f"the MuJoCo backend only (leave it at 1)")
    cal = calibration if isinstance(calibration, Calibration) else load_calibration(calibration)
    if can_bus is None and cal.bus.interface == "virtual":
        # python-can's virtual bus does not cross processes: the simulated drives (a CAN node
        # answering from a MuJoCo arm) must run in this one, beside the driver.
        from robot_app.hal.can.simulated import simulated_can_arm

        with simulated_can_arm(task, cal, mode="realtime") as arm:
            yield arm.backend
        return
    backend = CanBackend(cal, bus=can_bus)
    try:
        yield backend
    finally:
        _disconnect(backend)


register_backend("mujoco", _mujoco)
register_backend("can", _can)
