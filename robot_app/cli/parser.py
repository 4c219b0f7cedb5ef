"""The argument parser of every command."""

from __future__ import annotations

import argparse

from robot_app.cli.args import (_nonnegative_int, _positive_float, _positive_int,
                                _positive_seconds, _seed)
from robot_app.learning.algorithms import ALGORITHMS  # the improver registry's names (no torch)
from robot_app.learning.telemetry import RESTART_MIN_BEST  # (no torch)
from robot_app.cli.learn import _cmd_eval, _cmd_gym, _cmd_resume, _cmd_run
from robot_app.cli.tools import (_cmd_demo, _cmd_hil, _cmd_models_build, _cmd_panel, _cmd_runs,
                                 _cmd_sim_node, _cmd_tasks_check, _cmd_tasks_list)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="robot-app",
        description="Teach a PR2 arm contact-rich skills with asynchronous model-based RL.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    _add_model_commands(commands)
    _add_run_command(commands)
    _add_run_folder_commands(commands)
    _add_tool_commands(commands)
    from robot_app.cli.experiments import add_parser as add_experiments_parser

    add_experiments_parser(commands)  # robot-app experiments grid|report|contact|seeds
    return parser


def _add_model_commands(commands) -> None:
    """models build, tasks list|check."""
    models = commands.add_parser("models", help="the PR2 MuJoCo model and task scenes")
    models_commands = models.add_subparsers(dest="models_command", required=True)
    build = models_commands.add_parser("build", help="export the model and scenes as MJCF")
    build.add_argument("--out", help="output folder (default: models/pr2/build)")
    build.set_defaults(handler=_cmd_models_build)

    tasks = commands.add_parser("tasks", help="task definitions in tasks/")
    tasks_commands = tasks.add_subparsers(dest="tasks_command", required=True)
    tasks_commands.add_parser("list", help="list the tasks").set_defaults(handler=_cmd_tasks_list)
    check = tasks_commands.add_parser("check", help="validate a task file and its target")
    check.add_argument("task", help="a task name in tasks/ or a path to a .toml file")
    check.add_argument("--json", action="store_true", help="print the report as JSON")
    check.set_defaults(handler=_cmd_tasks_check)


