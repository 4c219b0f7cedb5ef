"""make_run: one validated request builds every kind of run, the same from the CLI and the panel;
a refused request leaves nothing behind. Runs are built, not run (the runtimes' own tests run
them), except the short replay and video checks at the end."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import pytest

from robot_app.cli.learn import run_request
from robot_app.cli.parser import build_parser
from robot_app.errors import ConfigError
from robot_app.learning.launch import RunRequest, RuntimeRun, make_run
from robot_app.learning.launch_runs import GymRun, ReplayRun, VideoRun
from robot_app.learning.runtime import LocalRuntime
from robot_app.learning.runtime.sequential_run import SequentialRun
from robot_app.learning.telemetry import PASS_MARGIN
from robot_app.paths import tasks_dir
from robot_app.panel.session import StartRequest
from robot_app.runs import RunError, read_json

POLICY_RUN = "20250101-000000-reach-async"


def only_folder(runs: Path) -> Path:
    (folder,) = runs.iterdir()
    return folder


def test_async_and_sequential_requests_build_their_runtimes_and_write_config_json(tmp_path):
    run = make_run(RunRequest(task="reach", budget_s=30, runs_dir=str(tmp_path / "a")))
    assert isinstance(run, RuntimeRun) and isinstance(run.runtime, LocalRuntime)
    assert run.kind == "async" and run.progress.state == "starting"  # built, not started
    assert run.run_dir == only_folder(tmp_path / "a") and run.run_dir.name.endswith("-reach-async")
    saved = read_json(run.run_dir / "config.json")
    assert (saved["mode"], saved["runtime"]) == ("async", "local")
    assert saved["config"]["robot_time_budget_s"] == 30 and saved["config"]["task"] == "reach"

    run = make_run(RunRequest(mode="sequential", task="reach", runs_dir=str(tmp_path / "s")))
    assert isinstance(run.runtime, SequentialRun) and run.kind == "sequential"
    saved = read_json(only_folder(tmp_path / "s") / "config.json")
    assert saved["mode"] == "sequential" and saved["config"]["pacing"] == "fast"


def test_gym_replay_and_video_requests_build_their_runs(tmp_path, make_policy_run):
    source = make_policy_run(tmp_path / POLICY_RUN)
    gym = make_run(RunRequest(mode="gym", task="Reacher-v5", env_steps=100))
    assert isinstance(gym, GymRun) and gym.run_dir is None and gym.config.env_steps == 100
    replay = make_run(RunRequest(mode="replay", source=str(source)))
    assert isinstance(replay, ReplayRun) and replay.task.name == "reach"
    assert replay.pacing == "realtime"  # the operator watches it
    video = make_run(RunRequest(mode="video", source=str(source)))
    assert isinstance(video, VideoRun) and video.path == source / "eval" / "episode.gif"
    assert sorted(p.name for p in tmp_path.iterdir()) == [POLICY_RUN]  # they write no folder


def test_the_ray_runtime_is_built_for_runtime_ray_and_a_failed_build_leaves_no_folder(tmp_path):
    with socket.socket() as s:  # a port nothing listens on: the connection is refused at once
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    runs = tmp_path / "runs"
    with pytest.raises(ConfigError, match="could not connect to the Ray cluster"):
        make_run(RunRequest(runtime="ray", address=f"127.0.0.1:{port}", runs_dir=str(runs)))
    assert not runs.exists() or not any(runs.iterdir())


@pytest.mark.parametrize("fields, message", [
    ({"task": "juggling"}, "unknown task 'juggling'"),
    ({"backend": "can"}, "backend can needs a calibration"),
    ({"calibration": "sim"}, "is for the CAN backend"),
    ({"backend": "can", "calibration": "no_such_arm"}, "no_such_arm"),
    ({"backend": "can", "calibration": "sim", "time_scale": 3}, "the CAN arm runs in real time"),
    ({"seed": -1}, "seed"),
    ({"budget_s": 0}, "budget_s"),
    ({"mode": "sequential", "backend": "can", "calibration": "sim"}, "MuJoCo backend only"),
    ({"mode": "sequential", "trajectories": 5}, "trajectories does not apply to a sequential"),
    ({"mode": "sequential", "runtime": "ray"}, "runtime does not apply"),
    ({"mode": "replay"}, "needs source"),
    ({"mode": "gym", "task": "Reacher-v99"}, "unknown gymnasium env 'Reacher-v99'"),
    ({"collection_batch": 0}, "collection_batch"),
    ({"max_kl": 0}, "max_kl"),
    ({"mode": "sequential", "algo": "meppo", "max_kl": 0.05}, "meppo has none"),
    ({"algo": "meppo", "max_kl": 0.05}, "meppo has none"),
    ({"obs_normalizer": "running"}, "obs_normalizer"),
    ({"confirm_episodes": 5}, "confirm_episodes"),
    ({"mode": "gym", "task": "Reacher-v5", "confirm_episodes": 50}, "confirm_episodes"),
    ({"deploy_average": 1}, "deploy_average"),
    ({"mode": "sequential", "deploy_average": 10}, "deploy_average"),
    ({"restart_from_best": 0}, "restart_from_best"),
    ({"restart_from_best": 1.5}, "restart_from_best"),
    ({"mode": "sequential", "restart_from_best": 0.3}, "restart_from_best"),
    ({"restart_from_best": 0.3, "eval_episodes": 0}, "evaluates none"),
    ({"model_motion_scale": 0}, "model_motion_scale"),
    ({"mode": "sequential", "model_motion_scale": 0.002}, "model_motion_scale"),
    ({"visited_starts": 1.0}, "visited_starts"),
    ({"mode": "sequential", "visited_starts": 0.5}, "visited_starts"),
    ({"policy_steps_per_trajectory": 0}, "policy_steps_per_trajectory"),
    ({"model_points": "both"}, "model_points"),
    ({"training_noise_rad": -0.01}, "training_noise_rad"),
    ({"mode": "sequential", "training_noise_rad": 0.6}, "training_noise_rad"),
    ({"mode": "gym", "task": "Reacher-v5", "training_noise_rad": 0.04}, "training_noise_rad"),
    ({"mode": "gym", "task": "Reacher-v5", "model_points": "joints"}, "model_points"),
    ({"mode": "sequential", "policy_steps_per_trajectory": 1.0}, "policy_steps_per_trajectory"),
    ({"learning_order": "in_order", "policy_steps_per_trajectory": 1.0}, "caps the interleaved"),
])
def test_a_refused_request_raises_config_error_and_creates_no_folder(tmp_path, fields, message):
    runs = tmp_path / "runs"
    learning = fields.get("mode", "async") in ("async", "sequential")  # the modes with runs_dir
    with pytest.raises(ConfigError, match=message):
        make_run(RunRequest.checked(**({"runs_dir": str(runs)} if learning else {}), **fields))
    assert not runs.exists()


def test_a_runs_dir_that_is_a_file_is_refused_before_anything_is_written(tmp_path):
    file = tmp_path / "runs"
    file.write_text("not a folder")
    with pytest.raises(ConfigError, match="is a file, not a folder"):
        make_run(RunRequest(runs_dir=str(file)))
    with pytest.raises(ConfigError, match="is a file"):
        make_run(RunRequest(mode="sequential", runs_dir=str(file / "below")))
    assert file.read_text() == "not a folder"


def test_a_replay_of_a_run_without_a_policy_is_refused(tmp_path, make_policy_run):
    empty = tmp_path / "20250101-000001-reach-async"
    empty.mkdir()
    with pytest.raises(ConfigError, match="is not a run folder"):
        make_run(RunRequest(mode="video", source=str(empty)))
    (empty / "config.json").write_text("{}")
    with pytest.raises(ConfigError, match="no policy checkpoint"):
        make_run(RunRequest(mode="replay", source=str(empty)))
    with pytest.raises(ConfigError, match="no evaluation video and no policy"):
        make_run(RunRequest(mode="video", source=str(empty)))


@pytest.mark.parametrize("mode, cli_extra", [
    ("async", ["--trajectories", "100000"]),
    ("sequential", ["--iterations", "100000"]),
])
def test_the_cli_and_the_panel_write_the_same_config_json_for_the_same_request(
        tmp_path, mode, cli_extra):
    # The panel's choices (budget, time scale, evaluation, real time, no cap) given as options.
    panel = StartRequest(task="reach", mode=mode, algo="metrpo", budget_s=45.0, time_scale=2.0,
                         eval_episodes=3).run_request(tmp_path / "panel")
    args = build_parser().parse_args(
        ["run", "reach", "--mode", mode, "--algo", "metrpo", "--budget-s", "45", "--time-scale",
         "2", "--eval-episodes", "3", "--pacing", "realtime", "--runs-dir",
         str(tmp_path / "cli"), *cli_extra])
    cli = run_request(args)
    runs = [make_run(request) for request in (panel, cli)]
    saved = [json.loads((run.run_dir / "config.json").read_text()) for run in runs]
    assert saved[0] == saved[1]
    assert saved[0]["mode"] == mode and saved[0]["config"]["algo"] == "metrpo"
    assert saved[0]["config"]["robot_time_budget_s"] == 45.0


@pytest.mark.parametrize(("mode", "normaliser"), [("async", "start_to_target"),
                                                  ("sequential", "target_log")])
def test_the_normaliser_and_trust_region_options_reach_the_saved_config(tmp_path, mode,
                                                                        normaliser):
    args = build_parser().parse_args(["run", "reach", "--mode", mode, "--obs-normalizer",
                                      normaliser, "--runs-dir", str(tmp_path),
                                      "--max-kl", "0.05", "--confirm-episodes", "50"])
    saved = json.loads((make_run(run_request(args)).run_dir / "config.json").read_text())
    assert saved["config"]["obs_normalizer"] == normaliser
    assert saved["config"]["policy_max_kl"] == 0.05
    assert saved["config"]["confirm_episodes"] == 50
    default = build_parser().parse_args(["run", "reach", "--mode", mode, "--runs-dir",
                                         str(tmp_path / "default")])
    saved = json.loads((make_run(run_request(default)).run_dir / "config.json").read_text())
    assert saved["config"]["obs_normalizer"] == "first_data"
    assert saved["config"]["policy_max_kl"] == 0.06  # tasks/reach.toml's
    assert saved["config"]["confirm_episodes"] is None  # as many as eval_episodes


def test_the_deploy_average_reaches_an_async_config_and_defaults_to_none(tmp_path):
    args = build_parser().parse_args(["run", "reach", "--deploy-average", "10", "--runs-dir",
                                      str(tmp_path)])
    saved = json.loads((make_run(run_request(args)).run_dir / "config.json").read_text())
    assert saved["config"]["deploy_average_steps"] == 10
    default = build_parser().parse_args(["run", "reach", "--runs-dir", str(tmp_path / "d")])
    saved = json.loads((make_run(run_request(default)).run_dir / "config.json").read_text())
    assert saved["config"]["deploy_average_steps"] is None  # the latest step's, as before


def test_restart_from_best_reaches_an_async_config_and_defaults_to_none(tmp_path):
    args = build_parser().parse_args(["run", "shape_matching", "--restart-from-best", "0.3",
                                      "--runs-dir", str(tmp_path)])
    saved = json.loads((make_run(run_request(args)).run_dir / "config.json").read_text())
    assert saved["config"]["restart_drop"] == 0.3
    default = build_parser().parse_args(["run", "reach", "--runs-dir", str(tmp_path / "d")])
    saved = json.loads((make_run(run_request(default)).run_dir / "config.json").read_text())
    assert saved["config"]["restart_drop"] is None  # no restarts, as before


def test_the_model_motion_scale_reaches_the_run_s_dynamics_config_and_defaults_to_none(tmp_path):
    args = build_parser().parse_args(["run", "lego_stacking", "--model-motion-scale", "0.002",
                                      "--seed", "3", "--runs-dir", str(tmp_path)])
    saved = json.loads((make_run(run_request(args)).run_dir / "config.json").read_text())
    assert saved["config"]["dynamics"]["motion_weight_scale_m"] == 0.002
    assert saved["config"]["dynamics"]["seed"] == 3  # the ensemble's seed still follows the run's
    default = build_parser().parse_args(["run", "lego_stacking", "--runs-dir",
                                         str(tmp_path / "d")])
    saved = json.loads((make_run(run_request(default)).run_dir / "config.json").read_text())
    assert saved["config"]["dynamics"]["motion_weight_scale_m"] is None  # uniform, as before
    assert saved["config"]["dynamics"]["points_from_joints"] is True  # lego's task file: joints
    assert saved["config"]["visited_start_fraction"] == 0.0  # first states only, as before
    visited = build_parser().parse_args(["run", "lego_stacking", "--visited-starts", "0.5",
                                         "--runs-dir", str(tmp_path / "v")])
    saved = json.loads((make_run(run_request(visited)).run_dir / "config.json").read_text())
    assert saved["config"]["visited_start_fraction"] == 0.5
    assert saved["config"]["policy_steps_per_trajectory"] is None  # uncapped, as before
    capped = build_parser().parse_args(["run", "lego_stacking", "--policy-steps-per-trajectory",
                                        "1.5", "--runs-dir", str(tmp_path / "c")])
    saved = json.loads((make_run(run_request(capped)).run_dir / "config.json").read_text())
    assert saved["config"]["policy_steps_per_trajectory"] == 1.5



@pytest.mark.parametrize("task, option, from_joints", [
    ("lego_stacking", [], True),  # the task file's model_points = "joints"
    ("lego_stacking", ["--model-points", "learned"], False),  # the ablation
    ("shape_matching", [], False),  # no model_points in the file: learned
    ("shape_matching", ["--model-points", "joints"], True),
])
@pytest.mark.parametrize("mode", ["async", "sequential"])
def test_the_model_s_points_come_from_the_task_file_unless_the_command_says(tmp_path, task,
                                                                            option, from_joints,
                                                                            mode):
    weighting = ["--model-motion-scale", "0.002"] if mode == "async" else []  # async only
    args = build_parser().parse_args(["run", task, "--mode", mode, *option, *weighting,
                                      "--seed", "4", "--runs-dir", str(tmp_path)])
    saved = json.loads((make_run(run_request(args)).run_dir / "config.json").read_text())
    if mode == "sequential":
        assert saved["config"]["model_points_from_joints"] is from_joints
        return
    dynamics = saved["config"]["dynamics"]
    assert dynamics["points_from_joints"] is from_joints
    assert dynamics["motion_weight_scale_m"] == 0.002 and dynamics["seed"] == 4


@pytest.mark.parametrize("task, option, noise", [
    ("shape_matching", [], 0.04),  # the task file's [initial] training_noise_rad
    ("shape_matching", ["--training-noise-rad", "0.02"], 0.02),  # the ablation
    ("lego_stacking", [], 0.02),  # no training_noise_rad in the file: its noise_rad
    ("reach", ["--training-noise-rad", "0.1"], 0.1),
])
@pytest.mark.parametrize("mode", ["async", "sequential"])
def test_the_training_noise_comes_from_the_task_file_unless_the_command_says(tmp_path, task,
                                                                           option, noise, mode):
    args = build_parser().parse_args(["run", task, "--mode", mode, *option,
                                      "--runs-dir", str(tmp_path)])
    saved = json.loads((make_run(run_request(args)).run_dir / "config.json").read_text())
    assert saved["config"]["training_noise_rad"] == noise  # resolved: the folder says it


# (config key, task file value, command-line value, the config's value without either)
PASS_RULES = [("pass_margin", 0.1, 0.3, PASS_MARGIN),
              ("eval_episodes", 25, 30, 20),
              ("confirm_episodes", 50, 30, None)]  # None: as many as the first set


@pytest.mark.parametrize("key, in_file, on_command, default", PASS_RULES)
@pytest.mark.parametrize("override", [False, True])
@pytest.mark.parametrize("mode", ["async", "sequential"])
def test_the_pass_rule_comes_from_the_task_file_unless_the_command_says(tmp_path, key, in_file,
                                                                       on_command, default,
                                                                       override, mode):
    task = tmp_path / "reach_rule.toml"  # the shipped reach plus one pass-rule line
    text = (tasks_dir() / "reach.toml").read_text(encoding="utf-8")
    task.write_text(text.replace("\n[", f"\n{key} = {in_file}\n\n[", 1), encoding="utf-8")
    option = ["--" + key.replace("_", "-"), str(on_command)] if override else []
    args = build_parser().parse_args(["run", str(task), "--mode", mode, *option,
                                      "--runs-dir", str(tmp_path / "runs")])
    saved = json.loads((make_run(run_request(args)).run_dir / "config.json").read_text())
    assert saved["config"][key] == (on_command if override else in_file)
    # and a task file without the line keeps the learner's default
    plain = build_parser().parse_args(["run", "reach", "--mode", mode,
                                       "--runs-dir", str(tmp_path / "plain")])
    saved = json.loads((make_run(run_request(plain)).run_dir / "config.json").read_text())
    assert saved["config"][key] == default


@pytest.mark.parametrize("option, expected", [([], "target_log"),
                                              (["--obs-normalizer", "first_data"], "first_data")])
@pytest.mark.parametrize("mode", ["async", "sequential"])
def test_the_policy_normaliser_comes_from_the_task_file_unless_the_command_says(tmp_path, option,
                                                                              expected, mode):
    task = tmp_path / "reach_log.toml"  # the shipped reach plus the normaliser line
    text = (tasks_dir() / "reach.toml").read_text(encoding="utf-8")
    task.write_text(text.replace("\n[", '\nobs_normalizer = "target_log"\n\n[', 1),
                    encoding="utf-8")

    def normaliser(task_ref, folder):
        args = build_parser().parse_args(["run", str(task_ref), "--mode", mode, *option,
                                          "--runs-dir", str(tmp_path / folder)])
        saved = json.loads((make_run(run_request(args)).run_dir / "config.json").read_text())
        return saved["config"]["obs_normalizer"]

    assert normaliser(task, "edited") == expected
    assert normaliser("lego_stacking", "lego") == expected  # its file sets it (results 0.27)
    assert normaliser("reach", "reach") == ("first_data" if not option else expected)


def test_resume_saves_only_the_new_budgets_and_refuses_other_changes(tmp_path):
    first = make_run(RunRequest(task="reach", budget_s=30, runs_dir=str(tmp_path)))
    before = read_json(first.run_dir / "config.json")
    resumed = make_run(RunRequest(resume=str(first.run_dir), budget_s=90, trajectories=7))
    assert isinstance(resumed, RuntimeRun) and resumed.resume and resumed.run_dir == first.run_dir
    after = read_json(first.run_dir / "config.json")
    assert after["config"]["robot_time_budget_s"] == 90 and after["config"]["total_trajectories"] == 7
    changed = {k for k in before["config"] if before["config"][k] != after["config"][k]}
    assert changed == {"robot_time_budget_s", "total_trajectories"}
    assert after["runtime"] == "local"
    with pytest.raises(ConfigError, match="algo cannot change on resume"):
        RunRequest.checked(resume=str(first.run_dir), algo="meppo")
    sequential = make_run(RunRequest(mode="sequential", runs_dir=str(tmp_path / "s")))
    with pytest.raises(RunError, match="only asynchronous runs can be resumed"):
        make_run(RunRequest(resume=str(sequential.run_dir)))


def test_a_run_keeps_a_copy_of_its_task_file_and_its_readers_use_that_copy(tmp_path,
                                                                          make_policy_run):
    """RUN/task.toml holds the bytes the run was started with: editing the task file afterwards,
    or removing it, changes nothing for the run's evaluation, replay or resume."""
    from robot_app.evaluation import evaluate_policy_checkpoint
    from robot_app.runs import load_checkpoint, save_checkpoint

    text = (tasks_dir() / "reach.toml").read_text(encoding="utf-8")
    assert "\nsuccess_threshold_m = 0.03 " in text
    source = tmp_path / "my_reach.toml"
    source.write_text(text.replace("\nsuccess_threshold_m = 0.03 ", "\nsuccess_threshold_m = 0.05 "),
                      encoding="utf-8")
    run = make_run(RunRequest(task=str(source), budget_s=30, runs_dir=str(tmp_path / "runs")))
    assert (run.run_dir / "task.toml").read_bytes() == source.read_bytes()
    assert run.runtime.task.success_threshold_m == 0.05
    sequential = make_run(RunRequest(mode="sequential", task="shape_matching",
                                     runs_dir=str(tmp_path / "s")))
    assert ((sequential.run_dir / "task.toml").read_bytes()
            == (tasks_dir() / "shape_matching.toml").read_bytes())
    # a policy checkpoint as the run's policy worker saves it (naming the config's task)
    state = load_checkpoint(make_policy_run(tmp_path / "policy") / "checkpoints" / "policy.pt")
    save_checkpoint(run.run_dir / "checkpoints" / "policy.pt",
                    {**state, "task": read_json(run.run_dir / "config.json")["config"]["task"]})
    (run.run_dir / "data").mkdir()  # its journal (empty: it stopped before a trajectory)

    source.write_text(text, encoding="utf-8")  # edited since the run: the threshold 0.03 again
    report = evaluate_policy_checkpoint(run.run_dir, episodes=1, seed=0)
    assert report.success_threshold_m == 0.05
    source.unlink()  # and removed
    assert make_run(RunRequest(mode="replay", source=str(run.run_dir))).task.success_threshold_m \
        == 0.05
    resumed = make_run(RunRequest(resume=str(run.run_dir), budget_s=60))
    assert resumed.resume and resumed.runtime.task.success_threshold_m == 0.05

    (run.run_dir / "task.toml").write_text("success_threshold_m = [", encoding="utf-8")
    with pytest.raises(ConfigError, match="task.toml"):  # a damaged copy is named, not skipped
        evaluate_policy_checkpoint(run.run_dir, episodes=1, seed=0)
    # A run folder from before the copy was saved reads the task its config names, as it is now.
    (run.run_dir / "task.toml").unlink()
    with pytest.raises(ConfigError, match="my_reach.toml"):
        evaluate_policy_checkpoint(run.run_dir, episodes=1, seed=0)


