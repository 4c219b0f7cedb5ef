"""The act-time planner (robot_app.learning.planner.PolicyMPPI) against the plain policy, on
finished runs: each run's delivered policy, alone and through MPPI on the run's last ensemble,
on the same fresh episodes.

    .venv/bin/python benchmarks/bench_planner.py RUN [RUN ...] [--episodes N] [--json FILE]
        [--horizon H] [--samples N] [--iterations I] [--noise S] [--temperature T]
        [--pessimism P]

For every run folder: `--episodes` deterministic episodes on the MuJoCo arm (fast pacing, the
reset seeds of `robot-app eval`) of the delivered policy alone (what `robot-app eval RUN` runs)
and through the planner (`robot-app eval RUN --planner mppi`). It prints, per run and arm, the
success rate (final distance below the task's threshold), the median and worst final distance,
and the planner's time per control period (p50 / p95 / max, ms) against the 0.1 s period: a
planner that cannot keep up on this CPU is no planner for the 10 Hz arm.

Success rates and distances do not depend on the CPU (fast pacing, fixed seeds); the planning
time does, so the script prints the CPU model beside it. Nothing else should run meanwhile.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_app import cpu  # noqa: E402
from robot_app.evaluation.episodes import evaluate_policy_checkpoint  # noqa: E402
from robot_app.learning.planner import PlannerConfig  # noqa: E402

PERIOD_MS = 100.0  # the 10 Hz control period


def summary(report) -> dict:
    d = np.array(report.final_distances_m)
    return {"success_rate": report.success_rate, "median_final_distance_m": float(np.median(d)),
            "worst_final_distance_m": float(d.max()), "final_distances_m": d.tolist()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--json", type=Path)
    defaults = PlannerConfig()
    for name in ("horizon", "samples", "iterations"):
        parser.add_argument(f"--{name}", type=int, default=getattr(defaults, name))
    for name in ("noise", "temperature", "pessimism"):
        parser.add_argument(f"--{name}", type=float, default=getattr(defaults, name))
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    config = PlannerConfig(horizon=args.horizon, samples=args.samples,
                           iterations=args.iterations, noise=args.noise,
                           temperature=args.temperature, pessimism=args.pessimism)
    torch.set_num_threads(1)  # as each learning worker has
    print(cpu.header(threads=1))
    print(f"planner: {config}")
    results = []
    for run in args.runs:
        plain = evaluate_policy_checkpoint(run, episodes=args.episodes)
        planned = evaluate_policy_checkpoint(run, episodes=args.episodes, planner="mppi",
                                             planner_config=config)
        r = {"run": str(run), "task": plain.task, "checkpoint": plain.checkpoint,
             "episodes": args.episodes, "threshold_m": plain.success_threshold_m,
             "policy": summary(plain), "policy+mppi": summary(planned),
             "plan_ms": planned.plan_ms}
        results.append(r)
        for arm in ("policy", "policy+mppi"):
            s = r[arm]
            print(f"{r['task']:>15s} {run.name}: {arm:>12s} {s['success_rate']:6.0%} of "
                  f"{args.episodes}, median {s['median_final_distance_m'] * 1e3:5.1f} mm, "
                  f"worst {s['worst_final_distance_m'] * 1e3:5.1f} mm", flush=True)
        t = r["plan_ms"]
        print(f"{'':>15s} planning per period: p50 {t['p50']:.1f} ms, p95 {t['p95']:.1f} ms, "
              f"max {t['max']:.1f} ms (period {PERIOD_MS:.0f} ms)", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
