"""The methods of the experiment grid, by name: a new method is one entry of METHODS.

ISSUE_METHODS are the main comparison (the default --methods, and the main plots); the others
are ablations and tuning variants (their own *_ablations.png plots, beside async MB-MPO).
"""

from __future__ import annotations

from robot_app.experiments.cell import Method
from robot_app.experiments.model_based import run_async, run_sequential
from robot_app.experiments.model_free import run_model_free

ISSUE_METHODS = ("async-mbmpo", "seq-mbmpo", "async-metrpo", "async-meppo", "sac", "ppo")
# The insertion tasks' five light joints before the torque-limit tuning of docs/results.md,
# section 3 (N·m; the tuned task files have 1, 1, 0.2, 0.2, 0.1).
OLD_LIMITS = {"l_upper_arm_roll_joint": 3.0, "l_elbow_flex_joint": 3.0,
              "l_forearm_roll_joint": 1.0, "l_wrist_flex_joint": 1.0, "l_wrist_roll_joint": 1.0}
MODEL_FREE_KEYS = ("model_free_steps", "model_free_eval_every", "eval_episodes", "full_budget")
METHODS: dict[str, Method] = {
    "async-mbmpo": Method(run_async, {"algo": "mbmpo"}, about="asynchronous MB-MPO"),
    "async-metrpo": Method(run_async, {"algo": "metrpo"}, about="asynchronous ME-TRPO"),
    "async-meppo": Method(run_async, {"algo": "meppo"}, about="asynchronous ME-PPO"),
    "async-mbmpo-ema0.9": Method(run_async, {"algo": "mbmpo", "ema_weight": 0.9},
                                 about="async MB-MPO, model early-stopping EMA weight 0.9"),
    "async-mbmpo-ema0.999": Method(run_async, {"algo": "mbmpo", "ema_weight": 0.999},
                                   about="async MB-MPO, model early-stopping EMA weight 0.999"),
    "async-mbmpo-kl0.01": Method(run_async, {"algo": "mbmpo", "max_kl": 0.01},
                                 about="async MB-MPO, the seed paper's trust region 0.01 "
                                       "(default 0.03)"),
    "async-mbmpo-norm-start-to-target": Method(
        run_async, {"algo": "mbmpo", "obs_normalizer": "start_to_target"},
        about="async MB-MPO, the policy's normaliser fitted to the first trajectory and the "
              "start-to-target poses"),
    # The seed paper's ablations: model and policy learning in turns while the arm collects
    # (section 5.2, "partially asynchronous"), a new policy once per N = 5 trajectories (5.3).
    "partial-async-metrpo": Method(run_async, {"algo": "metrpo", "learning_order": "in_order"},
                                   about="ME-TRPO, model and policy learning in turns "
                                         "(E=50, G=5), collection asynchronous"),
    "partial-async-mbmpo": Method(run_async, {"algo": "mbmpo", "learning_order": "in_order"},
                                  about="MB-MPO, model and policy learning in turns (E=50, G=5)"),
    "batch-async-mbmpo": Method(run_async, {"algo": "mbmpo", "collection_batch": 5},
                                about="MB-MPO, a new policy once per 5 trajectories"),
    # The insertion tasks as they were before the torque-limit tuning of docs/results.md,
    # section 3 (the five light joints at 3, 3, 1, 1, 1 N·m instead of 1, 1, 0.2, 0.2, 0.1),
    # and that with reset noise 0.005 rad instead of 0.02 (uniform +- per joint).
    "async-mbmpo-old-limits": Method(
        run_async, {"algo": "mbmpo", "task_overrides": {"control.torque_limits_nm": OLD_LIMITS}},
        about="async MB-MPO, the insertion tasks' earlier torque limits 10, 10, 3, 3, 1, 1, 1 N·m"),
    "async-mbmpo-old-limits-noise0.005": Method(
        run_async, {"algo": "mbmpo", "task_overrides": {"control.torque_limits_nm": OLD_LIMITS,
                                                        "initial": {"noise_rad": 0.005}}},
        about="async MB-MPO, the earlier torque limits and reset noise 0.005 rad"),
    "seq-mbmpo": Method(run_sequential, {"algo": "mbmpo"},
                        about="sequential MB-MPO (N=5, E<=50, G=5), realtime pacing"),
    "sac": Method(run_model_free, {"algo": "sac"}, MODEL_FREE_KEYS, "SAC (stable-baselines3)"),
    "ppo": Method(run_model_free, {"algo": "ppo"}, MODEL_FREE_KEYS, "PPO (stable-baselines3)"),
}
