"""benchmarks/diag_eval_swing.py on eval.csv files written here: the binomial baseline and the
ratio it reports, and a clear refusal for a folder without metrics."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "benchmarks" / "diag_eval_swing.py"


def _run_folder(tmp_path: Path, name: str, rates: list[float], episodes: int = 20) -> Path:
    run = tmp_path / name
    (run / "metrics").mkdir(parents=True)
    with open(run / "metrics" / "eval.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["robot_time_s", "success_rate", "episodes"])
        writer.writeheader()
        for i, rate in enumerate(rates):
            writer.writerow({"robot_time_s": 6.0 * i, "success_rate": rate,
                             "episodes": episodes})
        # a confirmed pass holds both sets: not a first-set evaluation, left out
        writer.writerow({"robot_time_s": 6.0 * len(rates), "success_rate": 0.0,
                         "episodes": 2 * episodes})
    return run


def test_the_swing_is_measured_against_binomial_noise(tmp_path: Path) -> None:
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        from diag_eval_swing import binomial_mean_abs_change
    finally:
        sys.path.pop(0)
    assert binomial_mean_abs_change(0.0, 20) == 0.0 and binomial_mean_abs_change(1.0, 20) == 0.0
    assert binomial_mean_abs_change(0.5, 1) == pytest.approx(0.5)  # |X1 - X2| is 1 half the time

    flipping = _run_folder(tmp_path, "flipping", [0.0, 0.1, 1.0, 0.0, 1.0, 0.0, 1.0])
    steady = _run_folder(tmp_path, "steady", [0.0, 0.5, 0.5, 0.5, 0.5])
    never = _run_folder(tmp_path, "never", [0.0, 0.1, 0.2])
    out = tmp_path / "swing.json"
    done = subprocess.run([sys.executable, str(SCRIPT), str(flipping), str(steady), str(never),
                           "--json", str(out)], capture_output=True, text=True, timeout=60,
                          check=False)
    assert done.returncode == 0, done.stderr
    flip, same, low = json.loads(out.read_text())
    # from the first evaluation at 30 % on: 1.0, 0.0, 1.0, 0.0, 1.0 (the 40-episode row left out)
    assert flip["evaluations"] == 5 and flip["mean_abs_change"] == pytest.approx(1.0)
    assert flip["binomial_mean_abs_change"] == pytest.approx(binomial_mean_abs_change(0.5, 20))
    assert flip["ratio"] > 5  # the policy itself flips, far beyond noise
    assert same["mean_abs_change"] == 0.0 and same["ratio"] == 0.0
    assert low["ratio"] is None and "never 30%" in done.stdout


def test_a_folder_without_eval_csv_is_refused_naming_it(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True,
                          text=True, timeout=60, check=False)
    assert done.returncode == 2 and "no metrics/eval.csv" in done.stderr
