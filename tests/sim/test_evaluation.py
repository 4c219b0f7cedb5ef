"""robot_app.evaluation on a small but real run folder: real checkpoint, MuJoCo, rendering."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image, ImageSequence

from robot_app.evaluation import (episode_seeds, evaluate_policy_checkpoint, evaluate_run,
                                  plot_learning_curves, record_episode_video)
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.workers import AsyncConfig
from robot_app.runs import MetricsWriter, RunError, load_checkpoint, save_checkpoint, write_json
from robot_app.tasks import load_task

REPO = Path(__file__).resolve().parents[2]
TASK = load_task("reach")
HORIZON = TASK.control.horizon_steps  # 30 steps at 10 Hz


def _policy_state(policy: GaussianMLPPolicy, version: int = 7) -> dict:
    hparams = dict(policy.hparams, hidden_sizes=list(policy.hparams["hidden_sizes"]))
    return {"theta": torch.as_tensor(policy.get_flat_params()), "hparams": hparams,
            "version": version, "steps": version, "task": "reach"}


def _write_metrics(run_dir: Path) -> None:
    writer = MetricsWriter(run_dir, tensorboard=False)
    rng = np.random.default_rng(0)
    total = 0.0
    for seq in range(12):
        total += HORIZON * TASK.control_period_s
        writer.write("data", {
            "worker": 0, "seq": seq, "steps": HORIZON, "robot_time_s": total,
            "return": float(-50 + 10 * seq + rng.normal()),
            "final_distance_m": float(0.3 * 0.8 ** seq), "success": int(seq > 10),
            "policy_version": seq // 2, "member": seq % 5, "wall_s": 3.0,
            "wall_end": 1000.0 + 3 * seq, "staleness": seq % 3, "safety_events": 0,
            "total_robot_time_s": total})
    for version in range(1, 9):
        writer.write("model", {"version": version, "epoch": version,
                               "val_loss": 1.0 / version, "members_stopped": 0,
                               "transitions": 30 * version, "trajectories": version,
                               "pulled": 1, "step_s": 0.1})
        writer.write("policy", {"version": version, "model_version": version,
                                "staleness": version % 2, "step_s": 0.5})
    for k in range(4):
        writer.write("eval", {"policy_version": 2 * k, "robot_time_s": 9.0 * (k + 1),
                              "trajectories": 3 * (k + 1), "env_steps": 90 * (k + 1),
                              "success_rate": k / 4, "final_distance_m": 0.2 / (k + 1),
                              "return": -40.0 + 10 * k})
    writer.close()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "20250101-000000-reach-async"
    run.mkdir()
    write_json(run / "config.json",
               {"mode": "async", "config": AsyncConfig(task="reach").model_dump(mode="json")})
    write_json(run / "status.json", {"state": "completed", "mode": "async"})
    torch.manual_seed(0)
    save_checkpoint(run / "checkpoints" / "policy.pt", _policy_state(GaussianMLPPolicy()))
    _write_metrics(run)
    return run


@pytest.fixture(scope="module")
def report(run_dir):
    return evaluate_policy_checkpoint(run_dir, episodes=3, seed=0)


def test_the_report_has_one_finite_entry_per_episode_and_consistent_success(report):
    assert report.episodes == 3 and report.task == "reach" and report.mode == "async"
    assert report.policy_version == 7
    assert report.success_threshold_m == TASK.success_threshold_m
    assert report.seeds == episode_seeds(0, 3)
    for values in (report.final_distances_m, report.successes, report.returns, report.steps):
        assert len(values) == 3
    assert all(math.isfinite(d) and d >= 0 for d in report.final_distances_m)
    assert all(math.isfinite(r) for r in report.returns)
    assert report.successes == [d < report.success_threshold_m for d in report.final_distances_m]
    assert report.steps == [HORIZON] * 3
    assert report.median_final_distance_m == pytest.approx(np.median(report.final_distances_m))
    assert report.success_rate == pytest.approx(np.mean(report.successes))
    json.dumps(report.to_dict())  # JSON-able


def test_episodes_are_deterministic(run_dir, report):
    again = evaluate_policy_checkpoint(run_dir, episodes=1, seed=0)
    assert again.final_distances_m[0] == report.final_distances_m[0]


def test_the_video_has_one_frame_per_control_step_plus_the_start(run_dir, report, tmp_path):
    info = record_episode_video(run_dir, None, tmp_path / "episode.gif", width=160, height=120)
    assert info.steps == HORIZON and info.frames == HORIZON + 1
    # The video is episode 0 of the evaluation with the same seed.
    assert info.final_distance_m == report.final_distances_m[0]
    with Image.open(info.path) as gif:
        assert gif.format == "GIF" and gif.size == (160, 120)
        assert gif.n_frames == HORIZON + 1
        frames = [np.asarray(f.convert("RGB"), dtype=np.int16)
                  for f in ImageSequence.Iterator(gif)]
    print(f"render {info.render_ms_per_frame:.1f} ms/frame at 160x120")
    below_caption = [f[16:] for f in frames]  # rows under the time/distance caption
    assert all(f.std() > 10 for f in below_caption)  # not blank: robot, floor, sky
    assert np.abs(below_caption[-1] - below_caption[0]).max() > 30  # the arm moved
    # Without ffmpeg (imageio-ffmpeg or PyAV) the GIF is all there is, and a note says so.
    assert info.mp4_path is not None or any("MP4" in n for n in info.notes)


def test_a_policy_can_be_filmed_without_a_run_folder(tmp_path):
    info = record_episode_video(GaussianMLPPolicy(), "reach", tmp_path / "p.gif", width=64,
                                height=48, annotate=False, mp4=False)
    with Image.open(info.path) as gif:
        assert gif.size == (64, 48)
    with pytest.raises(ValueError, match="needs a task"):
        record_episode_video(GaussianMLPPolicy(), None, tmp_path / "q.gif")


def test_the_learning_curves_png_has_every_stream(run_dir, tmp_path):
    plotted = plot_learning_curves(run_dir, tmp_path / "curves.png")
    assert plotted["panels"] == ["final distance", "success rate", "return",
                                 "model validation loss", "data staleness", "policy staleness"]
    assert plotted["missing"] == []
    with Image.open(plotted["path"]) as png:
        assert png.format == "PNG"
        assert 800 <= png.size[0] <= 2000 and 600 <= png.size[1] <= 2000


def test_missing_streams_are_skipped_and_no_metrics_at_all_is_an_error(run_dir, tmp_path):
    run = tmp_path / "partial"
    (run / "metrics").mkdir(parents=True)
    (run / "config.json").write_text((run_dir / "config.json").read_text())
    (run / "metrics" / "model.csv").write_text((run_dir / "metrics" / "model.csv").read_text())
    plotted = plot_learning_curves(run, tmp_path / "partial.png")
    assert plotted["panels"] == ["model validation loss"]
    assert set(plotted["missing"]) == {"data", "policy", "eval"}
    (run / "metrics" / "model.csv").unlink()
    with pytest.raises(RunError, match="no metrics"):
        plot_learning_curves(run, tmp_path / "none.png")


def test_a_sequential_run_folder_is_plotted(tmp_path):
    run = tmp_path / "seq"
    (run / "metrics").mkdir(parents=True)
    write_json(run / "config.json", {"mode": "sequential", "config": {"task": "reach"}})
    lines = ["iteration,robot_time_s,final_distance_m,eval_final_distance_m,mean_return,"
             "model_val_loss,success_rate,eval_success_rate"]
    lines += [f"{i},{15 * (i + 1)},{0.3 / (i + 1)},{0.25 / (i + 1)},{-30 + i},{1 / (i + 1)},"
              f"0.0,{'nan' if i == 0 else i / 4}" for i in range(4)]
    (run / "metrics" / "sequential.csv").write_text("\n".join(lines) + "\n")
    plotted = plot_learning_curves(run, tmp_path / "seq.png")
    assert plotted["panels"] == ["final distance", "success rate", "return",
                                 "model validation loss"]
    assert Image.open(plotted["path"]).size[0] > 0


def test_evaluate_run_writes_the_eval_folder(run_dir):
    result = evaluate_run(run_dir, episodes=2)
    out = run_dir / "eval"
    assert result["video"] == str(out / "episode.gif") and (out / "episode.gif").exists()
    assert result["plot"] == str(out / "learning_curves.png")
    assert (out / "learning_curves.png").exists()
    saved = json.loads((out / "eval.json").read_text())
    for key in ("task", "policy_version", "median_final_distance_m", "success_rate",
                "success_threshold_m"):  # what `robot-app eval` prints
        assert saved[key] == result[key]
    assert len(saved["final_distances_m"]) == 2 and saved["video_info"]["frames"] == HORIZON + 1


def test_an_evaluation_on_other_starts_has_its_own_report_and_leaves_the_check_alone(
        run_dir, tmp_path, capsys):
    import shutil

    from robot_app.cli import main
    from robot_app.evaluation import eval_file_names

    run = tmp_path / run_dir.name
    shutil.copytree(run_dir, run)
    shutil.rmtree(run / "eval", ignore_errors=True)
    check = evaluate_run(run, episodes=2, video=False, plot=False)
    # `robot-app eval RUN --seed 3`: other starts, in eval/eval_seed3.json; the check of the
    # delivered policy on seed 0's starts (eval/eval.json, what `experiments seeds` reads) stays.
    code = main(["eval", str(run), "--episodes", "2", "--seed", "3", "--no-video", "--no-plot"])
    out = capsys.readouterr().out
    assert code == 0 and "the starts of seed 3" in out
    assert f"report: {run / 'eval' / 'eval_seed3.json'}" in out  # where it went
    other = json.loads((run / "eval" / "eval_seed3.json").read_text())
    assert other["seed"] == 3 and other["seeds"] == episode_seeds(3, 2) != check["seeds"]
    assert other["final_distances_m"] != check["final_distances_m"]  # other starts, other ends
    kept = json.loads((run / "eval" / "eval.json").read_text())
    assert kept["seed"] == 0 and kept["final_distances_m"] == check["final_distances_m"]
    assert eval_file_names(None, 0) == ("eval.json", "episode.gif")
    assert eval_file_names("mppi", 3) == ("eval_mppi_seed3.json", "episode_mppi_seed3.gif")
    with pytest.raises(SystemExit) as refused:  # argparse's usage error
        main(["eval", str(run), "--episodes", "1", "--seed", "-1"])
    assert refused.value.code == 2 and "--seed: must be >= 0, got '-1'" in capsys.readouterr().err


def test_a_folder_without_a_policy_checkpoint_says_what_to_do(run_dir, tmp_path):
    run = tmp_path / "untrained"
    run.mkdir()
    (run / "config.json").write_text((run_dir / "config.json").read_text())
    with pytest.raises(RunError, match=r"no policy checkpoint.*robot-app resume"):
        evaluate_policy_checkpoint(run)
    with pytest.raises(RunError, match="no policy checkpoint"):
        evaluate_run(run, episodes=1)
    with pytest.raises(RunError, match="config.json is missing"):
        evaluate_policy_checkpoint(tmp_path)
    # Its learning curves alone can still be had.
    (run / "metrics").mkdir()
    (run / "metrics" / "model.csv").write_text((run_dir / "metrics" / "model.csv").read_text())
    result = evaluate_run(run, episodes=0, video=False)
    assert result["policy_version"] is None and result["video"] is None
    assert Path(result["plot"]).exists() and (run / "eval" / "eval.json").exists()


class Payload:
    """Unpickling this creates a file: what a malicious checkpoint could do."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_checkpoints_with_pickled_objects_are_refused(run_dir, tmp_path):
    run = tmp_path / "evil"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text((run_dir / "config.json").read_text())
    marker = tmp_path / "code-ran"
    state = _policy_state(GaussianMLPPolicy())
    state["extra"] = Payload(marker)
    torch.save(state, run / "checkpoints" / "policy.pt")
    with pytest.raises(RunError, match="unreadable"):
        load_checkpoint(run / "checkpoints" / "policy.pt")
    with pytest.raises(RunError, match="unreadable"):
        evaluate_policy_checkpoint(run, episodes=1)
    assert not marker.exists()


