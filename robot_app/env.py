"""Gymnasium environments: one step is one control tick through the safety layer.

    import gymnasium as gym
    import robot_app.env                                         # registers the envs
    env = gym.make("robot_app/PR2Reach-v0")                      # MuJoCo, fast pacing
    env = gym.make("robot_app.env:robot_app/PR2Reach-v0")        # the same, importing for you
    env = gym.make("robot_app/PR2Reach-v0", pacing="realtime")   # robot time = wall time
    env = gym.make("robot_app/PR2Reach-v0", backend="can", calibration="sim", reset_mode="physical")

Observation: 23 float32 (7 q rad, 7 qd rad/s, 9 object-point coordinates m, base frame).
Action: 7 torques (N·m) in the task's limits; whatever the action, the safety layer decides what
is sent (`info["torque_sent"]`). `env.unwrapped.reward_fn(obs, action, next_obs)` is the same
batched reward (numpy or torch) for imagined transitions; the env scores each step with the
action clipped to the task's torque limits, and model-based learners should clip the same way.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from robot_app import rewards
from robot_app.control import ControlLoop
from robot_app.control.pd import PDController
from robot_app.errors import ConfigError
from robot_app.hal.base import Backend, BackendState
from robot_app.kinematics import ArmKinematics, task_reward
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import Task, load_task
from robot_app.types import OBS_DIM, POINTS_SLICE

ENV_IDS = {
    "robot_app/PR2Reach-v0": "reach",
    "robot_app/PR2ShapeMatching-v0": "shape_matching",
    "robot_app/PR2LegoStacking-v0": "lego_stacking",
}
RESET_MODES = ("teleport", "physical")


def make_backend(task: Task, backend: str | Backend = "mujoco", *, pacing: str = "fast",
                 time_scale: float = 1.0, calibration=None, can_bus=None) -> Backend:
    """A Backend for `task`: "mujoco", "can" (needs a calibration), or a Backend instance."""
    if isinstance(backend, Backend):
        return backend
    if backend == "mujoco":
        from robot_app.hal.mujoco import MujocoBackend

        return MujocoBackend(task, pacing=pacing, time_scale=time_scale)
    if backend == "can":
        from robot_app.calibration import load_calibration
        from robot_app.hal.can.driver import CanBackend

        if calibration is None:
            raise ConfigError("backend 'can' needs a calibration (a name in calibration/ or a path)")
        calibration = load_calibration(calibration) if isinstance(calibration, str) else calibration
        return CanBackend(calibration, bus=can_bus)
    raise ConfigError(f"unknown backend {backend!r}: use 'mujoco' or 'can'")


class PR2Env(gym.Env):
    """A PR2 left-arm task as a gymnasium environment.

    Args:
        task: a task name in tasks/, a path, or a Task.
        backend: "mujoco" (default), "can", or a Backend instance.
        pacing: MuJoCo pacing, "fast" (default) or "realtime"; the loop sleeps only in realtime
            or on the CAN backend.
        reset_mode: "teleport" (MuJoCo only) or "physical" (a PD move to the start through the
            safety layer, taking robot time).
        calibration: for backend "can"; also tightens the safety limits when given.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str | Task = "reach", *, backend: str | Backend = "mujoco",
                 pacing: str = "fast", time_scale: float = 1.0, reset_mode: str = "teleport",
                 calibration=None, can_bus=None) -> None:
        super().__init__()
        self.task = task if isinstance(task, Task) else load_task(task)
        if reset_mode not in RESET_MODES:
            raise ConfigError(f"reset_mode must be one of {RESET_MODES}, got {reset_mode!r}")
        self.backend = make_backend(self.task, backend, pacing=pacing, time_scale=time_scale,
                                    calibration=calibration, can_bus=can_bus)
        if reset_mode == "teleport" and not hasattr(self.backend, "teleport"):
            raise ConfigError(f"backend {self.backend.name!r} cannot teleport; use reset_mode='physical'")
        self.reset_mode = reset_mode
        if calibration is not None and isinstance(calibration, str):
            from robot_app.calibration import load_calibration

            calibration = load_calibration(calibration)
        self.kinematics = ArmKinematics.from_task(self.task)
        self.safety = SafetyLayer(SafetyLimits.from_task(self.task, calibration))
        paced = pacing == "realtime" or self.backend.name != "mujoco"
        self.loop = ControlLoop(self.backend, self.kinematics, self.safety,
                                rate_hz=self.task.control.rate_hz, paced=paced,
                                time_scale=time_scale)
        limits = self.task.torque_limits.astype(np.float32)
        self.action_space = gym.spaces.Box(-limits, limits, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), dtype=np.float32)
        self._reward_task = task_reward(self.task)  # targets (m, base frame) and weights
        self._target = self._reward_task.target_points.ravel()
        self._observation: np.ndarray | None = None
        self._steps = 0

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode at the task's initial configuration plus uniform reset noise.

        options: {"initial_q": (7,) rad} starts exactly there instead (no noise).
        """
        super().reset(seed=seed)
        options = options or {}
        q0 = np.asarray(options.get("initial_q", self.task.initial_q), dtype=float).copy()
        noise = self.task.initial.noise_rad if "initial_q" not in options else 0.0
        if noise > 0:
            q0 = np.clip(q0 + self.np_random.uniform(-noise, noise, q0.shape),
                         self.kinematics.lower, self.kinematics.upper)
        if not self.safety.estopped:  # an e-stop needs the operator's reset (clear_estop)
            self.safety.reset()
        if self.reset_mode == "teleport":
            if self.backend.state != BackendState.DISCONNECTED:
                self.loop.stop()
            else:
                self.backend.connect()
            self.backend.teleport(q0)
            observation = self.loop.start()
            reset_time = 0.0
        else:
            observation = self.loop.start()
            began = self.loop.last_state.robot_time
            observation = self._move_physically(q0, observation)
            reset_time = float(self.loop.last_state.robot_time - began)
        self._steps = 0
        self._observation = observation
        info = self._info(observation, None)
        info["reset_robot_time_s"] = reset_time  # the physical move took this robot time (s)
        return observation.astype(np.float32), info

    def step(self, action):
        if self._observation is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        action = np.asarray(action, dtype=float)
        command = self.loop.act(action, fresh=True)
        self.loop.wait()
        _, observation = self.loop.sense()
        scored = np.clip(np.nan_to_num(action, nan=0.0), -self.task.torque_limits,
                         self.task.torque_limits) if action.shape == (7,) else np.zeros(7)
        reward = float(self.reward_fn(self._observation, scored, observation))
        if not np.isfinite(reward):  # a state the safety layer rejected: score it as worst seen
            reward = float(self.reward_fn(self._observation, scored, self._observation))
        self._observation = observation
        self._steps += 1
        terminated = self.safety.estopped or self.safety.faulted
        truncated = self._steps >= self.task.control.horizon_steps
        return (observation.astype(np.float32), reward, terminated, truncated,
                self._info(observation, command))

    def close(self) -> None:
        if self.backend.state != BackendState.DISCONNECTED:
            self.backend.disconnect()

    # -- for model-based learners and operators -------------------------------------------
    def reward_fn(self, obs, action, next_obs):
        """The task's batched reward (numpy or torch), the same maths as every step's reward."""
        return rewards.reward(obs, action, next_obs, self._reward_task)

    def clear_estop(self) -> dict:
        """The operator's explicit reset of a latched e-stop or fault."""
        return self.safety.reset()

    # -- helpers ---------------------------------------------------------------------------
    def _info(self, observation: np.ndarray, command) -> dict:
        distance = float(np.linalg.norm(observation[POINTS_SLICE] - self._target))
        info = {
            "distance": distance,
            "is_success": bool(distance < self.task.success_threshold_m),
            "robot_time": float(self.loop.last_state.robot_time),
            "torque_sent": (np.zeros(7) if command is None else np.array(command.torques)),
            "safety": {"stages": () if command is None else command.stages,
                       "zero_reason": "" if command is None else command.zero_reason,
                       "estopped": self.safety.estopped, "faulted": self.safety.faulted},
        }
        return info

    def _move_physically(self, q_goal: np.ndarray, observation: np.ndarray,
                         tolerance_rad: float = 0.02, timeout_s: float = 10.0) -> np.ndarray:
        """A PD move to q_goal through the loop and the safety layer (robot time passes)."""
        controller = PDController(self.task, [q_goal])
        start = self.loop.last_state.robot_time
        while self.loop.last_state.robot_time - start < timeout_s:
            q, qd = observation[:7], observation[7:14]
            if np.max(np.abs(q - q_goal)) < tolerance_rad and np.max(np.abs(qd)) < 0.05:
                break
            self.loop.act(controller(observation))
            self.loop.wait()
            _, observation = self.loop.sense()
        return observation


def register_envs() -> None:
    """Register the three task envs with gymnasium (runs when robot_app.env is imported)."""
    for env_id, task_name in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="robot_app.env:PR2Env", kwargs={"task": task_name})


register_envs()
