"""Robot time of the physical reset move, per task: what every training episode pays on top of
its 3 s (issue 16's target: a median of at most 1.5 s per reset on every task).

    .venv/bin/python benchmarks/bench_reset.py [--quick] [--episodes N] [--json FILE]

The reset is PR2Env's: a move to the task's start (plus its reset noise) through the control
loop and the safety layer, on the MuJoCo arm, ending when every joint is within 0.02 rad and
0.05 rad/s of it (or after 10 s). Two controllers, measured in the same run:

- "JointMove": the default (robot_app.control.pd.JointMove), computed torque on M(q) with a
  discrete-time design at 10 rad/s, scaled as a whole to the torque limits;
- "JointMove, B qd unscaled": the same until 2026-12-25, which scaled only the inertial term
  and always added the full damping cancellation B qd (it anti-damps the light joints while a
  shoulder runs at its top speed; see JointMove's docstring);
- "PD 4 rad/s": the baseline both replaced, PDController's diagonal-inertia PD.

Robot time is simulated time, so the figures do not depend on the CPU; the script reports and
never fails on a miss. "past goal" is the furthest any joint went beyond its goal during the
move (rad), "timeouts" the moves that ended at the 10 s timeout. Each episode before a reset is
one of:

- "exploring": 30 steps of uniform random torques at half the task's limits (an early episode);
- "flailing": a whole horizon of uniform random torques at the full limits (what an untrained
  policy does in a run's first trajectories);
- "from target": the arm placed at the reach target (a late, successful reach episode).

"detoured" counts the moves that were pressed against the scene (or stuck) and reached the
start by the detour (robot_app.control.reset_move), "away" those that ended away from it
(stalled after the detour, or timed out). A last table replays four poses where flailing lego stacking policies left the
arm, under the table's near edge, with the guard and without it (the straight move alone).

--quick: 4 resets per task and case instead of 12, JointMove only (no baseline), and the
wedged poses with the guard only; about 15 s.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_app import cpu  # noqa: E402
from robot_app.control import reset_move  # noqa: E402
from robot_app.control.pd import JointMove, PDController  # noqa: E402
from robot_app.types import Q_SLICE, QD_SLICE  # noqa: E402
from robot_app.env import PR2Env  # noqa: E402
from robot_app.tasks import load_task  # noqa: E402

TASKS = ("reach", "shape_matching", "lego_stacking")
TARGET_S = 1.5  # the median per reset


class UnscaledDampingJointMove(JointMove):
    """JointMove before 2026-12-25: s M W a + B qd, s the largest that fits the limits (0 when
    the damping term alone fills one), then clipped."""

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        q, qd = observation[Q_SLICE], observation[QD_SLICE]
        acceleration = self.kp * (self.q_goal - q) - self.kd * qd  # rad/s²
        inertia = self.kinematics.mass_matrix(q)
        inertial = inertia @ (self._hold_gain(inertia) @ acceleration)  # N·m
        damping = self.damping * qd  # N·m
        magnitude = np.abs(inertial)
        moving = magnitude > 1e-12
        room = self.limits - np.sign(inertial) * damping
        scale = float(np.clip(np.min(room[moving] / magnitude[moving], initial=1.0), 0.0, 1.0))
        return np.clip(scale * inertial + damping, -self.limits, self.limits)


CONTROLLERS = {
    "JointMove": JointMove,
    "JointMove, B qd unscaled": UnscaledDampingJointMove,
    "PD 4 rad/s": lambda task, q_goal, kinematics: PDController(task, [q_goal]),
}
CASES = ("exploring", "flailing", "from target")
TIMEOUT_S = 10.0  # PR2Env's physical reset gives up after this much robot time


def _recording(make_controller, moves: list):
    """A reset_controller factory that records, per move, how far any joint went beyond its
    goal (rad; 0 if none crossed it): the controller sees every observation of the move."""
    def factory(task, q_goal, kinematics):
        controller = make_controller(task, q_goal, kinematics)
        goal = np.asarray(q_goal, dtype=float)
        move = {"start_error": None, "past_goal_rad": 0.0}
        moves.append(move)

        def command(observation):
            error = observation[Q_SLICE] - goal
            if move["start_error"] is None:
                move["start_error"] = np.sign(error)
            beyond = float(np.max(-error * move["start_error"]))
            move["past_goal_rad"] = max(move["past_goal_rad"], beyond)
            return controller(observation)
        return command
    return factory


# Where flailing lego stacking policies left the arm (rad; trajectory ends of four realtime
# runs, 2026-12-25): the upper arm and the elbow under the table's near edge, where the
# straight move presses the shoulder lift up into the table top at its 10 N·m limit.
WEDGED_UNDER_THE_TABLE_RAD = {
    "elbow under the edge": [-0.019, 0.699, -0.37, -2.137, 1.85, -1.603, 3.13],
    "forearm rolled over": [0.075, 0.837, -0.655, -2.305, 3.04, -0.085, 2.065],
    "upper arm rolled out": [0.342, 0.478, 1.065, -1.669, 2.606, -1.99, 2.087],
    "shoulder lifted low": [0.113, 1.262, -0.612, -1.933, 1.992, -1.083, 1.768],
}


@contextlib.contextmanager
def unguarded():
    """The straight move alone, as before the guard: no stall ever ends or detours it."""
    update = reset_move.StallGuard.update
    reset_move.StallGuard.update = lambda self, *args: ""
    try:
        yield
    finally:
        reset_move.StallGuard.update = update


def wedged_reset(q, *, guarded: bool = True) -> dict:
    """The physical reset of lego stacking's arm placed at rest at q (rad): its outcome, robot
    seconds, the torques written to the backend (N·m) and the final joint error (rad)."""
    env = PR2Env("lego_stacking", reset_mode="teleport")
    try:
        env.reset(options={"initial_q": np.asarray(q, dtype=float)})
        env.reset_mode = "physical"
        sent = []
        write = env.backend.write
        env.backend.write = lambda command: (sent.append(np.array(command.torques)),
                                             write(command))[1]
        with contextlib.nullcontext() if guarded else unguarded():
            _, info = env.reset(options={"initial_q": env.task.initial_q})
        return {"outcome": info["reset_outcome"], "seconds": float(info["reset_robot_time_s"]),
                "sent": np.array(sent), "limits": env.task.torque_limits,
                "error_rad": float(np.max(np.abs(env.loop.last_state.q - env.task.initial_q)))}
    finally:
        env.close()


def reset_times(task_name: str, episodes: int, case: str, seed: int = 0,
                controller: str = "JointMove") -> list[tuple[float, float, str]]:
    """(robot seconds, rad past the goal, outcome) of `episodes` physical resets after episodes
    of the given case."""
    task = load_task(task_name)
    env = PR2Env(task, pacing="fast", reset_mode="physical")
    moves: list[dict] = []
    env.reset_controller = _recording(CONTROLLERS[controller], moves)
    rng = np.random.default_rng(seed)
    target_q = None
    if case == "from target":
        joints = getattr(task.target, "joint_positions", None)
        if not joints:
            env.close()
            return []  # the insertion tasks' targets are object poses, not joint angles
        target_q = np.array(list(joints.values()))
    steps, amplitude = ((task.control.horizon_steps, 1.0) if case == "flailing"
                        else (30, 0.5))  # steps, fraction of the torque limits
    results = []
    try:
        env.reset(seed=seed)
        for i in range(episodes):
            if target_q is None:
                for _ in range(steps):
                    *_, terminated, truncated, _ = env.step(
                        rng.uniform(-amplitude, amplitude, 7) * task.torque_limits)
                    if terminated or truncated:
                        break
            else:  # a teleport there, then the physical reset back
                env.reset_mode = "teleport"
                env.reset(options={"initial_q": target_q + rng.uniform(-0.02, 0.02, 7)})
                env.reset_mode = "physical"
            moves.clear()
            _, info = env.reset(seed=seed + 1 + i)
            past = max((move["past_goal_rad"] for move in moves), default=0.0)
            results.append((float(info["reset_robot_time_s"]), past, info["reset_outcome"]))
    finally:
        env.close()
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    episodes = args.episodes or (4 if args.quick else 12)
    print(cpu.header())
    print(f"physical reset robot time (s), {episodes} resets per task and case; target: median "
          f"<= {TARGET_S:g} s")
    rows = []
    for task in TASKS:
        for case in CASES:
            medians = {}
            for controller in (["JointMove"] if args.quick else CONTROLLERS):
                results = reset_times(task, episodes, case, controller=controller)
                if not results:
                    break
                times = [t for t, _, _ in results]
                past = [p for _, p, _ in results]
                outcomes = [o for _, _, o in results]
                timeouts = sum(t >= TIMEOUT_S - 1e-6 for t in times)
                detoured = outcomes.count(reset_move.DETOURED)
                away = sum(o in reset_move.AWAY_FROM_START for o in outcomes)
                median = medians[controller] = float(np.median(times))
                rows.append({"task": task, "case": case, "controller": controller,
                             "median_s": median, "max_s": float(np.max(times)),
                             "samples_s": times, "timeouts": int(timeouts),
                             "past_goal_rad": past, "outcomes": outcomes,
                             "detoured": detoured, "away": away})
                # The target is the reset a run pays after most of its trajectories; a flail
                # is its first few, reported as a worst case.
                verdict = ("-" if case == "flailing"
                           else "PASS" if median <= TARGET_S else "MISS")
                print(f"  {task:15s} {case:11s} {controller:24s} median {median:5.2f}  "
                      f"max {np.max(times):5.2f}  timeouts {timeouts:2d}  detoured "
                      f"{detoured:2d}  away {away:2d}  past goal median "
                      f"{np.median(past):4.2f} max {np.max(past):4.2f} rad  {verdict}")
            if len(medians) == len(CONTROLLERS) and not args.quick:
                print(f"  {'':15s} {'':11s} JointMove / PD median: "
                      f"{medians['JointMove'] / medians['PD 4 rad/s']:.2f}; JointMove / "
                      f"B qd unscaled: {medians['JointMove'] / medians['JointMove, B qd unscaled']:.2f}")
    print("lego stacking, arms wedged under the table's near edge (from rest): outcome, robot s, "
          "final joint error")
    wedged = []
    for pose, q in WEDGED_UNDER_THE_TABLE_RAD.items():
        for guarded in ((True,) if args.quick else (True, False)):
            result = wedged_reset(q, guarded=guarded)
            wedged.append({"pose": pose, "guarded": guarded,
                           **{k: result[k] for k in ("outcome", "seconds", "error_rad")}})
            label = "guard and detour" if guarded else "straight move alone"
            print(f"  {pose:22s} {label:20s} {result['outcome']:22s} {result['seconds']:5.2f} s"
                  f"  {result['error_rad']:4.2f} rad")
    if args.json:
        meta = {"quick": args.quick, "episodes": episodes, "target_median_s": TARGET_S,
                "cpu": {**asdict(cpu.detect()), "header": cpu.header()}}
        args.json.write_text(json.dumps({"meta": meta, "rows": rows, "wedged": wedged},
                                        indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
