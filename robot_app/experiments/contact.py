"""What limits the insertion tasks (docs/results.md, section 6): where a run's episodes end
relative to the goal, and how well its dynamics ensemble predicts the arm in contact and out of
it.

    robot-app experiments contact results/grid/shape_matching/async-mbmpo/seed0

Where episodes end: for the last --last trajectories the run collected (its latest policies,
with their exploration noise), the held object's pose at the episode's end against its goal,
from the three object points: the lateral offset of point 0 (the peg tip / brick rim centre)
in the base xy plane (mm), its height above the goal (mm; the hole is 40 mm deep, the studs
3.4 mm high) and the rotation error (deg, the angle of the rotation between the object frame
spanned by the points and the goal's; the plus peg fits its hole only within about 6 degrees
(3 mm of clearance at the tips of its 30 mm arms), the brick its studs within a few).

Model error: for every real transition (obs, action, next_obs) the run collected (data/*.npz),
the ensemble saved in checkpoints/model.pt predicts next_obs with each member. Reported per
group of transitions, for the 9 object-point coordinates (m, base frame):
  - step: the true one-step motion of the points, |next_points - points| (m)
  - error: the members' mean prediction error, mean_k |predicted_k - next_points| (m)
  - spread: the ensemble's disagreement, the root mean square over members of the distance
    from each member's prediction to the members' mean (m): what MB-MPO's members differ by
  - error/step: how large the error is against the motion it predicts
The groups: "contact" transitions, where the held object or the gripper touches the fixture
(box or base brick) at the start or at the end of the step (MuJoCo's contact list after
mj_forward at the observed joint angles; a contact at 1 mm or closer), and "free" the rest.
These are the model's training and validation data, so the error is a lower bound of what it
makes on new data; the contact-vs-free ratio is the finding.

    robot-app experiments contact RUN --refit 200,200,200 500,500,500

fits fresh ensembles of the given widths (the product's trainer, early stopping and defaults,
at most --refit-seconds each) on the run's first 80 % of trajectories and reports the same
statistics on the last 20 %, which none of them saw: whether a larger model predicts the
contact better, on data from the policies that collected it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from robot_app.errors import ConfigError

CONTACT_DISTANCE_M = 1e-3  # a geom pair this close (or penetrating) counts as touching


def fixture_geoms(model) -> set[int]:
    """The box's or base brick's geoms. The scene compiler fuses the static fixture body into
    the world body, so they are the world's geoms other than the floor plane."""
    import mujoco

    return {g for g in range(model.ngeom) if model.geom_bodyid[g] == 0 and model.geom(g).name
            and model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE}


def contact_sim(task):
    """(ArmSim of the task on its own copy of the scene model, the fixture's geoms), with the
    fixture's geom margin widened to CONTACT_DISTANCE_M: MuJoCo lists a geom pair only within
    its margin (0 in the scene), so a touch without penetration counts too. A copy, because
    load_scene_model shares one model per task within a process (the envs' physics)."""
    import copy

    import mujoco

    from robot_app.robot.sim import ArmSim

    sim = ArmSim(task)
    sim.model = copy.deepcopy(sim.model)
    sim.data = mujoco.MjData(sim.model)
    fixture = fixture_geoms(sim.model)
    sim.model.geom_margin[list(fixture)] = CONTACT_DISTANCE_M
    return sim, fixture


def touching_fixture(sim, fixture: set[int], q: np.ndarray, qd: np.ndarray) -> bool:
    """Whether anything touches a fixture geom with the arm at joint angles q (rad)."""
    sim.reset(q, qd)
    return any((contact.geom1 in fixture or contact.geom2 in fixture)
               and contact.dist <= CONTACT_DISTANCE_M
               for contact in sim.data.contact[:sim.data.ncon])


def load_run(run_dir: Path):
    """(task, trajectories in collection order, per-trajectory contact flags (T,) bool)."""
    from robot_app.learning.servers import TrajectoryJournal
    from robot_app.runs import read_json, run_task
    from robot_app.types import Q_SLICE, QD_SLICE

    task = run_task(run_dir, read_json(run_dir / "config.json")["config"]["task"])
    trajectories = TrajectoryJournal(run_dir / "data").load_all()
    if not trajectories:
        raise ConfigError(f"{run_dir}/data holds no trajectories: give a run folder that has "
                          f"collected some")
    sim, fixture = contact_sim(task)
    contacts = []
    for t in trajectories:
        # next_obs[i] is obs[i + 1] within an episode: check each of its T + 1 states once
        states = np.concatenate([t.obs, t.next_obs[-1:]])
        touching = np.array([touching_fixture(sim, fixture, s[Q_SLICE], s[QD_SLICE])
                             for s in states])
        contacts.append(touching[:-1] | touching[1:])
    return task, trajectories, contacts


