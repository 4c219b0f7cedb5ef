"""Where a finished run's delivered policy stops, on the arm and in the run's own ensemble.

    .venv/bin/python benchmarks/diag_policy_end.py RUN [RUN ...] [--episodes N] [--fk-points]
        [--gap-from STEP ...] [--json FILE]

For every run folder, `--episodes` deterministic episodes of the delivered policy on the MuJoCo
arm (fast pacing, `robot-app eval`'s reset seeds), and the same policy closed-loop in each member
of the run's last ensemble (checkpoints/model.pt) from each episode's real first observation.
It prints, per episode: the final distance on the arm and in each member (mm), the distance at
steps 10 and 20, the largest joint speed at the last step (rad/s), and the last three actions
of the joint whose actions swing most (normalised; alternating signs mean the policy sits in a
period-2 cycle of its own feedback); then, per run, how far the members' points are from the
arm's at steps 5, 10, 20, 30, 40 and 50 of the same episodes (where the members' closed loop
leaves the real one; docs/results.md 0.15). `--gap-from 0 10 20` repeats that gap with the
members started from the arm's real state at each of those steps (the gap 5, 10, 20, ... steps
later): how fast they drift from a state that starts right, e.g. a seated brick.
docs/results.md 0.10 has what it showed on reach, 0.14 and 0.15 on lego stacking. `--fk-points`: in the members, replace the 9 predicted point coordinates after
every step with the Pinocchio forward kinematics of the 7 predicted joint angles (the state's
points are that function of its joints on the arm), to see whether the members' error is in
their points or in their joints.

`--approach-height MM` adds, per episode and per outcome (the final distance below the task's
threshold on the arm, or not), where the first object point (the peg's tip on shape matching)
ends and how it arrives, on the arm and in the members: its height above its target along base
z at the last step, and its offset from the target across base z (the hole's axis) at the first
step it is within MM of the target's height (shape matching: 45, 5 mm above the hole's mouth).
docs/results.md 0.24 has what it showed on shape matching: the members put every jam inside the
hole.

A diagnostic, not a speed benchmark: nothing in it depends on the CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_app.env import PR2Env  # noqa: E402
from robot_app.evaluation.run_policy import episode_seeds, load_policy  # noqa: E402
from robot_app.kinematics import ArmKinematics, target_points  # noqa: E402
from robot_app.learning.planner import run_ensemble  # noqa: E402
from robot_app.learning.steps import evaluate_deterministic  # noqa: E402
from robot_app.runs import run_task  # noqa: E402
from robot_app.types import N_JOINTS, POINTS_SLICE  # noqa: E402


@torch.no_grad()
def imagined_points(policy, ensemble, first_obs: np.ndarray, steps: int,
                    kinematics: ArmKinematics | None = None) -> np.ndarray:
    """The deterministic policy closed-loop for `steps` in each member from first_obs: the
    members' 9 point coordinates after each step (steps, K, 9) (m, base frame). With
    `kinematics`, each step's points are the forward kinematics of the member's predicted joint
    angles (rad), not its predicted points."""
    k = ensemble.ensemble_size
    obs = torch.as_tensor(first_obs, dtype=torch.float32).expand(k, -1).clone()
    members = torch.arange(k)
    points = []
    for _ in range(steps):
        action = torch.as_tensor(np.clip(policy.act(obs.double().numpy(), deterministic=True),
                                         -1, 1), dtype=torch.float32)
        obs = ensemble.predict(obs, action, members)
        if kinematics is not None:
            joints = obs[:, :N_JOINTS].double().numpy()
            obs[:, POINTS_SLICE] = torch.as_tensor(kinematics.fk_points(joints),
                                                   dtype=torch.float32)
        points.append(obs[:, POINTS_SLICE].double().numpy())
    return np.stack(points)


def imagined_final_mm(policy, ensemble, first_obs: np.ndarray, steps: int,
                      target: np.ndarray, kinematics: ArmKinematics | None = None) -> list[float]:
    """The final distance (mm) per member of imagined_points' closed loop."""
    final = imagined_points(policy, ensemble, first_obs, steps, kinematics)[-1]
    return (np.linalg.norm(final - target, axis=1) * 1e3).tolist()


GAP_STEPS = (5, 10, 20, 30, 40, 50)  # steps after the members' start at which the gap is printed


def played_on_the_arm(run_dir: Path, episodes: int):
    """The run's delivered policy, deterministically, on the MuJoCo arm (fast pacing) for
    `robot-app eval`'s first `episodes` reset seeds: (policy, info, task, target points (9,) m,
    episodes)."""
    policy, info = load_policy(run_dir)
    task = run_task(run_dir, info["task"])  # RUN/task.toml when the run saved one
    env = PR2Env(task, pacing="fast")
    try:
        played = evaluate_deterministic(env, policy, None, episode_seeds(0, episodes))
    finally:
        env.close()
    return policy, info, task, target_points(task).reshape(-1), played


def tip_approach(tip_path: np.ndarray, tip_target: np.ndarray, approach_m: float) -> dict:
    """The first point's path (T, ..., 3) (m, base frame): its height above tip_target along
    base z at the last step and its offset across base z at the first step within approach_m of
    the target's height (the last step if it never comes that low), in mm; arrays over the
    trailing axes (the members)."""
    height = (tip_path[..., 2] - tip_target[2]) * 1e3  # (T, ...)
    lateral = np.linalg.norm(tip_path[..., :2] - tip_target[:2], axis=-1) * 1e3
    low = height <= approach_m * 1e3
    first = np.where(low.any(axis=0), low.argmax(axis=0), len(height) - 1)
    at_approach = np.take_along_axis(lateral, first[None], axis=0)[0]
    return {"end_height_mm": height[-1].tolist(), "lateral_at_approach_mm": at_approach.tolist(),
            "approach_step": (first + 1).tolist()}


