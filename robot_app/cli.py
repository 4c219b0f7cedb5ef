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
    from robot_app.paths import project_root
    from robot_app.runs import new_run_dir, write_json
    from robot_app.tasks import load_task

    task = load_task(args.task)
    runs_dir = Path(args.runs_dir or project_root() / "runs")
    if args.mode == "sequential":
        return _run_sequential(args, task, runs_dir)
    config = _async_config(args, task)
    run_dir = new_run_dir(runs_dir, task.name, "async")
    write_json(run_dir / "config.json", {"mode": "async", "runtime": args.runtime,
                                         "config": config.model_dump(mode="json")})
    return _run_async(config, run_dir, args.runtime, args.address, resume=False)


def _async_config(args: argparse.Namespace, task, base: dict | None = None):
    from robot_app.config import validate_model
    from robot_app.learning.workers import AsyncConfig

    # A task from tasks/ is saved by name (the run folder stays valid in another checkout).
    named = "/" not in args.task and not args.task.endswith(".toml")
    values = dict(base or {"task": task.name if named else str(Path(args.task).resolve())})
    given = {"algo": args.algo, "backend": getattr(args, "backend", None),
             "calibration": getattr(args, "calibration", None),
             "pacing": getattr(args, "pacing", None), "time_scale": getattr(args, "time_scale", None),
             "total_trajectories": args.trajectories, "robot_time_budget_s": args.budget_s,
             "data_workers": getattr(args, "data_workers", None),
             "eval_episodes": getattr(args, "eval_episodes", None),
             "seed": getattr(args, "seed", None), "device": getattr(args, "device", None),
             "learning_order": getattr(args, "learning_order", None),
             "collection_batch": getattr(args, "collection_batch", None),
             "model_max_epochs": getattr(args, "epochs", None),
             "policy_steps_per_model": getattr(args, "policy_steps", None)}
    values.update({k: v for k, v in given.items() if v is not None})
    if getattr(args, "no_stop_on_success", False):
        values["stop_on_success"] = False
    return validate_model(AsyncConfig, values, "command-line options")


def _run_async(config, run_dir: Path, runtime: str, address: str | None, *, resume: bool) -> int:
    from robot_app.learning.runtime import LocalRuntime

    if runtime == "ray":
        from robot_app.learning.runtime.ray_runtime import RayRuntime

        run = RayRuntime(config, run_dir, resume=resume, address=address)
    else:
        run = LocalRuntime(config, run_dir, resume=resume)
    pacing = "realtime" if config.backend == "can" or config.pacing == "realtime" else "fast"
    print(f"{'resuming' if resume else 'async'} {config.algo} on {run.task.name} "
          f"({config.backend}, {pacing}{f' x{config.time_scale:g}' if config.time_scale != 1 else ''}"
          f", {runtime} runtime, {config.data_workers} data worker(s)): until "
          f"{config.total_trajectories} trajectories or {config.robot_time_budget_s:g} s of robot "
          f"time{', or evaluation success' if config.stop_on_success else ''}; Ctrl-C stops cleanly")
    print(f"run folder: {run_dir}")
    if resume:
        print(f"already collected: {run.initial_counts.pushed} trajectories, "
              f"{run.initial_counts.robot_time_s:.1f} s of robot time")
    print(f"{'robot s':>8s} {'traj':>5s} {'return':>8s} {'final d':>8s} {'model v':>7s} "
          f"{'loss':>6s} {'policy v':>8s} {'stale d/p':>9s} {'eval ok':>7s} {'eval d':>7s}",
          flush=True)

    def show(stream: str, record: dict, progress) -> None:
        if stream != "data":
            return
        p = progress.snapshot()
        print(f"{p['robot_time_s']:8.1f} {p['trajectories']:5d} {p['last_return']:8.2f} "
              f"{p['last_final_distance_m']:8.4f} {p['model_version']:7d} "
              f"{_shown(p['model_val_loss'], '6.3f')} {p['policy_version']:8d} "
              f"{_shown(p['data_staleness'], '4.0f')}/{_shown(p['policy_staleness'], '<4.0f')} "
              f"{_shown(p['eval_success_rate'], '7.0%')} "
              f"{_shown(p['eval_final_distance_m'], '7.4f')}", flush=True)

    progress = run.run(on_record=show)
    p = progress.snapshot()
    span = p["collection_ended"] - p["collection_started"]
    print(f"{p['state']} ({p['reason']}): {p['trajectories']} trajectories, "
          f"{p['robot_time_s']:.1f} s of robot time, {p['env_steps']} env steps")
    if p["success_robot_time_s"] == p["success_robot_time_s"]:
        print(f"evaluation success ({config.success_rate:.0%} of {config.eval_episodes} episodes "
              f"below {run.task.success_threshold_m:g} m) after {p['success_robot_time_s']:.1f} s "
              f"of training robot time")
    elif config.eval_episodes and p["eval_success_rate"] != p["eval_success_rate"]:
        print("no evaluation ran (no policy step finished before the run ended)")
    elif config.eval_episodes:
        print(f"no evaluation reached {config.success_rate:.0%} success (last: "
              f"{p['eval_success_rate']:.0%}, median final distance {p['eval_final_distance_m']:.4f} m)")
    if span == span:
        print(f"wall time from the first episode to the end of learning: "
              f"{p['learning_ended'] - p['collection_started']:.1f} s; episodes took "
              f"{p['collection_s']:.1f} s")
    print(f"metrics in {run_dir / 'metrics'}; evaluate with `robot-app eval {run_dir}`; "
          f"continue with `robot-app resume {run_dir}`")
    return 0


