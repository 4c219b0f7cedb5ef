"""robot-app experiments end to end: a quick grid of three methods (async, sequential and
model-free) writes a result.json per cell, the aggregate table and plots; a rerun skips every
finished cell; a cell without result.json is rerun alone; the report and the contact
diagnostics read the grid's folders."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from robot_app.experiments.cell import FINAL_EPISODES, Cell
from robot_app.experiments.contact import contact_sim, touching_fixture
from robot_app.experiments.methods import OLD_LIMITS
from robot_app.experiments.model_based import edit_toml_value, task_for
from robot_app.experiments.report import plot_groups
from robot_app.paths import tasks_dir

ROOT = Path(__file__).resolve().parents[2]
GRID = [sys.executable, "-m", "robot_app.cli", "experiments", "grid"]
REPORT = [sys.executable, "-m", "robot_app.cli", "experiments", "report"]
DIAGNOSTICS = [sys.executable, "-m", "robot_app.cli", "experiments", "contact"]
METHODS = ("async-mbmpo", "seq-mbmpo", "sac")
RESULT_KEYS = {"task", "method", "seed", "robot_time_to_success_s", "env_steps_to_success",
               "trajectories", "final_median_distance_m", "final_success_rate", "wall_s",
               "curve", "config", "machine", "settings"}


def run_grid(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([*GRID, "--quick", "--methods", *METHODS, "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=240, cwd=ROOT)


def cell_lines(stdout: str) -> dict[str, str]:
    """'reach <method> seed 0: ...' lines by method."""
    return {m: line for line in stdout.splitlines() for m in METHODS
            if line.startswith(f"reach {m} seed 0:")}


def results(out: Path) -> dict[str, Path]:
    return {m: out / "reach" / m / "seed0" / "result.json" for m in METHODS}


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """The quick grid of the three methods (about 70 s on 2 cores; slow tests only: the async
    cell's policy steps happen in wall time, so what it learns depends on the CPU)."""
    out = tmp_path_factory.mktemp("grid")
    done = run_grid(out)
    assert done.returncode == 0, done.stdout + done.stderr
    return out, done


MODEL_FREE = ("--quick", "--methods", "sac", "--model-free-steps", "200",
              "--model-free-eval-every", "100")


def test_a_model_free_cell_writes_its_result_and_the_aggregate_and_a_rerun_skips_it(tmp_path):
    """The grid end to end in the default suite, on the cell kind that counts env steps at fast
    pacing (about 10 s, the same on any CPU); the slow tests run the full quick grid."""
    out = tmp_path / "grid"

    def grid_once() -> subprocess.CompletedProcess:
        done = subprocess.run([*GRID, *MODEL_FREE, "--out", str(out)], capture_output=True,
                              text=True, timeout=240, cwd=ROOT)
        assert done.returncode == 0, done.stdout + done.stderr
        return done

    done = grid_once()
    path = out / "reach" / "sac" / "seed0" / "result.json"
    result = json.loads(path.read_text())
    assert RESULT_KEYS <= set(result), sorted(RESULT_KEYS - set(result))
    assert (result["task"], result["method"], result["seed"]) == ("reach", "sac", 0)
    assert result["config"]["pacing"] == "fast" and result["config"]["total_env_steps"] == 200
    steps = [point[1] for point in result["curve"]]  # env steps at each evaluation
    assert steps and steps[0] == 100 and steps == sorted(steps) and steps[-1] <= 200
    assert len(result["final_evaluation"]["final_distances_m"]) == FINAL_EPISODES
    assert (path.parent / "metrics" / "eval.csv").exists()
    table = (out / "aggregate.md").read_text().splitlines()
    assert any(row.startswith("| sac | ") for row in table), table
    assert "| sac |" in done.stdout
    for name in ("curves_reach.png", "time_to_success.png"):
        with Image.open(out / name) as image:
            image.verify()
    written = path.stat().st_mtime_ns
    assert "skipped" in cell_lines(grid_once().stdout)["sac"]
    assert path.stat().st_mtime_ns == written


@pytest.mark.slow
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
        assert len(result["final_evaluation"]["final_distances_m"]) == FINAL_EPISODES
        curve = result["curve"]
        assert curve, f"{method}: no evaluation during training"
        times = [point[0] for point in curve]
        assert all(len(point) == 4 for point in curve) and times == sorted(times)
        # one episode (3 s) and its physical reset (a move times out at 10 s) over at most
        assert 0 < times[-1] <= result["budget_robot_time_s"] + 3.0 + 10.0
        assert all(d > 0 and 0 <= rate <= 1 for _, _, d, rate in curve)
        if result["robot_time_to_success_s"] is None:
            assert result["env_steps_to_success"] is None
            assert all(rate < 0.9 for *_, rate in curve)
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_the_report_command_rewrites_the_aggregate_from_the_cells_alone(grid, tmp_path):
    out, _ = grid
    before = (out / "aggregate.md").read_text()
    for name in ("aggregate.md", "aggregate.json", "curves_reach.png"):
        (out / name).unlink()
    done = subprocess.run([*REPORT, "--out", str(out)], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    assert (out / "aggregate.md").read_text() == before
    assert (out / "aggregate.json").exists() and (out / "curves_reach.png").exists()
    assert "| async-mbmpo |" in done.stdout
    missing = subprocess.run([*REPORT, "--out", str(tmp_path / "nothing")],
                             capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert missing.returncode == 2 and "is not a folder" in missing.stderr, missing.stderr


@pytest.mark.slow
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
    done = subprocess.run([*GRID, flag, name, "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2
    message = done.stderr.strip()
    assert len(message.splitlines()) == 1 and name in message and known in message, message
    assert not list(tmp_path.iterdir())  # nothing ran


@pytest.mark.parametrize("task", ["shape_matching", "lego_stacking"])
def test_a_task_variant_runs_a_copy_of_the_task_that_differs_only_where_asked(tmp_path, task):
    from robot_app.tasks import load_task

    cell = Cell(task, "async-mbmpo-old-limits-noise0.005", 0, tmp_path, settings=None)
    assert task_for(cell, None) == task  # no variant: the task by name, no file written
    assert not list(tmp_path.iterdir())
    overrides = {"initial": {"noise_rad": 0.005}, "control.torque_limits_nm": OLD_LIMITS}
    variant = load_task(task_for(cell, overrides))
    assert variant.source.parent == tmp_path.resolve()  # the run folder holds what ran
    original = load_task(task)
    assert original.initial.noise_rad == 0.02 and variant.initial.noise_rad == 0.005
    assert original.torque_limits.tolist() == [10, 10, 1, 1, 0.2, 0.2, 0.1]
    assert variant.torque_limits.tolist() == [10, 10, 3, 3, 1, 1, 1]
    # the joints' names also key [initial.joint_positions]: those stay as they were
    assert variant.initial_q.tolist() == original.initial_q.tolist()
    mine, theirs = variant.model_dump(exclude={"source"}), original.model_dump(exclude={"source"})
    mine["initial"]["noise_rad"] = theirs["initial"]["noise_rad"]
    mine["control"]["torque_limits_nm"] = theirs["control"]["torque_limits_nm"]
    assert mine == theirs


def test_a_task_edit_must_hit_exactly_one_key_of_its_section():
    text = "[a]\nx = 1  # why\ny = 2\n[b]\nx = 3\n"
    assert edit_toml_value(text, "b", "x", 0.5) == "[a]\nx = 1  # why\ny = 2\n[b]\nx = 0.5\n"
    assert edit_toml_value(text, "a", "x", 4.0) == "[a]\nx = 4.0  # why\ny = 2\n[b]\nx = 3\n"
    with pytest.raises(ValueError, match=r"expected one 'y' in \[b\], found 0"):
        edit_toml_value(text, "b", "y", 1.0)


@pytest.mark.slow
def test_contact_diagnostics_report_every_transition_of_a_run_split_by_contact(grid):
    out, _ = grid
    run = out / "reach" / "async-mbmpo" / "seed0"
    done = subprocess.run([*DIAGNOSTICS, str(run)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = {cells[3]: cells for line in done.stdout.splitlines()
            if (cells := [c.strip() for c in line.split("|")])[1:3] == [str(run),
                                                                       "saved (its own data)"]}
    assert set(rows) == {"free", "contact", "all"}, done.stdout
    count = {name: int(cells[4]) for name, cells in rows.items()}
    steps = json.loads((run / "result.json").read_text())["env_steps"]
    assert count["free"] + count["contact"] == count["all"] == steps > 0
    # reach has no fixture to touch; its arm moves centimetres per step and the model
    # predicts that motion to within a fraction of it
    assert count["contact"] == 0
    step, error = float(rows["all"][5]), float(rows["all"][6])
    assert 0 < error and 0 < step < 0.2

    # a refit holds out the last 20 % of the trajectories and reports on those only
    refit = subprocess.run([*DIAGNOSTICS, str(run), "--refit", "32,32", "--refit-seconds", "5"],
                           capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert refit.returncode == 0, refit.stdout + refit.stderr
    held = [cells for line in refit.stdout.splitlines()
            if (cells := [c.strip() for c in line.split("|")])[1:2] == [str(run)]
            and "held-out" in cells[2]]
    assert [cells[3] for cells in held] == ["free", "contact", "all"], refit.stdout
    assert held[0][2].startswith("32,32: ") and "held-out" in held[0][2]
    trajectories = json.loads((run / "result.json").read_text())["trajectories"]
    per_trajectory = steps // trajectories
    held_out = trajectories - int(round(0.8 * trajectories))
    assert int(held[2][4]) == held_out * per_trajectory


def test_contact_diagnostics_need_a_run_folder(tmp_path):
    done = subprocess.run([*DIAGNOSTICS, str(tmp_path)], capture_output=True, text=True,
                          timeout=60, cwd=ROOT)
    assert done.returncode == 2 and "has no config.json" in done.stderr, done.stderr


@pytest.mark.parametrize("task", ["shape_matching", "lego_stacking"])
def test_the_contact_check_sees_the_object_on_the_fixture_and_not_above_it(task):
    import numpy as np

    from robot_app.kinematics import ArmKinematics, target_points
    from robot_app.robot.scenes import load_scene_model
    from robot_app.tasks import load_task

    spec = load_task(task)
    (sim, fixture), kinematics = contact_sim(spec), ArmKinematics.from_task(spec)
    assert {sim.model.geom(g).name for g in fixture} >= {"table"}
    # the widened margin is on a copy: the envs' shared scene model keeps its own
    shared = load_scene_model(spec)
    assert sim.model is not shared and shared.geom_margin[list(fixture)].max() == 0

    def touching(offset_m) -> bool:  # the object's points at their targets + offset (base frame)
        q, _ = kinematics.inverse_kinematics(target_points(spec) + np.asarray(offset_m),
                                             spec.initial_q, tolerance_m=1e-6)
        return touching_fixture(sim, fixture, q, np.zeros(7))

    assert touching([0, 0, 0.0])  # inserted / seated: on the hole's floor / the base brick
    assert not touching([0, 0, 0.12])  # the start height
    assert not touching([0, 0, 0.0015])  # straight above the goal, 1.5 mm off everything
    # 4 mm sideways and 3.5 mm up: on the box top / on the studs
    assert touching([0.004, 0, 0.0035])


def test_contact_diagnostics_refuse_a_refit_without_time(tmp_path, make_policy_run):
    run = make_policy_run(tmp_path / "run")  # an async run's folder; refused before any reading
    (run / "data").mkdir()
    done = subprocess.run([*DIAGNOSTICS, str(run), "--refit", "32,32", "--refit-seconds", "0"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2 and "--refit-seconds > 0" in done.stderr, done.stderr
    assert done.stdout == ""  # refused before any work


def test_a_grid_cell_uses_the_tasks_pass_rate_as_robot_app_run_does(tmp_path):
    from robot_app.experiments.grid import first_success
    from robot_app.experiments.model_based import cell_pass_rate

    assert cell_pass_rate("reach") == 0.9
    assert cell_pass_rate("shape_matching") == 0.95  # tasks/shape_matching.toml
    variant = task_for(Cell("shape_matching", "async-mbmpo", 0, tmp_path, None),
                       {"initial": {"noise_rad": 0.005}})
    assert cell_pass_rate(variant) == 0.95  # a variant keeps its task's criterion
    rows = [{"pass_rate": 0.9, "robot_time_s": 10.0}, {"pass_rate": 0.95, "robot_time_s": 20.0}]
    assert first_success(rows, 0.95)["robot_time_s"] == 20.0
    assert first_success(rows)["robot_time_s"] == 10.0


def test_a_grid_cell_takes_the_model_s_points_from_the_task_file_as_robot_app_run_does(tmp_path):
    from robot_app.experiments.model_based import cell_points_from_joints

    assert cell_points_from_joints("lego_stacking")  # tasks/lego_stacking.toml: "joints"
    assert cell_points_from_joints("reach")  # and tasks/reach.toml
    assert not cell_points_from_joints("shape_matching")
    variant = task_for(Cell("lego_stacking", "async-mbmpo", 0, tmp_path, None),
                       {"initial": {"noise_rad": 0.005}})
    assert cell_points_from_joints(variant)  # a variant keeps its task's model


def test_a_grid_cell_takes_the_pass_margin_from_the_task_file_as_robot_app_run_does(tmp_path):
    from robot_app.experiments.model_based import cell_pass_margin
    from robot_app.learning.telemetry import PASS_MARGIN

    assert cell_pass_margin("reach") == PASS_MARGIN  # no pass_margin in tasks/reach.toml
    assert cell_pass_margin("lego_stacking") == 0.1  # tasks/lego_stacking.toml sets it
    variant = task_for(Cell("reach", "async-mbmpo", 0, tmp_path, None),
                       {"initial": {"noise_rad": 0.005}})
    assert cell_pass_margin(variant) == PASS_MARGIN
    edited = tmp_path / "reach_margin.toml"
    text = Path(variant).read_text(encoding="utf-8")
    edited.write_text(text.replace("\n[", "\npass_margin = 0.1\n\n[", 1), encoding="utf-8")
    assert cell_pass_margin(str(edited)) == 0.1


def test_a_grid_cell_takes_its_evaluation_sets_from_the_task_file_as_robot_app_run_does(
        tmp_path):
    from robot_app.experiments.model_based import cell_confirm_episodes, cell_eval_episodes

    assert cell_confirm_episodes("reach") is None  # as many as the first set
    assert cell_eval_episodes("reach", 20) == 20  # the grid's --eval-episodes
    edited = tmp_path / "reach_sets.toml"
    text = (tasks_dir() / "reach.toml").read_text(encoding="utf-8")
    edited.write_text(text.replace("\n[", "\nconfirm_episodes = 50\neval_episodes = 25\n\n[", 1),
                      encoding="utf-8")
    assert cell_confirm_episodes(str(edited)) == 50
    assert cell_eval_episodes(str(edited), 20) == 25  # the file's, as `robot-app run` takes it


def test_a_grid_cell_takes_the_policy_normaliser_from_the_task_file_unless_its_method_says(
        tmp_path):
    from robot_app.experiments.model_based import cell_obs_normalizer

    assert cell_obs_normalizer("reach") is None  # the config's default, first_data
    assert cell_obs_normalizer("reach", "start_to_target") == "start_to_target"  # the method's
    edited = tmp_path / "reach_log.toml"
    text = (tasks_dir() / "reach.toml").read_text(encoding="utf-8")
    edited.write_text(text.replace("\n[", '\nobs_normalizer = "target_log"\n\n[', 1),
                      encoding="utf-8")
    assert cell_obs_normalizer(str(edited)) == "target_log"
    assert cell_obs_normalizer(str(edited), "start_to_target") == "start_to_target"
