"""Robot time of the physical reset move, per task: what every training episode pays on top of
its 3 s (issue 16's target: a median of at most 1.5 s per reset on every task).

    .venv/bin/python benchmarks/bench_reset.py [--quick] [--episodes N] [--json FILE]

The reset is PR2Env's: a move to the task's start (plus its reset noise) through the control
loop and the safety layer, on the MuJoCo arm, ending when every joint is within 0.02 rad and
0.05 rad/s of it (or after 10 s). Two controllers, measured in the same run:

- "JointMove": the default (robot_app.control.pd.JointMove), computed torque on M(q) with a
  discrete-time design at 10 rad/s, scaled as a whole to the torque limits;
- "PD 4 rad/s": the baseline it replaced, PDController's diagonal-inertia PD. Robot time is simulated time, so the figures do not depend on
the CPU; the script reports and never fails on a miss. Each episode before a reset is one of:

- "exploring": 30 steps of uniform random torques at half the task's limits (an early episode);
- "from target": the arm placed at the reach target (a late, successful reach episode).

--quick: 4 resets per task and case instead of 12, JointMove only (no baseline); about 6 s.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_app import cpu  # noqa: E402
from robot_app.control.pd import JointMove, PDController  # noqa: E402
from robot_app.env import PR2Env  # noqa: E402
from robot_app.tasks import load_task  # noqa: E402

TASKS = ("reach", "shape_matching", "lego_stacking")
TARGET_S = 1.5  # the median per reset


CONTROLLERS = {
    "JointMove": JointMove,
    "PD 4 rad/s": lambda task, q_goal, kinematics: PDController(task, [q_goal]),
}


def reset_times(task_name: str, episodes: int, case: str, seed: int = 0,
                controller: str = "JointMove") -> list[float]:
    """Robot seconds of `episodes` physical resets after episodes of the given case."""
    task = load_task(task_name)
    env = PR2Env(task, pacing="fast", reset_mode="physical")
    env.reset_controller = CONTROLLERS[controller]
    rng = np.random.default_rng(seed)
    target_q = None
    if case == "from target":
        joints = getattr(task.target, "joint_positions", None)
        if not joints:
            env.close()
            return []  # the insertion tasks' targets are object poses, not joint angles
        target_q = np.array(list(joints.values()))
    times = []
    try:
        env.reset(seed=seed)
        for i in range(episodes):
            if target_q is None:
                for _ in range(task.control.horizon_steps):
                    *_, terminated, truncated, _ = env.step(
                        rng.uniform(-0.5, 0.5, 7) * task.torque_limits)
                    if terminated or truncated:
                        break
            else:  # a teleport there, then the physical reset back
                env.reset_mode = "teleport"
                env.reset(options={"initial_q": target_q + rng.uniform(-0.02, 0.02, 7)})
                env.reset_mode = "physical"
            _, info = env.reset(seed=seed + 1 + i)
            times.append(float(info["reset_robot_time_s"]))
    finally:
        env.close()
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    episodes = args.episodes or (4 if args.quick else 12)
    print(cpu.header())
    print(f"physical reset robot time (s), {episodes} resets per task and case; target: median "
          f"<= {TARGET_S:g} s")
    rows = []
    for task in TASKS:
        for case in ("exploring", "from target"):
            medians = {}
            for controller in (["JointMove"] if args.quick else CONTROLLERS):
                times = reset_times(task, episodes, case, controller=controller)
                if not times:
                    break
                median = medians[controller] = float(np.median(times))
                rows.append({"task": task, "case": case, "controller": controller,
                             "median_s": median, "max_s": float(np.max(times)),
                             "samples_s": times})
                verdict = "PASS" if median <= TARGET_S else "MISS"
                print(f"  {task:15s} {case:12s} {controller:11s} median {median:5.2f}  "
                      f"max {np.max(times):5.2f}  {verdict}")
            if len(medians) == len(CONTROLLERS) and not args.quick:
                print(f"  {'':15s} {'':12s} JointMove / PD median: "
                      f"{medians['JointMove'] / medians['PD 4 rad/s']:.2f}")
    if args.json:
        meta = {"quick": args.quick, "episodes": episodes, "target_median_s": TARGET_S,
                "cpu": {**asdict(cpu.detect()), "header": cpu.header()}}
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