def rotation_from_points(points: np.ndarray) -> np.ndarray:
    """(3, 3) non-collinear object points (base frame) -> a rotation built from them: x along
    p1 - p0, y the part of p2 - p0 across it. For the task files' layout (origin, +x, +y) it is
    the object frame's rotation; for any other layout the rotation *between* two poses of the
    same points, which is all the diagnostics report, is still the object's."""
    x = points[1] - points[0]
    x = x / np.linalg.norm(x)
    y = points[2] - points[0]
    y = y - (y @ x) * x
    y = y / np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


def end_poses(task, trajectories, last: int) -> dict[str, float]:
    """Medians over the last `last` trajectories of where the object ends (module docstring)."""
    from robot_app.kinematics import target_points
    from robot_app.types import POINTS_SLICE

    goal = target_points(task)
    goal_rotation = rotation_from_points(goal)
    lateral, height, angle, distance = [], [], [], []
    for trajectory in trajectories[-last:]:
        points = trajectory.next_obs[-1, POINTS_SLICE].reshape(3, 3)
        offset = points[0] - goal[0]
        lateral.append(np.linalg.norm(offset[:2]) * 1e3)
        height.append(offset[2] * 1e3)
        relative = goal_rotation.T @ rotation_from_points(points)
        angle.append(np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1.0, 1.0))))
        distance.append(trajectory.final_distance_m)
    return {"episodes": len(distance), "distance_m": float(np.median(distance)),
            "lateral_mm": float(np.median(lateral)), "height_mm": float(np.median(height)),
            "rotation_deg": float(np.median(angle)),
            "inserted": int(sum(d < task.success_threshold_m for d in distance))}


def error_table(model, trajectories, contacts) -> dict[str, dict[str, float]]:
    """The statistics of the module docstring, per group, of `model` on these transitions."""
    import torch

    from robot_app.types import POINTS_SLICE

    obs = np.concatenate([t.obs for t in trajectories])
    actions = np.concatenate([t.actions for t in trajectories])
    next_obs = np.concatenate([t.next_obs for t in trajectories])
    contact = np.concatenate(contacts)
    with torch.no_grad():
        predicted = model.predict_all(obs, actions).cpu().numpy()  # (K, N, 23)
    points, truth = obs[:, POINTS_SLICE], next_obs[:, POINTS_SLICE]
    guesses = predicted[:, :, POINTS_SLICE]
    error = np.linalg.norm(guesses - truth, axis=2).mean(axis=0)
    spread = np.sqrt((np.linalg.norm(guesses - guesses.mean(axis=0), axis=2) ** 2).mean(axis=0))
    step = np.linalg.norm(truth - points, axis=1)
    ratio = error / np.maximum(step, 1e-6)

    def stats(mask: np.ndarray) -> dict[str, float]:
        if not mask.any():  # e.g. no contact at all on reach
            return {"transitions": 0, **dict.fromkeys(("step_m", "error_m", "error_p90_m",
                                                      "spread_m", "error_over_step"), np.nan)}
        return {"transitions": int(mask.sum()), "step_m": float(np.median(step[mask])),
                "error_m": float(np.median(error[mask])),
                "error_p90_m": float(np.percentile(error[mask], 90)),
                "spread_m": float(np.median(spread[mask])),
                "error_over_step": float(np.median(ratio[mask]))}

    return {"free": stats(~contact), "contact": stats(contact),
            "all": stats(np.ones_like(contact))}


def saved_model(run_dir: Path):
    """The ensemble of the run's checkpoints/model.pt."""
    from robot_app.learning.planner import run_ensemble

    return run_ensemble(run_dir)


def refit_model(trajectories, hidden_sizes: tuple[int, ...], seconds: float, seed: int, *,
                max_epochs: int | None = None, motion_weight_scale_m: float | None = None,
                points_from_joints: bool = False, kinematics=None):
    """A fresh ensemble of these widths (the product's trainer and early stopping, its other
    defaults) fitted on `trajectories` until every member stops, `seconds` of wall time pass or
    (when given) `max_epochs` epochs ran; returns (model, epochs, wall s). No cap on epochs per
    data (the run's 50 would stop a fresh model long before the run's own, which trained for
    all the run's epochs). motion_weight_scale_m, points_from_joints: DynamicsConfig's (the
    latter needs the task's ArmKinematics as `kinematics`)."""
    import time

    from robot_app.learning.buffer import TransitionBuffer
    from robot_app.learning.dynamics import DynamicsConfig, EnsembleTrainer

    trainer = EnsembleTrainer(DynamicsConfig(hidden_sizes=hidden_sizes, seed=seed,
                                             max_epochs_per_data=10**9,
                                             motion_weight_scale_m=motion_weight_scale_m,
                                             points_from_joints=points_from_joints),
                             kinematics=kinematics)
    buffer = TransitionBuffer(100_000, seed=seed)
    for t in trajectories:
        buffer.add(t.obs, t.actions, t.next_obs)
    trainer.set_data(buffer)
    started = time.monotonic()
    while (not trainer.all_stopped and time.monotonic() - started < seconds
           and (max_epochs is None or trainer.epochs < max_epochs)):
        trainer.fit_one_epoch()
    return trainer.model.eval(), trainer.epochs, time.monotonic() - started


