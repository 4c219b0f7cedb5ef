"""Speed of the control path: per-tick overhead, CAN round trip and loop pacing, with goals.

    .venv/bin/python benchmarks/bench_control.py [--quick] [--json FILE] [--seed N] [--task NAME]

1. Tick overhead: ControlLoop.observe (Pinocchio FK of the 3 object points) + SafetyLayer.filter,
   with and without a torch policy forward pass, per tick over a recorded rollout; baseline: the
   bare pinocchio.forwardKinematics call.
2. CAN round trip of 7 joints over python-can's `virtual` bus between two threads (frames.py /
   cantools encode and decode on both sides); baseline: the same exchange with raw can.Message
   frames. Also CanBackend.write -> read against SimMotorNode in lockstep (with physics).
3. Jitter of robot_app.control.timing.Rate at 100 Hz and 10 Hz with a real tick (read, observe,
   safety, MuJoCo fast-paced write); baseline: time.sleep(period) after each tick.

This machine is shared and noisy, so every number is the median over repeats, and each
measurement is interleaved with its baseline (A, B, A, B, ...) so that a burst of load from
elsewhere hits both alike. Read the ratios, not the absolute numbers, when comparing runs. Goals
are printed with PASS/MISS; the exit status is 0 either way (a benchmark reports; the tests
assert). See benchmarks/README.md.
"""

from __future__ import annotations

import os

# One thread everywhere: the control loop is single-threaded, and a multi-threaded torch or BLAS
# number would not be comparable with it.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import can  # noqa: E402
import cantools  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
import torch  # noqa: E402
from rich import box  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from robot_app.calibration import Calibration, load_calibration  # noqa: E402
from robot_app.control import ControlLoop  # noqa: E402
from robot_app.control.pd import PDController  # noqa: E402
from robot_app.control.timing import PeriodStats  # noqa: E402
from robot_app.hal.base import Backend  # noqa: E402
from robot_app.hal.can import CanBackend, frames  # noqa: E402
from robot_app.hal.mujoco import MujocoBackend  # noqa: E402
from robot_app.hal.sim_node import SimMotorNode  # noqa: E402
from robot_app.kinematics import ArmKinematics  # noqa: E402
from robot_app.safety import SafetyLayer, SafetyLimits  # noqa: E402
from robot_app.tasks import Task, load_task  # noqa: E402
from robot_app.types import N_JOINTS, OBS_DIM, JointState, SafeCommand  # noqa: E402
from _timing import write_json  # noqa: E402

TICK_GOAL_MS = 0.2  # goal: observe + safety filter, median per tick
CAN_MEDIAN_GOAL_MS = 0.5  # goal: one 7-joint exchange with cantools, median
CAN_P99_GOAL_MS = 1.0  # goal: the same, p99
JITTER_P99_GOAL_MS = 1.0  # goal: |period - nominal| p99 at 100 Hz with Rate
JITTER_GOAL_HZ = 100.0
EPISODE_TICKS = 30  # recorded rollout: a fresh random start and target every 30 ticks (3 s)
POLICY_HIDDEN = (64, 64)


@dataclass(frozen=True)
class Counts:
    """How much work each benchmark does; every figure is a median over `*_repeats`."""

    rollout_ticks: int  # recorded states the tick-overhead variants are timed on
    tick_repeats: int  # passes over the recorded states (every variant, interleaved per tick)
    can_exchanges: int  # echo exchanges per repeat (raw and cantools, interleaved)
    backend_exchanges: int  # CanBackend.write -> read round trips per repeat
    can_repeats: int
    jitter_ticks: dict  # rate_hz -> ticks per run (Rate and sleep baseline alike)
    jitter_repeats: int  # runs of each (rate, pacing), interleaved


DEFAULT_COUNTS = Counts(rollout_ticks=3000, tick_repeats=5, can_exchanges=1500,
                        backend_exchanges=500, can_repeats=5,
                        jitter_ticks={100.0: 200, 10.0: 30}, jitter_repeats=3)
