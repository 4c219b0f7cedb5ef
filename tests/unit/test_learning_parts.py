"""The learner's shared parts: the improver registry, the typed payloads over the parameter
servers' fixed layouts, the telemetry records, the policy checkpoint and the pure steps."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from robot_app.errors import ConfigError
from robot_app.learning.algorithms import ALGORITHMS
from robot_app.learning.async_config import AsyncConfig
from robot_app.learning.checkpoints import load_policy, save_policy
from robot_app.learning.dynamics import DynamicsConfig
from robot_app.learning.gym_learner import GymConfig
from robot_app.learning.improvers import IMPROVERS, MBMPO, METRPO, make_improver
from robot_app.learning.payloads import ModelPayload, PolicyPayload, polyak_average
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.sequential import SequentialConfig
from robot_app.learning.servers import ParamLayout, SharedParamServer, Trajectory
from robot_app.learning.steps import StartStates, deploy, member_params, sample_starts
from robot_app.learning.telemetry import (PASS_MARGIN, STREAMS, DataRecord, EvalRecord,
                                          ModelRecord, PolicyRecord, confirm_evaluation,
                                          evaluation_passes, pass_distance)
from robot_app.runs import MetricsWriter, RunError, read_metrics, save_checkpoint

SMALL = {"dynamics": DynamicsConfig(ensemble_size=3, hidden_sizes=(8, 8)), "start_states": 4}


# --- the registry -------------------------------------------------------------------------------


def test_the_registry_names_every_algorithm_once_and_says_which_adapts():
    assert tuple(IMPROVERS) == ALGORITHMS
    assert {name: cls.adapts for name, (_, cls) in IMPROVERS.items()} == {
        "mbmpo": True, "metrpo": False, "meppo": False}


def test_make_improver_applies_the_horizon_and_overrides_and_refuses_unknown_ones():
    improver = make_improver("mbmpo", 30, seed=7, max_kl=0.02)
    assert isinstance(improver, MBMPO)
    assert (improver.config.horizon, improver.config.seed, improver.config.max_kl) == (30, 7, 0.02)
    assert isinstance(make_improver("metrpo", 12), METRPO)
    with pytest.raises(ConfigError, match="meppo has no option max_kl"):
        make_improver("meppo", 30, max_kl=0.01)
    with pytest.raises(ConfigError, match="unknown algorithm 'sac': use one of mbmpo, metrpo, meppo"):
        make_improver("sac", 30)


@pytest.mark.parametrize("config", [SequentialConfig, AsyncConfig, GymConfig])
def test_every_config_takes_exactly_the_registered_names(config):
    for name in ALGORITHMS:
        assert config(algo=name).algo == name
    with pytest.raises(ValidationError, match="'mbmpo', 'metrpo' or 'meppo'"):
        config(algo="sac")


# --- payloads -------------------------------------------------------------------------------------


def test_a_model_payload_crosses_the_shared_server_by_name(tmp_path):
    config = AsyncConfig(**SMALL)
    server = SharedParamServer(mp.get_context("spawn"),
                               ParamLayout.of(ModelPayload.template(config)), tmp_path / "m.bin")
    template = ModelPayload.from_params(ModelPayload.template(config))
    sent = ModelPayload(ensemble={k: np.full_like(v, 0.5) for k, v in template.ensemble.items()},
                        start_obs=np.arange(4 * 23, dtype=np.float32).reshape(4, 23),
                        obs_mean=np.full(23, 2.0), obs_std=np.full(23, 3.0), transitions=90)
    server.push(1, sent.to_params())
    got = ModelPayload.from_params(server.pull()[1])
    assert got.transitions == 90 and set(got.ensemble) == set(template.ensemble)
    np.testing.assert_array_equal(got.start_obs, sent.start_obs)
    np.testing.assert_array_equal(got.obs_std, sent.obs_std)
    assert all(np.all(v == 0.5) for v in got.ensemble.values())


def test_the_policy_layout_carries_adaptations_only_for_an_adapting_improver():
    assert "adapted" in PolicyPayload.template(AsyncConfig(algo="mbmpo", **SMALL))
    assert "adapted" not in PolicyPayload.template(AsyncConfig(algo="metrpo", **SMALL))
    theta, adapted = np.zeros(4), np.array([[1.0, 2, 3, 4], [3.0, 2, 1, 0]])
    payload = PolicyPayload.from_params(
        PolicyPayload(theta=theta, model_version=3, model_steps=2, adapted=adapted).to_params())
    assert (payload.model_version, payload.model_steps) == (3, 2)
    np.testing.assert_array_equal(payload.deployed, [2.0, 2, 2, 2])  # the members' mean
    assert PolicyPayload(theta=theta, model_version=1).deployed is theta


def test_with_an_average_the_deployed_parameters_are_the_average_and_survive_the_server():
    config = AsyncConfig(algo="mbmpo", deploy_average_steps=4, **SMALL)
    template = PolicyPayload.template(config)
    assert template["averaged"].shape == template["theta"].shape
    assert "averaged" not in PolicyPayload.template(AsyncConfig(algo="mbmpo", **SMALL))
    theta, adapted = np.zeros(4), np.array([[1.0, 2, 3, 4], [3.0, 2, 1, 0]])
    averaged = np.array([0.5, 0.5, 0.5, 0.5])
    payload = PolicyPayload.from_params(PolicyPayload(
        theta=theta, model_version=3, adapted=adapted, averaged=averaged).to_params())
    np.testing.assert_array_equal(payload.deployed, averaged)  # evaluated and delivered
    np.testing.assert_array_equal(payload.latest, [2.0, 2, 2, 2])  # the step's own


def test_the_polyak_average_starts_at_the_first_version_and_decays_with_its_time_constant():
    first = polyak_average(None, np.array([1.0, -1.0]), steps=4)
    np.testing.assert_array_equal(first, [1.0, -1.0])
    average = first
    for _ in range(40):  # a step to a new constant version: 1 - (3/4)^n of the way there
        average = polyak_average(average, np.array([5.0, 3.0]), steps=4)
    np.testing.assert_allclose(average, [1.0, -1.0] + (1 - 0.75 ** 40) * np.array([4.0, 4.0]))
    once = polyak_average(first, np.array([5.0, 3.0]), steps=4)
    np.testing.assert_allclose(once, [2.0, 0.0])  # a quarter of the way
    with pytest.raises(ValueError, match="steps >= 1"):
        polyak_average(first, first, steps=0)


def test_a_trajectory_is_built_with_keywords_only():
    with pytest.raises(TypeError):
        Trajectory(np.zeros((1, 23)), np.zeros((1, 7)), np.zeros((1, 23)), np.zeros(1), 0.1,
                   False, 0.1, 0, -1, 0, 0, 0.0, 0.0)


# --- telemetry ------------------------------------------------------------------------------------


def test_records_keep_the_stream_columns_and_survive_a_metrics_csv(tmp_path):
    data = DataRecord(worker=0, seq=2, steps=30, robot_time_s=9.0, episode_robot_time_s=3.0,
                      episode_return=-4.5, final_distance_m=0.12, success=0, policy_version=4,
                      member=1, wall_s=3.1, wall_end=100.0, staleness=1, overruns=0,
                      safety_events=2, safety_zeroed=0)
    policy = PolicyRecord(version=5, model_version=3, staleness=1, step_s=0.4,
                          stats={"kl": 0.01, "imagined_return": -3.0})
    assert list(data.to_record())[:6] == ["worker", "seq", "steps", "robot_time_s",
                                         "episode_robot_time_s", "return"]
    assert policy.to_record() == {"version": 5, "model_version": 3, "staleness": 1,
                                  "step_s": 0.4, "kl": 0.01, "imagined_return": -3.0}
    assert set(STREAMS) == {"data", "model", "policy", "eval", "safety", "arm"}
    writer = MetricsWriter(tmp_path, tensorboard=False)
    for record in (data, policy):
        stream, row = record.item()
        writer.write(stream, {"wall_time": 1.0, **row})  # as the runtimes carry them
    writer.close()
    assert DataRecord.from_record(read_metrics(tmp_path, "data")[0]) == data
    assert PolicyRecord.from_record(read_metrics(tmp_path, "policy")[0]) == policy
    with pytest.raises(KeyError, match="val_loss"):
        ModelRecord.from_record({"version": 1, "epoch": 1})


def test_an_eval_record_summarises_its_episodes():
    class Played:  # the fields of steps.Episode that a summary reads
        def __init__(self, success, distance, ret):
            self.success, self.final_distance_m, self.episode_return = success, distance, ret

    record = EvalRecord.of([Played(True, 0.01, -1.0), Played(False, 0.2, -3.0),
                            Played(True, 0.03, -2.0)], policy_version=2, robot_time_s=30.0,
                           trajectories=10, env_steps=300, pass_distance_m=0.024)
    assert record.success_rate == pytest.approx(2 / 3)
    assert record.pass_rate == pytest.approx(1 / 3)  # 0.03 m is a success, not a pass
    assert (record.final_distance_m, record.episode_return) == (0.03, -2.0)
    assert record.to_record()["return"] == -2.0


class _Played:  # the fields of steps.Episode that a summary reads
    def __init__(self, distance):
        self.final_distance_m, self.success, self.episode_return = distance, distance < 0.03, -1.0


def _set(passing: int, of: int = 20) -> list[_Played]:
    return [_Played(0.01)] * passing + [_Played(0.07)] * (of - passing)  # inserted, or jammed


def test_a_passing_evaluation_counts_only_when_a_fresh_second_set_passes_too():
    asked = []

    def more(result):
        return lambda: (asked.append(1), result)[1]

    criterion = {"pass_distance_m": 0.024, "success_rate": 0.9}
    # the lucky pass of a policy that jams one time in four: 19 of 20, then 15 of 20
    lucky = _set(19)
    confirmation = confirm_evaluation(lucky, more(_set(15)), **criterion)
    record = EvalRecord.of(lucky, policy_version=3, robot_time_s=200.0, trajectories=40,
                           env_steps=1500, pass_distance_m=0.024, confirmation=confirmation)
    assert len(asked) == 1 and record.episodes == 40
    assert record.pass_rate == pytest.approx(0.75)  # the lower of the two sets' rates
    assert record.success_rate == pytest.approx(34 / 40)
    assert not evaluation_passes(record.to_record(), 0.9)
    # both sets pass: the record passes, at the lower rate
    both = EvalRecord.of(_set(20), policy_version=4, robot_time_s=210.0, trajectories=42,
                         env_steps=1560, pass_distance_m=0.024,
                         confirmation=confirm_evaluation(_set(20), more(_set(18)), **criterion))
    assert both.episodes == 40 and both.pass_rate == pytest.approx(0.9)
    assert evaluation_passes(both.to_record(), 0.9)
    # a first set that fails, or confirmation turned off, runs no second set
    asked.clear()
    assert confirm_evaluation(_set(17), more(_set(20)), **criterion) == ()
    assert confirm_evaluation(_set(20), more(_set(20)), **criterion, confirm=False) == ()
    assert asked == []
    assert confirm_evaluation(_set(20), more(None), **criterion) is None  # stopped meanwhile
    assert AsyncConfig().confirm_pass and SequentialConfig().confirm_pass


def test_an_evaluation_passes_below_the_threshold_less_the_margin_and_old_records_still_read():
    assert pass_distance(0.03, 0.2) == pytest.approx(0.024)
    assert pass_distance(0.004, 0.0) == 0.004
    assert pass_distance(0.03) == pytest.approx(0.03 * (1 - PASS_MARGIN))
    assert AsyncConfig().pass_margin == PASS_MARGIN == 0.2
    every_success = {"success_rate": 1.0, "pass_rate": 0.85}
    assert not evaluation_passes(every_success, 0.9)  # all under 30 mm, 15 % over 24 mm
    assert evaluation_passes({"success_rate": 0.9, "pass_rate": 0.9}, 0.9)
    # an eval.csv written before the margin has no pass_rate (or NaN in a resumed run's row)
    assert evaluation_passes({"success_rate": 0.95}, 0.9)
    assert not evaluation_passes({"success_rate": 0.85, "pass_rate": float("nan")}, 0.9)
    with pytest.raises(ValueError, match="pass_margin"):
        AsyncConfig(pass_margin=1.0)


def test_the_end_of_run_summary_states_the_pass_bar_with_or_without_a_margin():
    from robot_app.cli.learn import pass_bar

    assert pass_bar(AsyncConfig(), 0.03) == (
        "90% of 20 episodes below 0.024 m: the 0.03 m threshold less a 20% margin, and again "
        "on a fresh set of as many")
    # --pass-margin 0 is no "0% margin": the bar is the task's threshold itself
    assert pass_bar(AsyncConfig(pass_margin=0.0, success_rate=0.95), 0.004) == (
        "95% of 20 episodes below 0.004 m, the task's threshold (no margin), and again on a "
        "fresh set of as many")
    assert pass_bar(SequentialConfig(confirm_pass=False), 0.03).endswith("20% margin")
    assert pass_bar(AsyncConfig(confirm_episodes=50), 0.03).endswith("on a fresh set of 50")


@pytest.mark.parametrize("config", [AsyncConfig, SequentialConfig])
def test_a_confirmation_set_defaults_to_the_first_sets_size_and_has_at_least_20(config):
    assert config().confirm_episodes is None  # as many as eval_episodes
    assert config(confirm_episodes=50).confirm_episodes == 50
    with pytest.raises(ValidationError, match="confirm_episodes"):
        config(confirm_episodes=10)  # issue 16: an evaluation set has at least 20 episodes


def test_a_sequential_evaluation_confirms_on_confirm_episodes_fresh_episodes():
    from robot_app.learning.sequential import SequentialLearner
    from robot_app.tasks import load_task

    task = load_task("reach")
    # every episode passes a 5 m bar, so the first set passes and the confirmation runs
    easy = task.model_copy(update={"success_threshold_m": 5.0})
    learner = SequentialLearner(SequentialConfig(eval_episodes=20, confirm_episodes=25,
                                                 reset="teleport"), easy)
    try:
        record = learner.evaluate()
    finally:
        learner.close()
    assert record.episodes == 45 and record.pass_rate == 1.0


# --- the policy checkpoint ------------------------------------------------------------------------


def test_a_saved_policy_loads_acting_with_its_deployed_parameters(tmp_path):
    torch.manual_seed(0)
    policy = GaussianMLPPolicy()
    deployed = policy.get_flat_params() + 0.01
    save_policy(tmp_path / "policy.pt", policy, deployed, version=4, steps=9, task="reach")
    loaded, info = load_policy(tmp_path / "policy.pt")
    np.testing.assert_allclose(loaded.get_flat_params(), deployed, atol=1e-7)
    np.testing.assert_array_equal(info["theta"], policy.get_flat_params())
    assert (info["version"], info["steps"], info["task"]) == (4, 9, "reach")
    with pytest.raises(ValueError, match="deployed_params has shape"):
        save_policy(tmp_path / "bad.pt", policy, deployed[:-1], version=1, steps=1, task="reach")


def test_a_checkpoint_of_the_older_format_still_loads(tmp_path):
    torch.manual_seed(1)
    policy = GaussianMLPPolicy(hidden_sizes=(32,))
    save_checkpoint(tmp_path / "old.pt", {  # before deployed_theta; hidden_sizes as a list
        "theta": torch.as_tensor(policy.get_flat_params()),
        "hparams": dict(policy.hparams, hidden_sizes=[32]), "version": 3, "steps": 3,
        "task": "reach"})
    loaded, info = load_policy(tmp_path / "old.pt")
    np.testing.assert_allclose(loaded.get_flat_params(), policy.get_flat_params(), atol=1e-7)
    assert info["hparams"]["hidden_sizes"] == (32,)
    save_checkpoint(tmp_path / "model.pt", {"trainer": {}, "version": 1})
    with pytest.raises(RunError, match="not a policy checkpoint"):
        load_policy(tmp_path / "model.pt")


# --- pure steps -----------------------------------------------------------------------------------


def test_start_batches_are_drawn_from_the_collected_start_states():
    starts = [np.full(23, float(i), np.float32) for i in range(3)]
    batch = sample_starts(starts, np.random.default_rng(0), size=50)
    assert batch.shape == (50, 23) and batch.dtype == torch.float32
    assert set(batch[:, 0].tolist()) <= {0.0, 1.0, 2.0}
    with pytest.raises(ValueError, match="no start states yet"):
        sample_starts([], np.random.default_rng(0))


def test_start_states_draw_their_visited_share_from_the_states_after_each_first_one():
    # two episodes whose states carry (episode, step) in every feature
    episodes = [np.array([[e, t] * 4 for t in range(6)], np.float64) for e in (1, 2)]
    starts = StartStates(0.25, np.random.default_rng(0))
    for obs in episodes:
        starts.add(obs)
    assert len(starts) == 2
    drawn = starts.sample(400)
    assert drawn.shape == (400, 8) and drawn.dtype == np.float32
    firsts, later = drawn[:300], drawn[300:]  # round(0.25 x 400) = 100 visited states, last
    assert set(map(tuple, firsts[:, :2].tolist())) == {(1.0, 0.0), (2.0, 0.0)}
    steps = later[:, 1]
    assert steps.min() >= 1 and set(steps.tolist()) == {1.0, 2.0, 3.0, 4.0, 5.0}
    assert set(later[:, 0].tolist()) == {1.0, 2.0}
    # without a share, only first states, drawn exactly as sample_starts draws them
    only_firsts = StartStates(0.0, np.random.default_rng(3))
    for obs in episodes:
        only_firsts.add(obs)
    expected = sample_starts([e[0] for e in episodes], np.random.default_rng(3), 50).numpy()
    np.testing.assert_array_equal(only_firsts.sample(50), expected)
    with pytest.raises(ValueError, match="no start states yet"):
        StartStates(0.5).sample(4)
    with pytest.raises(ValueError, match="visited_fraction"):
        StartStates(1.0)


def test_the_visited_start_share_reaches_the_async_config_only():
    assert AsyncConfig(visited_start_fraction=0.5).visited_start_fraction == 0.5
    assert AsyncConfig().visited_start_fraction == 0.0
    with pytest.raises(ValidationError):
        AsyncConfig(visited_start_fraction=1.0)


def test_deploy_acts_with_the_policy_itself_unless_the_improver_adapts():
    policy = GaussianMLPPolicy()
    np.testing.assert_array_equal(deploy(make_improver("metrpo", 5), policy),
                                  policy.get_flat_params())
    shifted = {k: {name: p.detach() + k for name, p in policy.named_parameters()}
               for k in (1, 0)}  # member order does not depend on the dict's
    rows = member_params(policy, shifted)
    assert rows.shape == (2, policy.num_flat_params)
    assert rows[1, 0] == pytest.approx(rows[0, 0] + 1)
    flat = deploy(make_improver("mbmpo", 5), policy, adapted=shifted)
    np.testing.assert_allclose(flat, rows.mean(0))


def test_a_can_run_is_evaluated_on_its_own_mujoco_arm_like_a_mujoco_run():
    from robot_app.learning.runtime.base import worker_names

    for backend in ("mujoco", "can"):
        config = AsyncConfig(backend=backend, calibration="sim" if backend == "can" else None)
        assert ("eval", 0) in worker_names(config), backend
    assert ("eval", 0) not in worker_names(AsyncConfig(eval_episodes=0))


def test_no_confirm_pass_reaches_the_learners_config_in_both_modes():
    from robot_app.cli.learn import run_request
    from robot_app.cli.parser import build_parser
    from robot_app.learning.launch import _async_config, _sequential_config

    for mode, config_of in (("async", _async_config), ("sequential", _sequential_config)):
        default = run_request(build_parser().parse_args(["run", "reach", "--mode", mode]))
        ablation = run_request(build_parser().parse_args(
            ["run", "reach", "--mode", mode, "--no-confirm-pass"]))
        assert config_of(default, "reach").confirm_pass is True
        assert config_of(ablation, "reach").confirm_pass is False
