"""The physical reset's guard: a move that pushes at its torque limit without getting anywhere
is an arm pressed against the scene (the table, the box), and pushing on does not free it.

Measured on 3,398 recorded trajectory ends (the first 60 trajectories of 93 realtime runs of
shape matching, lego stacking and reach, replayed through JointMove on MuJoCo): 17 straight
moves ended at the 10 s timeout, 12 of them lego arms whose upper arm and elbow flailed under
the table's near edge (contacts at x 0.45 m, z 0.68-0.70 m, base frame). The straight
joint-space path to the start raises the arm through the table top: the shoulder lift pressed
up into it at its full 10 N·m for the whole 10 s, and nothing moved. Holding the shoulder lift
where it is (the joint that raises and lowers the arm against the horizontal table and box)
while the other joints go to their start angles brings the arm out from under the edge; the
straight move then finishes.

With the guard and the detour, 3,393 of the 3,398 moves reach the start (straight moves alone:
3,381), 18 of them by the detour, in 5.3-9.4 s. 5 end at the timeout instead of 17: shape
matching arms reaching down into the box, still getting closer when time ran out. None is
more than 1 s slower than the straight move (one is 0.7 s slower), and the moves' total robot
time falls from 3,957 s to 3,921 s. benchmarks/bench_reset.py reports the cases anyone can
reproduce.

    observation, outcome, seconds = move_to_start(JointMove, task, kinematics, q_start,
                                                  observation, step)
    # step(torques) sends one period's command (through the safety layer, in PR2Env) and
    # returns the next observation, or None when the move must end (an e-stop, a fault).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from robot_app.types import ARM_JOINT_NAMES, Q_SLICE, QD_SLICE

# How a physical reset ended (PR2Env's info["reset_outcome"], the data records, status.json).
REACHED = "reached"  # within tolerance of the start and at rest
DETOURED = "reached by the detour"  # the straight move was pressed; the detour got there
STALLED = "stalled"  # the detour did not free it: no progress for 4 s, the push was ended
TIMED_OUT = "timed out"  # still moving at the reset's timeout
STOPPED = "stopped"  # an e-stop or a fault latched during the move: zero torque is being sent
TELEPORTED = "teleported"  # MuJoCo's teleport reset (no move, no robot time)
# The outcomes that leave the arm away from its start: the episode begins where it is.
AWAY_FROM_START = (STALLED, TIMED_OUT, STOPPED)

# What StallGuard sees in one move.
PRESSED = "pressed"  # a joint at its torque limit that does not turn, and no progress
NO_PROGRESS = "no progress"  # no closer to the goal for no_progress_s, whatever the torques

# The detour holds this joint at its angle (see the module docstring).
DETOUR_HELD_JOINT = ARM_JOINT_NAMES.index("l_shoulder_lift_joint")
DETOUR_TOLERANCE_RAD = 0.1  # the detour's via-point needs no precision: the straight move follows


class StallGuard:
    """Watches one move, period by period, for the two ways it can stop getting anywhere.

    - PRESSED: for window_s, the same joint sets the move's torque scale (it is at its limit,
      |tau_j| = limit_j: JointMove scales the whole torque by that joint), it turns slower than
      slow_rad_s, and the joint-space distance to the goal (rad, Euclidean over the 7 joints)
      has not come down by progress_rad below its best. A joint at its limit that does not
      turn is pressing against something. (pressed=False leaves this test out.)
    - NO_PROGRESS: whatever the torques, the best distance has not come down by
      no_progress_rad in no_progress_s (the move wanders, or oscillates against a contact).

    A move that starts by braking a joint flung away from its goal (the usual end of an
    exploring episode) is not pressed: that joint turns fast while its distance grows. A
    forearm dragged across the table top at 0.03 rad/s is: of the six measured straight moves
    that got there, slowly, in 6.2-9.3 s, the detour brought three there in 5.3-7.2 s
    (straight: 7.3, 8.8, 8.9 s) and three 0.1-0.7 s later.
    """

    def __init__(self, torque_limits_nm, period_s: float, *, window_s: float = 1.0,
                 slow_rad_s: float = 0.1, progress_rad: float = 0.02,
                 no_progress_s: float = 4.0, no_progress_rad: float = 0.05,
                 pressed: bool = True) -> None:
        self.limits = np.asarray(torque_limits_nm, dtype=float)
        self.window = max(1, round(window_s / period_s))  # periods
        self.no_progress_window = max(1, round(no_progress_s / period_s))
        self.slow_rad_s, self.progress_rad = slow_rad_s, progress_rad
        self.no_progress_rad = no_progress_rad
        self.pressed = pressed
        self._best: list[float] = []  # the best distance so far, per period (rad)
        self._limiting: list[tuple[int, float]] = []  # (joint at its limit or -1, its |qd|)

    def update(self, q, qd, q_goal, torques) -> str:
        """The move after one more period: "" to go on, PRESSED or NO_PROGRESS.

        q, q_goal rad; qd rad/s; torques: the move's command this period (N·m)."""
        distance = float(np.linalg.norm(np.asarray(q_goal, float) - np.asarray(q, float)))
        self._best.append(min(distance, self._best[-1]) if self._best else distance)
        ratio = np.abs(np.asarray(torques, float)) / self.limits
        joint = int(np.argmax(ratio))
        at_limit = ratio[joint] >= 0.999  # the joint that set the scale is at its limit
        self._limiting.append((joint if at_limit else -1, abs(float(qd[joint]))))
        latest = len(self._best) - 1
        if self.pressed and latest >= self.window:
            recent = self._limiting[-self.window - 1:]
            held = (recent[0][0] >= 0 and all(j == recent[0][0] for j, _ in recent)
                    and max(speed for _, speed in recent) < self.slow_rad_s)
            if held and self._best[latest - self.window] - self._best[latest] < self.progress_rad:
                return PRESSED
        if latest >= self.no_progress_window and (
                self._best[latest - self.no_progress_window] - self._best[latest]
                < self.no_progress_rad):
            return NO_PROGRESS
        return ""


