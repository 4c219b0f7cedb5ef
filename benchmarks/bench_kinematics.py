"""Speed of the arm kinematics (Pinocchio) and of every task scene (MuJoCo), with goals.

    .venv/bin/python benchmarks/bench_kinematics.py [--quick] [--json FILE] [--seed N]

This machine is shared and noisy, so every number is the median over repeats, and each speed is
printed beside a baseline measured in the same run, with the two interleaved (A, B, A, B, ...) so
that a burst of load from elsewhere hits both alike. Read the ratios, not the absolute numbers,
when comparing runs. Goals are printed with PASS/MISS; the exit status is 0 either way (a
benchmark reports; the tests assert). See benchmarks/README.md.

The first line printed is the CPU (robot_app.cpu.header()); the figures themselves use no
torch, bf16 or torch.compile. --quick: fewer calls and repeats (single-call FK and Jacobian 300
calls x 3 repeats instead of 2,000 x 9, the 10,000-configuration batch and its loop 3 repeats
instead of 5, rollouts 20 control periods x 3 repeats instead of 300 x 7); under 15 s.
"""

from __future__ import annotations

import os

# One thread everywhere: numpy's BLAS would otherwise use both cores for the batch FK's einsum,
# and a multi-threaded number is not comparable with the single-threaded control loop's.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
from rich import box  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from robot_app import cpu  # noqa: E402
from robot_app.robot.assets import robot_spec  # noqa: E402
from robot_app.kinematics import ArmKinematics  # noqa: E402
from robot_app.robot.scenes import load_scene_model  # noqa: E402
from robot_app.tasks import Task, available_tasks, load_task  # noqa: E402
from robot_app.types import ARM_JOINT_NAMES, N_POINTS  # noqa: E402
from _timing import summary, time_interleaved, write_json  # noqa: E402

FK_BATCH_SIZE = 10_000  # configurations per batch FK call
FK_BATCH_GOAL_MS = 100.0  # goal: one batch of FK_BATCH_SIZE under this many ms
REAL_TIME_GOAL = 50.0  # goal: every scene simulates at least this many times faster than real time


@dataclass(frozen=True)
class Counts:
    """How much work each benchmark does; every timing is a median over `*_repeats`."""

    single_calls: int  # fk_points(q) / jacobian(q) calls per repeat
    single_repeats: int
    batch_repeats: int  # batches of FK_BATCH_SIZE (and as many baseline loops)
    sim_periods: int  # control periods simulated per repeat
    sim_repeats: int  # repeats of the scene (and as many of the bare robot)


DEFAULT_COUNTS = Counts(single_calls=2000, single_repeats=9, batch_repeats=5,
                        sim_periods=300, sim_repeats=7)
QUICK_COUNTS = Counts(single_calls=300, single_repeats=3, batch_repeats=3,
                      sim_periods=20, sim_repeats=3)


# --- timing helpers ------------------------------------------------------------------------------

# --- kinematics ----------------------------------------------------------------------------------

