"""bench_control.py, section 3: loop pacing, robot_app.control.timing.Rate against sleep(period).

ControlLoop.tick on MuJoCo (fast pacing: each write runs one control period of physics) at
100 Hz and 10 Hz, runs alternating Rate, sleep(period) (the baseline) and, where allowed, Rate
under SCHED_FIFO. See benchmarks/README.md, "bench_control.py".
"""

from __future__ import annotations

import gc
import os
import time

import numpy as np

from robot_app.control import ControlLoop
from robot_app.control.timing import PeriodStats
from robot_app.hal.mujoco import MujocoBackend
from robot_app.kinematics import ArmKinematics
from robot_app.safety import SafetyLayer, SafetyLimits
from robot_app.tasks import Task
from _control_common import JITTER_GOAL_HZ, JITTER_P99_GOAL_MS, Counts, summarize


def _period_figures(periods_s: np.ndarray, nominal_s: float) -> dict:
    periods = periods_s * 1e3
    jitter = np.abs(periods - nominal_s * 1e3)
    return {"jitter_median_ms": float(np.median(jitter)),
            "jitter_p99_ms": float(np.percentile(jitter, 99)),
            "jitter_max_ms": float(jitter.max()),
            "period_mean_ms": float(periods.mean()),
            "drift_ms": float((periods - nominal_s * 1e3).sum())}


FIFO_PRIORITY = 10  # SCHED_FIFO priority of the "Rate, SCHED_FIFO" row (1..99)


def _set_fifo(on: bool) -> bool:
    """Put the calling thread under SCHED_FIFO (on) or back to SCHED_OTHER; False if refused
    (not Linux, or no CAP_SYS_NICE / RLIMIT_RTPRIO)."""
    try:
        if on:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (AttributeError, OSError):
        return False


def bench_jitter(task: Task, counts: Counts) -> dict:
    """ControlLoop.tick on MuJoCo (fast pacing: each write runs one control period of physics)
    with a cheap damping policy, paced by Rate, against the same tick followed by a naive
    time.sleep(period); and, where allowed, paced by Rate with the thread under SCHED_FIFO."""
    damping = SafetyLimits.from_task(task).velocity_damping_nm_s_per_rad

    def policy(observation: np.ndarray) -> np.ndarray:
        return -damping * observation[7:14]

    fifo = _set_fifo(True) and _set_fifo(False)
    variants = ("rate", "sleep", "rate_fifo") if fifo else ("rate", "sleep")
    results = {}
    for rate_hz, ticks in counts.jitter_ticks.items():
        period = 1.0 / rate_hz
        loops = {v: ControlLoop(MujocoBackend(task, pacing="fast"), ArmKinematics.from_task(task),
                                SafetyLayer(SafetyLimits.from_task(task)), rate_hz=rate_hz,
                                paced=v != "sleep")
                 for v in variants}
        for loop in loops.values():  # warm-up
            loop.start()
            for _ in range(3):
                loop.tick(policy)
        runs: dict[str, list[dict]] = {v: [] for v in variants}
        work_ms: list[float] = []
        for _ in range(counts.jitter_repeats):
            for variant, loop in loops.items():  # interleaved: Rate, sleep, Rate FIFO, ...
                loop.stop()
                loop.backend.teleport(task.initial_q)
                loop.start()  # restarts the Rate's schedule (not its statistics)
                loop.rate.stats = PeriodStats(loop.rate.period_s)
                gc.collect()
                if variant == "sleep":
                    stats = PeriodStats(period)
                    for _ in range(ticks):
                        start = time.monotonic()
                        loop.tick(policy)  # paced=False: its Rate never sleeps
                        work_ms.append((time.monotonic() - start) * 1e3)
                        time.sleep(period)
                        stats.tick(time.monotonic())
                    figures = _period_figures(np.asarray(stats.periods), period)
                    figures["overruns"] = int(sum(1 for w in work_ms[-ticks:] if w > period * 1e3))
                else:
                    try:
                        if variant == "rate_fifo":
                            _set_fifo(True)
                        for _ in range(ticks):
                            loop.tick(policy)
                    finally:
                        if variant == "rate_fifo":
                            _set_fifo(False)
                    stats = loop.rate.stats
                    figures = _period_figures(np.asarray(stats.periods), period)
                    figures["overruns"] = stats.overruns
                runs[variant].append(figures)
        for loop in loops.values():
            loop.stop()
            loop.backend.disconnect()

        def combine(figures: list[dict]) -> dict:
            out = {k: summarize([f[k] for f in figures]) for k in
                   ("jitter_median_ms", "jitter_p99_ms", "period_mean_ms", "drift_ms")}
            out["jitter_max_ms"] = max(f["jitter_max_ms"] for f in figures)
            out["overruns"] = sum(f["overruns"] for f in figures)
            return out

        entry = {"ticks_per_run": ticks, **{v: combine(runs[v]) for v in variants},
                 "tick_work_ms": summarize(work_ms), "runs": runs}
        if rate_hz == JITTER_GOAL_HZ:
            entry["goal_p99_ms"] = JITTER_P99_GOAL_MS
            entry["pass"] = entry["rate"]["jitter_p99_ms"]["median"] <= JITTER_P99_GOAL_MS
        results[f"{rate_hz:g}"] = entry
    return results