def _add_run_command(commands) -> None:
    """run: learn a task."""
    run = commands.add_parser("run", help="learn a task (asynchronous MB-MPO on MuJoCo by default)")
    run.add_argument("task", help="a task name in tasks/ (reach) or a path to a task file; "
                                  "a path contains a slash or ends in .toml (./my_task.toml), "
                                  "so a folder named like a task in the working directory "
                                  "never shadows it")
    run.add_argument("--mode", choices=("async", "sequential"), default="async")
    run.add_argument("--algo", choices=ALGORITHMS, default=ALGORITHMS[0])
    run.add_argument("--runtime", choices=("local", "ray"), default="local",
                     help="async: worker processes on this machine, or Ray actors")
    run.add_argument("--address", default=None,
                     help="ray: 'auto' or HOST:PORT of a running cluster (default: start one)")
    run.add_argument("--backend", choices=("mujoco", "can"), default=None,
                     help="async: the arm (default mujoco; can needs --calibration)")
    run.add_argument("--calibration", default=None, help="CAN backend calibration name or path")
    run.add_argument("--pacing", choices=("realtime", "fast"), default=None,
                     help="MuJoCo pacing (async default realtime, sequential default fast)")
    run.add_argument("--time-scale", type=_positive_float, default=None,
                     help="robot seconds per wall second in realtime pacing (default 1)")
    run.add_argument("--trajectories", type=int, default=None,
                     help="async: also stop after this many trajectories (default: no cap; the "
                          "robot-time budget ends the run)")
    run.add_argument("--budget-s", type=_positive_float, default=None,
                     help="stop after this much training robot time (s, default 600)")
    run.add_argument("--data-workers", type=int, default=None, help="async: arms collecting")
    run.add_argument("--eval-episodes", type=int, default=None,
                     help="episodes per evaluation on a simulated arm (default: the task file's "
                          "eval_episodes, else 20; 0: none); "
                          "an evaluation passes at --pass-rate of them below the task's "
                          "threshold less the pass margin")
    run.add_argument("--pass-margin", type=float, default=None, metavar="FRACTION",
                     help="guard band of an evaluation's pass, a fraction of the task's "
                          "threshold (default: the task file's pass_margin, else 0.2: reach's "
                          "0.03 m bar becomes 0.024 m), so the delivered policy is clear of the "
                          "threshold on fresh episodes; 0: none")
    run.add_argument("--pass-rate", type=float, default=None, metavar="FRACTION",
                     help="the fraction of an evaluation's episodes that must end below the "
                          "pass distance, in its first set and in its confirmation (default: "
                          "the task file's pass_rate, 0.9 unless it asks for more, shape "
                          "matching 0.95; 0.9-1: the criterion is never looser than 90%%)")
    run.add_argument("--no-stop-on-success", action="store_true",
                     help="keep learning after an evaluation passes (the run still delivers "
                          "the policy that passed: checkpoints/success.pt)")
    run.add_argument("--confirm-episodes", type=int, default=None, metavar="N",
                     help="episodes of the confirmation set, run only after a first set passed "
                          "(default: the task file's confirm_episodes, else as many as "
                          "--eval-episodes; at least 20); it must pass at "
                          "--pass-rate too")
    run.add_argument("--deploy-average", type=int, default=None, metavar="STEPS",
                     help="async: evaluate and deliver the Polyak (exponential moving) average "
                          "of the policy's versions, with a time constant of STEPS policy steps "
                          "(at least 2), instead of the latest version; the arm still explores "
                          "with the latest")
    run.add_argument("--restart-from-best", type=float, default=None, metavar="DROP",
                     help="async: when an evaluation's success rate falls DROP (0-1, e.g. 0.3) "
                          "or more below the best evaluation's, and that best was at least "
                          f"{RESTART_MIN_BEST * 100:.0f}%%, the next policy step starts from the "
                          "best evaluated policy (checkpoints/best.pt) instead of the latest; "
                          "eval.csv's restarted_to names it")
    run.add_argument("--no-confirm-pass", action="store_true",
                     help="count an evaluation that passes at once, without the second, fresh "
                          "set of episodes that must pass too (for ablations)")
    run.add_argument("--reset", choices=("physical", "teleport"), default=None,
                     help="MuJoCo: how each episode starts. physical (default): a move "
                          "through the safety layer, counted in robot time as on the real arm; "
                          "teleport: 0 s, for plumbing and quick experiments only")
    run.add_argument("--learning-order", choices=("interleaved", "in_order"), default=None,
                     help="async: in_order fits the model to early stopping, then takes "
                          "--policy-steps policy steps on it, in turns, while the arm collects "
                          "(the seed paper's partially asynchronous mode; default interleaved)")
    run.add_argument("--obs-normalizer", choices=("start_to_target", "first_data", "target_log"),
                     default=None,
                     help="what the policy's observation normaliser is fitted to, once: the "
                          "first trajectory and the poses from the start to the target, the "
                          "first trajectory alone (default: first_data), or that with the "
                          "object's points centred on their targets on a log scale, 1 mm apart "
                          "near the goal (target_log)")
    run.add_argument("--max-kl", type=float, default=None, metavar="KL",
                     help="MB-MPO and ME-TRPO (async or sequential): the trust region, the "
                          "mean KL a policy step may reach (default: the task file's "
                          "mbmpo_max_kl for MB-MPO, else MB-MPO 0.03, ME-TRPO 0.01)")
    run.add_argument("--model-motion-scale", type=_positive_float, default=None, metavar="M",
                     help="async: weigh each transition in the dynamics model's loss by 1 / "
                          "(|dp|^2 + M^2), dp the object points' motion over the step (m), so "
                          "the ensemble fits the small motions in contact (the insertion "
                          "tasks) at the cost of the large ones (default: every transition "
                          "weighs the same; docs/results.md 0.15)")
    run.add_argument("--model-points", choices=("learned", "joints"), default=None,
                     help="async and sequential: where the dynamics model gets the object "
                          "points of the next state. joints: it predicts the 14 joint features "
                          "and takes the points from the forward kinematics of its predicted "
                          "angles, as they are on the arm; learned: it predicts all 23 "
                          "(default: the task file's model_points; reach and lego stacking: "
                          "joints, shape matching: learned; docs/results.md 0.16, 0.17)")
    run.add_argument("--training-noise-rad", type=float, default=None, metavar="RAD",
                     help="async and sequential: the training arm's reset noise, uniform per "
                          "joint around the task's start (0-0.5 rad; default: the task file's "
                          "[initial] training_noise_rad, else its noise_rad; shape matching "
                          "0.04, docs/results.md 0.25). Every evaluation keeps the task's "
                          "noise_rad")
    run.add_argument("--visited-starts", type=float, default=None, metavar="FRACTION",
                     help="async: the share of the imagined rollouts (MB-MPO's adaptation and "
                          "deployment too) that start from states the arm visited after an "
                          "episode's first step, the rest from episodes' first states (0-1, "
                          "default 0: from the reset distribution only; docs/results.md 0.15)")
    run.add_argument("--policy-steps-per-trajectory", type=_positive_float, default=None,
                     metavar="STEPS",
                     help="async, interleaved: the policy worker takes at most STEPS policy "
                          "steps per trajectory its latest model was trained on, so it cannot "
                          "run ahead of the data (default: as many as the CPU allows, 2.4-3.1 "
                          "per trajectory on lego on 2 cores; docs/results.md 0.16)")
    run.add_argument("--collection-batch", type=_positive_int, default=None,
                     help="async: the arm takes a new policy at most every N trajectories "
                          "(default 1, the latest before each one)")
    run.add_argument("--iterations", type=int, default=30, help="sequential: rounds")
    run.add_argument("--rollouts", type=int, default=5, help="sequential: N rollouts per round")
    run.add_argument("--epochs", type=_positive_int, default=50,
                     help="sequential and async in_order: E max model epochs per fit")
    run.add_argument("--policy-steps", type=_positive_int, default=5,
                     help="sequential and async in_order: G policy steps per fit")
    run.add_argument("--seed", type=_seed, default=0, help="0 to 2**32 - 1 (default 0)")
    run.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    run.add_argument("--runs-dir", default=None, help="where run folders go (default: runs/)")
    run.set_defaults(handler=_cmd_run)


