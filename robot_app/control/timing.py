"""Fixed-rate pacing and period statistics (jitter and overruns)."""

from __future__ import annotations

import time
from collections import deque

import numpy as np


class Rate:
    """Sleeps so that successive `wait()` calls are `period_s` apart (no drift accumulation).

    A period of 0 never sleeps ("fast" pacing). When a tick overruns its deadline the schedule
    restarts from now instead of bursting to catch up, and the overrun is counted.
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._deadline: float | None = None
        self.stats = PeriodStats(period_s)

    def wait(self) -> None:
        now = time.monotonic()
        if self._deadline is None:
            self._deadline = now
        self._deadline += self.period_s
        remaining = self._deadline - now
        if remaining > 0:
            # Sleep most of the way, then spin the last half millisecond for sub-ms jitter.
            if remaining > 0.001:
                time.sleep(remaining - 0.0005)
            while time.monotonic() < self._deadline:
                pass
        elif self.period_s > 0:
            self.stats.overruns += 1
            self._deadline = now
        self.stats.tick(time.monotonic())

    def restart(self) -> None:
        self._deadline = None
        self.stats.restart()


class PeriodStats:
    """Measured periods between ticks (s) over a window, with jitter percentiles."""

    def __init__(self, nominal_s: float, window: int = 10_000) -> None:
        self.nominal_s = nominal_s
        self.periods: deque[float] = deque(maxlen=window)
        self.overruns = 0
        self._last: float | None = None

    def tick(self, now: float) -> None:
        if self._last is not None:
            self.periods.append(now - self._last)
        self._last = now

    def restart(self) -> None:
        self._last = None

    def summary(self) -> dict[str, float]:
        """Period and |period - nominal| (jitter) statistics in ms."""
        if not self.periods:
            return {"ticks": 0, "overruns": self.overruns}
        periods = np.asarray(self.periods) * 1e3
        jitter = np.abs(periods - self.nominal_s * 1e3)
        return {
            "ticks": len(periods) + 1,
            "overruns": self.overruns,
            "period_ms_median": float(np.median(periods)),
            "jitter_ms_median": float(np.median(jitter)),
            "jitter_ms_p99": float(np.percentile(jitter, 99)),
            "jitter_ms_max": float(jitter.max()),
        }
