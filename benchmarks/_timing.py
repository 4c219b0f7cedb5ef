"""Timing helpers shared by the benchmark scripts (run them as `python benchmarks/bench_*.py`:
the scripts' folder is then on sys.path, so `from _timing import ...` works)."""

from __future__ import annotations

import gc
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path


def summary(samples: list[float], scale: float = 1.0) -> dict:
    """Median, min and max of `samples` times `scale`, with the scaled samples themselves."""
    scaled = [s * scale for s in samples]
    return {"median": statistics.median(scaled), "min": min(scaled), "max": max(scaled),
            "samples": scaled}


def time_interleaved(functions: list[Callable[[], object]], repeats: int,
                     warm: bool = True) -> list[list[float]]:
    """Wall seconds of each function, `repeats` times, run in turn (A, B, A, B, ...).

    Each function runs once untimed first when `warm` (caches, lazy allocation); the garbage
    collector is off while timing so that a collection does not land in one repeat only.
    """
    if warm:
        for function in functions:
            function()
    samples: list[list[float]] = [[] for _ in functions]
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(repeats):
            for function, out in zip(functions, samples):
                start = time.perf_counter()
                function()
                out.append(time.perf_counter() - start)
    finally:
        if was_enabled:
            gc.enable()
    return samples


def write_json(path: Path | None, results: dict) -> None:
    """Write every figure to `path` (no-op for None)."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
