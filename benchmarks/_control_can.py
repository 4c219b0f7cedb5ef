"""bench_control.py, section 2: CAN round trip of 7 joints over python-can's `virtual` bus.

Echo exchanges between two threads with raw can.Message frames (the baseline) and with
frames.py / cantools encode and decode, interleaved; CanBackend.write -> read against
SimMotorNode in lockstep (with physics, timed inside the node); the same rows with every thread
on one CPU; the codec's single-threaded cost. See benchmarks/README.md, "bench_control.py".
"""

from __future__ import annotations

import gc
import os
import threading
import time

import can
import numpy as np

from robot_app.calibration import Calibration, load_calibration
from robot_app.control.pd import PDController
from robot_app.hal.can import CanBackend, frames
from robot_app.hal.can.sim_node import SimMotorNode
from robot_app.kinematics import ArmKinematics
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import Task
from robot_app.types import N_JOINTS
from _control_common import (CAN_MEDIAN_GOAL_MS, CAN_P99_GOAL_MS, Counts, distribution,
                             summarize)


_RAW_COMMAND = bytes(4)  # a JointCommand payload (4 bytes)
_RAW_STATE = bytes(8)  # a JointState payload (8 bytes)


class _EchoDrive(threading.Thread):
    """A minimal drive for all 7 nodes: answers every JointCommand with one JointState of the
    same node, no physics. mode "cantools": decode the command and encode the state with
    robot_app.hal.can.frames; mode "raw": no decoding, fixed payloads."""

    def __init__(self, bus: can.BusABC, mode: str, positions: np.ndarray) -> None:
        super().__init__(name=f"echo-drive-{mode}", daemon=True)
        self.bus, self.mode, self.positions = bus, mode, positions
        self.stop_event = threading.Event()
        self.answered = 0
        self.errors = 0
        self._seq = 0

    def run(self) -> None:
        bus, cantools_mode = self.bus, self.mode == "cantools"
        command_base, state_base = frames.JOINT_COMMAND_BASE_ID, frames.JOINT_STATE_BASE_ID
        while not self.stop_event.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is None:
                continue
            try:
                if cantools_mode:
                    frame = frames.decode_message(msg)
                    if frame is None or frame.name != frames.JOINT_COMMAND:
                        continue
                    node = frame.node_id
                    reply = frames.joint_state(node, self.positions[node - 1], 0.0,
                                               frame.signals["torque"], self._seq, 0).to_can()
                else:
                    node = msg.arbitration_id - command_base
                    reply = can.Message(arbitration_id=state_base + node, data=_RAW_STATE,
                                        is_extended_id=False)
                bus.send(reply)
                self.answered += 1
                self._seq += 1
            except Exception:  # noqa: BLE001 - counted and reported; keep answering
                self.errors += 1


class _Driver:
    """The host side of one echo exchange: send 7 commands, receive (and decode) 7 states."""

    def __init__(self, bus: can.BusABC, node_ids: tuple[int, ...]) -> None:
        self.bus, self.node_ids = bus, node_ids
        self.seq = 0
        self.missing = 0  # states that did not arrive within the timeout
        self.wrong = 0  # states of an unexpected node or not a JointState

    def raw(self, torques: np.ndarray) -> None:
        bus = self.bus
        for node in self.node_ids:
            bus.send(can.Message(arbitration_id=frames.JOINT_COMMAND_BASE_ID + node,
                                 data=_RAW_COMMAND, is_extended_id=False))
        expected = set(self.node_ids)
        for _ in self.node_ids:
            msg = bus.recv(timeout=1.0)
            if msg is None:
                self.missing += 1
                continue
            node = msg.arbitration_id - frames.JOINT_STATE_BASE_ID
            if node not in expected:
                self.wrong += 1
            expected.discard(node)

    def cantools(self, torques: np.ndarray) -> None:
        bus = self.bus
        seq, self.seq = self.seq, (self.seq + 1) % frames.COMMAND_SEQ_MODULO
        for node, torque in zip(self.node_ids, torques):
            bus.send(frames.joint_command(node, float(torque), seq, True).to_can())
        expected = set(self.node_ids)
        for _ in self.node_ids:
            msg = bus.recv(timeout=1.0)
            if msg is None:
                self.missing += 1
                continue
            frame = frames.decode_message(msg)
            if frame is None or frame.name != frames.JOINT_STATE or frame.node_id not in expected:
                self.wrong += 1
                continue
            expected.discard(frame.node_id)


def _calibration_on(channel: str) -> Calibration:
    cal = load_calibration("sim")
    return cal.model_copy(update={"bus": cal.bus.model_copy(update={"interface": "virtual",
                                                                    "channel": channel})})