def _shown(value: float, spec: str) -> str:
    """value formatted by spec, or a dash of the same width while it is not known (NaN)."""
    if value == value:
        return format(value, spec)
    width = int("".join(c for c in spec if c.isdigit())[:1] or 1)
    return format("-", f">{width}")


def _cmd_resume(args: argparse.Namespace) -> int:
    from robot_app.config import validate_model
    from robot_app.learning.workers import AsyncConfig
    from robot_app.runs import RunError, read_run, write_json

    run_dir = Path(args.run)
    saved, status = read_run(run_dir)
    if saved.get("mode") != "async":
        raise RunError(f"{run_dir} is a {saved.get('mode')!r} run; only asynchronous runs can be "
                       f"resumed (start a new sequential run instead)")
    config = validate_model(AsyncConfig, saved["config"], str(run_dir / "config.json"))
    updates = {"total_trajectories": args.trajectories, "robot_time_budget_s": args.budget_s}
    updates = {k: v for k, v in updates.items() if v is not None}
    if updates:
        config = validate_model(AsyncConfig, {**config.model_dump(), **updates}, "command-line options")
        write_json(run_dir / "config.json", {**saved, "config": config.model_dump(mode="json")})
    runtime = args.runtime or saved.get("runtime", "local")
    return _run_async(config, run_dir, runtime, args.address, resume=True)


def _cmd_eval(args: argparse.Namespace) -> int:
    from robot_app.evaluation import evaluate_run

    report = evaluate_run(Path(args.run), episodes=args.episodes, video=not args.no_video,
                          plot=not args.no_plot)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    if args.episodes:
        print(f"{report['task']}: policy version {report['policy_version']}, {args.episodes} "
              f"deterministic episodes on the simulated arm")
        print(f"  median final distance {report['median_final_distance_m']:.4f} m (threshold "
              f"{report['success_threshold_m']:g} m), success {report['success_rate']:.0%}")
    else:
        print(f"{report['task']}: learning curves only (--episodes 0)")
    for key in ("video", "plot"):
        if report.get(key):
            print(f"  {key}: {report[key]}")
    return 0


