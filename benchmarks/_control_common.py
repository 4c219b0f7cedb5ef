"""Shared parts of benchmarks/bench_control.py: its goals, its counts (default and --quick) and
the statistics every section reports (median over repeats of per-repeat medians and p99)."""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import numpy as np

TICK_GOAL_MS = 0.2  # goal: observe + safety filter, median per tick
CAN_MEDIAN_GOAL_MS = 0.5  # goal: one 7-joint exchange with cantools, median
CAN_P99_GOAL_MS = 1.0  # goal: the same, p99
JITTER_P99_GOAL_MS = 1.0  # goal: |period - nominal| p99 at 100 Hz with Rate
JITTER_GOAL_HZ = 100.0
EPISODE_TICKS = 30  # recorded rollout: a fresh random start and target every 30 ticks (3 s)
POLICY_HIDDEN = (64, 64)


@dataclass(frozen=True)
class Counts:
    """How much work each benchmark does; every figure is a median over `*_repeats`."""

    rollout_ticks: int  # recorded states the tick-overhead variants are timed on
    tick_repeats: int  # passes over the recorded states (every variant, interleaved per tick)
    can_exchanges: int  # echo exchanges per repeat (raw and cantools, interleaved)
    backend_exchanges: int  # CanBackend.write -> read round trips per repeat
    can_repeats: int
    jitter_ticks: dict  # rate_hz -> ticks per run (Rate and sleep baseline alike)
    jitter_repeats: int  # runs of each (rate, pacing), interleaved
    estop_trials: int = 30  # HIL E-STOP requests per channel (section 4)


DEFAULT_COUNTS = Counts(rollout_ticks=3000, tick_repeats=5, can_exchanges=1500,
                        backend_exchanges=500, can_repeats=5,
                        jitter_ticks={100.0: 200, 10.0: 30}, jitter_repeats=3,
                        estop_trials=30)
QUICK_COUNTS = Counts(rollout_ticks=200, tick_repeats=3, can_exchanges=150, backend_exchanges=40,
                      can_repeats=3, jitter_ticks={100.0: 40, 10.0: 4}, jitter_repeats=2,
                      estop_trials=2)


def summarize(samples: list[float]) -> dict:
    """Median, min and max of per-repeat figures, with the figures themselves."""
    return {"median": statistics.median(samples), "min": min(samples), "max": max(samples),
            "samples": samples}


def distribution(per_repeat_ms: list[np.ndarray]) -> dict:
    """For per-call samples (ms) of every repeat: median over repeats of each repeat's median
    and p99, the worst single sample, and the number of samples."""
    return {
        "median_ms": summarize([float(np.median(a)) for a in per_repeat_ms]),
        "p99_ms": summarize([float(np.percentile(a, 99)) for a in per_repeat_ms]),
        "max_ms": float(max(a.max() for a in per_repeat_ms)),
        "n": int(sum(a.size for a in per_repeat_ms)),
    }