def _random_q(kin: ArmKinematics, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 7) rad, uniform within the joint limits (continuous roll joints within ±pi)."""
    lower = np.where(np.isfinite(kin.lower), kin.lower, -np.pi)
    upper = np.where(np.isfinite(kin.upper), kin.upper, np.pi)
    return rng.uniform(lower, upper, size=(n, len(ARM_JOINT_NAMES)))


def _pinocchio_configurations(model: pin.Model, q: np.ndarray) -> np.ndarray:
    """(N, 7) angles -> (N, nq) Pinocchio configurations, written independently of
    ArmKinematics so that the baseline also checks its conversion."""
    out = np.empty((q.shape[0], model.nq))
    for column, joint_id in enumerate(range(1, model.njoints)):
        joint = model.joints[joint_id]
        if joint.nq == 2:  # continuous joint: (cos, sin)
            out[:, joint.idx_q] = np.cos(q[:, column])
            out[:, joint.idx_q + 1] = np.sin(q[:, column])
        else:
            out[:, joint.idx_q] = q[:, column]
    return out


def bench_kinematics(task: Task, counts: Counts, rng: np.random.Generator) -> dict:
    kin = ArmKinematics.from_task(task)
    model, data = kin.model, kin.data

    # 1. one fk_points(q) call, as the control loop makes it (a fresh q every call)
    singles = list(_random_q(kin, counts.single_calls, rng))

    def single_fk():
        for q in singles:
            kin.fk_points(q)

    def single_jacobian():
        for q in singles:
            kin.jacobian(q)

    fk_s, jac_s = time_interleaved([single_fk, single_jacobian], counts.single_repeats)

    # 2. a batch of FK_BATCH_SIZE against a plain Python loop of Pinocchio calls that produces
    # the same (N, 9) array. The baseline's angle -> configuration conversion is done up front
    # (not timed), so the baseline is the bare cost of the Pinocchio calls from Python.
    batch_q = _random_q(kin, FK_BATCH_SIZE, rng)
    configurations = _pinocchio_configurations(model, batch_q)
    frame_ids = [model.getFrameId(f"object_point_{i}") for i in range(N_POINTS)]
    baseline_out = np.empty((FK_BATCH_SIZE, 3 * N_POINTS))

    def batch_fk():
        kin.fk_points(batch_q)

    def plain_loop():
        for row, configuration in enumerate(configurations):
            pin.forwardKinematics(model, data, configuration)
            for k, frame_id in enumerate(frame_ids):
                baseline_out[row, 3 * k: 3 * k + 3] = (
                    pin.updateFramePlacement(model, data, frame_id).translation)

    batch_s, loop_s = time_interleaved([batch_fk, plain_loop], counts.batch_repeats)
    disagreement_m = float(np.max(np.abs(kin.fk_points(batch_q) - baseline_out)))

    batch = summary(batch_s, 1e3)
    loop = summary(loop_s, 1e3)
    return {
        "fk_single_us": summary(fk_s, 1e6 / counts.single_calls),
        "jacobian_us": summary(jac_s, 1e6 / counts.single_calls),
        "fk_batch_ms": batch,
        "baseline_loop_ms": loop,
        "fk_batch_over_baseline": batch["median"] / loop["median"],
        "fk_batch_vs_baseline_max_abs_diff_m": disagreement_m,
        "fk_batch_goal_ms": FK_BATCH_GOAL_MS,
        "fk_batch_pass": batch["median"] < FK_BATCH_GOAL_MS,
    }


# --- simulation ----------------------------------------------------------------------------------

def _arm_indices(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(qpos addresses, actuator indices) of the arm joints in ARM_JOINT_NAMES order.

    Actuators are matched to joints through the joint each one drives (trnid), not by position,
    so a reordered or renamed actuator cannot silently drive the wrong joint.
    """
    driven = {}
    for i in range(model.nu):
        actuator = model.actuator(i)
        if actuator.trntype[0] == mujoco.mjtTrn.mjTRN_JOINT:
            driven[model.joint(actuator.trnid[0]).name] = i
    missing = [name for name in ARM_JOINT_NAMES if name not in driven]
    if missing:
        raise RuntimeError(f"no joint actuator drives {missing}: check robot_app.robot.assets")
    qpos = np.array([model.joint(name).qposadr[0] for name in ARM_JOINT_NAMES])
    return qpos, np.array([driven[name] for name in ARM_JOINT_NAMES])