def _run_sequential(args: argparse.Namespace, task, runs_dir: Path) -> int:
    import csv

    from robot_app.config import validate_model
    from robot_app.learning.sequential import SequentialConfig, train_sequential
    from robot_app.runs import new_run_dir, write_json

    config = validate_model(SequentialConfig, {
        "task": task.name, "algo": args.algo, "iterations": args.iterations,
        "rollouts_per_iteration": args.rollouts, "max_epochs": args.epochs,
        "policy_steps": args.policy_steps, "robot_time_budget_s": args.budget_s or 600.0,
        "seed": args.seed, "device": args.device, "pacing": args.pacing or "fast",
        "time_scale": args.time_scale or 1.0}, "command-line options")
    run_dir = new_run_dir(runs_dir, task.name, "sequential")
    write_json(run_dir / "config.json", {"mode": "sequential", "config": config.model_dump()})
    print(f"sequential {config.algo} on {task.name}: up to {config.iterations} iterations of "
          f"{config.rollouts_per_iteration} rollouts, {config.max_epochs} model epochs, "
          f"{config.policy_steps} policy steps; robot-time budget {config.robot_time_budget_s:g} s")
    print(f"run folder: {run_dir}")
    print(f"{'iter':>4s} {'robot s':>8s} {'return':>9s} {'final d (m)':>11s} {'success':>7s} "
          f"{'eval d (m)':>10s} {'eval ok':>7s} {'model loss':>10s} {'epochs':>6s} "
          f"{'imagined':>9s} {'wall s':>7s}", flush=True)
    (run_dir / "metrics").mkdir()
    metrics = (run_dir / "metrics" / "sequential.csv").open("w", newline="")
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
        history = train_sequential(config, task=task, on_iteration=show,
                                   checkpoint_dir=run_dir / "checkpoints")
    finally:
        metrics.close()
    last = history[-1]
    verdict = "reached" if last.eval_success_rate >= config.success_rate else "did not reach"
    write_json(run_dir / "status.json", {"state": "completed", "mode": "sequential",
                                         "robot_time_s": last.robot_time_s,
                                         "eval_success_rate": last.eval_success_rate})
    print(f"{verdict} an evaluation success rate of {config.success_rate:.0%} after "
          f"{last.robot_time_s:.1f} s of training robot time ({last.env_steps} env steps; "
          f"evaluation used {last.eval_robot_time_s:.1f} s more); "
          f"metrics in {run_dir / 'metrics' / 'sequential.csv'}")
    return 0


def _cmd_panel(args: argparse.Namespace) -> int:
    import time

    from robot_app.panel.app import is_loopback, resolve_token, serve
    from robot_app.panel.session import PanelSession
    from robot_app.paths import project_root

    token = resolve_token(args.host, args.token)
    session = PanelSession(Path(args.runs_dir or project_root() / "runs"))
    panel = serve(session, args.host, args.port, token)
    print(f"robot_app panel on {panel.url}  (operator log: {session.log_path})", flush=True)
    if not is_loopback(args.host):
        print(f"warning: the panel listens on {args.host}, not only this machine; anyone who can "
              f"reach port {panel.port} sees the page, and only the token opens it", flush=True)
    if token is not None:
        print(f"access token: {token}", flush=True)
    print("Ctrl-C stops the panel (and any run it started, after it saved)", flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        panel.close()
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


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"seconds must be a finite number > 0, got {text!r}")
    return value


