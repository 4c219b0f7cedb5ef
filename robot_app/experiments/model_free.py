"""The model-free cells: stable-baselines3 SAC or PPO on the same PR2Env, at fast pacing, for
the cell's env-step budget. Their robot time is env steps x control period. Evaluations go to
metrics/eval.csv in the async runs' format; the final evaluation uses the same reset seeds as
evaluate_policy_checkpoint (episode_seeds(1000 + seed)), so every method is scored alike.

stable-baselines3 is optional: it is imported only here, inside the functions (the grid's
argument check says how to install it).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from robot_app.experiments.cell import FINAL_EPISODES, SUCCESS_RATE, Cell
from robot_app.experiments.model_based import cell_pass_margin
from robot_app.learning.telemetry import pass_distance


@dataclass
class _Progress:
    """What the training callback and the evaluator share while model.learn runs."""

    episodes: int = 0  # finished training episodes
    evaluated: int = 0  # env steps at the latest evaluation
    versions: int = 0  # evaluations so far (the curve's "policy_version")
    stop: str = "budget reached"


def _episodes(env, act, seeds: list[int]) -> list[dict]:
    from robot_app.learning.sequential import collect_rollout

    return [collect_rollout(env, act, seed=s) for s in seeds]


def _sb3_model(algo: str, env, seed: int, total_steps: int):
    """(the SAC or PPO model on env with its defaults, the hyperparameters set here)."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.logger import Logger

    hyper: dict = {"seed": seed, "device": "cpu", "verbose": 0}
    if algo == "ppo":  # one rollout per update at most the budget, a multiple of the batch 64
        hyper["n_steps"] = max(64, min(2048, total_steps) // 64 * 64)
    model = {"sac": sb3.SAC, "ppo": sb3.PPO}[algo]("MlpPolicy", env, **hyper)
    # A logger with no outputs: sb3's default one makes an empty /tmp/SB3-<date> folder per run.
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model, hyper


def _config(cell: Cell, algo: str, model, hyper: dict) -> dict:
    """The cell's config.json "config": what ran, with sb3's own values that decide it."""
    import stable_baselines3 as sb3

    s = cell.settings
    return {"algo": algo, "task": cell.task, "pacing": "fast", "action_scaling": "[-1, 1]",
            "total_env_steps": s.model_free_steps, "eval_every_steps": s.model_free_eval_every,
            "eval_episodes": s.eval_episodes, "stop_on_success": not s.full_budget,
            "success_rate": SUCCESS_RATE, "stable_baselines3": sb3.__version__,
            "hyperparameters": {**hyper, **{k: getattr(model, k) for k in
                                            ("learning_rate", "gamma", "batch_size")}},
            "policy_kwargs": str(model.policy_kwargs)}


def _evaluator(cell: Cell, act, eval_env, writer, progress: _Progress,
               period_s: float, pass_below_m: float) -> Callable[[int], bool]:
    """evaluate(env_steps) -> whether the cell should stop: eval_episodes deterministic episodes
    on fresh reset seeds, one metrics/eval.csv row (robot time = env steps x period_s)."""
    s = cell.settings
    rng = np.random.default_rng([cell.seed, 2000])

    def evaluate(steps: int) -> bool:
        runs = _episodes(eval_env, act, [int(rng.integers(2**31)) for _ in range(s.eval_episodes)])
        progress.versions += 1
        success = float(np.mean([r["success"] for r in runs]))
        # the model-based runs' criterion, guard band included (telemetry.pass_distance)
        passing = float(np.mean([r["final_distance"] < pass_below_m for r in runs]))
        writer.write("eval", {"wall_time": time.time(), "policy_version": progress.versions,
                              "robot_time_s": steps * period_s, "trajectories": progress.episodes,
                              "env_steps": steps, "success_rate": success,
                              "final_distance_m": float(np.median([r["final_distance"]
                                                                   for r in runs])),
                              "return": float(np.mean([r["return"] for r in runs])),
                              "pass_rate": passing})
        progress.evaluated = steps
        return passing >= SUCCESS_RATE and not s.full_budget

    return evaluate


def run_model_free(cell: Cell, algo: str) -> dict:
    """A stable-baselines3 cell ("sac" or "ppo"); see cell.Method."""
    import gymnasium as gym

    from robot_app.env import PR2Env
    from robot_app.evaluation import episode_seeds
    from robot_app.runs import MetricsWriter, write_json, write_run_config
    from robot_app.tasks import load_task

    s = cell.settings
    task = load_task(cell.task)
    period = task.control_period_s
    # Actions in [-1, 1], torque = a x limits: the model-based policies' convention, so that
    # collect_rollout (the evaluator of every method) runs these policies unchanged.
    unit = np.ones(len(task.torque_limits), np.float32)  # float32 bounds: no gymnasium warning
    env = gym.wrappers.RescaleAction(  # the training arm: the task's training reset noise
        PR2Env(task, pacing="fast", reset_noise_rad=task.initial.training_noise), -unit, unit)
    eval_env = PR2Env(task, pacing="fast")
    model, hyper = _sb3_model(algo, env, cell.seed, s.model_free_steps)
    config = _config(cell, algo, model, hyper)
    write_run_config(cell.folder, algo, config)
    writer = MetricsWriter(cell.folder, tensorboard=False)
    progress = _Progress()

    def act(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs.astype(np.float32), deterministic=True)[0]

    evaluate = _evaluator(cell, act, eval_env, writer, progress, period,
                          pass_distance(task.success_threshold_m, cell_pass_margin(cell.task)))

    def on_step(local_vars: dict, _globals: dict) -> bool:  # False ends model.learn
        steps = local_vars["self"].num_timesteps
        progress.episodes += int(np.sum(local_vars["dones"]))
        if steps % s.model_free_eval_every == 0 and evaluate(steps):
            progress.stop = "success"
            return False
        return steps < s.model_free_steps  # PPO would finish its last rollout otherwise

    try:
        model.learn(total_timesteps=s.model_free_steps, callback=on_step)
        steps = model.num_timesteps
        if progress.evaluated != steps:  # the last point of the curve is the final policy
            evaluate(steps)
        (cell.folder / "checkpoints").mkdir()
        model.save(cell.folder / "checkpoints" / "model.zip")
        seeds = episode_seeds(1000 + cell.seed, FINAL_EPISODES)  # evaluate_policy_checkpoint's
        runs = _episodes(eval_env, act, seeds)
    finally:
        writer.close()
        env.close()
        eval_env.close()
    distances = [float(r["final_distance"]) for r in runs]
    write_json(cell.folder / "status.json", {"state": "completed", "mode": algo,
                                             "reason": progress.stop, "env_steps": steps})
    return {"config": config, "trajectories": progress.episodes, "env_steps": steps,
            "robot_time_s": steps * period,
            "budget_robot_time_s": s.model_free_steps * period, "stop_reason": progress.stop,
            "final": {"median_final_distance_m": float(np.median(distances)),
                      "success_rate": float(np.mean([bool(r["success"]) for r in runs])),
                      "final_distances_m": distances, "episode_seeds": seeds}}
