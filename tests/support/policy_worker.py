"""A real policy worker run in the test's own process: MB-MPO steps on an untrained ensemble
and real PR2 start states, on real parameter servers, for as long as `should_stop` says."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from robot_app.env import PR2Env
from robot_app.learning.async_config import AsyncConfig, Servers, WorkerContext
from robot_app.learning.payloads import ModelPayload, PolicyPayload, ensemble_of
from robot_app.learning.servers import ParamLayout, SharedParamServer
from robot_app.learning.workers import PolicyWorker
from robot_app.tasks import load_task


def reach_start_states(n: int) -> np.ndarray:
    """(n, 23) float32: reach's reset states of seeds 0..n-1 (teleport resets)."""
    env = PR2Env(load_task("reach"), pacing="fast", reset_mode="teleport")
    try:
        return np.stack([env.reset(seed=seed)[0] for seed in range(n)]).astype(np.float32)
    finally:
        env.close()


def policy_worker_servers(config: AsyncConfig, folder: Path) -> Servers:
    """What a policy worker talks to, with config's layouts: a model and a policy server
    (shared memory files in folder), no data server."""
    ctx = mp.get_context("spawn")
    return Servers(
        data=None,
        model=SharedParamServer(ctx, ParamLayout.of(ModelPayload.template(config)),
                                folder / "model.bin"),
        policy=SharedParamServer(ctx, ParamLayout.of(PolicyPayload.template(config)),
                                 folder / "policy.bin"))


def publish_untrained_model(config: AsyncConfig, servers: Servers) -> np.ndarray:
    """Push version 1 of the model server: an untrained ensemble of config's sizes, reach's
    start states, a normaliser from them; the start states."""
    starts = reach_start_states(config.start_states)
    servers.model.push(1, ModelPayload(
        ensemble=ensemble_of(config).export_params(), start_obs=starts,
        obs_mean=starts.mean(0).astype(np.float64),
        obs_std=starts.std(0).astype(np.float64) + 0.1, transitions=10_000).to_params())
    return starts


def run_policy_worker(config: AsyncConfig, servers: Servers, run_dir: Path,
                      should_stop: Callable[[], bool]) -> PolicyWorker:
    """PolicyWorker.run() with config's torch threads, as the runtime sets them in a worker
    process (restored after); the worker, once it has stopped."""
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    worker = PolicyWorker(config, servers, WorkerContext(run_dir, should_stop,
                                                         lambda stream, record: None))
    try:
        worker.run()
    finally:
        torch.set_num_threads(threads)
    return worker