def _cmd_gym(args: argparse.Namespace) -> int:
    from robot_app.learning.gym_learner import GymConfig, check_env_id, learn, resolve_reward_fn

    reward_fn = resolve_reward_fn(check_env_id(args.env_id), args.reward)
    config = GymConfig(algo=args.algo, env_steps=args.env_steps, seed=args.seed,
                       eval_episodes=args.eval_episodes)  # the ensemble's seed follows it
    out = Path(args.out) if args.out else None

    def show(it) -> None:
        record = {"iteration": it.iteration, "env_steps": it.env_steps,
                  "train_return": round(it.train_return, 3),
                  "eval_return": round(it.eval_return, 3), "model_epochs": it.model_epochs,
                  "wall_s": round(it.wall_s, 2)}
        print(json.dumps(record) if args.json else
              f"iteration {it.iteration:3d}  env steps {it.env_steps:6d}  "
              f"return train {it.train_return:8.2f} eval {it.eval_return:8.2f}  "
              f"model epochs {it.model_epochs:3d}  {it.wall_s:5.1f} s", flush=True)

    learn(args.env_id, reward_fn, config, out=out, on_iteration=show)
    if out is not None and not args.json:
        print(f"policy and history in {out}")
    return 0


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

    run = commands.add_parser("run", help="learn a task (asynchronous MB-MPO on MuJoCo by default)")
    run.add_argument("task", help="a task name in tasks/ or a path")
    run.add_argument("--mode", choices=("async", "sequential"), default="async")
    run.add_argument("--algo", choices=("mbmpo", "metrpo", "meppo"), default="mbmpo")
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
                     help="async: stop after this many trajectories (default 100)")
    run.add_argument("--budget-s", type=_positive_float, default=None,
                     help="stop after this much training robot time (s, default 600)")
    run.add_argument("--data-workers", type=int, default=None, help="async: arms collecting")
    run.add_argument("--eval-episodes", type=int, default=None,
                     help="async: episodes per evaluation on a simulated arm (0: none)")
    run.add_argument("--no-stop-on-success", action="store_true",
                     help="keep learning after an evaluation meets the success rate")
    run.add_argument("--learning-order", choices=("interleaved", "in_order"), default=None,
                     help="async: in_order fits the model to early stopping, then takes "
                          "--policy-steps policy steps on it, in turns, while the arm collects "
                          "(the seed paper's partially asynchronous mode; default interleaved)")
    run.add_argument("--collection-batch", type=_positive_int, default=None,
                     help="async: the arm takes a new policy at most every N trajectories "
                          "(default 1, the latest before each one)")
    run.add_argument("--iterations", type=int, default=30, help="sequential: rounds")
    run.add_argument("--rollouts", type=int, default=5, help="sequential: N rollouts per round")
    run.add_argument("--epochs", type=_positive_int, default=50,
                     help="sequential and async in_order: E max model epochs per fit")
    run.add_argument("--policy-steps", type=_positive_int, default=5,
                     help="sequential and async in_order: G policy steps per fit")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    run.add_argument("--runs-dir", default=None, help="where run folders go (default: runs/)")
    run.set_defaults(handler=_cmd_run)

    resume = commands.add_parser("resume", help="continue an asynchronous run from its folder")
    resume.add_argument("run", help="the run folder (runs/<time>-<task>-async)")
    resume.add_argument("--trajectories", type=int, default=None,
                        help="new total trajectory budget (default: the saved one)")
    resume.add_argument("--budget-s", type=_positive_float, default=None,
                        help="new total robot-time budget (s)")
    resume.add_argument("--runtime", choices=("local", "ray"), default=None)
    resume.add_argument("--address", default=None)
    resume.set_defaults(handler=_cmd_resume)

    evaluate = commands.add_parser("eval", help="evaluate a run's policy; video and plot")
    evaluate.add_argument("run", help="the run folder")
    evaluate.add_argument("--episodes", type=_nonnegative_int, default=10,
                          help="deterministic episodes on the simulated arm (default 10; 0: "
                               "only the learning curves)")
    evaluate.add_argument("--no-video", action="store_true", help="skip the episode video")
    evaluate.add_argument("--no-plot", action="store_true", help="skip the learning-curve plot")
    evaluate.add_argument("--json", action="store_true", help="print the report as JSON")
    evaluate.set_defaults(handler=_cmd_eval)

    demo = commands.add_parser("demo", help="one scripted episode per task, headless on MuJoCo")
    demo.add_argument("tasks", nargs="*", help="task names or paths (default: all in tasks/)")
    demo.add_argument("--seed", type=int, default=None, help="seed for the reset noise")
    demo.add_argument("--json", action="store_true", help="print results as JSON")
    demo.set_defaults(handler=_cmd_demo)

    panel = commands.add_parser("panel", help="the operator panel in a browser (viser)")
    panel.add_argument("--host", default="127.0.0.1",
                       help="interface to bind (default loopback; any other needs a token)")
    panel.add_argument("--port", type=int, default=8080)
    panel.add_argument("--token", default=None,
                       help="access token (default: none on loopback, else a random one)")
    panel.add_argument("--runs-dir", default=None, help="run folders (default: runs/)")
    panel.set_defaults(handler=_cmd_panel)

    gym_cmd = commands.add_parser("gym", help="the model-based learner on a gymnasium env")
    gym_cmd.add_argument("env_id", help="a registered gymnasium env id, e.g. Reacher-v5")
    gym_cmd.add_argument("--reward", default=None, metavar="MODULE:FUNCTION",
                         help="batched reward (obs, action, next_obs) -> reward of torch tensors "
                              "(default: the built-in one of the env; Reacher-v5 has one)")
    gym_cmd.add_argument("--algo", choices=("mbmpo", "metrpo", "meppo"), default="mbmpo")
    gym_cmd.add_argument("--env-steps", type=_positive_int, default=5000, help="collection budget")
    gym_cmd.add_argument("--eval-episodes", type=_positive_int, default=5)
    gym_cmd.add_argument("--seed", type=int, default=0)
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
