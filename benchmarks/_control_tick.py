"""bench_control.py, section 1: per-tick overhead of the control path on a recorded rollout.

Every variant (bare Pinocchio FK as the baseline, fk_points, observe, the safety filter, a torch
policy, the whole ControlLoop.tick on an I/O-free backend) is timed on each recorded state in
turn, interleaved per tick. See benchmarks/README.md, "bench_control.py".
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable

import numpy as np
import pinocchio as pin
import torch

from robot_app.control import ControlLoop
from robot_app.control.pd import PDController
from robot_app.hal.base import Backend
from robot_app.hal.mujoco import MujocoBackend
from robot_app.kinematics import ArmKinematics
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import Task
from robot_app.types import N_JOINTS, OBS_DIM, JointState, SafeCommand
from _control_common import (EPISODE_TICKS, POLICY_HIDDEN, TICK_GOAL_MS, Counts,
                             distribution)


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

    result = {name: distribution(s) for name, s in samples.items()}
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
