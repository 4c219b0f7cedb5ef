"""What a run folder must hold before a resume starts a worker, and the quarantine of bad data.

    check_resumable(run_dir, config, status)   # RunError naming a bad file, before any worker
    problem = trajectory_problem(trajectory)   # None, or what is wrong with it
    quarantine(run_dir, trajectory, problem)   # a live run moves a bad trajectory aside

A resume reads three kinds of files: the journal (data/traj-*.npz, every collected trajectory),
checkpoints/model.pt (the ensemble, read by the model worker) and the policy checkpoints
(policy.pt, and the delivered success.pt and best.pt; read by the policy, data and eval
workers). Each is checked here, in the supervisor, so that a damaged file is
one `error:` line that names it and says to move it away (exit code 2), rather than a worker's
traceback after every worker has started. A trajectory that is bad in a live run (a NaN from a
sensor, a wrong shape) is moved to data/quarantine/ by the model worker, with a line in
data/quarantine/quarantine.jsonl, and counted by the supervisor (status.json "quarantined").
"""

from __future__ import annotations

import json
import math
import os
import shlex
import time
from pathlib import Path

import numpy as np

from robot_app.learning.checkpoints import check_model_checkpoint, load_policy
from robot_app.learning.servers import Trajectory, TrajectoryJournal
from robot_app.runs import CHECKPOINT_CONSEQUENCE, RunError, damaged_message, fsync_dir
from robot_app.types import N_JOINTS, OBS_DIM

QUARANTINE = "quarantine"  # RUN/data/quarantine/: trajectories no learner may read
QUARANTINE_LOG = "quarantine.jsonl"  # one JSON line per quarantined trajectory
_ARRAYS = {"obs": OBS_DIM, "actions": N_JOINTS, "next_obs": OBS_DIM, "rewards": None}
_INTS = ("policy_version", "member", "worker", "seq")
_FLOATS = ("final_distance_m", "robot_time_s", "wall_start", "wall_end")


def trajectory_problem(trajectory: Trajectory) -> str | None:
    """What makes a trajectory unusable for the learners, or None when it is sound.

    Sound: obs and next_obs (T, 23), actions (T, 7), rewards (T,), T >= 1, all of a floating
    dtype and finite; worker, seq, policy_version, member whole numbers (worker, seq >= 0);
    robot_time_s, final_distance_m and the wall times finite (robot_time_s >= 0, s).
    """
    arrays = {name: np.asarray(getattr(trajectory, name)) for name in _ARRAYS}
    steps = arrays["obs"].shape[0] if arrays["obs"].ndim == 2 else -1
    for name, width in _ARRAYS.items():
        value = arrays[name]
        wanted = (steps,) if width is None else (steps, width)
        if steps < 1 or value.shape != wanted:
            shapes = ", ".join(f"{n} {arrays[n].shape}" for n in _ARRAYS)
            return (f"wrong shapes ({shapes}; wanted obs and next_obs (T, {OBS_DIM}), actions "
                    f"(T, {N_JOINTS}), rewards (T,) with the same T >= 1)")
        if not np.issubdtype(value.dtype, np.floating):
            return f"{name} has dtype {value.dtype}, not a floating-point dtype"
        if not np.isfinite(value).all():
            rows = np.flatnonzero(~np.isfinite(value.reshape(steps, -1)).all(1))
            return (f"{name} holds NaN or infinite values (rows "
                    f"{rows[:10].tolist()}{' ...' if rows.size > 10 else ''} of {steps})")
    for name in _INTS:
        value = getattr(trajectory, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            return f"{name} is {value!r}, not a whole number"
    if trajectory.worker < 0 or trajectory.seq < 0:
        return f"worker {trajectory.worker} and seq {trajectory.seq} must be >= 0"
    for name in _FLOATS:
        value = getattr(trajectory, name)
        if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) \
                or not math.isfinite(value):
            return f"{name} is {value!r}, not a finite number"
    if trajectory.robot_time_s < 0:
        return f"robot_time_s is {trajectory.robot_time_s!r} s, below 0"
    return None


def read_journal_file(path: Path) -> tuple[Trajectory | None, str | None]:
    """(the trajectory in one journal file, None) or (None or the trajectory, its problem)."""
    try:
        with np.load(path, allow_pickle=False) as arrays:  # pickled objects are refused
            trajectory = Trajectory.from_arrays(arrays)
    except Exception as exc:  # noqa: BLE001 - cut short, not an .npz, a field missing: named
        first = (str(exc).strip().splitlines() or [""])[0]
        return None, f"it is unreadable ({type(exc).__name__}: {first})"
    problem = trajectory_problem(trajectory)
    if problem is None and path.name != TrajectoryJournal(path.parent).path_for(
            trajectory.worker, trajectory.seq).name:
        problem = (f"it holds worker {trajectory.worker}'s trajectory {trajectory.seq}, which "
                   f"is not what its file name says")
    return trajectory, problem


def check_journal(run_dir: Path) -> list[Trajectory]:
    """Every trajectory of RUN/data, each one checked; RunError naming every damaged file (with
    the command that moves them to data/quarantine/)."""
    data = run_dir / "data"
    found, bad = [], []
    for path in sorted(data.glob("traj-w*-*.npz")):
        trajectory, problem = read_journal_file(path)
        if problem is None:
            found.append(trajectory)
        else:
            bad.append((path, problem))
    if bad:
        (first, problem), others = bad[0], [p for p, _ in bad[1:]]
        target = data / QUARANTINE
        more = f" ({len(others)} more journal files are damaged too)" if others else ""
        raise RunError(damaged_message(
            first, f"the journal entry is unusable: {problem}{more}",
            "the resume goes on without the trajectories moved away",
            move=f"mkdir -p {shlex.quote(str(target))} && mv "
                 f"{' '.join(shlex.quote(str(p)) for p, _ in bad)} {shlex.quote(str(target))}/"))
    return found