QUICK_COUNTS = Counts(rollout_ticks=200, tick_repeats=3, can_exchanges=150, backend_exchanges=40,
                      can_repeats=3, jitter_ticks={100.0: 40, 10.0: 4}, jitter_repeats=2)


# --- timing helpers ------------------------------------------------------------------------------

def _summary(samples: list[float]) -> dict:
    """Median, min and max of per-repeat figures, with the figures themselves."""
    return {"median": statistics.median(samples), "min": min(samples), "max": max(samples),
            "samples": samples}


def _distribution(per_repeat_ms: list[np.ndarray]) -> dict:
    """For per-call samples (ms) of every repeat: median over repeats of each repeat's median
    and p99, the worst single sample, and the number of samples."""
    return {
        "median_ms": _summary([float(np.median(a)) for a in per_repeat_ms]),
        "p99_ms": _summary([float(np.percentile(a, 99)) for a in per_repeat_ms]),
        "max_ms": float(max(a.max() for a in per_repeat_ms)),
        "n": int(sum(a.size for a in per_repeat_ms)),
    }


def _random_q(kin: ArmKinematics, n: int, rng: np.random.Generator,
              margin: float = 0.0) -> np.ndarray:
    """(n, 7) rad, uniform within the joint limits less `margin` (continuous joints: ±pi)."""
    lower = np.where(np.isfinite(kin.lower), kin.lower + margin, -np.pi)
    upper = np.where(np.isfinite(kin.upper), kin.upper - margin, np.pi)
    return rng.uniform(lower, upper, size=(n, N_JOINTS))


def _pin_configuration(model: pin.Model, q: np.ndarray) -> np.ndarray:
    """(7,) angles -> (nq,) Pinocchio configuration (cos, sin for continuous joints)."""
    out = np.empty(model.nq)
    for column, joint_id in enumerate(range(1, model.njoints)):
        joint = model.joints[joint_id]
        if joint.nq == 2:
            out[joint.idx_q], out[joint.idx_q + 1] = np.cos(q[column]), np.sin(q[column])
        else:
            out[joint.idx_q] = q[column]
    return out


# --- the policy ----------------------------------------------------------------------------------

