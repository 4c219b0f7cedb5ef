"""The learning commands: run, resume, eval and gym."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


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


def _cmd_gym(args: argparse.Namespace) -> int:
    from robot_app.learning.gym_learner import (
        GymConfig,
        check_env_id,
        learn,
        resolve_reward_fn,
    )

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