def _fresh_python(code: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY",
                                                            "WAYLAND_DISPLAY")}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="EGL default is Linux only")
def test_rendering_works_in_a_fresh_interpreter_whatever_was_imported_first(tmp_path):
    # mujoco imported first, MUJOCO_GL unset, no display: GLFW would fail; the module
    # switches the renderer to EGL before making a context.
    done = _fresh_python(f"""
        import os, mujoco
        assert "MUJOCO_GL" not in os.environ
        from robot_app.evaluation import record_episode_video
        from robot_app.learning.policy import GaussianMLPPolicy
        assert os.environ["MUJOCO_GL"] == "egl"
        info = record_episode_video(GaussianMLPPolicy(), "reach", {str(tmp_path / 'a.gif')!r},
                                    width=32, height=24, mp4=False)
        print("frames", info.frames)
        """)
    assert done.returncode == 0, done.stderr
    assert f"frames {HORIZON + 1}" in done.stdout
    # robot_app.evaluation imported first: mujoco itself starts on EGL.
    done = _fresh_python("""
        import os
        import robot_app.evaluation
        from mujoco.rendering.classic import gl_context
        print(os.environ["MUJOCO_GL"], gl_context.GLContext.__module__)
        """)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["egl", "mujoco.egl"]


@pytest.fixture(scope="module")
def planner_run(run_dir, tmp_path_factory) -> Path:
    """run_dir's folder with a model checkpoint as the model worker writes one: an ensemble
    fitted for a few epochs to real MuJoCo transitions of random torques on reach."""
    import shutil

    from robot_app.env import PR2Env
    from robot_app.learning.buffer import TransitionBuffer
    from robot_app.learning.dynamics import DynamicsConfig, EnsembleTrainer

    run = tmp_path_factory.mktemp("planner") / run_dir.name
    shutil.copytree(run_dir, run)
    env, rng = PR2Env(TASK, pacing="fast", reset_mode="teleport"), np.random.default_rng(0)
    buffer = TransitionBuffer(1000, seed=0)
    try:
        for seed in range(4):
            obs, _ = env.reset(seed=seed)
            rows = []
            for _ in range(HORIZON):
                a = rng.uniform(-0.5, 0.5, 7)
                nxt, *_ = env.step(a * TASK.torque_limits)
                rows.append((obs, a, nxt))
                obs = nxt
            buffer.add(*(np.array(c) for c in zip(*rows)))
    finally:
        env.close()
    trainer = EnsembleTrainer(DynamicsConfig(ensemble_size=2, hidden_sizes=(32, 32), seed=0))
    trainer.set_data(buffer)
    for _ in range(5):
        trainer.fit_one_epoch()
    save_checkpoint(run / "checkpoints" / "model.pt", {
        "trainer": trainer.state_dict(), "version": 1,
        "obs_stats": torch.stack([torch.zeros(23), torch.ones(23)]).double()})
    return run


