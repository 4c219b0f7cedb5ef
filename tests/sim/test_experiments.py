"""benchmarks/experiments.py end to end: a quick grid of three methods (async, sequential and
model-free) writes a result.json per cell, the aggregate table and plots; a rerun skips every
finished cell; a cell without result.json is rerun alone."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "experiments.py"
METHODS = ("async-mbmpo", "seq-mbmpo", "sac")
RESULT_KEYS = {"task", "method", "seed", "robot_time_to_success_s", "env_steps_to_success",
               "trajectories", "final_median_distance_m", "final_success_rate", "wall_s",
               "curve", "config", "machine", "settings"}


def run_grid(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--quick", "--methods", *METHODS,
                           "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=240, cwd=ROOT)


def cell_lines(stdout: str) -> dict[str, str]:
    """'reach <method> seed 0: ...' lines by method."""
    return {m: line for line in stdout.splitlines() for m in METHODS
            if line.startswith(f"reach {m} seed 0:")}


def results(out: Path) -> dict[str, Path]:
    return {m: out / "reach" / m / "seed0" / "result.json" for m in METHODS}


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid")
    done = run_grid(out)
    assert done.returncode == 0, done.stdout + done.stderr
    return out, done


def test_every_cell_writes_a_result_with_its_curve_config_and_machine(grid):
    out, done = grid
    lines = cell_lines(done.stdout)
    assert set(lines) == set(METHODS), done.stdout
    for method, path in results(out).items():
        result = json.loads(path.read_text())
        assert RESULT_KEYS <= set(result), sorted(RESULT_KEYS - set(result))
        assert (result["task"], result["method"], result["seed"]) == ("reach", method, 0)
        assert result["trajectories"] >= 1 and result["wall_s"] > 0
        assert 0 < result["final_median_distance_m"] < 5 and 0 <= result["final_success_rate"] <= 1
        assert len(result["final_evaluation"]["final_distances_m"]) == 10
        curve = result["curve"]
        assert curve, f"{method}: no evaluation during training"
        times = [point[0] for point in curve]
        assert all(len(point) == 4 for point in curve) and times == sorted(times)
        assert 0 < times[-1] <= result["budget_robot_time_s"] + 3.0  # one episode over at most
        assert all(d > 0 and 0 <= rate <= 1 for _, _, d, rate in curve)
        if result["robot_time_to_success_s"] is None:
            assert result["env_steps_to_success"] is None
            assert all(rate < 0.8 for *_, rate in curve)
        assert result["machine"]["cpu_count"] >= 1 and result["machine"]["torch"]
        assert (path.parent / "metrics" / "eval.csv").exists()
    configs = {m: json.loads(p.read_text())["config"] for m, p in results(out).items()}
    assert configs["async-mbmpo"]["pacing"] == configs["seq-mbmpo"]["pacing"] == "realtime"
    assert configs["async-mbmpo"]["time_scale"] == 2.0 and configs["sac"]["pacing"] == "fast"
    assert configs["sac"]["total_env_steps"] == 600
    # both kinds are evaluated at the end on the same 10 episode seeds
    seeds = {m: json.loads(p.read_text())["final_evaluation"]["episode_seeds"]
             for m, p in results(out).items()}
    assert seeds["async-mbmpo"] == seeds["seq-mbmpo"] == seeds["sac"]


def test_the_aggregate_has_a_row_per_method_and_small_valid_plots(grid):
    out, done = grid
    table = (out / "aggregate.md").read_text()
    for method in METHODS:
        assert any(row.startswith(f"| {method} | ") and row.count("|") == 8
                   for row in table.splitlines()), table
    rows = {row.split(" | ")[0][2:]: row.split(" | ") for row in table.splitlines()
            if row.startswith("| ") and " / " in row}
    # policy steps per robot second: measured for the async cell, "-" for the others
    assert float(rows["async-mbmpo"][6].rstrip(" |")) > 0, rows["async-mbmpo"]
    assert rows["sac"][6].rstrip(" |") == "-"
    assert "| async-mbmpo |" in done.stdout  # the table is printed at the end too
    aggregate = json.loads((out / "aggregate.json").read_text())
    assert set(aggregate["tasks"]["reach"]) == set(METHODS)
    for name in ("curves_reach.png", "time_to_success.png"):
        with Image.open(out / name) as image:
            image.verify()
        with Image.open(out / name) as image:
            width, height = image.size
        assert 600 <= width <= 1000 and 400 <= height <= 700, (name, image.size)


def test_a_rerun_skips_finished_cells_and_reruns_only_a_cell_without_result(grid):
    out, _ = grid
    paths = results(out)
    before = {m: p.stat().st_mtime_ns for m, p in paths.items()}
    again = run_grid(out)
    assert again.returncode == 0, again.stdout + again.stderr
    lines = cell_lines(again.stdout)
    assert all("skipped" in lines[m] for m in METHODS), again.stdout
    assert {m: p.stat().st_mtime_ns for m, p in paths.items()} == before

    paths["sac"].unlink()  # as if the sac cell had been interrupted
    third = run_grid(out)
    assert third.returncode == 0, third.stdout + third.stderr
    lines = cell_lines(third.stdout)
    assert "skipped" not in lines["sac"] and "rerun from scratch" in lines["sac"], lines["sac"]
    assert all("skipped" in lines[m] for m in ("async-mbmpo", "seq-mbmpo")), third.stdout
    assert paths["sac"].exists() and json.loads(paths["sac"].read_text())["curve"]
    for method in ("async-mbmpo", "seq-mbmpo"):
        assert paths[method].stat().st_mtime_ns == before[method]


def test_ablations_get_their_own_plots_beside_the_reference_method():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from experiments_report import plot_groups

    table = {"reach": dict.fromkeys(["async-mbmpo", "seq-mbmpo", "async-mbmpo-kl0.01",
                                     "batch-async-mbmpo"]),
             "lego_stacking": dict.fromkeys(["async-mbmpo"])}
    plots = plot_groups(table, ["async-mbmpo", "seq-mbmpo", "sac"])
    assert plots == {
        "curves_reach.png": ["async-mbmpo", "seq-mbmpo"],
        "curves_reach_ablations.png": ["async-mbmpo", "async-mbmpo-kl0.01", "batch-async-mbmpo"],
        "curves_lego_stacking.png": ["async-mbmpo"],
        "time_to_success.png": ["async-mbmpo", "seq-mbmpo"],
        "time_to_success_ablations.png": ["async-mbmpo", "async-mbmpo-kl0.01",
                                          "batch-async-mbmpo"]}
    # a grid of ablations only: they are the main plots, and there is no second set
    only = plot_groups({"reach": dict.fromkeys(["async-mbmpo-kl0.01"])}, ["async-mbmpo"])
    assert only == {"curves_reach.png": ["async-mbmpo-kl0.01"],
                    "time_to_success.png": ["async-mbmpo-kl0.01"]}


@pytest.mark.parametrize("flag, name, known", [("--methods", "not-a-method", "async-mbmpo, "),
                                               ("--tasks", "not-a-task", "lego_stacking, ")])
def test_an_unknown_method_or_task_exits_2_naming_the_known_ones(tmp_path, flag, name, known):
    done = subprocess.run([sys.executable, str(SCRIPT), flag, name, "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2
    message = done.stderr.strip()
    assert len(message.splitlines()) == 1 and name in message and known in message, message
    assert not list(tmp_path.iterdir())  # nothing ran