def move_to_start(make_controller, task, kinematics, q_start, observation: np.ndarray,
                  step: Callable[[np.ndarray], np.ndarray | None], *,
                  tolerance_rad: float = 0.02, settled_rad_s: float = 0.05,
                  timeout_s: float = 10.0) -> tuple[np.ndarray, str, float]:
    """The physical reset's move to q_start (rad), guarded.

    1. The straight move: the controller make_controller(task, goal, kinematics) builds
       (JointMove), until it is at the start, or StallGuard finds it pressed or making no
       progress.
    2. Then the detour: the same move with the shoulder lift held at its angle, until within
       DETOUR_TOLERANCE_RAD of that via-point or pressed in its turn (either way the arm has
       moved out from under the edge), then the straight move again. That last move is slow
       when it drags a link across the table, so only NO_PROGRESS ends it; it then ends its
       push with one period of zero torque, and the episode starts where the arm is.

    It ends within tolerance_rad of q_start on every joint and below settled_rad_s, or at
    timeout_s of robot time in all (the legs share it). Returns (the last observation, the outcome: REACHED,
    DETOURED, STALLED, TIMED_OUT or STOPPED, the robot seconds it took)."""
    period_s = 1.0 / task.control.rate_hz
    q_start = np.asarray(q_start, dtype=float)
    periods_left = round(timeout_s / period_s)
    elapsed = 0

    def leg(goal: np.ndarray, tolerance: float, settle: bool, pressed: bool = True) -> str:
        nonlocal observation, periods_left, elapsed
        controller = make_controller(task, goal, kinematics)
        guard = StallGuard(task.torque_limits, period_s, pressed=pressed)
        while True:
            q, qd = observation[Q_SLICE], observation[QD_SLICE]
            if (np.max(np.abs(q - goal)) < tolerance
                    and (not settle or np.max(np.abs(qd)) < settled_rad_s)):
                return REACHED
            if periods_left <= 0:
                return TIMED_OUT
            torques = np.asarray(controller(observation), dtype=float)
            why = guard.update(q, qd, goal, torques)
            if why:
                return why
            following = step(torques)
            if following is None:
                return STOPPED
            observation = following
            periods_left -= 1
            elapsed += 1

    outcome = leg(q_start, tolerance_rad, settle=True)
    if outcome in (PRESSED, NO_PROGRESS):
        via = q_start.copy()
        via[DETOUR_HELD_JOINT] = observation[Q_SLICE][DETOUR_HELD_JOINT]
        outcome = leg(via, DETOUR_TOLERANCE_RAD, settle=False)
        if outcome in (REACHED, PRESSED, NO_PROGRESS):
            outcome = leg(q_start, tolerance_rad, settle=True, pressed=False)
            outcome = {REACHED: DETOURED, NO_PROGRESS: STALLED}.get(outcome, outcome)
    if outcome == STALLED:
        following = step(np.zeros(len(q_start)))  # end the push: the arm is released
        if following is None:
            outcome = STOPPED
        else:
            observation = following
            elapsed += 1
    return observation, outcome, elapsed * period_s
