"""The Ray runtime end to end on a private local Ray instance (2 CPUs, loopback only).

Ray is part of the test extra: without it these tests fail (they never skip), with the
ConfigError that tells the user to `pip install -e .[ray]`.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from robot_app.errors import ConfigError, ShapeError
from robot_app.learning.payloads import RestartPayload
from robot_app.learning.runtime.ray_runtime import RayRuntime, make_servers
from robot_app.learning.servers import DataCounts, ServerError, Trajectory, TrajectoryJournal
from robot_app.learning.workers import AsyncConfig, model_payload_template
from robot_app.runs import read_json, read_metrics


def test_ray_runtime_runs_two_arms_and_every_transition_reaches_the_model(tmp_path):
    import ray

    assert not ray.is_initialized()  # so the runtime starts (and must stop) its own instance
    config = AsyncConfig(task="reach", pacing="fast", data_workers=2, total_trajectories=6,
                         eval_episodes=0, stop_on_success=False)
    runtime = RayRuntime(config, tmp_path, tensorboard=False)
    progress = runtime.run()

    assert progress.state == "completed", progress.error
    assert progress.reason == "trajectory cap 6 reached"
    assert read_json(tmp_path / "status.json")["state"] == "completed"
    assert not ray.is_initialized()  # the instance it started is shut down

    rows = read_metrics(tmp_path, "data")
    assert sorted((int(r["worker"]), int(r["seq"])) for r in rows) == [
        (w, s) for w in (0, 1) for s in range(3)]  # both arms, their share each

    journal = TrajectoryJournal(tmp_path / "data").load_all()
    assert len(journal) == 6
    collected = sum(t.steps for t in journal)
    assert collected == sum(int(r["steps"]) for r in rows) > 0
    counts = runtime.data_counts  # read from the data-server actor before it was killed
    assert (counts.pushed, counts.pulled) == (6, 6)
    assert counts.transitions_pushed == counts.transitions_pulled == collected
    model = read_metrics(tmp_path, "model")
    assert model, "the model worker reported nothing"
    assert int(model[-1]["transitions"]) == collected  # it drained the data server


def test_workers_of_a_started_instance_run_at_the_run_s_niceness_not_ray_s_15(tmp_path):
    """Ray starts workers at niceness 15 and os.nice(5) made the model worker 19: beside one busy
    process it got ~1.5 % of a core and missed the shutdown deadline. Data workers must run at
    0 (the control loop), model and policy at their WORKER_NICENESS (absolute)."""
    import ray

    from robot_app.learning.runtime.base import WORKER_NICENESS, _renice_to

    runtime = RayRuntime(AsyncConfig(task="reach"), tmp_path, tensorboard=False)  # starts Ray
    try:
        @ray.remote(num_cpus=0)
        def niceness_as(kind: str) -> int:
            _renice_to(WORKER_NICENESS.get(kind, 0))
            _renice_to(WORKER_NICENESS.get(kind, 0))  # idempotent: absolute, not an increment
            return os.nice(0)

        assert ray.get([niceness_as.remote(k) for k in ("data", "model", "eval")]) == [
            0, WORKER_NICENESS["model"], WORKER_NICENESS["eval"]]
    finally:
        runtime._close()
    assert not ray.is_initialized()


@pytest.mark.timeout(60)  # the failure is a hang (Ray's own connect retries for minutes)
def test_an_unreachable_cluster_address_is_a_config_error_within_seconds(tmp_path):
    import socket

    with socket.socket() as probe:  # a loopback port that nothing listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(ConfigError, match="could not connect to the Ray cluster"):
        RayRuntime(AsyncConfig(task="reach"), tmp_path, address=f"127.0.0.1:{port}")
    with pytest.raises(ConfigError, match="--runtime local"):
        RayRuntime(AsyncConfig(task="reach"), tmp_path, address="not an address")


def _trajectory(worker: int, seq: int, steps: int = 4) -> Trajectory:
    obs = np.zeros((steps, 23))
    return Trajectory(obs=obs, actions=np.zeros((steps, 7)), next_obs=obs + 1,
                      rewards=np.ones(steps), final_distance_m=0.1, success=False,
                      robot_time_s=0.4, policy_version=0, member=-1, worker=worker, seq=seq,
                      wall_start=time.time(), wall_end=time.time())


def test_the_server_actors_keep_the_contracts_of_the_local_servers(tmp_path):
    import ray

    config = AsyncConfig(task="reach", restart_drop=0.3)  # all four servers
    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        servers, actors = make_servers(config, tmp_path, initial=DataCounts(2, 2, 8, 8, 0.8))
        assert len(actors) == 4  # without restart_drop three (the other tests' runs)

        @ray.remote(num_cpus=0)
        def push_from_another_process(servers, trajectory):  # the clients pickle
            servers.data.push(trajectory)
            return servers.model.version

        began = time.monotonic()
        assert servers.data.pull_all(wait_s=0.2) == []  # waits for the first one, then gives up
        assert time.monotonic() - began >= 0.2
        assert ray.get(push_from_another_process.remote(servers, _trajectory(0, 0))) == 0
        assert TrajectoryJournal(tmp_path / "data").path_for(0, 0).exists()  # journaled
        with pytest.raises(ServerError, match="pushed seq 0 twice"):
            servers.data.push(_trajectory(0, 0))  # the journal refused it: not accepted
        servers.data.push(_trajectory(1, 0, steps=6))
        assert servers.data.counts() == DataCounts(4, 2, 18, 8, 0.8 + 0.8)
        got = servers.data.pull_all(wait_s=1.0)
        assert [(t.worker, t.seq, t.steps) for t in got] == [(0, 0, 4), (1, 0, 6)]
        assert servers.data.pull_all() == []
        assert servers.data.counts() == DataCounts(4, 4, 18, 18, 1.6)

        params = model_payload_template(config)
        assert servers.model.pull(newer_than=-1) is None  # version 0: empty
        servers.model.push(1, params)
        version, pulled = servers.model.pull(newer_than=0)
        assert version == servers.model.version == 1
        assert all(np.array_equal(pulled[k], params[k]) for k in params)
        pulled["obs_std"][...] = 2.0  # a copy the worker may write to
        assert servers.model.pull(newer_than=1) is None
        with pytest.raises(ServerError, match="versions must increase"):
            servers.model.push(1, params)
        with pytest.raises(ShapeError):
            servers.model.push(2, {**params, "obs_std": np.ones(3)})
        assert servers.model.version == 1

        assert servers.restart.pull() is None  # the restart channel: empty until a restart
        size = RestartPayload.template()["theta"].size  # the policy's flat parameters
        sent = RestartPayload(theta=np.full(size, 0.5), deployed=np.zeros(size),
                              source_version=7)
        servers.restart.push(1, sent.to_params())
        version, got = servers.restart.pull(newer_than=0)
        assert version == 1 and RestartPayload.from_params(got).source_version == 7
        np.testing.assert_array_equal(RestartPayload.from_params(got).theta, sent.theta)
    finally:
        ray.shutdown()
