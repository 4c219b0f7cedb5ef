"""The benchmark scripts run end to end and report every figure (speed itself is not asserted:
benchmarks report it, and the machine is noisy)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_bench_kinematics_quick_reports_fk_and_real_time_factor_for_every_task(tmp_path):
    out = tmp_path / "bench.json"
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_kinematics.py"), "--quick", "--json", str(out)],
        capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert "WARNING" not in result.stdout
    report = json.loads(out.read_text())
    assert sorted(report["tasks"]) == ["lego_stacking", "reach", "shape_matching"]
    for figures in report["tasks"].values():
        kinematics, simulation = figures["kinematics"], figures["simulation"]
        assert kinematics["fk_batch_vs_baseline_max_abs_diff_m"] <= 1e-9  # same points as Pinocchio
        assert simulation["finite"] is True and simulation["mujoco_warnings"] == 0
        for ratio in (kinematics["fk_batch_over_baseline"], simulation["scene_over_bare"]):
            assert math.isfinite(ratio) and ratio > 0
        assert simulation["steps_per_period"] == 50


def test_bench_control_quick_reports_tick_overhead_can_round_trip_and_jitter(tmp_path):
    out = tmp_path / "control.json"
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_control.py"), "--quick", "--json", str(out)],
        capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert {"tick", "can", "jitter"} <= set(report)
    text = result.stdout
    for heading in ("Per-tick overhead", "CAN round trip", "Loop pacing"):
        assert heading in text
