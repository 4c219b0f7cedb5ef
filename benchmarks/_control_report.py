"""bench_control.py's report: the three tables, the notes under them and the goals line."""

from __future__ import annotations

from rich import box
from rich.console import Console
from rich.table import Table

from _control_common import CAN_MEDIAN_GOAL_MS, CAN_P99_GOAL_MS, TICK_GOAL_MS
from _control_pacing import FIFO_PRIORITY


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def _spread(summary: dict) -> str:
    """Half the min-max range as a percentage of the median: how noisy the repeats were."""
    if summary["median"] == 0:
        return ""
    return f"±{50 * (summary['max'] - summary['min']) / abs(summary['median']):.0f}%"


def _ms(summary: dict, digits: int = 3) -> str:
    return f"{summary['median']:.{digits}f} {_spread(summary)}"


def _ms_abs(summary: dict) -> str:
    """Median ± half the min-max range, both in ms (for figures that can be ~0, like jitter)."""
    return f"{summary['median']:.3f} ±{(summary['max'] - summary['min']) / 2:.3f}"


TICK_ROWS = (
    ("bare_fk", "pinocchio.forwardKinematics alone (baseline)"),
    ("fk_points", "ArmKinematics.fk_points(q)"),
    ("observe", "ControlLoop.observe(state)"),
    ("safety", "SafetyLayer.filter"),
    ("observe_safety", "observe + safety filter"),
    ("policy_torch", "policy forward, torch (64,64) tanh MLP"),
    ("policy_numpy", "  same MLP in NumPy (reference)"),
    ("observe_policy_safety", "observe + torch policy + safety filter"),
    ("loop_tick", "ControlLoop.tick, I/O-free backend, torch policy"),
)


