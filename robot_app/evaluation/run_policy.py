"""The policy a run folder delivers, and the reset seeds of evaluation episodes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robot_app.runs import RunError, read_run

# --- the policy of a run folder ----------------------------------------------------------------


def read_run_config(run_dir: str | Path) -> tuple[str, dict, dict]:
    """(mode, config, status) of a run folder. config.json is {"mode", "config"}; an older
    sequential folder holds the bare SequentialConfig, which is accepted too."""
    config, status = read_run(run_dir)
    if "config" in config and isinstance(config["config"], dict):
        mode, inner = config.get("mode") or status.get("mode") or "async", config["config"]
    else:
        mode = config.get("mode") or status.get("mode") or (
            "sequential" if "iterations" in config else "async")
        inner = config
    return str(mode), inner, status


def load_policy(run_dir: str | Path, checkpoint: str | None = None):
    """(policy, info) from the run's delivered policy (robot_app.learning.delivery: success.pt,
    else best.pt, else policy.pt) or the named checkpoint in run_dir/checkpoints/, the policy
    acting with the checkpoint's deployed parameters.

    info: {"task", "version", "steps", "hparams", "mode", "checkpoint", "evaluation" (the
    in-run evaluation it was saved for, or None)}. Raises RunError when
    the folder is not a run folder, has no policy checkpoint, or the checkpoint is unreadable
    (damaged, not a robot_app checkpoint, or holding pickled objects, which are refused).
    """
    from robot_app.learning.checkpoints import load_policy as load_policy_checkpoint
    from robot_app.learning.delivery import delivered_policy_path

    run_dir = Path(run_dir)
    mode, config, status = read_run_config(run_dir)
    if checkpoint is not None and (checkpoint in ("", ".", "..")
                                   or Path(checkpoint).name != checkpoint):
        # a plain file name, so no checkpoint is ever read from outside the run's checkpoints/
        raise RunError(f"checkpoint {checkpoint!r} is not a file name in {run_dir}/checkpoints/ "
                       f"(give one, e.g. best.pt)")
    path = (delivered_policy_path(run_dir) if checkpoint is None
            else run_dir / "checkpoints" / checkpoint)
    if checkpoint is not None and not path.exists():
        present = sorted(p.name for p in (run_dir / "checkpoints").glob("*.pt"))
        raise RunError(f"{run_dir} has no checkpoint {checkpoint!r} (it has: "
                       f"{', '.join(present) or 'none'})")
    if not path.exists():
        state = status.get("state", "unknown")
        raise RunError(
            f"{run_dir} has no policy checkpoint ({path.relative_to(run_dir)} is missing; run "
            f"state: {state}): the run stopped before its first policy step was saved. Train "
            f"it further (`robot-app resume {run_dir}` for an async run) or evaluate a run "
            f"that trained longer; its learning curves alone can still be plotted "
            f"(`robot-app eval {run_dir} --episodes 0 --no-video`).")
    policy, loaded = load_policy_checkpoint(path)
    task = loaded["task"] or config.get("task")
    if not task:
        raise RunError(f"neither {path} nor {run_dir / 'config.json'} names the task")
    info = {"task": str(task), "version": loaded["version"], "steps": loaded["steps"],
            "hparams": loaded["hparams"], "mode": mode, "checkpoint": str(path),
            "evaluation": loaded.get("evaluation")}
    return policy, info


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The reset seed of each evaluation episode (episode 0 is also the video's)."""
    return [int(s) for s in np.random.default_rng(seed).integers(2**31, size=episodes)]