class _Rollout:
    """Noisy-torque rollout of one model from task.initial_q; calling it returns wall seconds of
    the stepping only (reset excluded). The same seeded torques are used on every call."""

    def __init__(self, model: mujoco.MjModel, task: Task, torques: np.ndarray) -> None:
        self.model, self.task, self.torques = model, task, torques
        self.data = mujoco.MjData(model)
        self.qpos_adr, self.ctrl_idx = _arm_indices(model)
        self.nstep = round(1.0 / (task.control.rate_hz * model.opt.timestep))
        self.simulated_s = len(torques) * self.nstep * model.opt.timestep
        self.mean_contacts = 0.0
        self.finite = True
        self.warnings = 0

    def __call__(self) -> float:
        model, data = self.model, self.data
        mujoco.mj_resetData(model, data)
        data.qpos[self.qpos_adr] = self.task.initial_q
        mujoco.mj_forward(model, data)
        contacts = 0
        start = time.perf_counter()
        for torque in self.torques:
            data.ctrl[self.ctrl_idx] = torque
            mujoco.mj_step(model, data, nstep=self.nstep)
            contacts += data.ncon
        wall = time.perf_counter() - start
        self.mean_contacts = contacts / len(self.torques)
        self.finite = bool(np.all(np.isfinite(data.qpos)))
        self.warnings = int(sum(w.number for w in data.warning))
        return wall


def bench_scene(task: Task, bare: mujoco.MjModel, counts: Counts,
                rng: np.random.Generator) -> dict:
    limits = task.torque_limits
    torques = rng.uniform(-limits, limits, size=(counts.sim_periods, len(ARM_JOINT_NAMES)))
    scene = _Rollout(load_scene_model(task), task, torques)
    robot = _Rollout(bare, task, torques)  # same start, rate and torques: only the scene differs
    walls: dict[str, list[float]] = {"scene": [], "bare": []}
    for _ in range(counts.sim_repeats + 1):  # the first pair warms up and is dropped
        for name, rollout in (("scene", scene), ("bare", robot)):
            walls[name].append(rollout())
    scene_rtf = summary([scene.simulated_s / w for w in walls["scene"][1:]])
    bare_rtf = summary([robot.simulated_s / w for w in walls["bare"][1:]])
    return {
        "rate_hz": task.control.rate_hz,
        "steps_per_period": scene.nstep,
        "simulated_s_per_repeat": scene.simulated_s,
        "scene_rtf": scene_rtf,
        "bare_robot_rtf": bare_rtf,
        "scene_over_bare": scene_rtf["median"] / bare_rtf["median"],
        "mean_contacts": scene.mean_contacts,
        "finite": scene.finite and robot.finite,
        "mujoco_warnings": scene.warnings + robot.warnings,
        "rtf_goal": REAL_TIME_GOAL,
        "rtf_pass": scene_rtf["median"] >= REAL_TIME_GOAL,
    }


# --- report --------------------------------------------------------------------------------------

def _verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def _spread(summary: dict) -> str:
    """Half the min-max range as a percentage of the median: how noisy the repeats were."""
    return f"±{50 * (summary['max'] - summary['min']) / summary['median']:.0f}%"