def _add_run_folder_commands(commands) -> None:
    """resume, eval and runs: what is done with run folders."""
    resume = commands.add_parser("resume", help="continue an asynchronous run from its folder")
    resume.add_argument("run", help="the run folder (runs/<time>-<task>-async)")
    resume.add_argument("--trajectories", type=int, default=None,
                        help="a new total trajectory cap (default: no cap when --budget-s is "
                             "given, else the saved one)")
    resume.add_argument("--budget-s", type=_positive_float, default=None,
                        help="new total robot-time budget (s)")
    resume.add_argument("--runtime", choices=("local", "ray"), default=None)
    resume.add_argument("--address", default=None)
    resume.set_defaults(handler=_cmd_resume)

    evaluate = commands.add_parser("eval", help="evaluate a run's policy; video and plot")
    evaluate.add_argument("run", help="the run folder")
    evaluate.add_argument("--episodes", type=_nonnegative_int, default=None,
                          help="deterministic episodes on the simulated arm (default 10; 0: "
                               "only the learning curves)")
    evaluate.add_argument("--checkpoint", default=None, metavar="NAME",
                          help="a file in RUN/checkpoints/ (success.pt, best.pt, policy.pt: the "
                               "last policy); default: the delivered policy (success.pt, else "
                               "best.pt, else policy.pt)")
    evaluate.add_argument("--planner", choices=("mppi",), default=None,
                          help="act through the planner: MPPI over a torque offset around the "
                               "policy, on the run's last ensemble (checkpoints/model.pt), "
                               "within the 0.1 s period; default: the policy alone")
    evaluate.add_argument("--seed", type=_nonnegative_int, default=0,
                          help="the stream of reset seeds (default 0: the same starts for every "
                               "run, the check `experiments seeds` reads, eval/eval.json); "
                               "another N draws other starts and writes eval/eval_seedN.json, "
                               "leaving the check as it is")
    evaluate.add_argument("--in-run-starts", action="store_true",
                          help="replay the in-run evaluation the checkpoint was saved for "
                               "(success.pt: the one that passed), on its own reset seeds, all "
                               "of its episodes, and compare; writes eval/eval_inrun.json")
    evaluate.add_argument("--no-video", action="store_true", help="skip the episode video")
    evaluate.add_argument("--no-plot", action="store_true", help="skip the learning-curve plot")
    evaluate.add_argument("--json", action="store_true", help="print the report as JSON")
    evaluate.set_defaults(handler=_cmd_eval)

    runs = commands.add_parser("runs", help="every run folder: state, task, robot time, success")
    runs.add_argument("--runs-dir", default=None, help="where the run folders are (default: runs/)")
    runs.add_argument("--json", action="store_true", help="print the list as JSON")
    runs.set_defaults(handler=_cmd_runs)