def _virtual_bus(channel: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


def bench_codec(counts: Counts) -> dict:
    """CPU time of one call of each frame codec, single-threaded, no bus (µs)."""
    message = frames.DATABASE.get_message_by_name(frames.JOINT_COMMAND)
    command = frames.joint_command(3, 1.234, 5, True)
    state = frames.joint_state(3, 0.5, 0.1, 1.2, 3, 0)
    command_msg, state_msg = command.to_can(), state.to_can()
    values = {"torque": 1.234, "seq": 5, "enable": 1}
    calls = {
        "frames.joint_command": lambda: frames.joint_command(3, 1.234, 5, True),
        "frames.joint_state": lambda: frames.joint_state(3, 0.5, 0.1, 1.2, 3, 0),
        "frames.decode_message(JointCommand)": lambda: frames.decode_message(command_msg),
        "frames.decode_message(JointState)": lambda: frames.decode_message(state_msg),
        "cantools Message.encode (JointCommand, strict)":
            lambda: message.encode(values, scaling=True, strict=True),
        "cantools Message.encode (JointCommand, strict=False)":
            lambda: message.encode(values, scaling=True, strict=False),
        "cantools Message.decode (JointCommand)":
            lambda: message.decode(command.data, decode_choices=False, scaling=True),
    }
    number = 2000 if counts.can_exchanges >= 1000 else 300
    out: dict[str, dict] = {name: [] for name in calls}
    for _ in range(5):
        for name, call in calls.items():
            start = time.perf_counter()
            for _ in range(number):
                call()
            out[name].append((time.perf_counter() - start) / number * 1e6)
    per_call = {name: summarize(v) for name, v in out.items()}
    # One exchange codes 7 commands (encode + decode) and 7 states (encode + decode).
    exchange_us = N_JOINTS * sum(per_call[k]["median"] for k in (
        "frames.joint_command", "frames.joint_state", "frames.decode_message(JointCommand)",
        "frames.decode_message(JointState)"))
    return {"per_call_us": per_call, "cpu_per_exchange_us": exchange_us}


class _Pinning:
    """Moves a set of threads (by native id) onto one CPU and back: the one-CPU variants run the
    same code with every thread of the exchange on the same core (Linux only)."""

    def __init__(self) -> None:
        self.available = hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) > 1
        self.all_cpus = os.sched_getaffinity(0) if self.available else set()
        self.one_cpu = {min(self.all_cpus)} if self.available else set()

    def set(self, thread_ids: list[int], pinned: bool) -> None:
        if self.available:
            for tid in thread_ids:
                os.sched_setaffinity(tid, self.one_cpu if pinned else self.all_cpus)