def test_a_replay_run_drives_the_policy_for_one_episode_and_publishes_every_tick(
        tmp_path, make_policy_run):
    source = make_policy_run(tmp_path / POLICY_RUN)
    run = make_run(RunRequest(mode="replay", source=str(source), pacing="fast"))
    arms: list[dict] = []
    progress = run.run(on_record=lambda stream, record, p: arms.append(record)
                       if stream == "arm" else None)
    assert (progress.state, progress.reason) == ("completed", "episode done")
    assert len(arms) >= 30  # reach: 30 control ticks, and the last state
    assert len(arms[-1]["q"]) == 7 and progress.arms[0] == arms[-1]
    assert np.isfinite(run.result["final_distance_m"])


def test_a_video_run_plays_frames_until_stopped(tmp_path, make_policy_run):
    source = make_policy_run(tmp_path / POLICY_RUN)
    run = make_run(RunRequest(mode="video", source=str(source)))
    shown: list[int] = []

    def show(stream: str, record: dict, progress) -> None:
        shown.append(record["index"])
        assert record["image"].shape == (240, 320, 3) and record["frames"] == 31
        if len(shown) == 3:
            run.request_stop("enough")  # before the frame's wait: no fourth frame

    progress = run.run(on_record=show)
    assert shown == [0, 1, 2]
    assert (progress.state, progress.reason) == ("stopped", "enough")
    assert run.path.exists()  # recorded once, for the next time


