"""The per-seed report (robot_app.experiments.seeds, `robot-app experiments seeds`): figures read
from run folders written with the app's own writers, the worst seed, and the command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from PIL import Image

from robot_app.errors import ConfigError
from robot_app.experiments.seeds import report_seeds, seed_row, seeds_markdown
from robot_app.learning.checkpoints import save_policy
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.workers import AsyncConfig
from robot_app.runs import MetricsWriter, write_json

ROOT = Path(__file__).resolve().parents[2]
SEEDS = [sys.executable, "-m", "robot_app.cli", "experiments", "seeds"]
EPISODE_S, RESET_S = 3.0, 1.0  # robot time of one trajectory: a 3 s episode, a 1 s reset


def make_run(folder: Path, *, seed: int, trajectories: int, passed_after: int | None,
             task: str = "reach", check: str | None = None, planner: str = "") -> Path:
    """A finished async run folder as the runtime leaves it: config.json, status.json,
    metrics/data.csv (one row per trajectory), metrics/eval.csv (an evaluation after each
    trajectory, the distance falling 10 mm each), the delivered checkpoint, and optionally
    eval/eval.json of `robot-app eval` on the checkpoint named `check`."""
    folder.mkdir(parents=True)
    write_json(folder / "config.json", {"mode": "async", "config": AsyncConfig(
        task=task, seed=seed).model_dump(mode="json")})
    writer = MetricsWriter(folder, tensorboard=False)
    total = 0.0
    for i in range(trajectories):
        total += EPISODE_S + RESET_S
        writer.write("data", {"steps": 30, "robot_time_s": EPISODE_S + RESET_S,
                              "reset_robot_time_s": RESET_S, "total_robot_time_s": total})
        writer.write("eval", {"robot_time_s": total, "final_distance_m": 0.1 - 0.01 * i,
                              "success_rate": 0.0, "pass_rate": 1.0 if passed_after == i + 1
                              else 0.0, "episodes": 40})
    writer.close()
    passed_at = None if passed_after is None else passed_after * (EPISODE_S + RESET_S)
    write_json(folder / "status.json", {"state": "completed", "mode": "async",
                                        "robot_time_s": total,
                                        "success_robot_time_s": passed_at})
    torch.manual_seed(seed)
    delivered = "success.pt" if passed_after is not None else "best.pt"
    for name in {delivered, "best.pt"}:
        save_policy(folder / "checkpoints" / name, GaussianMLPPolicy(), None, version=1,
                    steps=1, task=task)
    if check is not None:
        (folder / "eval").mkdir()
        write_json(folder / "eval" / "eval.json", {
            "checkpoint": str(folder / "checkpoints" / check), "planner": planner,
            "success_rate": 0.96, "final_distances_m": [0.010] * 47 + [0.020, 0.031, 0.035]})
    return folder


def test_a_seed_row_has_the_time_the_resets_and_the_trajectories_up_to_the_pass(tmp_path):
    run = make_run(tmp_path / "a", seed=4, trajectories=10, passed_after=6, check="success.pt")
    row = seed_row(run)
    assert (row.seed, row.task, row.mode, row.delivered) == (4, "reach", "async", "success.pt")
    assert row.time_to_pass_s == pytest.approx(24.0)
    assert row.trajectories_to_pass == 6 and row.resets_to_pass_s == pytest.approx(6.0)
    assert row.robot_time_s == pytest.approx(40.0)
    assert row.check_episodes == 50 and row.check_success_rate == pytest.approx(0.96)
    assert row.check_median_distance_m == pytest.approx(0.010)
    assert row.check_worst_distance_m == pytest.approx(0.035)
    assert len(row.curve) == 10 and row.curve[-1] == pytest.approx((40.0, 0.01))


@pytest.mark.parametrize("check, planner", [("best.pt", ""), ("success.pt", "mppi")])
def test_a_check_of_another_checkpoint_or_through_the_planner_is_not_the_delivered_policys(
        tmp_path, check, planner):
    row = seed_row(make_run(tmp_path / "a", seed=0, trajectories=4, passed_after=2,
                            check=check, planner=planner))
    assert row.delivered == "success.pt"
    assert row.check_episodes is None and row.check_success_rate is None


def test_an_eval_report_without_its_figures_counts_as_no_check(tmp_path):
    run = make_run(tmp_path / "a", seed=0, trajectories=4, passed_after=2, check="success.pt")
    write_json(run / "eval" / "eval.json", {"checkpoint": str(run / "checkpoints" / "success.pt"),
                                            "success_rate": None, "final_distances_m": ["x"]})
    row = seed_row(run)
    assert row.check_episodes is None and row.time_to_pass_s == pytest.approx(8.0)


def test_a_seed_that_never_passed_is_the_worst_and_counts_into_the_median(tmp_path):
    runs = [make_run(tmp_path / "s0", seed=0, trajectories=8, passed_after=3, check="success.pt"),
            make_run(tmp_path / "s1", seed=1, trajectories=9, passed_after=None, check="best.pt"),
            make_run(tmp_path / "s2", seed=2, trajectories=8, passed_after=5)]
    rows, summary = report_seeds(runs)
    assert summary["passed"] == 2 and summary["seeds"] == 3
    assert summary["median_time_to_pass_s"] == pytest.approx(20.0)  # 12, 20 and "never"
    assert summary["worst_time_to_pass_s"] is None and summary["slowest_seed"] == 1
    assert summary["checked"] == 2 and summary["delivered_min_success_rate"] == pytest.approx(0.96)
    text = seeds_markdown(rows, summary)
    assert "| 1 | no pass in 36 s | 9.0 s | 9 | best.pt | **96%** of 50 |" in text
    assert "2 of 3 seeds passed; median time to the pass 20.0 s; worst no pass (seed 1)" in text
    assert "not checked: seed 2" in text
    # half or more without a pass: no median to report
    _, two_failed = report_seeds(runs[1:] + [
        make_run(tmp_path / "s3", seed=3, trajectories=8, passed_after=None)])
    assert two_failed["median_time_to_pass_s"] is None


def test_runs_of_several_tasks_are_refused_naming_them(tmp_path):
    runs = [make_run(tmp_path / "a", seed=0, trajectories=3, passed_after=1),
            make_run(tmp_path / "b", seed=0, trajectories=3, passed_after=1,
                     task="lego_stacking")]
    with pytest.raises(ConfigError, match="several tasks .*lego_stacking, reach"):
        report_seeds(runs)


def test_the_command_prints_the_table_writes_the_curves_and_json(tmp_path):
    runs = [str(make_run(tmp_path / f"s{s}", seed=s, trajectories=6, passed_after=s + 2,
                         check="success.pt")) for s in range(3)]
    png = tmp_path / "out" / "curves.png"
    done = subprocess.run([*SEEDS, *runs, "--curves", str(png), "--label", "async MB-MPO"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert "3 of 3 seeds passed; median time to the pass 12.0 s; worst 16.0 s (seed 2)" in \
        done.stdout
    with Image.open(png) as image:
        assert image.size[0] > 300 and image.size[1] > 200
    done = subprocess.run([*SEEDS, *runs, "--json"], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    parsed = json.loads(done.stdout)
    assert [r["seed"] for r in parsed["rows"]] == [0, 1, 2]
    assert parsed["summary"]["worst_time_to_pass_s"] == pytest.approx(16.0)


def test_the_command_names_a_folder_that_is_no_run(tmp_path):
    done = subprocess.run([*SEEDS, str(tmp_path)], capture_output=True, text=True, timeout=60,
                          cwd=ROOT)
    assert done.returncode == 2 and "is not a robot_app run folder" in done.stderr, done.stderr
