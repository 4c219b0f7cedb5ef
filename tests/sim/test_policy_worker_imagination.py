"""What the asynchronous policy worker imagines with: the task's fixture gate when its task file
asks (imagined_entry_tolerance_m), with the latest model's weights inside it (the sequential
learner's side is in tests/sim/test_sequential.py); and a model whose imagination diverges does
not take the worker down. A real policy worker (MB-MPO steps on a real, if untrained, ensemble)
on real parameter servers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from support.policy_worker import (policy_worker_servers, publish_untrained_model,
                                   reach_start_states, run_policy_worker)

from robot_app import rewards
from robot_app.kinematics import task_reward
from robot_app.learning.async_config import AsyncConfig
from robot_app.learning.dynamics import DynamicsConfig
from robot_app.learning.fixture import FixtureEntryGate
from robot_app.learning.imagine import imagine
from robot_app.learning.payloads import ModelPayload, PolicyPayload
from robot_app.paths import tasks_dir
from robot_app.tasks import load_task


def gated_shape_matching(folder):
    text = (tasks_dir() / "shape_matching.toml").read_text(encoding="utf-8")
    assert "\npass_rate = 0.95\n" in text
    path = folder / "shape_gate.toml"
    path.write_text(text.replace("\npass_rate = 0.95\n",
                                 "\npass_rate = 0.95\nimagined_entry_tolerance_m = 0.004\n"),
                    encoding="utf-8")
    return str(path)


def servers_with_a_model(config: AsyncConfig, folder, scale_weights: float,
                         shift_weights: float = 0.0):
    """Servers whose model server holds, as version 2, an untrained ensemble of config's sizes
    with every weight w turned into scale_weights * w + shift_weights; and those weights."""
    servers = policy_worker_servers(config, folder)
    publish_untrained_model(config, servers)
    first = ModelPayload.from_params(servers.model.pull(newer_than=0)[1])
    weights = {name: scale_weights * value + shift_weights
               for name, value in first.ensemble.items()}
    servers.model.push(2, dataclasses.replace(first, ensemble=weights).to_params())
    return servers, weights


def small_config(task: str) -> AsyncConfig:
    return AsyncConfig(task=task, algo="mbmpo", start_states=8, checkpoint_interval_s=1e6,
                       dynamics=DynamicsConfig(ensemble_size=2, hidden_sizes=(16, 16)))


@pytest.mark.parametrize("gated", [True, False])
def test_the_policy_worker_imagines_through_the_gate_with_the_latest_model(tmp_path, gated):
    torch.manual_seed(0)
    config = small_config(gated_shape_matching(tmp_path) if gated else "shape_matching")
    # weights that no fresh ensemble of the worker's own could have by chance
    servers, pushed = servers_with_a_model(config, tmp_path, scale_weights=0.9)

    worker = run_policy_worker(config, servers, tmp_path,
                               lambda: servers.policy.version >= 1)  # one policy step

    assert servers.policy.version >= 1  # it stepped on what it imagined
    if gated:
        gate = worker.imagined
        assert isinstance(gate, FixtureEntryGate) and gate.tolerance_m == 0.004
        assert gate.ensemble is worker.ensemble  # a new model's weights go inside the gate
    else:
        assert worker.imagined is worker.ensemble
    held = worker.ensemble.export_params()
    assert held.keys() == pushed.keys()
    for name, value in pushed.items():
        np.testing.assert_array_equal(held[name], value, err_msg=name)


def test_a_model_whose_imagination_diverges_leaves_the_policy_and_its_adaptations_finite(
        tmp_path):
    """Every weight of an untrained ensemble shifted by +0.5: its imagined states and returns
    overflow to inf and NaN. The worker used to die in the baseline's least squares (MKL's
    "Parameter 6 was incorrect on entry to DGELSD"); had it lived, it would have published NaN
    adaptations that stop the data worker's arm. Now TRPO refuses the step and a member whose
    adaptation is not finite keeps theta."""
    torch.manual_seed(0)
    config = small_config("reach")
    servers, _ = servers_with_a_model(config, tmp_path, scale_weights=1.0, shift_weights=0.5)
    worker = run_policy_worker(config, servers, tmp_path, lambda: servers.policy.version >= 2)

    assert servers.policy.version >= 2  # two steps on the diverged model, and still running
    # The model does diverge: the worker's own imagination of its policy's rollouts.
    task = load_task("reach")
    starts = torch.as_tensor(reach_start_states(4))
    rollouts = imagine(worker.imagined, worker.policy, starts, torch.tensor([0, 1, 0, 1]),
                       task.control.horizon_steps,
                       lambda o, a, n: rewards.reward(o, a, n, task_reward(task)),
                       task.torque_limits)
    assert not torch.isfinite(rollouts.rewards).all()
    published = PolicyPayload.from_params(servers.policy.pull(newer_than=0)[1])
    assert np.isfinite(published.theta).all()
    assert published.adapted is not None and np.isfinite(published.adapted).all()
    np.testing.assert_array_equal(published.deployed, published.adapted.mean(0))
