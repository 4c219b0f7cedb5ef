"""bench_control.py, section 4: the operator's E-STOP in HIL, in milliseconds on the wire.

robot_app.hil.estop_latency against realtime simulated drives on python-can's virtual bus, the
loop paced at the task rate: each trial posts one E-STOP request from another thread at a
random instant of a tick, and a second node on the bus stamps the first zero-torque command
set that follows (the virtual bus's send time). Two request channels, as an operator's travel:
the in-process ArmSignals events (the panel's own runs) and the run folder's EstopFlag (a panel
attached to any run). Goal: p95 <= one control period (the loop reads both every tick; the
tests count it in frames and ticks, this measures it).
"""

from __future__ import annotations

from robot_app.hil import estop_latency
from robot_app.tasks import Task
from _control_common import Counts

CHANNELS = (("signals", "ArmSignals events (the panel's own run)"),
            ("flag", "EstopFlag in the run folder (any process)"))


def bench_estop(task: Task, counts: Counts, seed: int) -> dict:
    """Per channel: estop_latency's report (trials, latency_ms median/p95/max, ...), the goal
    (one control period, ms) and whether p95 met it."""
    out: dict = {}
    for k, (channel, label) in enumerate(CHANNELS):
        report = estop_latency(task, trials=counts.estop_trials, seed=seed + 1000 * k,
                               request="timer", channel=channel)
        report["label"] = label
        report["goal_p95_ms"] = report["period_ms"]
        report["pass"] = report["latency_ms"]["p95"] <= report["period_ms"]
        out[channel] = report
    return out
