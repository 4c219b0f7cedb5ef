"""A joint-space PD controller with gains from the arm's inertia, for scripted motion and
physical resets. Its torques are policy outputs like any other: they pass the safety layer.

    tau = Kp (q_goal - q) - Kd qd,  Kp = I w^2,  Kd = max(2 I w - b, 0)   [N·m]

I is the diagonal of the joint-space inertia at the task's initial configuration (kg·m², from
the MuJoCo model of the task), b the URDF joint damping, w the bandwidth (rad/s): a critically
damped response that stays stable at a 10 Hz zero-order hold for w around 4 rad/s.
"""

from __future__ import annotations

import functools

import numpy as np

from robot_app.tasks import Task
from robot_app.types import POINTS_SLICE, Q_SLICE, QD_SLICE


@functools.lru_cache(maxsize=16)
def _gains(task_json: str, bandwidth_rad_s: float) -> tuple[np.ndarray, np.ndarray]:
    from robot_app.robot.sim import ArmSim

    task = Task.model_validate_json(task_json)
    sim = ArmSim(task)
    sim.reset(task.initial_q)
    inertia = sim.joint_inertia()
    kp = inertia * bandwidth_rad_s**2
    kd = np.maximum(2.0 * inertia * bandwidth_rad_s - sim.joint_damping, 0.0)
    return kp, kd


class PDController:
    """Tracks joint waypoints (rad); advances when the object points are within `tolerance_m`."""

    def __init__(self, task: Task, waypoints, *, kinematics=None, bandwidth_rad_s: float = 4.0,
                 tolerance_m: float = 0.01) -> None:
        self.kp, self.kd = _gains(task.model_dump_json(), bandwidth_rad_s)
        self.limits = task.torque_limits
        self.waypoints = [np.asarray(w, dtype=float) for w in waypoints]
        self.kinematics, self.tolerance_m = kinematics, tolerance_m
        self.index = 0
        self._waypoint_points = ([kinematics.fk_points(w) for w in self.waypoints]
                                 if kinematics is not None else None)

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        q, qd = observation[Q_SLICE], observation[QD_SLICE]
        if self._waypoint_points is not None:
            points = observation[POINTS_SLICE]
            while (self.index < len(self.waypoints) - 1 and
                   np.linalg.norm(self._waypoint_points[self.index] - points) < self.tolerance_m):
                self.index += 1
        goal = self.waypoints[self.index]
        return np.clip(self.kp * (goal - q) - self.kd * qd, -self.limits, self.limits)


