"""Speed of the control path: per-tick overhead, CAN round trip and loop pacing, with goals.

    .venv/bin/python benchmarks/bench_control.py [--quick] [--json FILE] [--seed N] [--task NAME]

1. Tick overhead: ControlLoop.observe (Pinocchio FK of the 3 object points) + SafetyLayer.filter,
   with and without a torch policy forward pass, per tick over a recorded rollout; baseline: the
   bare pinocchio.forwardKinematics call.
2. CAN round trip of 7 joints over python-can's `virtual` bus between two threads (frames.py /
   cantools encode and decode on both sides); baseline: the same exchange with raw can.Message
   frames. Also CanBackend.write -> read against SimMotorNode in lockstep (with physics).
3. Jitter of robot_app.control.timing.Rate at 100 Hz and 10 Hz with a real tick (read, observe,
   safety, MuJoCo fast-paced write); baseline: time.sleep(period) after each tick.
4. E-STOP in HIL: from the operator's request (posted at a random instant) to the first
   zero-torque command set on the virtual bus, against realtime simulated drives, per request
   channel (in-process events, the run folder's flag); goal: p95 <= one control period.

This machine is shared and noisy, so every number is the median over repeats, and each
measurement is interleaved with its baseline (A, B, A, B, ...) so that a burst of load from
elsewhere hits both alike. Read the ratios, not the absolute numbers, when comparing runs. Goals
are printed with PASS/MISS; the exit status is 0 either way (a benchmark reports; the tests
assert). See benchmarks/README.md.

The first line printed is the CPU (robot_app.cpu.header()); nothing here uses bf16 or
torch.compile. --quick: 200 recorded ticks instead of 3,000, 150 / 40 CAN exchanges instead of
1,500 / 500, 40 / 4 paced ticks instead of 200 / 30, 2-3 repeats instead of 3-5, 5 E-STOP
trials per channel instead of 30; under 30 s.

The sections live beside this script: _control_tick.py (1), _control_can.py (2),
_control_pacing.py (3), _control_estop.py (4), _control_report.py (the tables),
_control_common.py (counts, goals, statistics).
"""

from __future__ import annotations

import os

# One thread everywhere: the control loop is single-threaded, and a multi-threaded torch or BLAS
# number would not be comparable with it. Set before numpy and torch are imported (by the
# section modules too).
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict  # noqa: E402
from pathlib import Path  # noqa: E402

import can  # noqa: E402
import cantools  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
import torch  # noqa: E402
from rich.console import Console  # noqa: E402

from robot_app import cpu  # noqa: E402
from robot_app.tasks import load_task  # noqa: E402
from _control_can import bench_can  # noqa: E402
from _control_estop import bench_estop  # noqa: E402
from _control_common import (CAN_MEDIAN_GOAL_MS, CAN_P99_GOAL_MS, DEFAULT_COUNTS,  # noqa: E402
                             JITTER_P99_GOAL_MS, QUICK_COUNTS, TICK_GOAL_MS)
from _control_pacing import bench_jitter  # noqa: E402
from _control_report import print_report  # noqa: E402
from _control_tick import bench_tick  # noqa: E402
from _timing import write_json  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small counts (smoke test, < 30 s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write every number here")
    parser.add_argument("--seed", type=int, default=0, help="seed of the rollout and the policy")
    parser.add_argument("--task", default="reach", help="task whose scene and limits to use")
    args = parser.parse_args(argv)
    counts = QUICK_COUNTS if args.quick else DEFAULT_COUNTS
    started = time.perf_counter()
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    console = Console(width=140)
    console.print(cpu.header(), highlight=False)

    task = load_task(args.task)
    rng = np.random.default_rng(args.seed)
    results: dict = {
        "tick": bench_tick(task, counts, rng, args.seed),
        "can": bench_can(task, counts, rng),
        "jitter": bench_jitter(task, counts),
        "estop": bench_estop(task, counts, args.seed),
    }
    goals = {
        f"observe + safety median <= {TICK_GOAL_MS:g} ms": results["tick"]["pass"],
        f"CAN exchange median <= {CAN_MEDIAN_GOAL_MS:g} ms": results["can"]["median_pass"],
        f"CAN exchange p99 <= {CAN_P99_GOAL_MS:g} ms": results["can"]["p99_pass"],
    }
    for hz, entry in results["jitter"].items():
        if "pass" in entry:
            goals[f"Rate jitter p99 at {hz} Hz <= {JITTER_P99_GOAL_MS:g} ms"] = entry["pass"]
    for channel, entry in results["estop"].items():
        goals[f"HIL E-STOP ({channel}) p95 <= {entry['goal_p95_ms']:g} ms"] = entry["pass"]
    results["meta"] = {
        "quick": args.quick, "seed": args.seed, "task": args.task,
        "counts": {**asdict(counts), "jitter_ticks": {f"{k:g}": v for k, v in
                                                      counts.jitter_ticks.items()}},
        "goals": goals, "wall_s": time.perf_counter() - started,
        "python": sys.version.split()[0], "numpy": np.__version__, "torch": torch.__version__,
        "mujoco": mujoco.__version__, "pinocchio": pin.__version__,
        "python_can": can.__version__, "cantools": cantools.__version__,
        "platform": platform.platform(), "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cpu": {**asdict(cpu.detect()), "header": cpu.header()},
        "thread_env": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                      "MKL_NUM_THREADS")},
    }
    print_report(console, results)
    write_json(args.json, results)
    return 0  # a benchmark reports; it does not fail on a missed goal


if __name__ == "__main__":
    sys.exit(main())