def make_policy(task: Task, seed: int) -> tuple[Callable[[np.ndarray], np.ndarray],
                                                Callable[[np.ndarray], np.ndarray]]:
    """A (64, 64) tanh MLP 23 -> 7, random weights, as the loop would call it (one observation,
    torch.no_grad, float32, output scaled to the torque limits), and the same network in NumPy
    (float64; for reference only)."""
    torch.manual_seed(seed)
    sizes = (OBS_DIM, *POLICY_HIDDEN, N_JOINTS)
    layers: list[torch.nn.Module] = []
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(torch.nn.Linear(fan_in, fan_out))
        if i < len(sizes) - 2:
            layers.append(torch.nn.Tanh())
    net = torch.nn.Sequential(*layers).eval()
    limits = task.torque_limits
    limits32 = torch.as_tensor(limits, dtype=torch.float32)

    def torch_policy(observation: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.from_numpy(observation.astype(np.float32))
            return (torch.tanh(net(x)) * limits32).numpy().astype(np.float64)

    weights = [(m.weight.detach().numpy().astype(np.float64),
                m.bias.detach().numpy().astype(np.float64))
               for m in net if isinstance(m, torch.nn.Linear)]

    def numpy_policy(observation: np.ndarray) -> np.ndarray:
        h = observation
        for w, b in weights[:-1]:
            h = np.tanh(w @ h + b)
        w, b = weights[-1]
        return np.tanh(w @ h + b) * limits

    return torch_policy, numpy_policy


# --- 1. tick overhead ----------------------------------------------------------------------------

class _ReplayBackend(Backend):
    """A backend with no I/O: read() returns `self.next_state`, write() does nothing. Lets
    ControlLoop.tick run its whole software path (checks, observe, policy, safety, recorder)."""

    name = "replay"

    def __init__(self) -> None:
        super().__init__()
        self.next_state: JointState | None = None

    def _connect(self) -> None: ...

    def _activate(self) -> None: ...

    def _deactivate(self) -> None: ...

    def _disconnect(self) -> None: ...

    def _read(self) -> JointState:
        return self.next_state

    def _write(self, command: SafeCommand) -> None: ...


def record_rollout(task: Task, n_ticks: int, rng: np.random.Generator) -> tuple[list, np.ndarray]:
    """Realistic states: a closed-loop rollout through ControlLoop + SafetyLayer on MuJoCo (fast
    pacing) of a PD controller towards a random in-limit target plus noise (±30 % of the torque
    limits), from a random in-limit start every EPISODE_TICKS. Returns the states and the policy
    torques (N·m) decided on each."""
    kin = ArmKinematics.from_task(task)
    backend = MujocoBackend(task, pacing="fast")
    loop = ControlLoop(backend, kin, SafetyLayer(SafetyLimits.from_task(task)),
                       rate_hz=task.control.rate_hz, paced=False)
    limits = task.torque_limits
    states, torques = [], []
    starts = _random_q(kin, n_ticks // EPISODE_TICKS + 1, rng, margin=0.15)
    targets = _random_q(kin, len(starts), rng, margin=0.15)
    loop.start()
    for episode in range(len(starts)):
        loop.stop()
        backend.teleport(starts[episode])
        loop.start()
        pd = PDController(task, [targets[episode]])

        def policy(observation: np.ndarray, pd=pd) -> np.ndarray:
            return pd(observation) + rng.uniform(-0.3, 0.3, N_JOINTS) * limits

        for _ in range(EPISODE_TICKS):
            if len(states) == n_ticks:
                break
            record = loop.tick(policy)
            states.append(record.state)
            torques.append(loop.recorder.entries[-1].tau_policy)
    loop.stop()
    backend.disconnect()
    return states, np.asarray(torques)


def bench_tick(task: Task, counts: Counts, rng: np.random.Generator, seed: int) -> dict:
    states, torques = record_rollout(task, counts.rollout_ticks, rng)
    limits = SafetyLimits.from_task(task)
    torch_policy, numpy_policy = make_policy(task, seed)
    n = len(states)

    def fresh_loop(backend: Backend | None = None) -> ControlLoop:
        # Each variant has its own kinematics and safety layer, so one variant's state (the
        # safety layer's last command) never depends on another's.
        return ControlLoop(backend or MujocoBackend(task), ArmKinematics.from_task(task),
                           SafetyLayer(limits), rate_hz=task.control.rate_hz, paced=False)

    bare_kin = ArmKinematics.from_task(task)
    configurations = [_pin_configuration(bare_kin.model, s.q) for s in states]
    observer = fresh_loop()
    observations = [observer.observe(s) for s in states]
    points = [o[14:] for o in observations]
    fk_kin = ArmKinematics.from_task(task)
    loops = {name: fresh_loop() for name in ("observe", "safety", "observe+safety",
                                            "observe+policy+safety")}
    replay = _ReplayBackend()
    replay.next_state = states[0]
    tick_loop = fresh_loop(replay)
    tick_loop.start()

    def bare_fk(i):
        pin.forwardKinematics(bare_kin.model, bare_kin.data, configurations[i])

    def fk_points(i):
        fk_kin.fk_points(states[i].q)

    def observe(i):
        loops["observe"].observe(states[i])

    def safety(i):
        loops["safety"].safety.filter(torques[i], states[i], points=points[i],
                                      now=time.monotonic(), fresh=True)

    def observe_safety(i):
        loop = loops["observe+safety"]
        observation = loop.observe(states[i])
        loop.safety.filter(torques[i], states[i], points=observation[14:], now=time.monotonic(),
                           fresh=True)

    def policy_torch(i):
        torch_policy(observations[i])

    def policy_numpy(i):
        numpy_policy(observations[i])

    def observe_policy_safety(i):
        loop = loops["observe+policy+safety"]
        observation = loop.observe(states[i])
        tau = torch_policy(observation)
        loop.safety.filter(tau, states[i], points=observation[14:], now=time.monotonic(),
                           fresh=True)

    def loop_tick(i):
        replay.next_state = states[i]
        tick_loop.tick(torch_policy)

    variants: dict[str, Callable[[int], None]] = {
        "bare_fk": bare_fk, "fk_points": fk_points, "observe": observe, "safety": safety,
        "observe_safety": observe_safety, "policy_torch": policy_torch,
        "policy_numpy": policy_numpy, "observe_policy_safety": observe_policy_safety,
        "loop_tick": loop_tick,
    }
    samples: dict[str, list[np.ndarray]] = {name: [] for name in variants}
    functions = list(variants.values())
    clock = time.perf_counter_ns
    for i in range(min(n, 200)):  # warm-up: caches, lazy allocation, torch's first calls
        for f in functions:
            f(i)
    for _ in range(counts.tick_repeats):
        for loop in (*loops.values(), tick_loop):
            loop.safety.restart()
        out = np.empty((len(functions), n))
        gc.collect()
        for i in range(n):  # interleaved per tick: every variant on the same state in turn
            for k, f in enumerate(functions):
                start = clock()
                f(i)
                out[k, i] = clock() - start
        for k, name in enumerate(variants):
            samples[name].append(out[k] * 1e-6)

    result = {name: _distribution(s) for name, s in samples.items()}
    stages = loops["observe+safety"].safety.counters
    # A latched fault would make filter() return zero torque at once: far cheaper, not a tick.
    latched = {name: loop.safety.reason for name, loop in (*loops.items(), ("tick", tick_loop))
               if loop.safety.reason}
    target = result["observe_safety"]["median_ms"]["median"]
    return {
        "ticks": n,
        "variants": result,
        "observe_safety_over_bare_fk": target / result["bare_fk"]["median_ms"]["median"],
        "safety_stage_counts": {k: v for k, v in stages.items() if v},
        "safety_latched": latched,
        "goal_ms": TICK_GOAL_MS,
        "pass": target <= TICK_GOAL_MS,
    }


# --- 2. CAN --------------------------------------------------------------------------------------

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
    per_call = {name: _summary(v) for name, v in out.items()}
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

    result = {k: _distribution(v) for k, v in samples.items()}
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


# --- 3. loop pacing ------------------------------------------------------------------------------

def _period_figures(periods_s: np.ndarray, nominal_s: float) -> dict:
    periods = periods_s * 1e3
    jitter = np.abs(periods - nominal_s * 1e3)
    return {"jitter_median_ms": float(np.median(jitter)),
            "jitter_p99_ms": float(np.percentile(jitter, 99)),
            "jitter_max_ms": float(jitter.max()),
            "period_mean_ms": float(periods.mean()),
            "drift_ms": float((periods - nominal_s * 1e3).sum())}


FIFO_PRIORITY = 10  # SCHED_FIFO priority of the "Rate, SCHED_FIFO" row (1..99)


def _set_fifo(on: bool) -> bool:
    """Put the calling thread under SCHED_FIFO (on) or back to SCHED_OTHER; False if refused
    (not Linux, or no CAP_SYS_NICE / RLIMIT_RTPRIO)."""
    try:
        if on:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (AttributeError, OSError):
        return False


def bench_jitter(task: Task, counts: Counts) -> dict:
    """ControlLoop.tick on MuJoCo (fast pacing: each write runs one control period of physics)
    with a cheap damping policy, paced by Rate, against the same tick followed by a naive
    time.sleep(period); and, where allowed, paced by Rate with the thread under SCHED_FIFO."""
    damping = SafetyLimits.from_task(task).velocity_damping_nm_s_per_rad

    def policy(observation: np.ndarray) -> np.ndarray:
        return -damping * observation[7:14]

    fifo = _set_fifo(True) and _set_fifo(False)
    variants = ("rate", "sleep", "rate_fifo") if fifo else ("rate", "sleep")
    results = {}
    for rate_hz, ticks in counts.jitter_ticks.items():
        period = 1.0 / rate_hz
        loops = {v: ControlLoop(MujocoBackend(task, pacing="fast"), ArmKinematics.from_task(task),
                                SafetyLayer(SafetyLimits.from_task(task)), rate_hz=rate_hz,
                                paced=v != "sleep")
                 for v in variants}
        for loop in loops.values():  # warm-up
            loop.start()
            for _ in range(3):
                loop.tick(policy)
        runs: dict[str, list[dict]] = {v: [] for v in variants}
        work_ms: list[float] = []
        for _ in range(counts.jitter_repeats):
            for variant, loop in loops.items():  # interleaved: Rate, sleep, Rate FIFO, ...
                loop.stop()
                loop.backend.teleport(task.initial_q)
                loop.start()  # restarts the Rate's schedule (not its statistics)
                loop.rate.stats = PeriodStats(loop.rate.period_s)
                gc.collect()
                if variant == "sleep":
                    stats = PeriodStats(period)
                    for _ in range(ticks):
                        start = time.monotonic()
                        loop.tick(policy)  # paced=False: its Rate never sleeps
                        work_ms.append((time.monotonic() - start) * 1e3)
                        time.sleep(period)
                        stats.tick(time.monotonic())
                    figures = _period_figures(np.asarray(stats.periods), period)
                    figures["overruns"] = int(sum(1 for w in work_ms[-ticks:] if w > period * 1e3))
                else:
                    try:
                        if variant == "rate_fifo":
                            _set_fifo(True)
                        for _ in range(ticks):
                            loop.tick(policy)
                    finally:
                        if variant == "rate_fifo":
                            _set_fifo(False)
                    stats = loop.rate.stats
                    figures = _period_figures(np.asarray(stats.periods), period)
                    figures["overruns"] = stats.overruns
                runs[variant].append(figures)
        for loop in loops.values():
            loop.stop()
            loop.backend.disconnect()

        def combine(figures: list[dict]) -> dict:
            out = {k: _summary([f[k] for f in figures]) for k in
                   ("jitter_median_ms", "jitter_p99_ms", "period_mean_ms", "drift_ms")}
            out["jitter_max_ms"] = max(f["jitter_max_ms"] for f in figures)
            out["overruns"] = sum(f["overruns"] for f in figures)
            return out

        entry = {"ticks_per_run": ticks, **{v: combine(runs[v]) for v in variants},
                 "tick_work_ms": _summary(work_ms), "runs": runs}
        if rate_hz == JITTER_GOAL_HZ:
            entry["goal_p99_ms"] = JITTER_P99_GOAL_MS
            entry["pass"] = entry["rate"]["jitter_p99_ms"]["median"] <= JITTER_P99_GOAL_MS
        results[f"{rate_hz:g}"] = entry
    return results


# --- report --------------------------------------------------------------------------------------

def _verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def _spread(summary: dict) -> str:
    """Half the min-max range as a percentage of the median: how noisy the repeats were."""
    if summary["median"] == 0:
        return ""
    return f"±{50 * (summary['max'] - summary['min']) / abs(summary['median']):.0f}%"


def _ms(summary: dict, digits: int = 3) -> str:
    return f"{summary['median']:.{digits}f} {_spread(summary)}"


def _ms_abs(summary: dict) -> str:
    """Median ± half the min-max range, both in ms (for figures that can be ~0, like jitter)."""
    return f"{summary['median']:.3f} ±{(summary['max'] - summary['min']) / 2:.3f}"


TICK_ROWS = (
    ("bare_fk", "pinocchio.forwardKinematics alone (baseline)"),
    ("fk_points", "ArmKinematics.fk_points(q)"),
    ("observe", "ControlLoop.observe(state)"),
    ("safety", "SafetyLayer.filter"),
    ("observe_safety", "observe + safety filter"),
    ("policy_torch", "policy forward, torch (64,64) tanh MLP"),
    ("policy_numpy", "  same MLP in NumPy (reference)"),
    ("observe_policy_safety", "observe + torch policy + safety filter"),
    ("loop_tick", "ControlLoop.tick, I/O-free backend, torch policy"),
)


def print_report(console: Console, results: dict) -> None:
    tick = results["tick"]
    table = Table(title=f"1. Per-tick overhead ({tick['ticks']:,} recorded states of task "
                        f"{results['meta']['task']!r}, every variant interleaved per tick)",
                  box=box.SIMPLE_HEAD, title_justify="left")
    for column in ("what is timed", "median ms", "p99 ms", "max ms", "/ bare FK",
                   f"goal <= {TICK_GOAL_MS:g} ms"):
        table.add_column(column, justify="left" if column == "what is timed" else "right")
    bare = tick["variants"]["bare_fk"]["median_ms"]["median"]
    for key, label in TICK_ROWS:
        v = tick["variants"][key]
        table.add_row(label, _ms(v["median_ms"], 4), _ms(v["p99_ms"], 4), f"{v['max_ms']:.3f}",
                      f"{v['median_ms']['median'] / bare:.1f}",
                      _verdict(tick["pass"]) if key == "observe_safety" else "")
    console.print(table)
    stages = ", ".join(f"{k} {v}" for k, v in tick["safety_stage_counts"].items())
    console.print(f"observe + safety / bare FK = {tick['observe_safety_over_bare_fk']:.1f}; "
                  f"safety counters of the observe + safety row (recorded torques): {stages}")
    if tick["safety_latched"]:
        console.print(f"WARNING safety layer latched during the tick benchmark: "
                      f"{tick['safety_latched']}")

    c = results["can"]
    table = Table(title="2. CAN round trip, 7 joints, python-can virtual bus, two threads "
                        "(one exchange = 7 commands out, 7 states back)",
                  box=box.SIMPLE_HEAD, title_justify="left")
    for column in ("exchange", "median ms", "p99 ms", "max ms", "goal"):
        table.add_column(column, justify="left" if column == "exchange" else "right")

    def row(label: str, d: dict, goal: str = "") -> None:
        table.add_row(label, _ms(d["median_ms"]), _ms(d["p99_ms"]), f"{d['max_ms']:.2f}", goal)

    echo, b = c["echo"], c["backend"]
    row("raw can.Message, no encode/decode (baseline)", echo["raw"])
    row("frames.py/cantools encode + decode, echo drive", echo["cantools"],
        f"median <= {CAN_MEDIAN_GOAL_MS:g}: {_verdict(c['median_pass'])}, "
        f"p99 <= {CAN_P99_GOAL_MS:g}: {_verdict(c['p99_pass'])}")
    row("CanBackend.write -> read, SimMotorNode lockstep", b["round_trip"])
    row(f"  of which physics ({b['physics_steps_per_exchange']} mj_steps)", b["physics"])
    row("  round trip - physics (per exchange)", b["round_trip_minus_physics"])
    if "raw_one_cpu" in echo:
        cpu = c["one_cpu_cpus"][0]
        row(f"raw, every thread on CPU {cpu}", echo["raw_one_cpu"])
        row(f"cantools, every thread on CPU {cpu}", echo["cantools_one_cpu"])
        row(f"CanBackend round trip, every thread on CPU {cpu}", b["round_trip_one_cpu"])
        row("  round trip - physics", b["round_trip_minus_physics_one_cpu"])
    console.print(table)
    codec = c["codec"]
    console.print(f"cantools/raw = {c['cantools_over_raw']:.2f} (+{c['cantools_minus_raw_ms']:.3f} "
                  f"ms per exchange); codec CPU for one exchange, single-threaded (7 x encode + "
                  f"decode, both directions): {codec['cpu_per_exchange_us']:.0f} µs")
    console.print("codec µs/call: " + ", ".join(
        f"{name} {s['median']:.1f}" for name, s in codec["per_call_us"].items()))

    table = Table(title="3. Loop pacing: |period - nominal| over ControlLoop.tick on MuJoCo "
                        "(read, observe, safety, fast-paced write)",
                  box=box.SIMPLE_HEAD, title_justify="left")
    for column in ("rate", "pacing", "ticks", "median ms", "p99 ms", "max ms", "period ms",
                   "drift ms", "overruns", "goal"):
        table.add_column(column, justify="left" if column in ("rate", "pacing") else "right",
                         no_wrap=column in ("rate", "pacing", "goal"))
    for hz, entry in results["jitter"].items():
        for key, label in (("rate", "Rate"), ("sleep", "sleep(period) (baseline)"),
                           ("rate_fifo", f"Rate, SCHED_FIFO {FIFO_PRIORITY}")):
            if key not in entry:
                continue
            r = entry[key]
            goal = ""
            if key == "rate" and "pass" in entry:
                goal = f"p99 <= {entry['goal_p99_ms']:g}: {_verdict(entry['pass'])}"
            ticks = f"{entry['ticks_per_run']} x {len(entry['runs'][key])}"
            table.add_row(f"{hz} Hz", label, ticks,
                          _ms_abs(r["jitter_median_ms"]), _ms_abs(r["jitter_p99_ms"]),
                          f"{r['jitter_max_ms']:.3f}", f"{r['period_mean_ms']['median']:.3f}",
                          f"{r['drift_ms']['median']:+.1f}", str(r["overruns"]), goal)
    console.print(table)
    works = ", ".join(f"{hz} Hz {e['tick_work_ms']['median']:.2f} ms"
                      for hz, e in results["jitter"].items())
    console.print(f"tick work (median, measured in the sleep runs): {works}; drift = sum of "
                  "(period - nominal) over a run, median over runs; ± here in ms (half the "
                  "min-max range over runs)")

    for mode, p in c["problems"].items():
        if any(p.values()):
            console.print(f"WARNING CAN {mode}: {p}")
    if b["faulty_reads"]:
        console.print(f"WARNING CanBackend: {b['faulty_reads']} reads had faults "
                      f"(counters {b['backend_counters']})")
    meta = results["meta"]
    passed = sum(meta["goals"].values())
    console.print(f"goals met: {passed}/{len(meta['goals'])}   "
                  f"({'quick' if meta['quick'] else 'default'} run, {meta['wall_s']:.1f} s; "
                  f"medians over {meta['counts']['tick_repeats']} / {meta['counts']['can_repeats']}"
                  f" / {meta['counts']['jitter_repeats']} repeats; ± is half the min-max range)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small counts (smoke test, < 15 s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write every number here")
    parser.add_argument("--seed", type=int, default=0, help="seed of the rollout and the policy")
    parser.add_argument("--task", default="reach", help="task whose scene and limits to use")
    args = parser.parse_args(argv)
    counts = QUICK_COUNTS if args.quick else DEFAULT_COUNTS
    started = time.perf_counter()
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)

    task = load_task(args.task)
    rng = np.random.default_rng(args.seed)
    results: dict = {
        "tick": bench_tick(task, counts, rng, args.seed),
        "can": bench_can(task, counts, rng),
        "jitter": bench_jitter(task, counts),
    }
    goals = {
        f"observe + safety median <= {TICK_GOAL_MS:g} ms": results["tick"]["pass"],
        f"CAN exchange median <= {CAN_MEDIAN_GOAL_MS:g} ms": results["can"]["median_pass"],
        f"CAN exchange p99 <= {CAN_P99_GOAL_MS:g} ms": results["can"]["p99_pass"],
    }
    for hz, entry in results["jitter"].items():
        if "pass" in entry:
            goals[f"Rate jitter p99 at {hz} Hz <= {JITTER_P99_GOAL_MS:g} ms"] = entry["pass"]
    results["meta"] = {
        "quick": args.quick, "seed": args.seed, "task": args.task,
        "counts": {**asdict(counts), "jitter_ticks": {f"{k:g}": v for k, v in
                                                      counts.jitter_ticks.items()}},
        "goals": goals, "wall_s": time.perf_counter() - started,
        "python": sys.version.split()[0], "numpy": np.__version__, "torch": torch.__version__,
        "mujoco": mujoco.__version__, "pinocchio": pin.__version__,
        "python_can": can.__version__, "cantools": cantools.__version__,
        "platform": platform.platform(), "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "thread_env": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                      "MKL_NUM_THREADS")},
    }
    print_report(Console(width=140), results)
    write_json(args.json, results)
    return 0  # a benchmark reports; it does not fail on a missed goal


if __name__ == "__main__":
    sys.exit(main())