def _add_tool_commands(commands) -> None:
    """demo, panel, gym, hil and sim-node."""
    demo = commands.add_parser("demo", help="one scripted episode per task, headless on MuJoCo")
    demo.add_argument("tasks", nargs="*", help="task names or paths (default: all in tasks/)")
    demo.add_argument("--seed", type=int, default=None, help="seed for the reset noise")
    demo.add_argument("--json", action="store_true", help="print results as JSON")
    demo.set_defaults(handler=_cmd_demo)

    panel = commands.add_parser("panel", help="the operator panel in a browser (viser)")
    panel.add_argument("--host", default="127.0.0.1",
                       help="interface to bind (default loopback; any other needs a token)")
    panel.add_argument("--port", type=int, default=8080, help="TCP port, 1-65535 (default 8080)")
    panel.add_argument("--token-file", default=None, metavar="FILE",
                       help="access token: the file's first line (kept out of argv; or set "
                            "$ROBOT_APP_PANEL_TOKEN)")
    panel.add_argument("--token", default=None,
                       help="access token on the command line (visible in ps: prefer "
                            "--token-file; default: none on loopback, else a random one)")
    panel.add_argument("--handover-s", type=float, default=10.0, metavar="S",
                       help="a request for control is granted after the holder's silence of "
                            "S s, or when it confirms (default 10)")
    panel.add_argument("--view-dpr", type=float, default=None, metavar="X",
                       help="draw every page's 3D view at X device pixels per CSS pixel, "
                            "0.1-4 (default: the browser's own, or 0.5 where it draws WebGL "
                            "without a GPU, so the E-STOP click never waits long behind a "
                            "frame); a page opened with ?fixedDpr= keeps its own")
    panel.add_argument("--runs-dir", default=None, help="run folders (default: runs/)")
    panel.set_defaults(handler=_cmd_panel)

    gym_cmd = commands.add_parser("gym", help="the model-based learner on a gymnasium env")
    gym_cmd.add_argument("env_id", help="a registered gymnasium env id, e.g. Reacher-v5")
    gym_cmd.add_argument("--reward", default=None, metavar="MODULE:FUNCTION",
                         help="batched reward (obs, action, next_obs) -> reward of torch tensors "
                              "(default: the built-in one of the env; Reacher-v5 has one)")
    gym_cmd.add_argument("--algo", choices=ALGORITHMS, default=ALGORITHMS[0])
    gym_cmd.add_argument("--env-steps", type=_positive_int, default=5000, help="collection budget")
    gym_cmd.add_argument("--eval-episodes", type=_positive_int, default=5)
    gym_cmd.add_argument("--seed", type=_seed, default=0, help="0 to 2**32 - 1 (default 0)")
    gym_cmd.add_argument("--out", default=None, help="folder for policy.pt and history.json")
    gym_cmd.add_argument("--json", action="store_true", help="one JSON line per iteration")
    gym_cmd.set_defaults(handler=_cmd_gym)

    hil = commands.add_parser("hil", help="run the CAN driver against simulated drives (HIL)")
    hil.add_argument("--task", default="reach", help="task name or path (default: reach)")
    hil.add_argument("--seconds", type=_positive_seconds, default=5.0, help="wall seconds (default 5)")
    hil.add_argument("--inject", default=None, metavar="SPEC",
                     help="faults, e.g. drop=0.1,corrupt=0.05,delay=0.02,duplicate=0.05,"
                          "reorder=0.05,silence=l_wrist_roll_joint,seed=1")
    hil.add_argument("--calibration", default="sim", help="calibration name or path (default sim)")
    hil.add_argument("--seed", type=int, default=0)
    hil.add_argument("--json", action="store_true", help="print the report as JSON")
    hil.add_argument("--log", default=None, metavar="FILE",
                     help="record the bus to FILE (.blf or .asc, python-can's writers); flight "
                          "logs of safety faults go to FILE's folder, <stem>-faults/")
    hil.set_defaults(handler=_cmd_hil)

    node = commands.add_parser("sim-node", help="simulated motor controllers on a CAN bus")
    node.add_argument("--task", default="reach", help="task whose scene to simulate")
    node.add_argument("--calibration", default="sim",
                      help="calibration whose [bus] to use (python-can interface, channel, bitrate)")
    node.add_argument("--seconds", type=_positive_seconds, default=None,
                      help="stop after this many seconds (default: until Ctrl-C)")
    node.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    node.set_defaults(handler=_cmd_sim_node)
