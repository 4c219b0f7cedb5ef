"""The learning commands: run, resume, eval and gym.

run, resume and gym turn their options into one RunRequest and let
robot_app.learning.launch.make_run build the run, as the panel does; what is printed here is
only the progress table and the summary.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# the options of `robot-app run` that are RunRequest fields of the same name (None: not given)
_RUN_FIELDS = ("task", "mode", "algo", "runtime", "address", "backend", "calibration", "pacing",
               "time_scale", "budget_s", "trajectories", "data_workers", "eval_episodes",
               "learning_order", "collection_batch", "epochs", "policy_steps", "seed", "device",
               "runs_dir", "reset", "pass_margin", "pass_rate", "obs_normalizer", "max_kl",
               "confirm_episodes", "deploy_average", "restart_from_best", "model_motion_scale",
               "visited_starts", "policy_steps_per_trajectory", "model_points",
               "training_noise_rad")


def run_request(args: argparse.Namespace):
    """The RunRequest of `robot-app run` options (ConfigError naming the bad option)."""
    from robot_app.config import validate_model
    from robot_app.learning.launch import RunRequest

    values = {name: getattr(args, name, None) for name in _RUN_FIELDS}
    if args.mode == "sequential":  # the sequential mode's rounds (defaults of the parser)
        values.update(iterations=args.iterations, rollouts=args.rollouts)
    if getattr(args, "no_stop_on_success", False):
        values["stop_on_success"] = False
    if getattr(args, "no_confirm_pass", False):
        values["confirm_pass"] = False
    return validate_model(RunRequest, {k: v for k, v in values.items() if v is not None},
                          "command-line options")


def _cmd_run(args: argparse.Namespace) -> int:
    from robot_app.learning.launch import make_run

    return _drive(make_run(run_request(args)))


def _cmd_resume(args: argparse.Namespace) -> int:
    from robot_app.config import validate_model
    from robot_app.learning.launch import RunRequest, make_run

    values = {"resume": args.run, "budget_s": args.budget_s, "trajectories": args.trajectories,
              "runtime": args.runtime, "address": args.address}
    request = validate_model(RunRequest, {k: v for k, v in values.items() if v is not None},
                             "command-line options")
    return _drive(make_run(request))


def reset_warning(record: dict) -> str | None:
    """The warning for a data record whose physical reset left the arm away from its start
    (robot_app.control.reset_move.AWAY_FROM_START), else None."""
    from robot_app.control import reset_move

    outcome = record.get("reset_outcome")
    if outcome not in reset_move.AWAY_FROM_START:
        return None
    why = {reset_move.STALLED: "pressed against something the detour did not free it from; "
                               "its push was ended",
           reset_move.TIMED_OUT: "still moving at its 10 s timeout",
           reset_move.STOPPED: "stopped by an e-stop or a fault"}[outcome]
    return (f"warning: the reset before trajectory {record['seq']} of data worker "
            f"{record['worker']} ended away from the start after "
            f"{float(record.get('reset_robot_time_s', 0.0)):.1f} s of robot time ({outcome}: "
            f"{why}); the episode began where the arm was. If this repeats, look for something "
            f"in the arm's way")


def _drive(run) -> int:
    """Run an async or sequential run to its end in this thread, one table row per
    trajectory, then the summary. Ctrl-C (or SIGTERM) stops it cleanly."""
    _header(run)
    print(f"{'robot s':>8s} {'traj':>5s} {'return':>8s} {'final d':>8s} {'model v':>7s} "
          f"{'loss':>6s} {'policy v':>8s} {'stale d/p':>9s} {'eval ok':>7s} {'eval d':>7s}",
          flush=True)

    def show(stream: str, record: dict, progress) -> None:
        if stream == "quarantine":  # the run goes on without it; the file names it
            print(f"warning: trajectory {record['seq']} of data worker {record['worker']} "
                  f"quarantined ({record['problem']}): moved to "
                  f"{record['file'] or run.run_dir / 'data' / 'quarantine'}", file=sys.stderr,
                  flush=True)
            return
        warning = reset_warning(record) if stream == "data" else None
        if warning:  # the operator should hear of an arm left away from its start
            print(warning, file=sys.stderr, flush=True)
        if stream == "safety" and record.get("event") in ("estop", "fault"):
            # the arm holds at zero torque until the operator's reset: a headless run must
            # say so, or it just looks stuck
            print(f"arm {record['worker']}: {record['event']} latched ({record.get('reason')}); "
                  f"it holds at zero torque until the operator's reset (the panel's Reset), "
                  f"or Ctrl-C stops the run; its last ticks are in {run.run_dir / 'faults'}",
                  file=sys.stderr, flush=True)
            return
        if stream != "data":
            return
        p = progress.snapshot()
        print(f"{p['robot_time_s']:8.1f} {p['trajectories']:5d} {p['last_return']:8.2f} "
              f"{p['last_final_distance_m']:8.4f} {p['model_version']:7d} "
              f"{_shown(p['model_val_loss'], '6.3f')} {p['policy_version']:8d} "
              f"{_shown(p['data_staleness'], '4.0f')}/{_shown(p['policy_staleness'], '<4.0f')} "
              f"{_shown(p['eval_success_rate'], '7.0%')} "
              f"{_shown(p['eval_final_distance_m'], '7.4f')}", flush=True)

    _summary(run, run.run(on_record=show).snapshot())
    return 0


def _header(run) -> None:
    config = run.config
    scale = f" x{config.time_scale:g}" if config.time_scale != 1 else ""
    until = (f"{config.robot_time_budget_s:g} s of robot time"
             f"{', or evaluation success' if config.stop_on_success else ''}; Ctrl-C stops "
             f"cleanly")
    if run.kind == "sequential":
        print(f"sequential {config.algo} on {run.task.name} (mujoco, {config.pacing}{scale}): "
              f"up to {config.iterations} iterations of {config.rollouts_per_iteration} "
              f"rollouts, {config.max_epochs} model epochs, {config.policy_steps} policy steps; "
              f"until {until}")
    else:
        pacing = "realtime" if config.backend == "can" or config.pacing == "realtime" else "fast"
        cap = ("" if config.total_trajectories is None
               else f"{config.total_trajectories} trajectories or ")
        print(f"{'resuming' if run.resume else 'async'} {config.algo} on {run.task.name} "
              f"({config.backend}, {pacing}{scale}, {run.runtime_name} runtime, "
              f"{config.data_workers} data worker(s)): until {cap}{until}")
    print(f"run folder: {run.run_dir}")
    if run.resume:
        print(f"already collected: {run.initial_counts.pushed} trajectories, "
              f"{run.initial_counts.robot_time_s:.1f} s of robot time")


def pass_bar(config, threshold_m: float) -> str:
    """What an evaluation of this run had to do to pass, in words (the end-of-run summary)."""
    from robot_app.learning.telemetry import pass_distance

    margin = (f": the {threshold_m:g} m threshold less a {config.pass_margin:.0%} margin"
              if config.pass_margin > 0 else ", the task's threshold (no margin)")
    return (f"{config.success_rate:.0%} of {config.eval_episodes} episodes below "
            f"{pass_distance(threshold_m, config.pass_margin):.4g} m{margin}"
            + _confirmation(config))


def _confirmation(config) -> str:
    if not getattr(config, "confirm_pass", False):
        return ""
    from robot_app.learning.telemetry import confirmation_episodes

    n = confirmation_episodes(config)
    return (", and again on a fresh set of as many" if n == config.eval_episodes
            else f", and again on a fresh set of {n}")


def _summary(run, p: dict) -> None:
    config, run_dir = run.config, run.run_dir
    span = p["collection_ended"] - p["collection_started"]
    print(f"{p['state']} ({p['reason']}): {p['trajectories']} trajectories, "
          f"{p['robot_time_s']:.1f} s of robot time ({p.get('reset_robot_time_s', 0.0):.1f} s "
          f"of it resets), {p['env_steps']} env steps")
    if p.get("resets_detoured") or p.get("resets_away_from_start"):
        print(f"physical resets: {p.get('resets_detoured', 0)} were pressed against the scene "
              f"and reached the start by the detour; {p.get('resets_away_from_start', 0)} ended "
              f"away from it (those episodes began where the arm was)")
    if p.get("quarantined"):
        print(f"{p['quarantined']} bad trajectories (NaN or a wrong shape) were set aside in "
              f"{run_dir / 'data' / 'quarantine'} (why: quarantine.jsonl there)")
    threshold = run.task.success_threshold_m
    bar = pass_bar(config, threshold)
    if p["success_robot_time_s"] == p["success_robot_time_s"]:
        print(f"evaluation success ({bar}) after {p['success_robot_time_s']:.1f} s "
              f"of training robot time")
    elif config.eval_episodes and p["eval_success_rate"] != p["eval_success_rate"]:
        print("no evaluation ran (no policy step finished before the run ended)")
    elif config.eval_episodes:
        print(f"no evaluation passed ({bar}; last: {p['eval_success_rate']:.0%} below "
              f"{threshold:g} m, median final distance {p['eval_final_distance_m']:.4f} m)")
    if p.get("delivered_policy"):  # the exact parameters of that evaluation (learning.delivery)
        kind = ("the policy that passed" if p["delivered_policy"].endswith("success.pt")
                else "the best evaluated policy, which did not pass")
        print(f"delivered: {run_dir / p['delivered_policy']}, {kind}: "
              f"{p['delivered_success_rate']:.0%} success, median final distance "
              f"{p['delivered_final_distance_m']:.4f} m, after {p['delivered_robot_time_s']:.1f} s "
              f"of training robot time")
    if span == span:
        print(f"wall time from the first episode to the end of learning: "
              f"{p['learning_ended'] - p['collection_started']:.1f} s; episodes took "
              f"{p['collection_s']:.1f} s")
    where = f"metrics in {run_dir / 'metrics'}; evaluate with `robot-app eval {run_dir}`"
    if run.kind == "sequential":
        print(where)
        return
    # the limit that ended the run is the one to raise on a resume (a new total, not more)
    raise_it = {"trajectory cap": " --trajectories N", "robot-time budget": " --budget-s S"}
    flags = "".join(flag for limit, flag in raise_it.items() if limit in p.get("limit", ""))
    print(f"{where}; continue with `robot-app resume {run_dir}{flags}`"
          f"{' (a new total, larger than this one)' if flags else ''}")


def _shown(value: float, spec: str) -> str:
    """value formatted by spec, or a dash of the same width while it is not known (NaN)."""
    if value == value:
        return format(value, spec)
    width = int("".join(c for c in spec if c.isdigit())[:1] or 1)
    return format("-", f">{width}")


def _cmd_eval(args: argparse.Namespace) -> int:
    from robot_app.errors import ConfigError
    from robot_app.evaluation import evaluate_run

    if args.in_run_starts and (args.episodes is not None or args.seed):
        raise ConfigError("--in-run-starts replays all the episodes of the in-run evaluation, "
                          "on its own reset seeds: leave out --episodes and --seed")
    episodes = None if args.in_run_starts else (10 if args.episodes is None else args.episodes)
    report = evaluate_run(Path(args.run), episodes=episodes, video=not args.no_video,
                          plot=not args.no_plot, checkpoint=args.checkpoint,
                          planner=args.planner, seed=args.seed, in_run_starts=args.in_run_starts)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    if report.get("in_run"):
        _print_in_run_replay(report)
    elif episodes:
        print(f"{report['task']}: {report.get('checkpoint') or 'policy'} (version "
              f"{report['policy_version']}), {episodes} deterministic episodes on the "
              f"simulated arm" + (f", the starts of seed {args.seed}" if args.seed else ""))
        print(f"  median final distance {report['median_final_distance_m']:.4f} m (threshold "
              f"{report['success_threshold_m']:g} m), success {report['success_rate']:.0%}")
        if report.get("planner"):
            t = report["plan_ms"]
            print(f"  through the {report['planner']} planner on the run's last ensemble: "
                  f"{t['p50']:.0f} ms per control period (p95 {t['p95']:.0f}, max "
                  f"{t['max']:.0f})")
    else:
        print(f"{report['task']}: learning curves only (--episodes 0)")
    for key in ("report", "video", "plot"):
        if report.get(key):
            print(f"  {key}: {report[key]}")
    return 0


def _print_in_run_replay(report: dict) -> None:
    """The replay of an in-run evaluation (eval --in-run-starts) beside what the run recorded."""
    in_run, n = report["in_run"], report["episodes"]
    replayed = int(round(report["success_rate"] * n))
    recorded = in_run.get("success_rate")
    print(f"{report['task']}: {report.get('checkpoint') or 'policy'} (version "
          f"{report['policy_version']}), the {n} starts of the in-run evaluation it was saved "
          f"for (at {in_run.get('robot_time_s', float('nan')):.1f} s of training robot time)")
    print(f"  replayed: {replayed} of {n} below the {report['success_threshold_m']:g} m "
          f"threshold ({report['success_rate']:.1%}), median final distance "
          f"{report['median_final_distance_m']:.4f} m")
    if isinstance(recorded, (int, float)):
        same = abs(recorded - report["success_rate"]) < 0.5 / n
        median = in_run.get("final_distance_m")
        print(f"  in-run:   {recorded:.1%} below the threshold"
              + (f", median final distance {median:.4f} m"
                 if isinstance(median, (int, float)) else "")
              + ("" if same else "  (the replay differs: the simulator, the task file or "
                                 "robot_app changed since the run)"))


def _cmd_gym(args: argparse.Namespace) -> int:
    from robot_app.config import validate_model
    from robot_app.learning.launch import RunRequest, make_run

    values = {"mode": "gym", "task": args.env_id, "reward": args.reward, "algo": args.algo,
              "env_steps": args.env_steps, "seed": args.seed,
              "eval_episodes": args.eval_episodes, "out": args.out}
    run = make_run(validate_model(RunRequest, {k: v for k, v in values.items() if v is not None},
                                  "command-line options"))

    def show(stream: str, it: dict, progress) -> None:
        record = {"iteration": it["iteration"], "env_steps": it["env_steps"],
                  "train_return": round(it["train_return"], 3),
                  "eval_return": round(it["eval_return"], 3),
                  "model_epochs": it["model_epochs"], "wall_s": round(it["wall_s"], 2)}
        print(json.dumps(record) if args.json else
              f"iteration {it['iteration']:3d}  env steps {it['env_steps']:6d}  "
              f"return train {it['train_return']:8.2f} eval {it['eval_return']:8.2f}  "
              f"model epochs {it['model_epochs']:3d}  {it['wall_s']:5.1f} s", flush=True)

    run.run(on_record=show)
    if run.run_dir is not None and not args.json:
        print(f"policy and history in {run.run_dir}")
    return 0
