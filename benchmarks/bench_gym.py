"""The learner beyond the PR2: MB-MPO on Gymnasium's Reacher-v5 against SAC at equal env steps.

    .venv/bin/python benchmarks/bench_gym.py                     # 6000 steps, seeds 0 1
    .venv/bin/python benchmarks/bench_gym.py --steps 3000 --seeds 0 --sac-steps 3000 20000
    .venv/bin/python benchmarks/bench_gym.py --quick             # smoke run, under 30 s

MB-MPO (robot_app.learning.gym_learner, the reward function reacher_v5_reward) runs --steps env
steps per seed; SAC (stable-baselines3 defaults, optional extra) runs each of --sac-steps. Both
are then scored the same way: the mean undiscounted return of 20 deterministic episodes on
fresh envs (reset seeds 1000..1019). Published SAC returns on Reacher once converged are about
-4 to -5 (e.g. the stable-baselines3 zoo and CleanRL runs, after 10^5 to 10^6 steps). Two
reference policies are scored on the same episodes: zero torque and uniform random torque.

The first line printed is the CPU (robot_app.cpu.header()): wall times depend on it. Every
learner here runs in float32 on one torch thread. --quick: seed 0, 250 MB-MPO env steps (one
iteration of 5 episodes) and one SAC run of 300 steps, scored as above (a smoke run, far from
converged; under 30 s); options given beside --quick win over its values.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from robot_app import cpu

EPISODES = 20
EVAL_SEED = 1000
DEFAULTS = {"steps": 6000, "sac_steps": [6000, 30000], "seeds": [0, 1]}
QUICK = {"steps": 250, "sac_steps": [300], "seeds": [0]}


def run_mbmpo(env_id: str, steps: int, seed: int) -> dict:
    from robot_app.learning.gym_learner import GymConfig, evaluate_saved, learn, resolve_reward_fn

    began = time.monotonic()
    with tempfile.TemporaryDirectory() as out:
        history = learn(env_id, resolve_reward_fn(env_id), GymConfig(env_steps=steps, seed=seed),
                        out=Path(out))
        returns = evaluate_saved(Path(out), EPISODES, EVAL_SEED)
    return {"method": "MB-MPO", "seed": seed, "env_steps": history[-1].env_steps,
            "return": float(np.mean(returns)), "wall_s": time.monotonic() - began,
            "curve": [(h.env_steps, h.eval_return) for h in history]}


def score(env_id: str, act) -> float:
    """Mean return of act(obs, rng) over the EPISODES evaluation episodes."""
    import gymnasium as gym

    env, rng, returns = gym.make(env_id), np.random.default_rng(EVAL_SEED), []
    for i in range(EPISODES):
        obs, _ = env.reset(seed=EVAL_SEED + i)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs, rng, env.action_space))
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def run_sac(env_id: str, steps: int, seed: int) -> dict:
    import gymnasium as gym
    import stable_baselines3 as sb3
    from stable_baselines3.common.logger import Logger

    began = time.monotonic()
    env = gym.make(env_id)
    model = sb3.SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    # A logger with no outputs: sb3's default one makes an empty /tmp/SB3-<date> folder per run.
    model.set_logger(Logger(folder=None, output_formats=[]))
    model.learn(total_timesteps=steps)
    env.close()
    mean_return = score(env_id, lambda obs, rng, space: model.predict(obs, deterministic=True)[0])
    return {"method": "SAC", "seed": seed, "env_steps": steps, "return": mean_return,
            "wall_s": time.monotonic() - began}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Reacher-v5")
    parser.add_argument("--steps", type=int, help="MB-MPO env steps per seed (6000)")
    parser.add_argument("--sac-steps", type=int, nargs="*",
                        help="SAC env steps (each a run per seed; 6000 30000); none: skip SAC")
    parser.add_argument("--seeds", type=int, nargs="+", help="default: 0 1")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: seed 0, 250 MB-MPO steps, SAC 300 (under 30 s)")
    args = parser.parse_args(argv)
    for key, default in DEFAULTS.items():  # --quick fills only what was not given
        if getattr(args, key) is None:
            setattr(args, key, QUICK[key] if args.quick else default)
    if args.steps <= 0 or any(s <= 0 for s in args.sac_steps):
        parser.error("--steps and --sac-steps must be > 0")
    if args.sac_steps and importlib.util.find_spec("stable_baselines3") is None:
        parser.error("SAC needs stable-baselines3 (`.venv/bin/pip install -e .[test]`), or "
                     "give --sac-steps with no value to skip it")
    torch.set_num_threads(1)  # as every learner here: 2 cores, comparable wall times
    print(cpu.header(), flush=True)
    references = {
        "zero torque": score(args.env, lambda obs, rng, space: np.zeros(space.shape, space.dtype)),
        "random": score(args.env, lambda obs, rng, space: rng.uniform(space.low, space.high)
                        .astype(space.dtype))}
    results = []
    for seed in args.seeds:
        results.append(run_mbmpo(args.env, args.steps, seed))
        print(json.dumps({k: v for k, v in results[-1].items() if k != "curve"}), flush=True)
        for steps in args.sac_steps:
            results.append(run_sac(args.env, steps, seed))
            print(json.dumps(results[-1]), flush=True)
    print(f"\n{args.env}: mean return of {EPISODES} deterministic episodes (median over seed"
          f"s {' '.join(map(str, args.seeds))}); published SAC, converged: about -4 to -5")
    print(f"{'method':8s} {'env steps':>9s} {'return':>8s} {'per seed':>24s} {'wall s':>7s}")
    for method, steps in [("MB-MPO", args.steps)] + [("SAC", s) for s in args.sac_steps]:
        rows = [r for r in results if r["method"] == method
                and (method == "MB-MPO" or r["env_steps"] == steps)]
        per_seed = " ".join(f"{r['return']:.2f}" for r in rows)
        print(f"{method:8s} {steps:9d} {statistics.median(r['return'] for r in rows):8.2f} "
              f"{per_seed:>24s} {statistics.median(r['wall_s'] for r in rows):7.0f}")
    for name, value in references.items():
        print(f"{name:12s} {'':>5s} {value:8.2f}")
    if args.json:
        args.json.write_text(json.dumps({"references": references, "runs": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
