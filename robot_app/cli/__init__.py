"""robot-app: the command line.

    robot-app models build [--out DIR]     export the PR2 model and every task scene as MJCF
    robot-app tasks list                   the tasks in tasks/
    robot-app tasks check FILE|NAME        validate a task; reachability and start distance
    robot-app run TASK [--mode async|sequential] [--algo mbmpo|metrpo|meppo]
                  [--runtime local|ray] [--backend mujoco|can] [--trajectories N] [--budget-s S]
                                           learn a task headless (async MB-MPO, MuJoCo, realtime)
    robot-app resume RUN                   continue an async run; nothing collected is lost
    robot-app eval RUN [--episodes N]      deterministic episodes, a video and the curves
    robot-app panel [--host H] [--port P] [--token T]
                                           the operator panel (loopback only without a token)
    robot-app demo [TASK ...]              one scripted episode per task on MuJoCo (headless)
    robot-app gym ENV_ID [--reward MOD:FN] [--env-steps N] [--out DIR]
                                           the same learner on any gymnasium env (Reacher-v5)
    robot-app hil [--task T] [--seconds S] [--inject SPEC] [--json]
                                           CAN driver <-> simulated drives session, with faults
    robot-app sim-node [--task T] [--calibration C] [--seconds S]
                                           simulated motor controllers on the calibration's bus

Bad input prints one clear message and exits with code 2.
"""

from __future__ import annotations

import sys

from robot_app.cli.args import EXIT_BAD_INPUT
from robot_app.errors import RobotAppError


def main(argv: list[str] | None = None) -> int:
    from robot_app.cli.parser import build_parser

    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except RobotAppError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