class JointMove:
    """The physical reset's move to one joint configuration: computed torque on the arm's
    joint-space inertia and damping, discretized exactly for the 10 Hz zero-order hold, and
    scaled down as a whole to fit the task's torque limits.

        a   = k_p (q_goal - q) - k_d qd                  (rad/s², the designed acceleration)
        tau = s (M(q) W(q) a + B qd),  s in (0, 1] the largest with |tau| <= the limits [N·m]

    M(q) is the 7x7 joint-space inertia at the current configuration (Pinocchio's CRBA, kg·m²)
    and B the diagonal URDF joint damping (N·m·s/rad). Over one period the arm obeys
    M qdd = tau - B qd with tau held, so qd(T) = Phi qd(0) + Gamma tau, Phi = exp(-M⁻¹B T).
    The torque above is the exact solution of qd(T) = qd(0) + T a: B qd cancels the damping
    over the whole period, and W = B^-1/2 V diag(l T / (1 - exp(-l T))) V^T B^1/2 (V, l: the
    eigenvectors and eigenvalues of B^1/2 M⁻¹ B^1/2) makes up for the velocity the damping
    takes within the period, which a plain M a + B qd misses: 30 % of the commanded
    acceleration on the wrist roll (B/M = 8 1/s), enough to overshoot its settle test. Every
    joint then is a double integrator under the hold, and

        k_p = (1 - p)² / T²,  k_d = (1 - p)(3 + p) / (2 T),  p = exp(-w T)

    put both closed-loop poles of that sampled system at z = p (critically damped). Here
    w = 10 rad/s; the loop stays stable for an inertia model up to 1.88x too heavy
    (2 / (k_d T)), and a lighter one only slows it.

    Why not the alternatives (benchmarks/bench_reset.py, 12 resets per task and case):
    - PDController's continuous-time design on the diagonal inertia at the start pose cannot
      go past w = 4 rad/s at 10 Hz: the wrist joints' effective inertia over the range
      (0.007-0.015 kg·m²) is a third of that diagonal, and their damping then reverses their
      motion every period (a 2-period oscillation that the 0.05 rad/s settle test waits out).
    - Computed torque clipped joint by joint: a clipped joint no longer gets the torque the
      coupling terms of the others assumed. After exploration had spun the upper-arm roll
      2.4 rad away, the coupling drove the shoulder lift down at 10 N·m and pressed the
      forearm onto the table for the whole 10 s timeout (shape matching and lego stacking).
      Scaling the whole acceleration keeps the joints coordinated instead: the move goes
      where the unsaturated one would, only slower.
    - Scaling only the inertial term, s M W a + B qd (the controller until 2026-12-25): a
      shoulder at its top speed (10 N·m against 10 N·m·s/rad of damping, 1 rad/s) leaves no
      room, s = 0, and every joint then gets only B qd, which cancels its own damping: the
      light joints spin on freely, pushed along their motion. After an untrained policy's
      flail the forearm roll went 3.3 rad past its goal, and moves ended at the 10 s timeout
      1.1-4.7 rad from the start (tests/sim/test_joint_move.py; benchmarks/bench_reset.py,
      "flailing"). Scaling the damping term with the rest keeps (1 - s) of the joints' own
      damping while the move is torque-limited: it only slows.
    - Coriolis and centrifugal terms (Pinocchio's RNEA): no measurable change at these speeds.
    The shoulders are torque-limited, not gain-limited: 10 N·m against 10 N·m·s/rad of damping
    is 1 rad/s at most.
    """

    def __init__(self, task: Task, q_goal, kinematics, *, bandwidth_rad_s: float = 10.0) -> None:
        self.period_s = 1.0 / task.control.rate_hz
        pole = float(np.exp(-bandwidth_rad_s * self.period_s))
        self.kp = (1.0 - pole) ** 2 / self.period_s**2  # 1/s², per unit inertia
        self.kd = (1.0 - pole) * (3.0 + pole) / (2.0 * self.period_s)  # 1/s
        self.q_goal = np.asarray(q_goal, dtype=float)
        self.kinematics = kinematics
        # A joint without damping is the plain double integrator (its factor in W is 1).
        self.damping = np.maximum(kinematics.joint_damping, 1e-9)
        self._root = np.sqrt(self.damping)
        self.limits = task.torque_limits

    def _hold_gain(self, inertia: np.ndarray) -> np.ndarray:
        """W = B^-1/2 V diag(l T / (1 - exp(-l T))) V^T B^1/2 (see the class docstring)."""
        modes, vectors = np.linalg.eigh(self._root[:, None] * np.linalg.inv(inertia)
                                        * self._root[None, :])
        decay = np.maximum(modes, 0.0) * self.period_s
        gain = np.where(decay > 1e-9, decay / -np.expm1(-np.maximum(decay, 1e-9)), 1.0)
        return (vectors * gain) @ vectors.T * (self._root[None, :] / self._root[:, None])

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        q, qd = observation[Q_SLICE], observation[QD_SLICE]
        acceleration = self.kp * (self.q_goal - q) - self.kd * qd  # rad/s², per joint
        inertia = self.kinematics.mass_matrix(q)
        # N·m: the designed torque; B qd cancels the joints' own viscous damping
        designed = inertia @ (self._hold_gain(inertia) @ acceleration) + self.damping * qd
        # The largest s <= 1 with every |s * designed| within its limit (always > 0).
        scale = min(1.0, float(np.min(self.limits / np.maximum(np.abs(designed), 1e-12))))
        return np.clip(scale * designed, -self.limits, self.limits)
