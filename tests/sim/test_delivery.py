"""The policy a run delivers is the exact one whose evaluation passed (checkpoints/success.pt),
else the best evaluated (best.pt); status.json names it; eval and resume use it; robot time
counts the physical resets, which are the default on MuJoCo."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robot_app.control import reset_move
from robot_app.evaluation import evaluate_run
from robot_app.learning.checkpoints import POLICY_CHECKPOINT, load_policy, save_policy
from robot_app.learning.delivery import (BEST_CHECKPOINT, SUCCESS_CHECKPOINT, DeliveredPolicy,
                                         delivered_policy_path)
from robot_app.learning.eval_worker import EVAL_SEED_OFFSET, evaluation_seeds
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.runtime import LocalRuntime
from robot_app.learning.workers import AsyncConfig, restart_point
from robot_app.runs import read_json, read_metrics, write_run_config
from robot_app.types import N_JOINTS, OBS_DIM

ROOT = Path(__file__).resolve().parents[2]


def _evaluation(rate: float, distance: float, version: int) -> dict:
    return {"policy_version": version, "robot_time_s": 3.0 * version, "trajectories": version,
            "env_steps": 30 * version, "success_rate": rate, "final_distance_m": distance,
            "return": -1.0, "episodes": 20, "saved": ""}


def _params(seed: int) -> tuple[GaussianMLPPolicy, np.ndarray]:
    policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
    theta = np.random.default_rng(seed).normal(size=policy.get_flat_params().shape)
    policy.set_flat_params(theta)
    return policy, theta + 0.5  # deployed differs from theta (MB-MPO's adaptation)


def test_the_first_pass_is_kept_as_success_and_the_best_as_best(tmp_path):
    keeper = DeliveredPolicy(tmp_path, success_rate=0.9, task="reach")
    offers = [(0.40, 0.08, 1), (0.85, 0.03, 2), (0.90, 0.02, 3), (1.00, 0.01, 4),
              (0.95, 0.01, 5), (1.00, 0.02, 6)]
    saved_by_version, deployed_by_version = {}, {}
    for rate, distance, version in offers:
        policy, deployed = _params(version)
        deployed_by_version[version] = deployed
        saved_by_version[version] = keeper.offer(policy, deployed, version=version, steps=version,
                                                 evaluation=_evaluation(rate, distance, version))
    assert saved_by_version == {1: (BEST_CHECKPOINT,), 2: (BEST_CHECKPOINT,),
                                3: (SUCCESS_CHECKPOINT, BEST_CHECKPOINT), 4: (BEST_CHECKPOINT,),
                                5: (), 6: ()}  # 6: same rate as 4, farther: not better
    _, passed = load_policy(tmp_path / SUCCESS_CHECKPOINT)
    assert passed["version"] == 3 and passed["evaluation"]["success_rate"] == 0.9
    np.testing.assert_array_equal(passed["deployed_theta"], deployed_by_version[3])  # exact
    _, best = load_policy(tmp_path / BEST_CHECKPOINT)
    assert best["version"] == 4
    np.testing.assert_array_equal(best["deployed_theta"], deployed_by_version[4])

    again = DeliveredPolicy(tmp_path, success_rate=0.9, task="reach")  # a resumed run
    policy, deployed = _params(7)
    assert again.offer(policy, deployed, version=7, steps=7,
                       evaluation=_evaluation(0.95, 0.005, 7)) == ()  # not better than 4
    assert load_policy(tmp_path / SUCCESS_CHECKPOINT)[1]["version"] == 3  # never replaced


def test_success_pt_waits_for_the_margin_not_just_the_threshold(tmp_path):
    keeper = DeliveredPolicy(tmp_path, success_rate=0.9, task="reach")
    policy, deployed = _params(1)
    just_under = {**_evaluation(1.0, 0.029, 1), "pass_rate": 0.0}  # all below 30 mm, none 24
    assert keeper.offer(policy, deployed, version=1, steps=1, evaluation=just_under) == (
        BEST_CHECKPOINT,)
    assert not (tmp_path / SUCCESS_CHECKPOINT).exists()
    policy, deployed = _params(2)
    clear = {**_evaluation(1.0, 0.020, 2), "pass_rate": 0.95}
    assert keeper.offer(policy, deployed, version=2, steps=2, evaluation=clear) == (
        SUCCESS_CHECKPOINT, BEST_CHECKPOINT)
    assert load_policy(tmp_path / SUCCESS_CHECKPOINT)[1]["evaluation"]["pass_rate"] == 0.95


def test_delivered_path_order_and_resume_restarts_from_the_passing_parameters(tmp_path):
    checkpoints = tmp_path / "checkpoints"
    assert delivered_policy_path(tmp_path) == checkpoints / POLICY_CHECKPOINT
    assert restart_point(tmp_path) is None
    last, last_deployed = _params(9)
    save_policy(checkpoints / POLICY_CHECKPOINT, last, last_deployed, version=9, steps=9,
                task="reach")
    keeper = DeliveredPolicy(checkpoints, success_rate=0.9, task="reach")
    weak, weak_deployed = _params(2)
    keeper.offer(weak, weak_deployed, version=2, steps=2, evaluation=_evaluation(0.5, 0.1, 2))
    assert delivered_policy_path(tmp_path) == checkpoints / BEST_CHECKPOINT
    assert restart_point(tmp_path)["version"] == 9  # no pass: the last policy goes on
    good, good_deployed = _params(5)
    keeper.offer(good, good_deployed, version=5, steps=5, evaluation=_evaluation(0.95, 0.01, 5))
    assert delivered_policy_path(tmp_path) == checkpoints / SUCCESS_CHECKPOINT
    restart = restart_point(tmp_path)
    np.testing.assert_array_equal(restart["theta"], good.get_flat_params())
    np.testing.assert_array_equal(restart["deployed_theta"], good_deployed)
    assert (restart["version"], restart["steps"]) == (9, 9)  # versions keep increasing


def test_evaluation_seeds_never_meet_training_seeds():
    seeds = evaluation_seeds(np.random.default_rng(0), 1000)
    assert len(set(seeds)) == 1000 and min(seeds) >= EVAL_SEED_OFFSET  # training: < 2**31
    assert max(seeds) < 2**32


@pytest.fixture(scope="module")
def passing_run(tmp_path_factory):
    """A short fast-paced async run on a reach variant whose threshold (5 m) every episode meets,
    so the first evaluation passes; physical resets (the default)."""
    folder = tmp_path_factory.mktemp("delivery")
    text = (ROOT / "tasks" / "reach.toml").read_text()
    task = folder / "reach_anywhere.toml"
    task.write_text(text.replace('name = "reach"', 'name = "reach_anywhere"')
                    .replace("success_threshold_m = 0.03", "success_threshold_m = 5.0"))
    run_dir = folder / "run"
    # The budget is far beyond what the first evaluation needs on any CPU: the run must end
    # by its success, however slow the learning side is beside the arm. 21 confirmation
    # episodes: the fewest that differ from the first set's 20 (the smallest set allowed),
    # since the evaluation's episodes take most of the fixture's time (30 once cost 40-57 s).
    config = AsyncConfig(task=str(task), pacing="fast", robot_time_budget_s=1e5,
                         eval_interval_s=0.1, confirm_episodes=21)
    run_dir.mkdir()
    write_run_config(run_dir, "async", config)  # as make_run does (eval reads it)
    progress = LocalRuntime(config, run_dir, tensorboard=False).run()
    return config, run_dir, progress


def test_a_passing_run_delivers_the_evaluated_parameters_and_status_names_them(passing_run):
    config, run_dir, progress = passing_run
    assert (config.eval_episodes, config.success_rate, config.reset) == (20, 0.9, "physical")
    assert progress.state == "completed" and progress.limit == "success", progress.reason
    status = read_json(run_dir / "status.json")
    assert status["delivered_policy"] == "checkpoints/success.pt"
    evals = read_metrics(run_dir, "eval")
    passed = [row for row in evals if "success.pt" in str(row["saved"])]
    # 20 episodes that passed, and the confirm_episodes = 21 fresh ones that confirmed them
    # (confirm_evaluation; by default as many as the first set)
    assert len(passed) == 1 and int(passed[0]["episodes"]) == 41
    _, info = load_policy(run_dir / "checkpoints" / SUCCESS_CHECKPOINT)
    assert info["version"] == int(passed[0]["policy_version"]) == status["delivered_policy_version"]
    assert info["evaluation"]["success_rate"] == status["delivered_success_rate"] == 1.0
    assert status["success_robot_time_s"] == status["delivered_robot_time_s"]

    report = evaluate_run(run_dir, episodes=2, video=False, plot=False)  # eval's default
    assert report["checkpoint"].endswith("success.pt")
    assert report["policy_version"] == info["version"]


def test_eval_checkpoint_evaluates_the_named_file_and_refuses_a_path(passing_run, capsys):
    from robot_app.cli import main

    _, run_dir, _ = passing_run
    last = load_policy(run_dir / "checkpoints" / POLICY_CHECKPOINT)[1]["version"]
    code = main(["eval", str(run_dir), "--checkpoint", "policy.pt", "--episodes", "1",
                 "--no-video", "--no-plot", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert '"checkpoint": "' in out and out.count("policy.pt") >= 1 and "success.pt" not in out
    assert f'"policy_version": {last},' in out
    for bad, says in (("../status.json", "is not a file name"), ("nope.pt", "has no checkpoint")):
        code = main(["eval", str(run_dir), "--checkpoint", bad, "--episodes", "1",
                     "--no-video", "--no-plot"])
        err = capsys.readouterr().err
        assert code == 2 and says in err, err


def test_robot_time_counts_the_physical_resets_separately(passing_run):
    config, run_dir, _ = passing_run
    status = read_json(run_dir / "status.json")
    rows = read_metrics(run_dir, "data")
    resets = [float(r["reset_robot_time_s"]) for r in rows]
    assert all(r > 0 for r in resets)  # each episode starts with a move that takes time
    steps = sum(int(r["steps"]) for r in rows)
    assert status["reset_robot_time_s"] == pytest.approx(sum(resets))
    assert status["robot_time_s"] == pytest.approx(steps * 0.1 + sum(resets))
    # how each reset ended, per trajectory, and the counts status.json gives the operator
    outcomes = [r["reset_outcome"] for r in rows]
    assert set(outcomes) <= {reset_move.REACHED, reset_move.DETOURED, *reset_move.AWAY_FROM_START}
    assert outcomes.count(reset_move.REACHED) >= len(rows) - 1  # reach: nothing in the way
    assert status["resets_detoured"] == outcomes.count(reset_move.DETOURED)
    assert status["resets_away_from_start"] == sum(o in reset_move.AWAY_FROM_START
                                                   for o in outcomes)


def test_cli_reset_teleport_is_refused_on_the_can_arm(tmp_path, capsys):
    from robot_app.cli import main

    code = main(["run", "reach", "--backend", "can", "--calibration", "sim", "--reset",
                 "teleport", "--runs-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "cannot teleport" in err and not any(tmp_path.iterdir())


@pytest.mark.parametrize("margin", ["1.0", "-0.1", "nan"])
def test_cli_pass_margin_outside_0_to_1_is_refused_naming_the_option(tmp_path, capsys, margin):
    from robot_app.cli import main

    code = main(["run", "reach", "--pass-margin", margin, "--runs-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "pass_margin" in err and not any(tmp_path.iterdir())


@pytest.mark.parametrize("rate", ["0.8", "1.5", "nan"])
def test_cli_pass_rate_below_90_percent_or_above_1_is_refused_naming_the_option(tmp_path, capsys,
                                                                                rate):
    from robot_app.cli import main

    code = main(["run", "reach", "--pass-rate", rate, "--runs-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "pass_rate" in err and not any(tmp_path.iterdir())


@pytest.mark.parametrize("mode", ["async", "sequential"])
def test_the_runs_criterion_is_the_tasks_pass_rate_unless_the_cli_asks_for_another(mode):
    from robot_app.cli.learn import run_request
    from robot_app.cli.parser import build_parser
    from robot_app.learning.launch import _async_config, _sequential_config

    config_of = _async_config if mode == "async" else _sequential_config

    def config(*argv):
        request = run_request(build_parser().parse_args(["run", *argv, "--mode", mode]))
        return config_of(request, argv[0])

    def rate(*argv):
        return config(*argv).success_rate

    assert rate("reach") == 0.9  # the default: the task file says nothing
    assert rate("shape_matching") == 0.95  # tasks/shape_matching.toml's pass_rate
    lego = config("lego_stacking")  # 24 of 25, then 96 of 100, since docs/results.md 0.28
    assert (lego.success_rate, lego.eval_episodes, lego.confirm_episodes) == (0.96, 25, 100)
    plain = config("reach")
    assert (plain.eval_episodes, plain.confirm_episodes) == (20, None)  # the learner's
    assert rate("lego_stacking", "--pass-rate", "0.9") == 0.9  # its ablation
    assert rate("reach", "--pass-rate", "0.95") == 0.95
    assert rate("shape_matching", "--pass-rate", "1.0") == 1.0


def test_eval_in_run_starts_replays_the_passing_evaluation_exactly(passing_run, capsys):
    from robot_app.cli import main

    _, run_dir, _ = passing_run
    recorded = load_policy(run_dir / "checkpoints" / SUCCESS_CHECKPOINT)[1]["evaluation"]
    seeds = recorded["reset_seeds"]  # the 20 that passed, then the 21 that confirmed them
    assert len(seeds) == len(set(seeds)) == recorded["episodes"] == 41
    assert min(seeds) >= EVAL_SEED_OFFSET  # none of training's starts

    code = main(["eval", str(run_dir), "--in-run-starts", "--no-video", "--no-plot", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    report = read_json(run_dir / "eval" / "eval_inrun.json")  # the plain check is left alone
    assert report["seeds"] == seeds and report["episodes"] == 41
    # Deterministic episodes of the same parameters from the same starts: the same distances,
    # so the same median to the last bit, and the same success rate.
    assert report["median_final_distance_m"] == recorded["final_distance_m"]
    assert report["success_rate"] == recorded["success_rate"]
    assert report["in_run"]["policy_version"] == recorded["policy_version"]
    assert "reset_seeds" not in report["in_run"]

    assert main(["eval", str(run_dir), "--in-run-starts", "--no-video", "--no-plot"]) == 0
    out = capsys.readouterr().out
    assert "the 41 starts of the in-run evaluation" in out and "replayed: 41 of 41" in out
    assert "in-run:   100.0% below the threshold, median final distance" in out
    assert "differs" not in out


def test_eval_in_run_starts_refuses_what_it_cannot_replay(passing_run, capsys):
    from robot_app.cli import main

    _, run_dir, _ = passing_run
    folder = run_dir / "checkpoints"
    policy, info = load_policy(folder / SUCCESS_CHECKPOINT)
    older = {k: v for k, v in info["evaluation"].items() if k != "reset_seeds"}
    save_policy(folder / "older.pt", policy, info["deployed_theta"], version=info["version"],
                steps=info["steps"], task=info["task"], evaluation=older)
    try:
        for extra, says in ((["--episodes", "5"], "leave out --episodes and --seed"),
                            (["--seed", "3"], "leave out --episodes and --seed"),
                            (["--checkpoint", "policy.pt"],
                             "policy.pt was not saved for an in-run evaluation"),
                            (["--checkpoint", "older.pt"],
                             "older.pt was saved before in-run evaluations kept their reset")):
            code = main(["eval", str(run_dir), "--in-run-starts", "--no-video", "--no-plot",
                         *extra])
            err = capsys.readouterr().err
            assert code == 2 and says in err, err
    finally:
        (folder / "older.pt").unlink()


def test_a_resumed_evaluator_draws_starts_the_earlier_sessions_did_not(tmp_path):
    from robot_app.learning.eval_worker import evaluation_stream

    first = evaluation_seeds(evaluation_stream(3, tmp_path, resume=False), 20)
    # a first session's stream is the one every run has drawn from: replays of older runs hold
    assert first == evaluation_seeds(np.random.default_rng([3, 2000]), 20)
    (tmp_path / "metrics").mkdir()
    (tmp_path / "metrics" / "eval.csv").write_text("policy_version,success_rate\n1,0.5\n2,0.6\n")
    assert evaluation_seeds(evaluation_stream(3, tmp_path, resume=False), 20) == first
    stream = evaluation_stream(3, tmp_path, resume=True)  # after the 2 evaluations recorded
    resumed = evaluation_seeds(stream, 20)
    assert resumed == evaluation_seeds(np.random.default_rng([3, 2000, 2]), 20)
    earlier = set(evaluation_seeds(np.random.default_rng([3, 2000]), 2 * 20))
    assert not earlier & set(resumed)
    # a resume with nothing recorded yet (stopped before its first evaluation) starts as new
    (tmp_path / "metrics" / "eval.csv").write_text("policy_version,success_rate\n")
    assert evaluation_seeds(evaluation_stream(3, tmp_path, resume=True), 20) == first