def test_a_seed_beyond_32_bits_is_refused_by_the_request_itself():
    """The panel builds requests without the CLI's argparse check: a seed numpy and torch
    cannot take must be refused here, naming the field, before a run folder exists."""
    from robot_app.errors import ConfigError
    from robot_app.learning.launch import RunRequest

    assert RunRequest.checked(seed=2**32 - 1).seed == 2**32 - 1
    for bad in (2**32, -1):
        with pytest.raises(ConfigError, match="seed"):
            RunRequest.checked(seed=bad)


@pytest.mark.parametrize("mode", ["async", "sequential"])
def test_the_task_files_trust_region_reaches_mbmpo_runs_and_max_kl_overrides_it(tmp_path, mode):
    from robot_app.learning.sequential import SequentialConfig, SequentialLearner
    from robot_app.tasks import load_task

    lines = load_task("reach").source.read_text().splitlines(keepends=True)
    lines = [line for line in lines if not line.startswith("mbmpo_max_kl")]  # the shipped 0.06
    task_file = tmp_path / "reach_kl.toml"  # top level, before the first table
    task_file.write_text("".join(lines).replace("success_threshold_m =", "mbmpo_max_kl = 0.05\n"
                                                "success_threshold_m =", 1))
    assert load_task(task_file).mbmpo_max_kl == 0.05

    def saved_max_kl(*extra: str):
        args = build_parser().parse_args(["run", str(task_file), "--mode", mode, "--runs-dir",
                                          str(tmp_path / "runs"), *extra])
        run = make_run(run_request(args))
        return json.loads((run.run_dir / "config.json").read_text())["config"]["policy_max_kl"]

    assert saved_max_kl() == 0.05  # MB-MPO takes the task's
    assert saved_max_kl("--max-kl", "0.02") == 0.02  # the command line wins
    assert saved_max_kl("--algo", "metrpo") is None  # ME-TRPO keeps its own default (0.01)
    assert saved_max_kl("--algo", "meppo") is None  # ME-PPO has no trust region to take
    if mode == "sequential":  # and the sequential learner's improver steps with it
        learner = SequentialLearner(SequentialConfig(task=str(task_file), policy_max_kl=0.05),
                                    load_task(task_file))
        try:
            assert learner.improver.config.max_kl == 0.05
        finally:
            learner.close()