def test_the_planner_acts_on_the_runs_ensemble_and_reports_its_time_per_period(planner_run,
                                                                              report):
    planned = evaluate_policy_checkpoint(planner_run, episodes=3, seed=0, planner="mppi")
    assert planned.planner == "mppi" and planned.seeds == report.seeds
    assert planned.steps == [HORIZON] * 3
    assert all(math.isfinite(d) for d in planned.final_distances_m)
    # The same policy and reset seeds: the planner's offsets changed what the arm did.
    assert planned.final_distances_m != report.final_distances_m
    assert 0 < planned.plan_ms["p50"] <= planned.plan_ms["p95"] <= planned.plan_ms["max"]
    alone = evaluate_policy_checkpoint(planner_run, episodes=3, seed=0)
    assert alone.planner == "" and alone.final_distances_m == report.final_distances_m
    video = record_episode_video(planner_run, None, planner_run / "eval" / "planned.gif",
                                 width=32, height=24, mp4=False, planner="mppi")
    assert video.frames == HORIZON + 1
    assert video.final_distance_m == planned.final_distances_m[0]


def test_the_planner_needs_the_runs_model_and_a_known_name(run_dir):
    with pytest.raises(RunError, match="no checkpoints/model.pt, the ensemble the planner "
                                       "plans on: an async run saves it"):
        evaluate_policy_checkpoint(run_dir, episodes=1, planner="mppi")
    with pytest.raises(ValueError, match="unknown planner 'cem': use one of mppi"):
        evaluate_run(run_dir, episodes=1, video=False, plot=False, planner="cem")