def bench_can(task: Task, counts: Counts, rng: np.random.Generator) -> dict:
    stamp = f"{os.getpid()}_{time.monotonic_ns()}"
    cal = load_calibration("sim")
    node_ids = cal.node_ids
    positions = np.linspace(-1.0, 1.0, 128)
    limits = task.torque_limits
    pinning = _Pinning()

    # -- echo exchanges, raw and cantools, each on its own channel and drive thread
    buses, drives, drivers = [], {}, {}
    for mode in ("raw", "cantools"):
        channel = f"bench_control_{mode}_{stamp}"
        drive_bus, host_bus = _virtual_bus(channel), _virtual_bus(channel)
        buses += [drive_bus, host_bus]
        drives[mode] = _EchoDrive(drive_bus, mode, positions)
        drives[mode].start()
        drivers[mode] = _Driver(host_bus, node_ids)

    # -- CanBackend against SimMotorNode (lockstep), with the node's physics timed
    channel = f"bench_control_backend_{stamp}"
    cal_backend = _calibration_on(channel)
    node_bus, backend_bus = _virtual_bus(channel), _virtual_bus(channel)
    buses += [node_bus, backend_bus]
    node = SimMotorNode(task, cal_backend, node_bus, mode="lockstep")
    physics_s: list[float] = []
    sim_step = node.sim.step

    def timed_step(torques, n_steps=None):  # the node's one control period of physics
        start = time.perf_counter()
        sim_step(torques, n_steps)
        physics_s.append(time.perf_counter() - start)

    node.sim.step = timed_step
    node.start()
    backend = CanBackend(cal_backend, backend_bus, sync_states=True)
    backend.connect()
    backend.activate()
    safety = SafetyLayer(SafetyLimits.from_task(task, cal_backend))
    kin = ArmKinematics.from_task(task)
    pd = PDController(task, [task.initial_q])
    reading = backend.read()
    faulty_reads = 0
    main_tid = threading.get_native_id()
    echo_tids = [main_tid, *(d.native_id for d in drives.values())]
    backend_tids = [main_tid, backend._thread.native_id, node._thread.native_id]

    def backend_exchange() -> tuple[float, float]:
        """(round trip s, physics s) of one write -> read; the command is decided (PD towards
        the initial configuration, through the safety layer) before the clock starts."""
        nonlocal reading, faulty_reads
        observation = np.concatenate([reading.q, reading.qd, kin.fk_points(reading.q)])
        command = safety.filter(pd(observation), reading, points=observation[14:])
        before = len(physics_s)
        start = time.perf_counter()
        backend.write(command)
        reading = backend.read()
        wall = time.perf_counter() - start
        if not reading.ok:  # a stalled thread (state_timeout_s): recover outside the clock
            faulty_reads += 1
            backend.deactivate()
            backend.activate()
            safety.reset()
            safety.restart()
            reading = backend.read()
        return wall, (physics_s[-1] if len(physics_s) > before else float("nan"))

    variants = ("", "_one_cpu") if pinning.available else ("",)
    series = [f"{name}{v}" for v in variants for name in ("raw", "cantools", "backend",
                                                          "backend_physics",
                                                          "backend_minus_physics")]
    samples: dict[str, list[np.ndarray]] = {k: [] for k in series}
    try:
        clock = time.perf_counter_ns
        commands = rng.uniform(-limits, limits, size=(counts.can_exchanges, N_JOINTS))
        for _ in range(20):  # warm-up
            drivers["raw"].raw(commands[0])
            drivers["cantools"].cantools(commands[0])
            backend_exchange()
        for _ in range(counts.can_repeats):
            for v in variants:  # blocks: all threads free, then all on one CPU
                pinning.set(echo_tids, pinned=bool(v))
                gc.collect()
                raw, cod = np.empty(counts.can_exchanges), np.empty(counts.can_exchanges)
                for i, torques in enumerate(commands):  # interleaved: raw, cantools, raw, ...
                    start = clock()
                    drivers["raw"].raw(torques)
                    raw[i] = clock() - start
                    start = clock()
                    drivers["cantools"].cantools(torques)
                    cod[i] = clock() - start
                pinning.set(echo_tids, pinned=False)
                samples[f"raw{v}"].append(raw * 1e-6)
                samples[f"cantools{v}"].append(cod * 1e-6)
            for v in variants:
                pinning.set(backend_tids, pinned=bool(v))
                gc.collect()
                walls = np.array([backend_exchange()
                                  for _ in range(counts.backend_exchanges)]) * 1e3
                pinning.set(backend_tids, pinned=False)
                samples[f"backend{v}"].append(walls[:, 0])
                samples[f"backend_physics{v}"].append(walls[:, 1])
                samples[f"backend_minus_physics{v}"].append(walls[:, 0] - walls[:, 1])
    finally:
        pinning.set(echo_tids + backend_tids[1:], pinned=False)
        backend.disconnect()
        node.stop()
        for drive in drives.values():
            drive.stop_event.set()
            drive.join(timeout=2.0)
        for bus in buses:
            bus.shutdown()

    result = {k: distribution(v) for k, v in samples.items()}
    cod, raw = result["cantools"], result["raw"]
    out = {
        "exchanges_per_repeat": counts.can_exchanges,
        "backend_exchanges_per_repeat": counts.backend_exchanges,
        "one_cpu_cpus": sorted(pinning.one_cpu),
        "echo": {k: result[k] for k in result if k.startswith(("raw", "cantools"))},
        "cantools_over_raw": cod["median_ms"]["median"] / raw["median_ms"]["median"],
        "cantools_minus_raw_ms": cod["median_ms"]["median"] - raw["median_ms"]["median"],
        "backend": {"physics_steps_per_exchange": node.sim.substeps,
                    "faulty_reads": faulty_reads, "backend_counters": backend.counters,
                    "node_counters": dict(node.counters)},
        "problems": {mode: {"missing": drivers[mode].missing, "wrong": drivers[mode].wrong,
                            "drive_errors": drives[mode].errors} for mode in drivers},
        "codec": bench_codec(counts),
        "median_goal_ms": CAN_MEDIAN_GOAL_MS, "p99_goal_ms": CAN_P99_GOAL_MS,
        "median_pass": cod["median_ms"]["median"] <= CAN_MEDIAN_GOAL_MS,
        "p99_pass": cod["p99_ms"]["median"] <= CAN_P99_GOAL_MS,
    }
    for v in variants:
        out["backend"][f"round_trip{v}"] = result[f"backend{v}"]
        out["backend"][f"physics{v}"] = result[f"backend_physics{v}"]
        out["backend"][f"round_trip_minus_physics{v}"] = result[f"backend_minus_physics{v}"]
    if "cantools_one_cpu" in result:
        out["cantools_one_cpu_over_cantools"] = (result["cantools_one_cpu"]["median_ms"]["median"]
                                                 / cod["median_ms"]["median"])
    return out