def print_report(console: Console, results: dict) -> None:
    tick = results["tick"]
    table = Table(title=f"1. Per-tick overhead ({tick['ticks']:,} recorded states of task "
                        f"{results['meta']['task']!r}, every variant interleaved per tick)",
                  box=box.SIMPLE_HEAD, title_justify="left")
    for column in ("what is timed", "median ms", "p99 ms", "max ms", "/ bare FK",
                   f"goal <= {TICK_GOAL_MS:g} ms"):
        table.add_column(column, justify="left" if column == "what is timed" else "right")
    bare = tick["variants"]["bare_fk"]["median_ms"]["median"]
    for key, label in TICK_ROWS:
        v = tick["variants"][key]
        table.add_row(label, _ms(v["median_ms"], 4), _ms(v["p99_ms"], 4), f"{v['max_ms']:.3f}",
                      f"{v['median_ms']['median'] / bare:.1f}",
                      _verdict(tick["pass"]) if key == "observe_safety" else "")
    console.print(table)
    stages = ", ".join(f"{k} {v}" for k, v in tick["safety_stage_counts"].items())
    console.print(f"observe + safety / bare FK = {tick['observe_safety_over_bare_fk']:.1f}; "
                  f"safety counters of the observe + safety row (recorded torques): {stages}")
    if tick["safety_latched"]:
        console.print(f"WARNING safety layer latched during the tick benchmark: "
                      f"{tick['safety_latched']}")

    c = results["can"]
    table = Table(title="2. CAN round trip, 7 joints, python-can virtual bus, two threads "
                        "(one exchange = 7 commands out, 7 states back)",
                  box=box.SIMPLE_HEAD, title_justify="left")
    for column in ("exchange", "median ms", "p99 ms", "max ms", "goal"):
        table.add_column(column, justify="left" if column == "exchange" else "right")

    def row(label: str, d: dict, goal: str = "") -> None:
        table.add_row(label, _ms(d["median_ms"]), _ms(d["p99_ms"]), f"{d['max_ms']:.2f}", goal)

    echo, b = c["echo"], c["backend"]
    row("raw can.Message, no encode/decode (baseline)", echo["raw"])
    row("frames.py/cantools encode + decode, echo drive", echo["cantools"],
        f"median <= {CAN_MEDIAN_GOAL_MS:g}: {_verdict(c['median_pass'])}, "
        f"p99 <= {CAN_P99_GOAL_MS:g}: {_verdict(c['p99_pass'])}")
    row("CanBackend.write -> read, SimMotorNode lockstep", b["round_trip"])
    row(f"  of which physics ({b['physics_steps_per_exchange']} mj_steps)", b["physics"])
    row("  round trip - physics (per exchange)", b["round_trip_minus_physics"])
    if "raw_one_cpu" in echo:
        cpu = c["one_cpu_cpus"][0]
        row(f"raw, every thread on CPU {cpu}", echo["raw_one_cpu"])
        row(f"cantools, every thread on CPU {cpu}", echo["cantools_one_cpu"])
        row(f"CanBackend round trip, every thread on CPU {cpu}", b["round_trip_one_cpu"])
        row("  round trip - physics", b["round_trip_minus_physics_one_cpu"])
    console.print(table)
    codec = c["codec"]
    console.print(f"cantools/raw = {c['cantools_over_raw']:.2f} (+{c['cantools_minus_raw_ms']:.3f} "
                  f"ms per exchange); codec CPU for one exchange, single-threaded (7 x encode + "
                  f"decode, both directions): {codec['cpu_per_exchange_us']:.0f} µs")
    console.print("codec µs/call: " + ", ".join(
        f"{name} {s['median']:.1f}" for name, s in codec["per_call_us"].items()))

    table = Table(title="3. Loop pacing: |period - nominal| over ControlLoop.tick on MuJoCo "
                        "(read, observe, safety, fast-paced write)",
                  box=box.SIMPLE_HEAD, title_justify="left")
    for column in ("rate", "pacing", "ticks", "median ms", "p99 ms", "max ms", "period ms",
                   "drift ms", "overruns", "goal"):
        table.add_column(column, justify="left" if column in ("rate", "pacing") else "right",
                         no_wrap=column in ("rate", "pacing", "goal"))
    for hz, entry in results["jitter"].items():
        for key, label in (("rate", "Rate"), ("sleep", "sleep(period) (baseline)"),
                           ("rate_fifo", f"Rate, SCHED_FIFO {FIFO_PRIORITY}")):
            if key not in entry:
                continue
            r = entry[key]
            goal = ""
            if key == "rate" and "pass" in entry:
                goal = f"p99 <= {entry['goal_p99_ms']:g}: {_verdict(entry['pass'])}"
            ticks = f"{entry['ticks_per_run']} x {len(entry['runs'][key])}"
            table.add_row(f"{hz} Hz", label, ticks,
                          _ms_abs(r["jitter_median_ms"]), _ms_abs(r["jitter_p99_ms"]),
                          f"{r['jitter_max_ms']:.3f}", f"{r['period_mean_ms']['median']:.3f}",
                          f"{r['drift_ms']['median']:+.1f}", str(r["overruns"]), goal)
    console.print(table)
    works = ", ".join(f"{hz} Hz {e['tick_work_ms']['median']:.2f} ms"
                      for hz, e in results["jitter"].items())
    console.print(f"tick work (median, measured in the sleep runs): {works}; drift = sum of "
                  "(period - nominal) over a run, median over runs; ± here in ms (half the "
                  "min-max range over runs)")

    _estop_table(console, results["estop"])

    for mode, p in c["problems"].items():
        if any(p.values()):
            console.print(f"WARNING CAN {mode}: {p}")
    if b["faulty_reads"]:
        console.print(f"WARNING CanBackend: {b['faulty_reads']} reads had faults "
                      f"(counters {b['backend_counters']})")
    meta = results["meta"]
    passed = sum(meta["goals"].values())
    console.print(f"goals met: {passed}/{len(meta['goals'])}   "
                  f"({'quick' if meta['quick'] else 'default'} run, {meta['wall_s']:.1f} s; "
                  f"medians over {meta['counts']['tick_repeats']} / {meta['counts']['can_repeats']}"
                  f" / {meta['counts']['jitter_repeats']} repeats; ± is half the min-max range)")


def _estop_table(console: Console, estop: dict) -> None:
    """Section 4: the HIL E-STOP, request -> first zero-torque command set on the bus."""
    period = next(iter(estop.values()))["period_ms"]
    table = Table(title=f"4. E-STOP in HIL: request at a random instant -> first zero-torque "
                        f"command set on the virtual bus (realtime drives, {1e3 / period:g} Hz "
                        f"loop)", box=box.SIMPLE_HEAD, title_justify="left")
    for column in ("request channel", "trials", "median ms", "p95 ms", "max ms",
                   "non-zero sets after", "ticks begun after", "goal"):
        table.add_column(column, justify="left" if column == "request channel" else "right",
                         no_wrap=column in ("request channel", "goal"))
    for entry in estop.values():
        lat = entry["latency_ms"]
        table.add_row(entry["label"], str(len(entry["trials"])), f"{lat['median']:.1f}",
                      f"{lat['p95']:.1f}", f"{lat['max']:.1f}",
                      str(entry["nonzero_sets_after_request"]),
                      str(entry["ticks_begun_after_request"]),
                      f"p95 <= {entry['goal_p95_ms']:g}: {_verdict(entry['pass'])}")
    console.print(table)
    console.print("both channels are read before every command: a request waits for the next "
                  "tick (uniform over one period), then that tick's e-stop trips the drives' "
                  "ESTOP and sends zero torque; worst counts over the trials")