def test_robot_app_eval_with_the_planner_says_so_and_refuses_a_run_without_a_model(
        planner_run, run_dir, capsys):
    from robot_app.cli import main

    code = main(["eval", str(planner_run), "--episodes", "1", "--planner", "mppi",
                 "--no-video", "--no-plot"])
    out = capsys.readouterr().out
    assert code == 0 and "through the mppi planner on the run's last ensemble" in out
    assert "ms per control period" in out
    code = main(["eval", str(run_dir), "--episodes", "1", "--planner", "mppi", "--no-video",
                 "--no-plot"])
    captured = capsys.readouterr()
    assert code == 2 and "has no checkpoints/model.pt" in captured.err


def test_a_planner_evaluation_has_its_own_report_and_leaves_the_plain_check_alone(planner_run,
                                                                                  tmp_path):
    import shutil

    run = tmp_path / planner_run.name
    shutil.copytree(planner_run, run)
    shutil.rmtree(run / "eval", ignore_errors=True)
    # The plain check of the delivered policy (eval/eval.json) is what `experiments seeds`
    # counts and the panel's video is eval/episode.gif: a planner evaluation must not replace
    # either.
    plain = evaluate_run(run, episodes=2, video=False, plot=False)
    planned = evaluate_run(run, episodes=2, video=True, plot=False, planner="mppi")
    eval_dir = run / "eval"
    assert Path(plain["report"]) == eval_dir / "eval.json"
    assert Path(planned["report"]) == eval_dir / "eval_mppi.json"
    assert Path(planned["video"]) == eval_dir / "episode_mppi.gif"
    assert Path(planned["video"]).exists() and not (eval_dir / "episode.gif").exists()
    kept = json.loads((eval_dir / "eval.json").read_text())
    assert kept["planner"] == "" and kept["final_distances_m"] == plain["final_distances_m"]
    assert json.loads((eval_dir / "eval_mppi.json").read_text())["planner"] == "mppi"


