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
    robot-app runs [--runs-dir DIR] [--json]
                                           every run folder: state, task, robot time, success

Exit codes: 0 done; 2 bad input (one message that says what to change); 1 a failure (a
worker crashed, a backend faulted; one message) or a bug (one line, and the file the
traceback was written to), or, silently, stdout's reader went away (`| head`).
robot_app.errors.exit_code says which error is which.
"""

from __future__ import annotations

import datetime
import os
import sys
import tempfile
import traceback
from pathlib import Path

from robot_app.errors import EXIT_BAD_INPUT, EXIT_FAILURE, RobotAppError, exit_code

__all__ = ["EXIT_BAD_INPUT", "EXIT_FAILURE", "main"]


def main(argv: list[str] | None = None) -> int:
    from robot_app.cli.parser import build_parser

    args = build_parser().parse_args(argv)
    try:
        code = args.handler(args)
        sys.stdout.flush()  # here, not at exit: a reader that went away is caught below
        return code
    except RobotAppError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exit_code(exc)
    except BrokenPipeError:
        # The reader of stdout went away (`robot-app runs | head`): not a bug. Point stdout at
        # devnull so the interpreter's own flush at exit does not raise again (the recipe of
        # Python's signal module docs), and exit 1 without a message.
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):  # stdout has no file descriptor (captured, replaced)
            pass
        return EXIT_FAILURE
    except Exception as exc:  # noqa: BLE001 - a bug: one line here, the traceback in a file
        first = (str(exc).strip().splitlines() or [""])[0]
        where = _save_traceback()
        shown = f"written to {where}" if where else "printed above"
        print(f"error: unexpected {type(exc).__name__}: {first} (a bug in robot_app, not in "
              f"your input; the traceback is {shown}; please report it)", file=sys.stderr)
        return EXIT_FAILURE


def _save_traceback() -> Path | None:
    """The current exception's traceback in a new file under the temp folder (None, with the
    traceback printed to stderr, when that folder cannot be written)."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    path = Path(tempfile.gettempdir()) / f"robot-app-traceback-{stamp}-{os.getpid()}.txt"
    text = f"robot-app {' '.join(sys.argv[1:])}\n\n{traceback.format_exc()}"
    try:
        path.write_text(text)
    except OSError:
        print(text, file=sys.stderr)
        return None
    return path
