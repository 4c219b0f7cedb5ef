"""--deploy-average: the policy worker publishes, evaluates and checkpoints the Polyak average of
its versions' adaptations, while the arm explores with the latest; a real policy worker (MB-MPO
steps on a real, if untrained, ensemble and real PR2 start states) on real parameter servers."""

from __future__ import annotations

import numpy as np
import torch
from support.policy_worker import (policy_worker_servers, publish_untrained_model,
                                   run_policy_worker)

from robot_app.learning.async_config import AsyncConfig
from robot_app.learning.checkpoints import POLICY_CHECKPOINT, load_policy
from robot_app.learning.dynamics import DynamicsConfig
from robot_app.learning.payloads import PolicyPayload

STEPS = 3  # the average's time constant, policy steps
VERSIONS = 4  # policy steps the test watches


def test_the_deployed_parameters_are_the_polyak_average_of_the_versions(tmp_path):
    torch.manual_seed(0)  # the ensemble's and the policy's initial weights: the same every run
    config = AsyncConfig(task="reach", algo="mbmpo", deploy_average_steps=STEPS,
                         start_states=8, checkpoint_interval_s=1e6,
                         dynamics=DynamicsConfig(ensemble_size=2, hidden_sizes=(16, 16)))
    servers = policy_worker_servers(config, tmp_path)
    publish_untrained_model(config, servers)

    published: dict[int, PolicyPayload] = {}

    def should_stop() -> bool:  # the worker asks once per loop: collect what it pushed
        got = servers.policy.pull(newer_than=max(published, default=0))
        if got is not None:
            published[got[0]] = PolicyPayload.from_params(got[1])
        return len(published) >= VERSIONS

    run_policy_worker(config, servers, tmp_path, should_stop)

    assert sorted(published) == list(range(1, VERSIONS + 1))
    first = published[1]
    assert first.adapted is not None and first.averaged is not None
    np.testing.assert_array_equal(first.deployed, first.latest)  # the average starts there
    for version in range(2, VERSIONS + 1):
        before, now = published[version - 1], published[version]
        np.testing.assert_allclose(
            now.deployed, before.deployed + (now.latest - before.deployed) / STEPS, rtol=0,
            atol=1e-12)
        assert not np.allclose(now.deployed, now.latest)  # the policy moved; the average lags
        # the arm explores with the latest adaptations, not with the average
        np.testing.assert_array_equal(now.latest, now.adapted.mean(0))
    # the worker's last checkpoint holds, as deployed, what the evaluator would have measured
    _, info = load_policy(tmp_path / "checkpoints" / POLICY_CHECKPOINT)
    assert info["version"] == VERSIONS
    np.testing.assert_array_equal(info["deployed_theta"], published[VERSIONS].deployed)