def print_report(console: Console, results: dict) -> None:
    kin = Table(title=f"Kinematics (Pinocchio; batch = {FK_BATCH_SIZE:,} configurations)",
                box=box.SIMPLE_HEAD, title_justify="left")
    for column in ("task", "fk µs/call", "jac µs/call", "fk batch ms", "plain loop ms",
                   "batch/loop", f"goal < {FK_BATCH_GOAL_MS:.0f} ms"):
        kin.add_column(column, justify="left" if column == "task" else "right")
    for name, r in results["tasks"].items():
        k = r["kinematics"]
        kin.add_row(
            name,
            f"{k['fk_single_us']['median']:.1f} {_spread(k['fk_single_us'])}",
            f"{k['jacobian_us']['median']:.1f} {_spread(k['jacobian_us'])}",
            f"{k['fk_batch_ms']['median']:.1f} {_spread(k['fk_batch_ms'])}",
            f"{k['baseline_loop_ms']['median']:.1f} {_spread(k['baseline_loop_ms'])}",
            f"{k['fk_batch_over_baseline']:.2f}",
            _verdict(k["fk_batch_pass"]),
        )
    console.print(kin)

    sim = Table(title="Simulation (MuJoCo, one thread, noisy torques; RTF = simulated s / wall s)",
                box=box.SIMPLE_HEAD, title_justify="left")
    for column in ("task", "rate Hz", "steps/period", "scene RTF", "bare robot RTF",
                   "scene/bare", "contacts", f"goal >= {REAL_TIME_GOAL:.0f}x"):
        sim.add_column(column, justify="left" if column == "task" else "right")
    for name, r in results["tasks"].items():
        s = r["simulation"]
        sim.add_row(
            name, f"{s['rate_hz']:g}", str(s["steps_per_period"]),
            f"{s['scene_rtf']['median']:.1f}x {_spread(s['scene_rtf'])}",
            f"{s['bare_robot_rtf']['median']:.1f}x {_spread(s['bare_robot_rtf'])}",
            f"{s['scene_over_bare']:.2f}", f"{s['mean_contacts']:.1f}",
            _verdict(s["rtf_pass"]),
        )
    console.print(sim)

    for name, r in results["tasks"].items():
        diff = r["kinematics"]["fk_batch_vs_baseline_max_abs_diff_m"]
        if diff > 1e-9:
            console.print(f"WARNING {name}: fk_points and the plain loop disagree by {diff:.2e} m")
        if not r["simulation"]["finite"] or r["simulation"]["mujoco_warnings"]:
            console.print(f"WARNING {name}: the rollout went non-finite or raised MuJoCo warnings")
    meta = results["meta"]
    passed = sum(meta["goals"].values())
    console.print(f"goals met: {passed}/{len(meta['goals'])}   "
                  f"({'quick' if meta['quick'] else 'default'} run, {meta['wall_s']:.1f} s; "
                  f"medians over {meta['counts']['single_repeats']} / "
                  f"{meta['counts']['batch_repeats']} / {meta['counts']['sim_repeats']} repeats; "
                  f"± is half the min-max range)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small counts (smoke test, < 15 s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write every number here")
    parser.add_argument("--seed", type=int, default=0, help="seed of configurations and torques")
    args = parser.parse_args(argv)
    counts = QUICK_COUNTS if args.quick else DEFAULT_COUNTS
    console = Console(width=120)
    console.print(cpu.header(), highlight=False)
    started = time.perf_counter()

    bare = robot_spec().compile()
    results: dict = {"tasks": {}}
    for name in available_tasks():
        task = load_task(name)
        rng = np.random.default_rng(args.seed)
        results["tasks"][name] = {
            "kinematics": bench_kinematics(task, counts, rng),
            "simulation": bench_scene(task, bare, counts, rng),
        }

    goals = {}
    for name, r in results["tasks"].items():
        goals[f"{name}: fk batch < {FK_BATCH_GOAL_MS:g} ms"] = r["kinematics"]["fk_batch_pass"]
        goals[f"{name}: scene >= {REAL_TIME_GOAL:g}x real time"] = r["simulation"]["rtf_pass"]
    results["meta"] = {
        "quick": args.quick, "seed": args.seed, "counts": asdict(counts),
        "fk_batch_size": FK_BATCH_SIZE, "goals": goals,
        "wall_s": time.perf_counter() - started,
        "python": sys.version.split()[0], "numpy": np.__version__,
        "mujoco": mujoco.__version__, "pinocchio": pin.__version__,
        "platform": platform.platform(), "cpu_count": os.cpu_count(),
        "cpu": {**asdict(cpu.detect()), "header": cpu.header()},
        "thread_env": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                      "MKL_NUM_THREADS")},
    }
    print_report(console, results)
    write_json(args.json, results)
    return 0  # a benchmark reports; it does not fail on a missed goal


if __name__ == "__main__":
    sys.exit(main())