def print_row(run: str, model: str, table: dict[str, dict[str, float]]) -> None:
    for name, row in table.items():
        print(f"| {run} | {model} | {name} | {row['transitions']} | {row['step_m']:.4f} | "
              f"{row['error_m']:.4f} | {row['error_p90_m']:.4f} | {row['spread_m']:.4f} | "
              f"{row['error_over_step']:.2f} |", flush=True)


def hidden_sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(w) for w in text.split(","))
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give layer widths like 200,200,200")
    return sizes


def check_runs(run_dirs: list[Path], refit: bool, last: int, refit_seconds: float) -> None:
    """Refuse, before any work, what cannot be reported (ConfigError naming what to give)."""
    for run_dir in run_dirs:
        need = ("config.json", "data") + (() if refit else ("checkpoints/model.pt",))
        for missing in need:
            if not (run_dir / missing).exists():
                raise ConfigError(f"{run_dir} has no {missing}: give a finished run folder")
    if last < 1 or refit_seconds <= 0:
        raise ConfigError("--last must be >= 1 and --refit-seconds > 0")


def refit_cut(run_dir: Path, trajectories: list) -> int:
    """The trajectories a refit fits on (the first 80 %); the rest are held out."""
    cut = int(round(0.8 * len(trajectories)))
    if cut < 2 or cut == len(trajectories):
        raise ConfigError(f"{run_dir} has {len(trajectories)} trajectories; --refit needs at "
                          f"least 3")
    return cut


def print_end_poses(runs: list[tuple], last: int) -> None:
    """The table of where each run's last `last` collected episodes end (medians)."""
    print(f"Where the last {last} collected episodes end (medians):\n")
    print("| run | episodes | final distance (m) | below threshold | point-0 lateral offset (mm) "
          "| point-0 height above goal (mm) | rotation error (deg) |")
    print("|---|---|---|---|---|---|---|")
    for run_dir, task, trajectories, _ in runs:
        end = end_poses(task, trajectories, last)
        print(f"| {run_dir} | {end['episodes']} | {end['distance_m']:.4f} | {end['inserted']} | "
              f"{end['lateral_mm']:.1f} | {end['height_mm']:.1f} | {end['rotation_deg']:.1f} |")


def print_model_errors(runs: list[tuple], refit: list[tuple[int, ...]] | None,
                       refit_seconds: float) -> None:
    """The model-error table: the saved ensemble on the run's own data, or (refit) fresh
    ensembles of each width on the held-out last 20 % of the trajectories."""
    print("\nModel error on the object points:\n")
    print("| run | model | group | transitions | median step (m) | median error (m) "
          "| 90th pct error (m) | median spread (m) | median error/step |")
    print("|---|---|---|---|---|---|---|---|---|")
    for run_dir, _, trajectories, contacts in runs:
        if not refit:
            print_row(str(run_dir), "saved (its own data)",
                      error_table(saved_model(run_dir), trajectories, contacts))
            continue
        cut = refit_cut(run_dir, trajectories)
        for sizes in refit:
            model, epochs, wall = refit_model(trajectories[:cut], sizes, refit_seconds, seed=0)
            print_row(str(run_dir), f"{','.join(map(str, sizes))}: {epochs} epochs, {wall:.0f} s, "
                      f"held-out", error_table(model, trajectories[cut:], contacts[cut:]))


def diagnose(run_dirs: list[Path], refit: list[tuple[int, ...]] | None = None, last: int = 10,
             refit_seconds: float = 120.0) -> None:
    """Print both tables (the module docstring) for these run folders; ConfigError first if
    one of them cannot be reported."""
    import torch

    check_runs(run_dirs, bool(refit), last, refit_seconds)
    torch.set_num_threads(1)
    runs = [(run_dir, *load_run(run_dir)) for run_dir in run_dirs]
    if refit:  # refuse a run too short to hold some out before printing anything
        for run_dir, _, trajectories, _ in runs:
            refit_cut(run_dir, trajectories)
    print_end_poses(runs, last)
    print_model_errors(runs, refit, refit_seconds)
