"""The benchmark scripts run end to end and report every figure (speed itself is not asserted:
benchmarks report it, and the machine is noisy); each prints the CPU it ran on first, and none
measures bf16 where it would be emulated."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def assert_cpu_header_first(stdout: str, report: dict) -> None:
    """The first line names the CPU (robot_app.cpu.header()) and the JSON keeps the same."""
    first = stdout.splitlines()[0]
    assert first.startswith("CPU: ") and " · torch capability " in first, first
    assert " · native bf16: " in first and " · threads " in first, first
    assert report["meta"]["cpu"]["header"].split(" · ")[:2] == first.split(" · ")[:2]


def test_bench_kinematics_quick_reports_fk_and_real_time_factor_for_every_task(tmp_path):
    out = tmp_path / "bench.json"
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_kinematics.py"), "--quick", "--json", str(out)],
        capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert "WARNING" not in result.stdout
    report = json.loads(out.read_text())
    assert_cpu_header_first(result.stdout, report)
    assert sorted(report["tasks"]) == ["lego_stacking", "reach", "shape_matching"]
    for figures in report["tasks"].values():
        kinematics, simulation = figures["kinematics"], figures["simulation"]
        assert kinematics["fk_batch_vs_baseline_max_abs_diff_m"] <= 1e-9  # same points as Pinocchio
        assert simulation["finite"] is True and simulation["mujoco_warnings"] == 0
        for ratio in (kinematics["fk_batch_over_baseline"], simulation["scene_over_bare"]):
            assert math.isfinite(ratio) and ratio > 0
        assert simulation["steps_per_period"] == 50


def test_bench_reset_quick_reports_the_physical_reset_time_of_every_task(tmp_path):
    out = tmp_path / "bench.json"
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_reset.py"), "--quick", "--json", str(out)],
        capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert_cpu_header_first(result.stdout, report)
    rows = report["rows"]
    assert {row["task"] for row in rows} == {"reach", "shape_matching", "lego_stacking"}
    assert {row["controller"] for row in rows} == {"JointMove"}  # the default; no baseline
    # reach has a joint-space target; the insertion tasks' targets are object poses
    assert {(row["task"], row["case"]) for row in rows} == {
        *((task, case) for task in ("reach", "shape_matching", "lego_stacking")
          for case in ("exploring", "flailing")), ("reach", "from target")}
    for row in rows:  # robot time of real moves: positive, within the move's 10 s timeout
        assert len(row["samples_s"]) == 4 and all(0 < t <= 10.2 for t in row["samples_s"])
        assert row["timeouts"] == sum(t >= 9.999 for t in row["samples_s"])
        assert len(row["past_goal_rad"]) == 4
        assert all(math.isfinite(p) and p >= 0.0 for p in row["past_goal_rad"])
        verdict = ("-" if row["case"] == "flailing"
                   else "PASS" if row["median_s"] <= 1.5 else "MISS")
        assert any(line.split()[:2] == [row["task"], row["case"].split()[0]]
                   and line.rstrip().endswith(verdict) for line in result.stdout.splitlines())
        assert len(row["outcomes"]) == 4
        assert row["detoured"] == row["outcomes"].count("reached by the detour")
        assert row["away"] <= 4 - row["outcomes"].count("reached") - row["detoured"]
    # the arms wedged under the table: with the guard, each one reaches its start by the detour
    wedged = report["wedged"]
    assert len(wedged) == 4 and all(w["guarded"] for w in wedged)  # --quick: no baseline
    assert all(w["outcome"] == "reached by the detour" and w["error_rad"] < 0.02
               and w["seconds"] < 10.0 for w in wedged)
    assert sum("guard and detour" in line for line in result.stdout.splitlines()) == 4


def test_bench_control_quick_reports_tick_overhead_can_round_trip_and_jitter(tmp_path):
    out = tmp_path / "control.json"
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_control.py"), "--quick", "--json", str(out)],
        capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert_cpu_header_first(result.stdout, report)
    assert {"tick", "can", "jitter"} <= set(report)
    text = result.stdout
    for heading in ("Per-tick overhead", "CAN round trip", "Loop pacing"):
        assert heading in text


def test_bench_dynamics_quick_without_native_bf16_skips_every_bf16_row_and_says_so(tmp_path):
    # oneDNN capped to AVX2 emulates bf16 as an AVX2-only CPU does (a quick run once stalled
    # there for minutes in the bf16 matmul): robot_app.cpu must see it, the script skip it.
    out = tmp_path / "dynamics.json"
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": "AVX2"}
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_dynamics.py"), "--quick", "--json",
         str(out)], capture_output=True, text=True, timeout=240, cwd=ROOT, env=env)
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert_cpu_header_first(result.stdout, report)
    assert "native bf16: no (ONEDNN_MAX_CPU_ISA=AVX2)" in result.stdout.splitlines()[0]
    assert report["meta"]["cpu"]["native_bf16"] is False
    assert "NOTE bf16 skipped" in result.stdout and "no native bf16" in result.stdout
    assert report["matmul"]["bf16_gflops"] is None and report["matmul"]["float32_gflops"]
    for figures in report["sizes"].values():
        assert set(figures["training"]["variants"]) == {"5 x nn.Sequential loop",
                                                        "batched float32"}
        assert set(figures["imagination"]) == {"float32"}
        ratio = figures["training"]["variants"]["batched float32"]["over_baseline"]
        assert math.isfinite(ratio) and ratio > 0  # still against the loop of the same run
    assert len(report["meta"]["goals"]) == 3
    fk = report["points_from_joints"]  # the FK head's cost, against the same run's default
    assert fk["fk_points_steps_per_s"]["median"] > 0 and math.isfinite(fk["fk_over_learned"])
    assert "Points from the joints" in result.stdout


def test_bench_dynamics_compiles_only_a_bf16_graph_on_native_bf16_and_never_when_quick():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_dynamics import DEFAULT_COUNTS, QUICK_COUNTS, skipped_variants

    assert skipped_variants(DEFAULT_COUNTS, native_bf16=True) == []
    emulated = skipped_variants(DEFAULT_COUNTS, native_bf16=False)
    assert len(emulated) == 2 and emulated[0].startswith("bf16 skipped")
    assert "would compile a bf16 graph" in emulated[1]
    assert skipped_variants(QUICK_COUNTS, native_bf16=True) == [
        "bf16 + torch.compile skipped: --quick never compiles (tens of seconds)"]
    assert len(skipped_variants(QUICK_COUNTS, native_bf16=False)) == 2


def test_bench_reset_replay_replays_recorded_trajectory_ends_with_and_without_the_guard(tmp_path):
    """A run folder as robot-app run writes it (task.toml, data/traj-*.npz) whose one
    trajectory ended with the arm wedged under the table: the straight move times out there,
    the guarded one reaches the start by the detour."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import numpy as np
    from bench_reset import WEDGED_UNDER_THE_TABLE_RAD

    run = tmp_path / "runs" / "20261225-000000-lego_stacking-async"
    (run / "data").mkdir(parents=True)
    (run / "task.toml").write_text((ROOT / "tasks" / "lego_stacking.toml").read_text())
    end = np.zeros((3, 23), dtype=np.float32)
    end[-1, :7] = WEDGED_UNDER_THE_TABLE_RAD["elbow under the edge"]
    np.savez(run / "data" / "traj-w00-000000.npz", obs=end, next_obs=end)
    out = tmp_path / "replay.json"
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_reset_replay.py"), str(tmp_path / "runs"),
         "--json", str(out)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert_cpu_header_first(result.stdout, report)
    (row,) = report["rows"]
    assert row["straight"] == {"outcome": "timed out", "seconds": 10.0}
    assert row["guarded"]["outcome"] == "reached by the detour"
    assert row["guarded"]["seconds"] < 10.0
    assert report["summary"]["guarded"]["outcomes"] == {"reached by the detour": 1}
