"""--restart-from-best: when an evaluation falls far enough below the best, the evaluator sends
the policy worker back to best.pt's parameters, once per descent, and the next policy step starts
from them. Real parameter servers, a real DeliveredPolicy on disk, a real policy worker (MB-MPO
steps on an untrained ensemble and real PR2 start states)."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest
import torch
from support.policy_worker import publish_untrained_model, run_policy_worker

from robot_app.learning.async_config import AsyncConfig, Servers
from robot_app.learning.checkpoints import load_policy
from robot_app.learning.delivery import BEST_CHECKPOINT, DeliveredPolicy
from robot_app.learning.dynamics import DynamicsConfig
from robot_app.learning.eval_worker import RESTART_MIN_BEST, Restarts, restart_due
from robot_app.learning.payloads import ModelPayload, PolicyPayload, RestartPayload
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.servers import ParamLayout, SharedParamServer
from robot_app.types import N_JOINTS, OBS_DIM


@pytest.mark.parametrize(("best", "rate", "drop", "due"), [
    (0.9, 0.6, 0.3, True),     # exactly the drop (0.9 - 0.3 in floating point is 0.6000...01)
    (0.9, 0.65, 0.3, False),   # less than the drop
    (0.9, 0.0, 0.3, True),
    (RESTART_MIN_BEST, 0.0, 0.3, True),
    (RESTART_MIN_BEST - 0.05, 0.0, 0.3, False),  # no skill to go back to
    (1.0, 0.0, None, False),   # restarts off
    (1.0, 0.5, 0.5, True),
])
def test_restart_due_needs_a_good_best_and_a_fall_of_at_least_the_drop(best, rate, drop, due):
    assert restart_due(best, rate, drop) is due


def _server(tmp_path, name: str, template) -> SharedParamServer:
    return SharedParamServer(mp.get_context("spawn"), ParamLayout.of(template),
                             tmp_path / f"{name}.bin")


def _offer(keeper: DeliveredPolicy, version: int, rate: float) -> tuple[np.ndarray, np.ndarray]:
    policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
    theta = np.random.default_rng(version).normal(size=policy.num_flat_params)
    policy.set_flat_params(theta)
    deployed = theta + 0.5  # as MB-MPO's adaptation: not theta
    keeper.offer(policy, deployed, version=version, steps=version, evaluation={
        "policy_version": version, "robot_time_s": 5.0 * version, "trajectories": version,
        "env_steps": 50 * version, "success_rate": rate, "final_distance_m": 0.05,
        "return": -1.0, "episodes": 20, "pass_rate": 0.0, "saved": ""})
    return policy.get_flat_params(), deployed  # theta as the policy holds it (float32)


def test_a_fall_sends_best_pt_s_parameters_once_per_descent(tmp_path):
    server = _server(tmp_path, "restart", RestartPayload.template())
    keeper = DeliveredPolicy(tmp_path / "checkpoints", success_rate=0.9, task="shape_matching")
    restarts = Restarts(server, drop=0.3)

    _offer(keeper, 1, 0.2)
    assert restarts.after(keeper, version=1, descends_from=0, success_rate=0.2) == 0
    best_theta, best_deployed = _offer(keeper, 4, 0.85)  # the best, saved as best.pt
    assert restarts.after(keeper, version=4, descends_from=0, success_rate=0.85) == 0
    _offer(keeper, 6, 0.6)
    assert restarts.after(keeper, version=6, descends_from=0, success_rate=0.6) == 0  # 25 points
    _offer(keeper, 8, 0.5)
    assert restarts.after(keeper, version=8, descends_from=0, success_rate=0.5) == 4
    version, params = server.pull()
    sent = RestartPayload.from_params(params)
    assert (version, sent.source_version) == (1, 4)
    np.testing.assert_array_equal(sent.theta, best_theta)  # exactly best.pt's
    np.testing.assert_array_equal(sent.deployed, best_deployed)
    _, on_disk = load_policy(tmp_path / "checkpoints" / BEST_CHECKPOINT)
    np.testing.assert_array_equal(on_disk["theta"], sent.theta)

    # version 9 was published before the policy worker took restart 1: no news, nothing sent
    _offer(keeper, 9, 0.1)
    assert restarts.after(keeper, version=9, descends_from=0, success_rate=0.1) == 0
    assert server.version == 1
    # version 12 descends from restart 1 and fell again: a second restart, to the same best
    _offer(keeper, 12, 0.1)
    assert restarts.after(keeper, version=12, descends_from=1, success_rate=0.1) == 4
    assert server.version == 2

    # a resumed run's keeper knows the best from best.pt, and its restarts count from 0 again
    again = DeliveredPolicy(tmp_path / "checkpoints", success_rate=0.9, task="shape_matching")
    assert again.best.version == 4
    np.testing.assert_array_equal(again.best.deployed, best_deployed)
    off = Restarts(None, drop=0.3)  # a run without the restart server never sends
    assert off.after(again, version=13, descends_from=0, success_rate=0.0) == 0


def test_the_policy_worker_steps_from_the_restart_it_is_sent(tmp_path):
    torch.manual_seed(0)
    config = AsyncConfig(task="reach", algo="mbmpo", restart_drop=0.3, start_states=8,
                         checkpoint_interval_s=1e6,
                         dynamics=DynamicsConfig(ensemble_size=2, hidden_sizes=(16, 16)))
    servers = Servers(data=None, model=_server(tmp_path, "model", ModelPayload.template(config)),
                      policy=_server(tmp_path, "policy", PolicyPayload.template(config)),
                      restart=_server(tmp_path, "restart", RestartPayload.template()))
    starts = publish_untrained_model(config, servers)

    # the "best": another policy's weights, far from where the worker's own policy goes
    best = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
    best.set_obs_normalizer(starts.mean(0), starts.std(0) + 0.1)
    best_theta = best.get_flat_params() + np.random.default_rng(7).normal(
        0.0, 0.3, best.num_flat_params)
    best.set_flat_params(best_theta)
    best_theta = best.get_flat_params()  # as a policy holds it (float32), as best.pt would
    published: dict[int, PolicyPayload] = {}

    def should_stop() -> bool:  # the worker asks once per loop: collect what it pushed
        got = servers.policy.pull(newer_than=max(published, default=0))
        if got is not None:
            published[got[0]] = PolicyPayload.from_params(got[1])
            if got[0] == 2:  # as the evaluator would, after version 2's evaluation
                servers.restart.push(1, RestartPayload(theta=best_theta, deployed=best_theta,
                                                       source_version=1).to_params())
        return len(published) >= 4

    run_policy_worker(config, servers, tmp_path, should_stop)

    assert sorted(published) == [1, 2, 3, 4]  # versions go on increasing
    assert [published[v].restarts for v in (1, 2, 3, 4)] == [0, 0, 1, 1]

    def distance(theta):  # trainable parameters only: the normaliser is the same in both
        n = sum(p.numel() for p in best.parameters())
        return float(np.linalg.norm((theta - best_theta)[:n]))

    own_path = distance(published[2].theta)
    # version 3 is one trust-region step from the best, version 2 was where the worker's own
    # policy had got to: far from it
    assert distance(published[3].theta) < 0.2 * own_path
    assert distance(published[3].theta) > 1e-4  # a step was taken, not a copy published
