"""The evaluator of an asynchronous run: the deployed policy, deterministically, on its own
simulated arm (fast pacing) whenever a new version appears, at most every eval_interval_s.

Its robot time is not the run's; its "eval" records (robot_app.learning.telemetry.EvalRecord)
carry the training robot time, trajectories and env steps the evaluated policy had, so the
learning curves and the success stop are measured against what training cost.
"""

from __future__ import annotations

import time

import numpy as np

from robot_app.learning.async_config import AsyncConfig, Servers, WorkerContext
from robot_app.learning.payloads import PolicyPayload
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.steps import evaluate_deterministic
from robot_app.learning.telemetry import EvalRecord
from robot_app.types import N_JOINTS, OBS_DIM

POLL_S = 0.05  # how often it looks for a new policy version


class EvalWorker:
    """Runs the deterministic policy on its own simulated arm (fast pacing) whenever a new
    version appears, at most every eval_interval_s; its robot time is not the run's."""

    def __init__(self, config: AsyncConfig, servers: Servers, ctx: WorkerContext) -> None:
        self.config, self.servers, self.ctx = config, servers, ctx

    def run(self) -> None:
        from robot_app.env import PR2Env

        config, task = self.config, self.config.load_task()
        policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
        rng = np.random.default_rng([config.seed, 2000])
        version, last = 0, -np.inf
        env = PR2Env(task, pacing="fast")
        try:
            while not self.ctx.should_stop():
                if time.monotonic() - last < config.eval_interval_s:
                    time.sleep(POLL_S)
                    continue
                counts = self.servers.data.counts()  # the training robot time this policy had
                got = self.servers.policy.pull(newer_than=version)
                if got is None:
                    time.sleep(POLL_S)
                    continue
                last = time.monotonic()
                version, payload = got[0], PolicyPayload.from_params(got[1])
                seeds = [int(rng.integers(2**31)) for _ in range(config.eval_episodes)]
                episodes = evaluate_deterministic(env, policy, payload.deployed, seeds,
                                                  should_stop=self.ctx.should_stop)
                if episodes is None:
                    return  # stopped mid-episode
                self.ctx.emit(*EvalRecord.of(
                    episodes, policy_version=version, robot_time_s=counts.robot_time_s,
                    trajectories=counts.pushed, env_steps=counts.transitions_pushed).item())
        finally:
            env.close()