@pytest.mark.parametrize("script, expect", [
    ("bench_planner.py", ["policy+mppi", "planning per period"]),
    ("diag_policy_end.py", ["members", "last actions"]),
])
def test_the_planner_benchmark_and_the_end_diagnostic_run_on_a_real_run_folder(
        planner_run, tmp_path, script, expect):
    out = tmp_path / "out.json"
    done = subprocess.run([sys.executable, str(REPO / "benchmarks" / script), str(planner_run),
                           "--episodes", "1", "--json", str(out)], capture_output=True,
                          text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stdout + done.stderr
    assert all(text in done.stdout for text in expect), done.stdout
    result = json.loads(out.read_text())[0]
    assert result["run"] == str(planner_run)
    if script == "bench_planner.py":
        assert {"policy", "policy+mppi", "plan_ms"} <= set(result)
        assert len(result["policy+mppi"]["final_distances_m"]) == 1
    else:
        assert len(result["episodes"][0]["members_final_mm"]) == 2  # the fixture's 2 members
        gap = np.asarray(result["episodes"][0]["member_arm_gap_mm"]["0"])  # (steps, members)
        assert gap.shape == (HORIZON, 2) and (gap >= 0).all()
        assert "started at step 0" in done.stdout and "step 30:" in done.stdout


def test_the_end_diagnostic_starts_the_members_from_the_arm_s_state_at_later_steps(planner_run,
                                                                                 tmp_path):
    out = tmp_path / "out.json"
    done = subprocess.run([sys.executable, str(REPO / "benchmarks" / "diag_policy_end.py"),
                           str(planner_run), "--episodes", "1", "--gap-from", "0", "10",
                           "--json", str(out)], capture_output=True, text=True, timeout=300,
                          cwd=REPO)
    assert done.returncode == 0, done.stdout + done.stderr
    gaps = json.loads(out.read_text())[0]["episodes"][0]["member_arm_gap_mm"]
    assert np.shape(gaps["0"]) == (HORIZON, 2) and np.shape(gaps["10"]) == (HORIZON - 10, 2)
    # from step 10 of a 30-step episode: the gap 5, 10 and 20 steps later, not 30
    assert "started at step 10" in done.stdout and "step 15:" in done.stdout
    assert "step 40:" not in done.stdout.split("started at step 10")[1]  # past the horizon


def test_the_end_diagnostic_can_take_the_members_points_from_forward_kinematics(planner_run):
    """diag_policy_end.py --fk-points: after each imagined step the 9 point coordinates are the
    Pinocchio forward kinematics of the member's predicted joint angles, not its own points."""
    import importlib.util

    from robot_app.env import PR2Env
    from robot_app.evaluation.run_policy import load_policy
    from robot_app.kinematics import ArmKinematics, target_points
    from robot_app.learning.planner import run_ensemble
    from robot_app.types import POINTS_SLICE

    spec = importlib.util.spec_from_file_location("diag_policy_end",
                                                  REPO / "benchmarks" / "diag_policy_end.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    policy, _ = load_policy(planner_run)
    ensemble, kinematics = run_ensemble(planner_run), ArmKinematics.from_task(TASK)
    target = target_points(TASK).reshape(-1)
    env = PR2Env(TASK, pacing="fast", reset_mode="teleport")
    try:
        obs0, _ = env.reset(seed=0)  # a real start state (rad, rad/s, m)
    finally:
        env.close()
    with torch.no_grad():  # one step by hand: the members' prediction, then FK of its joints
        obs = torch.as_tensor(obs0, dtype=torch.float32).expand(2, -1).clone()
        action = torch.as_tensor(np.clip(policy.act(obs.double().numpy(), deterministic=True),
                                         -1, 1), dtype=torch.float32)
        predicted = ensemble.predict(obs, action, torch.arange(2)).double().numpy()
    own = np.linalg.norm(predicted[:, POINTS_SLICE] - target, axis=1) * 1e3
    from_fk = np.linalg.norm(kinematics.fk_points(predicted[:, :7]) - target, axis=1) * 1e3
    assert not np.allclose(own, from_fk, atol=0.1)  # the two differ, so the check can fail
    assert diag.imagined_final_mm(policy, ensemble, obs0, 1, target) == pytest.approx(
        own.tolist(), abs=1e-3)
    assert diag.imagined_final_mm(policy, ensemble, obs0, 1, target, kinematics) == \
        pytest.approx(from_fk.tolist(), abs=1e-3)


def test_the_model_weighting_diagnostic_refits_on_a_run_s_journal_for_each_scale(planner_run,
                                                                               tmp_path):
    """diag_model_weighting.py: for each scale a fresh ensemble on the first 80 % of the run's
    journaled trajectories, its error on the rest, and the members' closed loop."""
    import shutil

    from robot_app.env import PR2Env
    from robot_app.learning.servers import Trajectory, TrajectoryJournal

    run = tmp_path / planner_run.name
    shutil.copytree(planner_run, run)
    journal, rng = TrajectoryJournal(run / "data"), np.random.default_rng(1)
    env = PR2Env(TASK, pacing="fast", reset_mode="teleport")
    try:
        for seq in range(5):  # 5 real episodes of random torques: 4 to fit, 1 held out
            obs, _ = env.reset(seed=seq)
            rows = []
            for _ in range(HORIZON):
                action = rng.uniform(-0.5, 0.5, 7)
                nxt, reward, *_ = env.step(action * TASK.torque_limits)
                rows.append((obs, action, nxt, reward))
                obs = nxt
            o, a, n, r = (np.array(c) for c in zip(*rows))
            journal.append(Trajectory(obs=o, actions=a, next_obs=n, rewards=r,
                                      final_distance_m=0.1, success=False, robot_time_s=3.0,
                                      policy_version=0, member=-1, worker=0, seq=seq,
                                      wall_start=float(seq), wall_end=seq + 0.5))
    finally:
        env.close()
    out = tmp_path / "weighting.json"
    done = subprocess.run([sys.executable, str(REPO / "benchmarks" / "diag_model_weighting.py"),
                           str(run), "--scales", "none", "0.002", "--points-from-joints",
                           "--epochs", "2", "--episodes", "1", "--json", str(out)],
                          capture_output=True,
                          text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "uniform (2 epochs)" in done.stdout and "scale 2 mm (2 epochs)" in done.stdout
    assert "uniform, FK points (2 epochs)" in done.stdout
    result = json.loads(out.read_text())[0]
    assert [(fit["scale_m"], fit["points_from_joints"]) for fit in result["fits"]] == [
        (None, False), (None, True), (0.002, False), (0.002, True)]
    for fit in result["fits"]:
        assert fit["epochs"] == 2
        assert fit["free"]["transitions"] == HORIZON  # the held-out episode; reach never touches
        assert len(fit["members_final_mm"]) == 5  # the product's ensemble of 5, one episode
    assert len(result["arm_final_mm"]) == 1
    bad = subprocess.run([sys.executable, str(REPO / "benchmarks" / "diag_model_weighting.py"),
                          str(run), "--scales", "-1"], capture_output=True, text=True,
                         timeout=120, cwd=REPO)
    assert bad.returncode == 2 and "positive scale" in bad.stderr


def _end_diagnostic():
    import importlib.util

    spec = importlib.util.spec_from_file_location("diag_policy_end",
                                                  REPO / "benchmarks" / "diag_policy_end.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    return diag


def test_the_end_diagnostic_s_approach_is_the_first_point_s_end_height_and_its_offset_at_arrival():
    diag = _end_diagnostic()
    target = np.array([0.6, 0.25, 0.70])
    # three steps of the first point (m, base frame) on the arm, and for two members
    arm = target + np.array([[0.010, 0.0, 0.10], [0.003, 0.004, 0.04], [0.0, 0.002, 0.01]])
    members = np.stack([arm, target + np.array([[0.0, 0.0, 0.2]] * 3)], axis=1)  # (3, 2, 3)
    on_arm = diag.tip_approach(arm, target, 0.045)
    assert on_arm["end_height_mm"] == pytest.approx(10.0)
    assert on_arm["lateral_at_approach_mm"] == pytest.approx(5.0)  # at step 2, 40 mm up
    assert on_arm["approach_step"] == 2
    both = diag.tip_approach(members, target, 0.045)
    assert both["end_height_mm"] == pytest.approx([10.0, 200.0])
    assert both["lateral_at_approach_mm"] == pytest.approx([5.0, 0.0])  # never low: last step
    assert both["approach_step"] == [2, 3]
    rows = [{"succeeded": True, "approach": {"arm": on_arm, "members": both}}]
    (line,) = diag.approach_summary(rows)
    assert line.startswith("  succeeded: 1 episodes") and "ends 10.0 mm above" in line


def test_the_end_diagnostic_reports_the_approach_per_outcome_on_a_real_run(planner_run, tmp_path,
                                                                         capsys):
    diag = _end_diagnostic()  # in-process: the script's main(), without a second interpreter
    out = tmp_path / "out.json"
    assert diag.main([str(planner_run), "--episodes", "1", "--approach-height", "1000",
                      "--json", str(out)]) == 0
    (episode,) = json.loads(out.read_text())[0]["episodes"]
    # 1 m above the target: the first point qualifies at its first step
    assert episode["approach"]["arm"]["approach_step"] == 1
    assert np.shape(episode["approach"]["members"]["end_height_mm"]) == (2,)
    assert episode["succeeded"] == (episode["arm_final_mm"] < TASK.success_threshold_m * 1e3)
    assert "approach at 1000 mm above its target" in capsys.readouterr().out
    with pytest.raises(SystemExit) as refused:
        diag.main([str(planner_run), "--approach-height", "0"])
    assert refused.value.code == 2
    assert "--approach-height must be a positive" in capsys.readouterr().err


def test_the_start_offset_diagnostic_bins_each_check_episode_by_its_start(tmp_path, capsys):
    """diag_start_offsets.py: each episode of a `robot-app eval --json` report goes to the bin of
    its start's offset from the hole's axis, measured on the start the evaluation's own
    (physical) reset reaches; two reports of one task pool their episodes."""
    import importlib.util

    from robot_app.env import PR2Env
    from robot_app.kinematics import target_points
    from robot_app.types import POINTS_SLICE

    spec = importlib.util.spec_from_file_location(
        "diag_start_offsets", REPO / "benchmarks" / "diag_start_offsets.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    task = load_task("shape_matching")
    seeds = episode_seeds(0, 6)  # `robot-app eval`'s first six reset seeds
    successes = [True, False, True, True, False, True]
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    first.write_text(json.dumps({"task": "shape_matching", "seeds": seeds,
                                 "successes": successes}))
    second.write_text(json.dumps({"task": "shape_matching", "seeds": seeds[:2],
                                  "successes": [True, True]}))
    out = tmp_path / "offsets.json"
    assert diag.main([str(first), str(second), "--bins-mm", "5", "10", "--json", str(out)]) == 0
    result = json.loads(out.read_text())

    env = PR2Env(task, pacing="fast")  # physical resets, as the evaluation's arm does them
    try:
        tip_xy = [env.reset(seed=s)[0][POINTS_SLICE][:2] for s in seeds]
    finally:
        env.close()
    offsets = 1000 * np.linalg.norm(np.array(tip_xy) - target_points(task)[0, :2], axis=1)
    expected = np.searchsorted([5.0, 10.0], offsets, side="right")
    assert len(set(expected.tolist())) > 1  # the six starts span bins, so the binning can fail
    near_edge = np.min(np.abs(offsets[:, None] - np.array([5.0, 10.0])))
    assert near_edge > 0.5  # none within 0.5 mm of an edge: the teleport start may differ a bit
    rows = result["files"][0]["bins"]
    assert [r["episodes"] for r in rows] == [int((expected == i).sum()) for i in range(3)]
    assert [r["successes"] for r in rows] == [
        int(np.asarray(successes)[expected == i].sum()) for i in range(3)]
    pooled = result["tasks"]["shape_matching"]
    assert sum(r["episodes"] for r in pooled["bins"]) == 8 and pooled["distinct_starts"] == 6
    assert sum(r["successes"] for r in pooled["bins"]) == 6
    assert "shape_matching, all 8 episodes" in capsys.readouterr().out

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"task": "shape_matching", "seeds": [1, 2], "successes": [True]}))
    assert diag.main([str(bad)]) == 2
    assert "'seeds' and 'successes' of one length" in capsys.readouterr().err
    assert diag.main([str(first), "--bins-mm", "10", "5"]) == 2
    assert "positive and increasing" in capsys.readouterr().err
    gone = tmp_path / "gone.json"  # a run's task file that is no longer there
    gone.write_text(json.dumps({"task": str(tmp_path / "moved.toml"), "seeds": [1],
                                "successes": [True]}))
    assert diag.main([str(gone)]) == 2
    assert "moved.toml" in capsys.readouterr().err
