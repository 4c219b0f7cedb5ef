"""The evaluator of an asynchronous run: the deployed policy, deterministically, on its own
simulated arm (fast pacing) whenever a new version appears, at most every eval_interval_s.

Its robot time is not the run's; its "eval" records (robot_app.learning.telemetry.EvalRecord)
carry the training robot time, trajectories and env steps the evaluated policy had, so the
learning curves and the success stop are measured against what training cost.

The parameters it evaluated are saved, before the record goes out, as the run's delivered policy
where they earn it (checkpoints/success.pt, best.pt: robot_app.learning.delivery): the policy a
run delivers is the one that passed, not whatever the policy worker held when the run stopped.
Its reset seeds are drawn from [2**31, 2**32), training's from [0, 2**31): an evaluation never
starts where a training episode did.

With AsyncConfig.restart_drop it also sends the policy worker back to best.pt's parameters when
an evaluation falls that far below the best (restart_due), through the restart server.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from robot_app.learning.async_config import AsyncConfig, Servers, WorkerContext
from robot_app.learning.delivery import DeliveredPolicy, saved_evaluation
from robot_app.learning.payloads import PolicyPayload, RestartPayload
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.steps import evaluate_deterministic
from robot_app.learning.telemetry import (RESTART_MIN_BEST, EvalRecord, confirm_evaluation,
                                          confirmation_episodes, pass_distance)
from robot_app.runs import read_metrics, run_task
from robot_app.types import N_JOINTS, OBS_DIM

POLL_S = 0.05  # how often it looks for a new policy version
EVAL_SEED_OFFSET = 2**31  # evaluation reset seeds are >= this; training's are below it


def restart_due(best_rate: float, rate: float, drop: float | None) -> bool:
    """Should an evaluation at success rate `rate` send the policy worker back to the best
    evaluation's parameters (success rate `best_rate`)? With restart_drop `drop` (None: never):
    when the best is at least RESTART_MIN_BEST and `rate` is at least `drop` below it. Rates in
    [0, 1]; a tolerance of 1e-9 so that 0.9 - 0.3 counts 0.6 as a drop of 0.3."""
    return (drop is not None and best_rate >= RESTART_MIN_BEST
            and rate <= best_rate - drop + 1e-9)


def evaluation_seeds(rng: np.random.Generator, episodes: int) -> list[int]:
    """Fresh reset seeds for one evaluation, disjoint from every training episode's."""
    return [EVAL_SEED_OFFSET + int(s) for s in rng.integers(2**31, size=episodes)]


def evaluation_stream(seed: int, run_dir: str | Path, resume: bool) -> np.random.Generator:
    """The evaluator's stream of reset seeds (evaluation_seeds). A run's first session draws
    from [seed, 2000], as runs always have; a resumed session from [seed, 2000, n], n the
    evaluations its run folder already recorded (metrics/eval.csv), so that a resume does not
    evaluate again on the earlier sessions' starts, in the same order."""
    earlier = len(read_metrics(run_dir, "eval")) if resume else 0
    return np.random.default_rng([seed, 2000, earlier] if earlier else [seed, 2000])


class Restarts:
    """The evaluator's side of AsyncConfig.restart_drop: after each evaluation, send the policy
    worker back to the best evaluated parameters when restart_due says so.

        restarts = Restarts(servers.restart, config.restart_drop)   # server None: never
        to = restarts.after(keeper, version=v, descends_from=payload.restarts, success_rate=r)

    `sent` counts the restarts sent, and is the restart server's version."""

    def __init__(self, server, drop: float | None) -> None:
        self.server, self.drop, self.sent = server, drop, 0

    def after(self, keeper: DeliveredPolicy, *, version: int, descends_from: int,
              success_rate: float) -> int:
        """The version sent back to (0: none) after the evaluation of `version` at
        `success_rate`, offered to `keeper` already. descends_from: the restarts the policy
        worker had taken when it published `version`; a version published before the latest
        restart was taken is no news about what came of it, and sends nothing."""
        best = keeper.best
        if (self.server is None or descends_from != self.sent or best is None
                or best.version == version
                or not restart_due(keeper.best_score[0], success_rate, self.drop)):
            return 0
        self.sent += 1
        self.server.push(self.sent, RestartPayload(theta=best.theta, deployed=best.deployed,
                                                   source_version=best.version).to_params())
        return best.version


class EvalWorker:
    """Runs the deterministic policy on its own simulated arm (fast pacing) whenever a new
    version appears, at most every eval_interval_s; its robot time is not the run's."""

    def __init__(self, config: AsyncConfig, servers: Servers, ctx: WorkerContext) -> None:
        self.config, self.servers, self.ctx = config, servers, ctx

    def run(self) -> None:
        from robot_app.env import PR2Env

        config, task = self.config, run_task(self.ctx.run_dir, self.config.task)
        policy = GaussianMLPPolicy(OBS_DIM, N_JOINTS)
        rng = evaluation_stream(config.seed, self.ctx.run_dir, self.ctx.resume)
        version, last = 0, -np.inf
        restarts = Restarts(self.servers.restart, config.restart_drop)
        env = PR2Env(task, pacing="fast")
        bar = pass_distance(task.success_threshold_m, config.pass_margin)  # m
        keeper = DeliveredPolicy(self.ctx.run_dir / "checkpoints",
                                 success_rate=config.success_rate, task=config.task)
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
                def episodes_of_fresh_seeds(n=config.eval_episodes, payload=payload):
                    return evaluate_deterministic(
                        env, policy, payload.deployed, evaluation_seeds(rng, n),
                        should_stop=self.ctx.should_stop)

                episodes = episodes_of_fresh_seeds()
                if episodes is None:
                    return  # stopped mid-episode
                confirm_n = confirmation_episodes(config)
                confirmation = confirm_evaluation(
                    episodes, lambda: episodes_of_fresh_seeds(confirm_n), pass_distance_m=bar,
                    success_rate=config.success_rate, confirm=config.confirm_pass)
                if confirmation is None:
                    return  # stopped mid-episode
                record = EvalRecord.of(
                    episodes, policy_version=version, robot_time_s=counts.robot_time_s,
                    trajectories=counts.pushed, env_steps=counts.transitions_pushed,
                    pass_distance_m=bar, confirmation=confirmation)
                policy.set_flat_params(payload.theta)  # saved beside what acted (deployed)
                saved = keeper.offer(policy, payload.deployed, version=version, steps=version,
                                     evaluation=saved_evaluation(record,
                                                                 [*episodes, *confirmation]))
                restarted_to = restarts.after(keeper, version=version,
                                              descends_from=payload.restarts,
                                              success_rate=record.success_rate)
                self.ctx.emit(*dataclasses.replace(record, saved="+".join(saved),
                                                   restarted_to=restarted_to).item())
        finally:
            env.close()