def approach_summary(rows: list[dict]) -> list[str]:
    """Per outcome, the medians of tip_approach on the arm and over the members."""
    lines = []
    for name, done in (("succeeded", True), ("failed", False)):
        group = [r for r in rows if r["succeeded"] == done]
        if not group:
            continue

        def median(side: str, key: str) -> float:
            return float(np.median(np.concatenate([np.ravel(r["approach"][side][key])
                                                   for r in group])))
        lines.append(
            f"  {name}: {len(group)} episodes; the first point ends "
            f"{median('arm', 'end_height_mm'):.1f} mm above its target on the arm, "
            f"{median('members', 'end_height_mm'):.1f} mm in the members; off the target across "
            f"base z on its approach {median('arm', 'lateral_at_approach_mm'):.1f} mm on the arm, "
            f"{median('members', 'lateral_at_approach_mm'):.1f} mm in the members (medians)")
    return lines


def diagnose(run_dir: Path, episodes: int, fk_points: bool = False,
             gap_from: tuple[int, ...] = (0,), approach_height_m: float | None = None) -> dict:
    policy, info, task, target, played = played_on_the_arm(run_dir, episodes)
    ensemble = run_ensemble(run_dir)
    kinematics = ArmKinematics.from_task(task) if fk_points else None
    rows = []
    for episode in played:
        d_mm = np.linalg.norm(episode.next_obs[:, POINTS_SLICE] - target, axis=1) * 1e3
        last = episode.actions[-3:]
        joint = int(np.argmax(np.abs(np.diff(last, axis=0)).sum(0)))
        imagined = imagined_points(policy, ensemble, episode.obs[0], len(episode.obs),
                                   kinematics)  # (T, K, 9)
        gaps = {}
        for start in gap_from:  # the members from the arm's real state at step `start`
            from_there = imagined if start == 0 else imagined_points(
                policy, ensemble, episode.obs[start], len(episode.obs) - start, kinematics)
            # how far each member's points are from the arm's at the same step (mm): where
            # the members' closed loop leaves the real one
            gaps[str(start)] = (np.linalg.norm(
                from_there - episode.next_obs[start:, None, POINTS_SLICE], axis=2) * 1e3).tolist()
        row = {}
        if approach_height_m is not None:
            row["succeeded"] = bool(d_mm[-1] < task.success_threshold_m * 1e3)
            row["approach"] = {
                "arm": tip_approach(episode.next_obs[:, POINTS_SLICE][:, :3], target[:3],
                                    approach_height_m),
                "members": tip_approach(imagined[:, :, :3], target[:3], approach_height_m)}
        rows.append({
            **row,
            "arm_final_mm": float(d_mm[-1]), "arm_mm_at_10_20": [float(d_mm[9]), float(d_mm[19])],
            "members_final_mm": (np.linalg.norm(imagined[-1] - target, axis=1) * 1e3).tolist(),
            "member_arm_gap_mm": gaps,
            "last_max_speed_rad_s": float(np.abs(episode.next_obs[-1, 7:14]).max()),
            "swinging_joint": task.joint_names[joint],
            "its_last_actions": [float(a) for a in last[:, joint]]})
    return {"run": str(run_dir), "task": task.name, "checkpoint": info["checkpoint"],
            "members_points": "forward kinematics" if fk_points else "predicted",
            "episodes": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--fk-points", action="store_true",
                        help="the members' points from forward kinematics of their joints")
    parser.add_argument("--gap-from", type=int, nargs="+", default=[0], metavar="STEP",
                        help="also start the members from the arm's state at these steps")
    parser.add_argument("--approach-height", type=float, default=None, metavar="MM",
                        help="per outcome: where the first point ends, and how far off its "
                             "target across base z it is at its first step within MM above it")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if args.approach_height is not None and not args.approach_height > 0:
        parser.error("--approach-height must be a positive number of mm")
    if min(args.gap_from) < 0:
        parser.error("--gap-from steps must be >= 0")
    torch.set_num_threads(1)
    results = []
    for run in args.runs:
        result = diagnose(run, args.episodes, args.fk_points, tuple(args.gap_from),
                          None if args.approach_height is None else args.approach_height / 1e3)
        results.append(result)
        print(f"{result['task']} {run.name} ({Path(result['checkpoint']).name}; members' "
              f"points {result['members_points']}):")
        for e in result["episodes"]:
            members = ", ".join(f"{m:.1f}" for m in e["members_final_mm"])
            actions = ", ".join(f"{a:+.2f}" for a in e["its_last_actions"])
            print(f"  arm {e['arm_final_mm']:.1f} mm (step 10: {e['arm_mm_at_10_20'][0]:.1f}, "
                  f"20: {e['arm_mm_at_10_20'][1]:.1f}); members {members} mm; last speed "
                  f"<= {e['last_max_speed_rad_s']:.2f} rad/s; {e['swinging_joint']} last "
                  f"actions {actions}")
        for start in args.gap_from:
            gaps = [np.asarray(e["member_arm_gap_mm"][str(start)]) for e in result["episodes"]]
            at = [(n, np.concatenate([g[n - 1] for g in gaps]))
                  for n in GAP_STEPS if all(len(g) >= n for g in gaps)]
            print(f"  members' points from the arm's, started at step {start}, median [range] "
                  f"over episodes and members: " + "; ".join(
                      f"step {start + n}: {np.median(v):.1f} [{v.min():.1f}-{v.max():.1f}] mm"
                      for n, v in at))
        if args.approach_height is not None:
            print(f"  the first point, approach at {args.approach_height:g} mm above its target:")
            print("\n".join(approach_summary(result["episodes"])))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
