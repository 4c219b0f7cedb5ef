"""Gymnasium environments: one step is one control tick through the safety layer.

    import gymnasium as gym
    import robot_app                                             # registers one env per task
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

import contextlib
from collections.abc import Iterator

import gymnasium as gym
import numpy as np

from robot_app import env_ids, rewards
from robot_app.control import ControlLoop, reset_move
from robot_app.control.pd import JointMove
from robot_app.errors import ConfigError, FaultLatched
from robot_app.hal import open_backend
from robot_app.hal.base import Backend, BackendState
from robot_app.kinematics import ArmKinematics, task_reward
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import Task, load_task
from robot_app.types import OBS_DIM, POINTS_SLICE

ENV_IDS = env_ids()  # {id: task name} from tasks/, registered by `import robot_app`
RESET_MODES = ("teleport", "physical")


def make_backend(task: Task, backend: str | Backend = "mujoco", *,
                 resources: contextlib.ExitStack, pacing: str = "fast", time_scale: float = 1.0,
                 calibration=None, can_bus=None) -> Backend:
    """A Backend for `task`: a Backend instance as given, or a name of the HAL registry
    (robot_app.hal: "mujoco", "can"; "can" needs a calibration, and runs the simulated drives
    when the calibration's bus is "virtual"), opened in `resources`. Closing `resources`
    disconnects it and stops whatever it started beside it. Raises ConfigError for an unknown
    name or options the backend cannot take."""
    if isinstance(backend, Backend):
        return backend
    return resources.enter_context(open_backend(backend, task, pacing=pacing,
                                                time_scale=time_scale, calibration=calibration,
                                                can_bus=can_bus))


@contextlib.contextmanager
def make_arm(backend: str, task: str | Task, *, pacing: str = "fast", time_scale: float = 1.0,
             calibration=None, reset_mode: str | None = None,
             reset_noise_rad: float | None = None) -> Iterator[PR2Env]:
    """A ready PR2Env on the named backend of the HAL registry; closed on exit (the backend
    disconnected: zero torque, drives disabled; simulated drives stopped).

    pacing, time_scale: MuJoCo's (the CAN arm always runs in real time). calibration: a name in
    calibration/, a path or a Calibration; required by "can", and it tightens the safety limits
    on any backend. reset_mode: None picks "teleport" where the backend can (MuJoCo), else
    "physical" (a JointMove through the safety layer, taking robot time). reset_noise_rad: as
    PR2Env's (the training arm passes the task's training noise).
    """
    from robot_app.calibration import load_calibration

    task = task if isinstance(task, Task) else load_task(task)
    if isinstance(calibration, str):  # loaded once, for the backend and the safety limits
        calibration = load_calibration(calibration)
    with open_backend(backend, task, pacing=pacing, time_scale=time_scale,
                      calibration=calibration) as opened:
        mode = reset_mode or ("teleport" if hasattr(opened, "teleport") else "physical")
        env = PR2Env(task, backend=opened, pacing=pacing, time_scale=time_scale,
                     reset_mode=mode, calibration=calibration, reset_noise_rad=reset_noise_rad)
        try:
            yield env
        finally:
            env.close()


class PR2Env(gym.Env):
    """A PR2 left-arm task as a gymnasium environment.

    Args:
        task: a task name in tasks/, a path, or a Task.
        backend: "mujoco" (default), "can", or a Backend instance.
        pacing: MuJoCo pacing, "fast" (default) or "realtime"; the loop sleeps only in realtime
            or on the CAN backend.
        reset_mode: "teleport" (MuJoCo only) or "physical" (a JointMove to the start through the
            safety layer, taking robot time).
        calibration: for backend "can"; also tightens the safety limits when given.
        reset_noise_rad: the reset noise (rad, uniform ± per joint); None: the task's noise_rad,
            the starts every evaluation uses. The training arm passes the task's
            initial.training_noise.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str | Task = "reach", *, backend: str | Backend = "mujoco",
                 pacing: str = "fast", time_scale: float = 1.0, reset_mode: str = "teleport",
                 calibration=None, can_bus=None, reset_noise_rad: float | None = None) -> None:
        super().__init__()
        self.task = task if isinstance(task, Task) else load_task(task)
        if reset_noise_rad is None:
            reset_noise_rad = self.task.initial.noise_rad
        elif (isinstance(reset_noise_rad, bool) or not isinstance(reset_noise_rad, (int, float))
              or not 0.0 <= reset_noise_rad <= 0.5):
            raise ConfigError(f"reset_noise_rad must be a number of rad in [0, 0.5] (uniform ± "
                              f"per joint), got {reset_noise_rad!r}")
        self.reset_noise_rad = float(reset_noise_rad)
        if reset_mode not in RESET_MODES:
            raise ConfigError(f"reset_mode must be one of {RESET_MODES}, got {reset_mode!r}")
        if calibration is not None and isinstance(calibration, str):
            from robot_app.calibration import load_calibration

            calibration = load_calibration(calibration)
        # What the backend started beside it (the simulated drives of a virtual CAN bus):
        # released by close(), or at once if this constructor fails.
        self._resources = contextlib.ExitStack()
        try:
            self.backend = make_backend(self.task, backend, resources=self._resources,
                                        pacing=pacing, time_scale=time_scale,
                                        calibration=calibration, can_bus=can_bus)
            if reset_mode == "teleport" and not hasattr(self.backend, "teleport"):
                raise ConfigError(f"backend {self.backend.name!r} cannot teleport; use "
                                  f"reset_mode='physical'")
        except BaseException:
            self._resources.close()
            raise
        self.reset_mode = reset_mode
        self.kinematics = ArmKinematics.from_task(self.task)
        self.safety = SafetyLayer(SafetyLimits.from_task(self.task, calibration),
                                  check_state_age=not self.backend.physics_waits_for_commands)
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

    # The physical reset's controller: (task, q_goal rad, kinematics) -> a callable from the
    # observation to torques (N·m), which pass the safety layer like a policy's.
    reset_controller = JointMove

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode at the task's initial configuration plus uniform reset noise
        (reset_noise_rad, rad per joint).

        options: {"initial_q": (7,) rad} starts exactly there instead (no noise).
        """
        super().reset(seed=seed)
        options = options or {}
        q0 = np.asarray(options.get("initial_q", self.task.initial_q), dtype=float).copy()
        noise = self.reset_noise_rad if "initial_q" not in options else 0.0
        if noise > 0:
            q0 = np.clip(q0 + self.np_random.uniform(-noise, noise, q0.shape),
                         self.kinematics.lower, self.kinematics.upper)
        # An episode boundary clears only a fault that a bad policy output alone latched (a
        # NaN action in simulation). An e-stop, and any fault of the arm (stale joint, drive
        # fault, bus error), stay latched until the operator's reset (clear_estop).
        self.safety.clear_policy_fault()
        if self.loop.fault_latched:
            why = self.safety.reason or f"backend: {self.backend.fault_reason}"
            raise FaultLatched(f"the arm has a latched fault ({why}); fix its cause, then the "
                               f"operator's reset clears it (panel: Reset; code: clear_estop())")
        if self.reset_mode == "teleport":
            if self.backend.state != BackendState.DISCONNECTED:
                self.loop.stop()
            else:
                self.backend.connect()
            self.backend.teleport(q0)
            observation = self.loop.start()
            reset_time, outcome = 0.0, reset_move.TELEPORTED
        else:
            observation = self.loop.start()
            began = self.loop.last_state.robot_time
            observation, outcome = self._move_physically(q0, observation)
            reset_time = float(self.loop.last_state.robot_time - began)
        self._steps = 0
        self._observation = observation
        info = self._info(observation, None)
        info["reset_robot_time_s"] = reset_time  # the physical move took this robot time (s)
        # reset_move.REACHED, ...; one of reset_move.AWAY_FROM_START: the episode starts where
        # the arm was left, not at its start (pressed against the scene, timed out, stopped)
        info["reset_outcome"] = outcome
        return observation.astype(np.float32), info

    def step(self, action):
        if self._observation is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        # The raw action goes to the safety layer, which refuses anything but 7 real numbers
        # (a bool, a string or a complex value latches a fault and sends zero torque).
        command = self.loop.act(action, fresh=True)
        action = np.asarray(command.torques if _not_numeric(action) else action, dtype=float)
        self.loop.wait()
        state, observation = self.loop.sense()
        scored = np.clip(np.nan_to_num(action, nan=0.0), -self.task.torque_limits,
                         self.task.torque_limits) if action.shape == (7,) else np.zeros(7)
        reward = float(self.reward_fn(self._observation, scored, observation))
        if not np.isfinite(reward):  # a state the safety layer rejected: score it as worst seen
            reward = float(self.reward_fn(self._observation, scored, self._observation))
        self._observation = observation
        self._steps += 1
        # A reading with faults ends the episode now (the safety layer latches it with the
        # next command, which is zero torque either way).
        terminated = self.safety.estopped or self.safety.faulted or not state.ok
        truncated = self._steps >= self.task.control.horizon_steps
        return (observation.astype(np.float32), reward, terminated, truncated,
                self._info(observation, command))

    def close(self) -> None:
        if self.backend.state != BackendState.DISCONNECTED:
            self.backend.disconnect()
        self._resources.close()

    # -- for model-based learners and operators -------------------------------------------
    def reward_fn(self, obs, action, next_obs):
        """The task's batched reward (numpy or torch), the same maths as every step's reward."""
        return rewards.reward(obs, action, next_obs, self._reward_task)

    def clear_estop(self) -> dict:
        """The operator's explicit reset of a latched e-stop or fault (the backend's FAULT too:
        its drives are disabled, and the next reset() enables them again)."""
        return self.loop.clear_estop()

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
                         tolerance_rad: float = 0.02,
                         timeout_s: float = 10.0) -> tuple[np.ndarray, str]:
        """A move to q_goal through the loop and the safety layer (robot time passes), guarded
        against pushing into the scene (robot_app.control.reset_move.move_to_start: the
        straight JointMove, a detour when it is pressed or stuck, the push ended when nothing
        frees the arm).
        It ends within tolerance_rad of q_goal and 0.05 rad/s, or at timeout_s. Returns (the
        last observation, the outcome: reset_move.REACHED, DETOURED, STALLED, ...)."""

        def step(torques: np.ndarray) -> np.ndarray | None:
            if self.safety.estopped or self.safety.faulted:
                return None  # zero torque is being sent: the move is over (the operator resets)
            self.loop.act(torques)
            self.loop.wait()
            _, following = self.loop.sense()
            return following

        observation, outcome, _ = reset_move.move_to_start(
            self.reset_controller, self.task, self.kinematics, q_goal, observation, step,
            tolerance_rad=tolerance_rad, timeout_s=timeout_s)
        return observation, outcome


def _not_numeric(action) -> bool:
    """True unless `action` converts to real numbers without reinterpretation (no bools,
    strings, complex values or objects)."""
    try:
        return np.asarray(action).dtype.kind not in "iuf"
    except Exception:  # noqa: BLE001 - anything that is not even an array
        return True
