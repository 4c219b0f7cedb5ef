"""robot-app: the command line.

    robot-app models build [--out DIR]     export the PR2 model and every task scene as MJCF
    robot-app tasks list                   the tasks in tasks/
    robot-app tasks check FILE|NAME        validate a task; reachability and start distance
    robot-app run TASK --mode sequential [--algo mbmpo|metrpo|meppo] [...]
                                           learn a task headless on MuJoCo
    robot-app demo [TASK ...]              one scripted episode per task on MuJoCo (headless)
    robot-app hil [--task T] [--seconds S] [--inject SPEC] [--json]
                                           CAN driver <-> simulated drives session, with faults
    robot-app sim-node [--task T] [--calibration C] [--seconds S]
                                           simulated motor controllers on the calibration's bus

Bad input prints one clear message and exits with code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from robot_app.errors import RobotAppError

EXIT_BAD_INPUT = 2


def _cmd_models_build(args: argparse.Namespace) -> int:
    from robot_app.assets import robot_spec
    from robot_app.paths import models_dir
    from robot_app.scenes import export_scene
    from robot_app.tasks import available_tasks, load_task

    out = Path(args.out) if args.out else models_dir() / "build"
    out.mkdir(parents=True, exist_ok=True)
    robot = out / "pr2_left_arm.xml"
    robot.write_text(robot_spec().to_xml(), encoding="utf-8")
    print(f"wrote {robot}")
    for name in available_tasks():
        print(f"wrote {export_scene(load_task(name), out)}")
    print("note: MJCF export rounds to 6 significant digits; robot_app itself builds the exact "
          "model in memory from example-robot-data on every load.")
    return 0


def _cmd_tasks_list(args: argparse.Namespace) -> int:
    from robot_app.tasks import available_tasks, load_task

    for name in available_tasks():
        task = load_task(name)
        print(f"{name:16s} horizon {task.control.horizon_steps:3d} steps at "
              f"{task.control.rate_hz:g} Hz, success < {task.success_threshold_m:g} m  "
              f"{task.description}")
    return 0


def _cmd_tasks_check(args: argparse.Namespace) -> int:
    from robot_app.checks import REACH_TOLERANCE_M, check_task
    from robot_app.tasks import load_task

    report = check_task(load_task(args.task))
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
    else:
        print(f"{report.task}: valid")
        verdict = "reachable" if report.target_reachable else "NOT reachable"
        print(f"  target {verdict} (IK residual {report.ik_residual_m:.2e} m, "
              f"tolerance {REACH_TOLERANCE_M:g} m)")
        print(f"  start distance {report.start_distance_m:.4f} m, "
              f"success threshold {report.success_threshold_m:g} m")
        print(f"  contacts at the initial configuration: {report.contacts_at_start}")
    if not report.target_reachable:
        print(f"error: the target of {report.task} is not reachable within the joint limits; "
              "move the target or the fixture closer to the arm", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from robot_app.scripted import run_scripted_episode
    from robot_app.tasks import available_tasks, load_task

    names = args.tasks or available_tasks()
    results = [run_scripted_episode(load_task(name), seed=args.seed) for name in names]
    if args.json:
        print(json.dumps([r.__dict__ for r in results], indent=2))
        return 0
    print("scripted episode per task (gymnasium env -> control loop -> safety layer -> MuJoCo, "
          "10 Hz torque control; the learner replaces it)")
    print(f"{'task':16s} {'start d (m)':>12s} {'final d (m)':>12s} {'threshold':>10s} "
          f"{'robot time':>10s}  result")
    for r in results:
        threshold = load_task(r.task).success_threshold_m
        print(f"{r.task:16s} {r.start_distance_m:12.4f} {r.final_distance_m:12.4f} "
              f"{threshold:10.4f} {r.robot_time_s:9.1f}s  {'success' if r.success else 'miss'}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    import csv
    import datetime

    from robot_app.config import validate_model
    from robot_app.learning.sequential import SequentialConfig, train_sequential
    from robot_app.paths import project_root
    from robot_app.tasks import load_task

    if args.mode != "sequential":
        print("error: --mode async arrives with the asynchronous runtime (issue 5); "
              "use --mode sequential", file=sys.stderr)
        return EXIT_BAD_INPUT
    task = load_task(args.task)
    config = validate_model(SequentialConfig, {
        "task": task.name, "algo": args.algo, "iterations": args.iterations,
        "rollouts_per_iteration": args.rollouts, "max_epochs": args.epochs,
        "policy_steps": args.policy_steps, "robot_time_budget_s": args.budget_s,
        "seed": args.seed, "device": args.device}, "command-line options")
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    run_dir = Path(args.runs_dir or project_root() / "runs") / f"{stamp}-{task.name}-sequential"
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(config.model_dump_json(indent=2))
    print(f"sequential {config.algo} on {task.name}: up to {config.iterations} iterations of "
          f"{config.rollouts_per_iteration} rollouts, {config.max_epochs} model epochs, "
          f"{config.policy_steps} policy steps; robot-time budget {config.robot_time_budget_s:g} s")
    print(f"run folder: {run_dir}")
    print(f"{'iter':>4s} {'robot s':>8s} {'return':>9s} {'final d (m)':>11s} {'success':>7s} "
          f"{'eval d (m)':>10s} {'eval ok':>7s} {'model loss':>10s} {'epochs':>6s} "
          f"{'imagined':>9s} {'wall s':>7s}", flush=True)
    metrics = (run_dir / "metrics.csv").open("w", newline="")
    writer = None

    def show(stats) -> None:
        nonlocal writer
        row = {k: v for k, v in stats.__dict__.items() if k != "policy_stats"}
        row.update({f"policy_{k}": v for k, v in stats.policy_stats.items()})
        if writer is None:
            writer = csv.DictWriter(metrics, fieldnames=list(row))
            writer.writeheader()
        writer.writerow(row)
        metrics.flush()
        print(f"{stats.iteration:4d} {stats.robot_time_s:8.1f} {stats.mean_return:9.2f} "
              f"{stats.final_distance_m:11.4f} {stats.success_rate:7.0%} "
              f"{stats.eval_final_distance_m:10.4f} {stats.eval_success_rate:7.0%} "
              f"{stats.model_val_loss:10.4f} {stats.model_epochs:6d} "
              f"{stats.policy_stats.get('imagined_return', float('nan')):9.2f} "
              f"{stats.wall_s:7.1f}", flush=True)

    try:
        history = train_sequential(config, task=task, on_iteration=show)
    finally:
        metrics.close()
    last = history[-1]
    verdict = "reached" if last.eval_success_rate >= config.success_rate else "did not reach"
    print(f"{verdict} an evaluation success rate of {config.success_rate:.0%} after "
          f"{last.robot_time_s:.1f} s of training robot time ({last.env_steps} env steps; "
          f"evaluation used {last.eval_robot_time_s:.1f} s more); "
          f"metrics in {run_dir / 'metrics.csv'}")
    return 0


def _cmd_hil(args: argparse.Namespace) -> int:
    from robot_app.hil import run_hil_session

    report = run_hil_session(task=args.task, seconds=args.seconds, inject=args.inject,
                             calibration=args.calibration, seed=args.seed)
    if args.json:
        print(json.dumps(report, indent=2, default=str))
        return 0
    print(f"HIL session: {args.task}, {args.seconds:g} s, CAN driver <-> virtual bus <-> "
          f"simulated drives (MuJoCo){', injecting ' + args.inject if args.inject else ''}")
    for section, values in report.items():
        if isinstance(values, dict):
            shown = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                              for k, v in values.items())
            print(f"  {section}: {shown}")
        else:
            print(f"  {section}: {values}")
    return 0


def _cmd_sim_node(args: argparse.Namespace) -> int:
    from robot_app.hal.sim_node import run_sim_node

    print(f"simulated drives for {args.task} on the bus of calibration {args.calibration!r} "
          f"({'until Ctrl-C' if args.seconds is None else f'{args.seconds:g} s'})", flush=True)
    counters = run_sim_node(args.task, args.calibration, args.seconds, mode=args.mode)
    print(json.dumps(counters, indent=2))
    return 0


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"seconds must be a finite number > 0, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="robot-app",
        description="Teach a PR2 arm contact-rich skills with asynchronous model-based RL.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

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

    run = commands.add_parser("run", help="learn a task (headless, MuJoCo backend)")
    run.add_argument("task", help="a task name in tasks/ or a path")
    run.add_argument("--mode", choices=("sequential", "async"), default="sequential")
    run.add_argument("--algo", choices=("mbmpo", "metrpo", "meppo"), default="mbmpo")
    run.add_argument("--iterations", type=int, default=30, help="collect/fit/improve rounds")
    run.add_argument("--rollouts", type=int, default=5, help="N: rollouts per iteration")
    run.add_argument("--epochs", type=int, default=50, help="E: max model epochs per iteration")
    run.add_argument("--policy-steps", type=int, default=5, help="G: policy steps per iteration")
    run.add_argument("--budget-s", type=float, default=600.0, help="robot-time budget (s)")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    run.add_argument("--runs-dir", default=None, help="where run folders go (default: runs/)")
    run.set_defaults(handler=_cmd_run)

    demo = commands.add_parser("demo", help="one scripted episode per task, headless on MuJoCo")
    demo.add_argument("tasks", nargs="*", help="task names or paths (default: all in tasks/)")
    demo.add_argument("--seed", type=int, default=None, help="seed for the reset noise")
    demo.add_argument("--json", action="store_true", help="print results as JSON")
    demo.set_defaults(handler=_cmd_demo)

    hil = commands.add_parser("hil", help="run the CAN driver against simulated drives (HIL)")
    hil.add_argument("--task", default="reach", help="task name or path (default: reach)")
    hil.add_argument("--seconds", type=_positive_seconds, default=5.0, help="wall seconds (default 5)")
    hil.add_argument("--inject", default=None, metavar="SPEC",
                     help="faults, e.g. drop=0.1,corrupt=0.05,delay=0.02,duplicate=0.05,"
                          "reorder=0.05,silence=l_wrist_roll_joint,seed=1")
    hil.add_argument("--calibration", default="sim", help="calibration name or path (default sim)")
    hil.add_argument("--seed", type=int, default=0)
    hil.add_argument("--json", action="store_true", help="print the report as JSON")
    hil.set_defaults(handler=_cmd_hil)

    node = commands.add_parser("sim-node", help="simulated motor controllers on a CAN bus")
    node.add_argument("--task", default="reach", help="task whose scene to simulate")
    node.add_argument("--calibration", default="sim",
                      help="calibration whose [bus] to use (python-can interface, channel, bitrate)")
    node.add_argument("--seconds", type=_positive_seconds, default=None,
                      help="stop after this many seconds (default: until Ctrl-C)")
    node.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    node.set_defaults(handler=_cmd_sim_node)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except RobotAppError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