def check_resumable(run_dir: str | Path, config, status: dict) -> list[Trajectory]:
    """Check everything a resume of run_dir will read, before any worker starts: the journal
    (present unless the run never collected: no trajectory recorded, no metrics, no
    checkpoints; every entry sound; as many trajectories as status.json counts), model.pt (fits
    config.dynamics, finite) and every policy checkpoint (policy.pt, success.pt, best.pt: fits
    the workers' policy, finite). Returns the
    journal's trajectories. Raises RunError naming the first damaged or missing file."""
    from robot_app.learning.policy import GaussianMLPPolicy

    run_dir = Path(run_dir)
    data = run_dir / "data"
    collected = (status.get("trajectories") or (run_dir / "metrics" / "data.csv").exists()
                 or (run_dir / "checkpoints").exists())
    if not data.is_dir() and collected:
        raise RunError(f"{data} is missing: it is the journal of every trajectory the run "
                       f"collected, and a resume without it would silently start learning from "
                       f"zero. Restore the folder (from a backup or a copy of the run folder), "
                       f"or start a new run with `robot-app run`")
    journal = check_journal(run_dir) if data.is_dir() else []  # else: it never collected
    quarantined = len(list((run_dir / "data" / QUARANTINE).glob("*.npz")))
    recorded = status.get("trajectories")
    if isinstance(recorded, int) and len(journal) + quarantined < recorded:
        raise RunError(f"{run_dir / 'data'} holds {len(journal)} trajectories"
                       f"{f' (and {quarantined} quarantined)' if quarantined else ''}, but "
                       f"{run_dir / 'status.json'} records {recorded}: journal files are "
                       f"missing. Restore them (from a backup or a copy of the run folder), or "
                       f"start a new run with `robot-app run`")
    model = run_dir / "checkpoints" / "model.pt"
    if model.exists():
        check_model_checkpoint(model, config.dynamics)
    # policy.pt, and the delivered success.pt and best.pt (learning.delivery), which a resume
    # reads too: every policy checkpoint must fit the policy the workers build
    wanted = GaussianMLPPolicy().get_flat_params().shape
    for path in sorted((run_dir / "checkpoints").glob("*.pt")):
        if path.name == model.name:
            continue
        _, info = load_policy(path)
        if info["theta"].shape != wanted:
            raise RunError(damaged_message(
                path, f"its policy has {info['theta'].shape[0]} parameters, the workers' "
                      f"policy {wanted[0]} (hparams {info['hparams']})",
                CHECKPOINT_CONSEQUENCE.get(path.name, "the run's other files are untouched")))
    return journal


def quarantine(run_dir: Path, trajectory: Trajectory, problem: str) -> Path | None:
    """Move a bad trajectory's journal file to RUN/data/quarantine/ (under a name no other
    file there has) and log it in quarantine.jsonl. Returns where it went (None when the
    journal has no file of that name, e.g. a trajectory that never reached the journal)."""
    data = run_dir / "data"
    folder = data / QUARANTINE
    folder.mkdir(parents=True, exist_ok=True)
    source = None
    with_name = _journal_name(data, trajectory)
    if with_name is not None and (data / with_name).is_file():
        source = data / with_name
    moved = None
    if source is not None:
        moved, n = folder / source.name, 1
        while moved.exists():  # a resumed worker reuses a quarantined trajectory's seq
            n += 1
            moved = folder / f"{source.stem}-{n}{source.suffix}"
        os.replace(source, moved)
        fsync_dir(folder)
        fsync_dir(data)
    entry = {"time": time.time(), "file": str(moved) if moved else None,
             "journal_name": with_name, "problem": problem}
    with open(folder / QUARANTINE_LOG, "a") as log:
        log.write(json.dumps(entry) + "\n")
        log.flush()
        os.fsync(log.fileno())
    return moved


def _journal_name(data: Path, trajectory: Trajectory) -> str | None:
    try:
        return TrajectoryJournal(data).path_for(int(trajectory.worker), int(trajectory.seq)).name
    except (TypeError, ValueError):
        return None


def quarantined(ctx, trajectory: Trajectory) -> bool:
    """In a worker (ctx: its WorkerContext): True, after moving the trajectory to quarantine and
    telling the supervisor (a `_quarantine` record), when it is unusable; False when it is sound.
    One bad trajectory (a NaN from a sensor, a wrong shape) is set aside, not a crash."""
    problem = trajectory_problem(trajectory)
    if problem is None:
        return False
    moved = quarantine(ctx.run_dir, trajectory, problem)
    ctx.emit("_quarantine", {"worker": trajectory.worker, "seq": trajectory.seq,
                             "file": str(moved) if moved else "", "problem": problem})
    return True


def quarantine_count(run_dir: Path) -> int:
    """Trajectories this run folder's sessions have quarantined (lines of the quarantine log)."""
    log = Path(run_dir) / "data" / QUARANTINE / QUARANTINE_LOG
    if not log.is_file():
        return 0
    return sum(1 for line in log.read_text().splitlines() if line.strip())
