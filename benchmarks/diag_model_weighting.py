"""What the model loss's motion weighting (`robot-app run --model-motion-scale M`) does to a fresh
ensemble fitted on a finished run's own data.

    .venv/bin/python benchmarks/diag_model_weighting.py RUN [RUN ...] [--scales none 0.002 0.005]
        [--points-from-joints] [--epochs 300] [--episodes 4] [--json FILE]

For every run folder and every scale (`none`: uniform weights, the default), a fresh ensemble
(the product's trainer, DynamicsConfig(motion_weight_scale_m=scale), early stopping, at most
--epochs epochs, seed 0) is fitted on the run's first 80 % of trajectories; with
--points-from-joints, a second one per scale that predicts the joints only and takes the points
from their forward kinematics (DynamicsConfig.points_from_joints). Then, for each:
- its one-step error on the object points over the held-out last 20 %, in contact and out of it
  (robot_app.experiments.contact: the median motion per step, the median error, error/step; an
  error/step above 1 is worse than predicting no motion);
- the run's delivered policy closed-loop in each of its members from the real first state of
  --episodes deterministic episodes (`robot-app eval`'s reset seeds) on the MuJoCo arm: the
  members' final distance against the arm's (mm).
docs/results.md 0.15 has what it showed on lego stacking. A diagnostic, not a speed benchmark:
the epochs are capped, not timed, so nothing in it depends on the CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from diag_policy_end import imagined_final_mm, played_on_the_arm  # noqa: E402

from robot_app.experiments.contact import (error_table, load_run, refit_cut,  # noqa: E402
                                           refit_model)
from robot_app.kinematics import ArmKinematics  # noqa: E402
from robot_app.learning.dynamics import DynamicsConfig  # noqa: E402
from robot_app.types import POINTS_SLICE  # noqa: E402


def scale_arg(text: str) -> float | None:
    if text == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give 'none' or a positive scale in m")
    return value


def diagnose(run_dir: Path, scales: list[float | None], epochs: int, episodes: int,
             from_joints: tuple[bool, ...] = (False,)) -> dict:
    task, trajectories, contacts = load_run(run_dir)
    kinematics = ArmKinematics.from_task(task)
    policy, _, _, target, played = played_on_the_arm(run_dir, episodes)
    arm = [float(np.linalg.norm(e.next_obs[-1, POINTS_SLICE] - target) * 1e3) for e in played]
    cut = refit_cut(run_dir, trajectories)
    sizes = DynamicsConfig().hidden_sizes
    result = {"run": str(run_dir), "task": task.name, "arm_final_mm": arm, "fits": []}
    for scale, joints in ((s, j) for s in scales for j in from_joints):
        model, ran, wall = refit_model(trajectories[:cut], sizes, float("inf"), seed=0,
                                       max_epochs=epochs, motion_weight_scale_m=scale,
                                       points_from_joints=joints, kinematics=kinematics)
        held_out = error_table(model, trajectories[cut:], contacts[cut:])
        ends = [m for e in played
                for m in imagined_final_mm(policy, model, e.obs[0], len(e.obs), target)]
        result["fits"].append({"scale_m": scale, "points_from_joints": joints,
                               "epochs": ran, "wall_s": wall,
                               "contact": held_out["contact"], "free": held_out["free"],
                               "members_final_mm": ends})
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--scales", nargs="+", type=scale_arg, default=[None, 0.002, 0.005])
    parser.add_argument("--points-from-joints", action="store_true",
                        help="also fit, per scale, a model that takes its points from the FK "
                             "of its predicted joints")
    parser.add_argument("--epochs", type=int, default=300)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    if args.epochs < 1 or args.episodes < 1:
        parser.error("--epochs and --episodes must be >= 1")
    torch.set_num_threads(1)
    results = []
    for run in args.runs:
        result = diagnose(run, args.scales, args.epochs, args.episodes,
                          (False, True) if args.points_from_joints else (False,))
        results.append(result)
        print(f"{result['task']} {run.name}: arm final "
              + ", ".join(f"{a:.1f}" for a in result["arm_final_mm"]) + " mm")
        for fit in result["fits"]:
            contact, free, ends = fit["contact"], fit["free"], np.asarray(fit["members_final_mm"])
            name = "uniform" if fit["scale_m"] is None else f"scale {fit['scale_m'] * 1e3:g} mm"
            name += ", FK points" if fit["points_from_joints"] else ""
            print(f"  {name:>25s} ({fit['epochs']} epochs): held-out contact "
                  f"{contact['error_m'] * 1e3:.2f} mm on {contact['step_m'] * 1e3:.2f} mm steps "
                  f"(x{contact['error_over_step']:.2f}, {contact['transitions']} steps), free "
                  f"{free['error_m'] * 1e3:.2f} mm on {free['step_m'] * 1e3:.1f} mm "
                  f"(x{free['error_over_step']:.2f}); members' final {np.median(ends):.1f} "
                  f"[{ends.min():.1f}-{ends.max():.1f}] mm", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
