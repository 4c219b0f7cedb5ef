"""The other commands: models build, tasks list/check, demo, panel, hil, sim-node and runs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from robot_app.errors import EXIT_BAD_INPUT


def _cmd_models_build(args: argparse.Namespace) -> int:
    from robot_app.paths import models_dir
    from robot_app.robot.assets import robot_spec
    from robot_app.robot.scenes import export_scene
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


def _cmd_panel(args: argparse.Namespace) -> int:
    import os
    import time

    from robot_app.panel.app import is_loopback, resolve_token, serve
    from robot_app.panel.page import check_view_dpr
    from robot_app.panel.security import TOKEN_ENV, PanelError, check_listen
    from robot_app.panel.session import PanelSession
    from robot_app.paths import project_root

    if not 1 <= args.port <= 65535:
        raise PanelError(f"--port {args.port} is not a TCP port: pass 1-65535 (default 8080)")
    if not args.handover_s > 0:
        raise PanelError(f"--handover-s {args.handover_s:g} must be > 0 s")
    check_view_dpr(args.view_dpr)
    check_listen(args.host, args.port)  # a bad host or a busy port: one line, exit 2
    given = args.token is not None or args.token_file is not None or TOKEN_ENV in os.environ
    token = resolve_token(args.host, args.token, args.token_file)
    session = PanelSession(Path(args.runs_dir or project_root() / "runs"),
                           handover_s=args.handover_s)
    panel = serve(session, args.host, args.port, token, view_dpr=args.view_dpr)
    try:  # from here on, Ctrl-C (even during the first prints) closes the panel cleanly
        print(f"robot_app panel on {panel.url}  (operator log: {session.log_path})", flush=True)
        if not is_loopback(args.host):
            print(f"warning: the panel listens on {args.host}, not only this machine; anyone "
                  f"who can reach port {panel.port} sees the page, and only the token opens it",
                  flush=True)
        if token is not None and not given:  # a token the operator gave is never printed
            print(f"access token: {token}", flush=True)
        elif token is not None:
            print("access token: the one given (--token-file, $ROBOT_APP_PANEL_TOKEN or "
                  "--token)", flush=True)
        print("Ctrl-C stops the panel (and any run it started, after it saved)", flush=True)
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        panel.close()
    return 0


def _cmd_hil(args: argparse.Namespace) -> int:
    from robot_app.errors import ConfigError
    from robot_app.hil import run_hil_session

    log = getattr(args, "log", None)
    if log is not None and Path(log).suffix.lower() not in (".blf", ".asc"):
        raise ConfigError(f"--log {log}: use a .blf or .asc file (python-can's BLF and ASC "
                          f"writers; both read back with can.LogReader)")
    report = run_hil_session(task=args.task, seconds=args.seconds, inject=args.inject,
                             calibration=args.calibration, seed=args.seed, log=log)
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
    if log is not None:
        print(f"bus recorded to {log} (decode: README, \"CAN flight log\")")
    return 0


def _cmd_sim_node(args: argparse.Namespace) -> int:
    from robot_app.hal.can.sim_node import run_sim_node

    print(f"simulated drives for {args.task} on the bus of calibration {args.calibration!r} "
          f"({'until Ctrl-C' if args.seconds is None else f'{args.seconds:g} s'})", flush=True)
    counters = run_sim_node(args.task, args.calibration, args.seconds, mode=args.mode)
    print(json.dumps(counters, indent=2))
    return 0




def _cmd_runs(args: argparse.Namespace) -> int:
    from robot_app.paths import project_root
    from robot_app.runs import RunError, list_runs

    runs_dir = Path(args.runs_dir) if args.runs_dir else project_root() / "runs"
    if args.runs_dir and not runs_dir.is_dir():
        raise RunError(f"--runs-dir {runs_dir} is not a folder; give the folder that holds the run "
                       f"folders (what `robot-app run --runs-dir` was given; default runs/)")
    runs = list_runs(runs_dir) if runs_dir.is_dir() else []
    if args.json:
        print(json.dumps(runs, indent=2))
        return 0
    if not runs:
        print(f"no runs in {runs_dir}")
        return 0
    width = max(len("run"), *(len(r["name"]) for r in runs))
    print(f"{'run':{width}s}  {'state':11s} {'task':16s} {'mode':10s} {'robot s':>8s} "
          f"{'success s':>9s} {'eval ok':>7s}")
    for r in runs:
        print(f"{r['name']:{width}s}  {r['state']:11s} {str(r['task']):16s} {str(r['mode']):10s} "
              f"{_or_dash(r['robot_time_s'], '8.1f')} "
              f"{_or_dash(r['success_robot_time_s'], '9.1f')} "
              f"{_or_dash(r['eval_success_rate'], '7.0%')}")
    return 0


def _or_dash(value, spec: str) -> str:
    """value formatted by spec, or "-" right-aligned to the same width when it is unknown."""
    width = int(spec.split(".")[0] or 1)
    return format(value, spec) if isinstance(value, (int, float)) else format("-", f">{width}")
