"""Model-based learning: dynamics ensemble, Gaussian policy, imagined rollouts, MB-MPO /
ME-TRPO / ME-PPO policy improvement, and the sequential trainer.

Shapes and conventions shared by every module here:
  - observations (..., 23): 7 q (rad), 7 qd (rad/s), 9 object-point coordinates (m, base frame);
  - policy actions are normalised: a in roughly [-1, 1]^7; torque (N·m) = a * action_scale,
    action_scale = the task's torque limits. Learners, imagined rollouts and the env all clip
    a to [-1, 1] before scaling, so rewards are computed on the same torques everywhere;
  - rewards come from robot_app.rewards (one batched implementation, numpy and torch);
  - K = ensemble size (default 5), members indexed 0..K-1.
The pieces take other dimensions too: gym_learner runs them on any gymnasium env given a
batched reward function (e.g. Reacher-v5: 10 observations, 2 actions).

Where things are:
  steps.py        the algorithm once: collect_episode, sample_starts, fit_until_stopped,
                  improve, deploy, evaluate_deterministic; composed by sequential.py (in
                  order), gym_learner.py (in order, any gymnasium env) and the asynchronous
                  workers.py / eval_worker.py (in parallel)
  improvers.py    MB-MPO, ME-TRPO, ME-PPO and their registry (IMPROVERS, make_improver,
                  improver.adapts); algorithms.py their names without torch
  checkpoints.py  save_policy / load_policy, the one policy checkpoint format
  payloads.py     ModelPayload / PolicyPayload, named views over the parameter servers' layouts
  telemetry.py    one record class per telemetry stream (data, model, policy, eval, safety, arm)
  async_config.py AsyncConfig, and what a runtime hands every worker
"""
