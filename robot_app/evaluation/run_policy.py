"""The policy a run folder delivers, and the reset seeds of evaluation episodes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robot_app.runs import RunError, load_checkpoint, read_run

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


def load_policy(run_dir: str | Path):
    """(policy, info) from run_dir/checkpoints/policy.pt, loaded with weights_only=True.

    info: {"task", "version", "steps", "hparams", "mode", "checkpoint"}. Raises RunError when
    the folder is not a run folder, has no policy checkpoint, or the checkpoint is unreadable
    (damaged, not a robot_app checkpoint, or holding pickled objects, which are refused).
    """
    from robot_app.learning.policy import GaussianMLPPolicy

    run_dir = Path(run_dir)
    mode, config, status = read_run_config(run_dir)
    path = run_dir / "checkpoints" / "policy.pt"
    if not path.exists():
        state = status.get("state", "unknown")
        raise RunError(
            f"{run_dir} has no policy checkpoint ({path.relative_to(run_dir)} is missing; run "
            f"state: {state}): the run stopped before its first policy step was saved. Train "
            f"it further (`robot-app resume {run_dir}` for an async run) or evaluate a run "
            f"that trained longer; its learning curves alone can still be plotted "
            f"(`robot-app eval {run_dir} --episodes 0 --no-video`).")
    state = load_checkpoint(path)
    if not isinstance(state, dict) or "theta" not in state:
        raise RunError(f"{path} is not a policy checkpoint (it lacks 'theta'); a robot_app "
                       f"policy checkpoint holds theta, hparams, version, steps and task")
    hparams = dict(state.get("hparams") or {})
    if "hidden_sizes" in hparams:
        hparams["hidden_sizes"] = tuple(int(h) for h in hparams["hidden_sizes"])
    try:
        policy = GaussianMLPPolicy(**hparams)
        # MB-MPO checkpoints hold the adapted policy they were trained to act with as
        # deployed_theta (robot_app.learning.workers.deployed_theta); older ones only theta.
        policy.set_flat_params(np.asarray(state.get("deployed_theta", state["theta"]),
                                          dtype=np.float64))
    except (TypeError, ValueError) as exc:  # ShapeError is a ValueError
        raise RunError(f"{path} does not fit a GaussianMLPPolicy({hparams}): {exc}; the "
                       f"checkpoint is damaged or from another version of robot_app") from exc
    policy.eval()
    task = state.get("task") or config.get("task")
    if not task:
        raise RunError(f"neither {path} nor {run_dir / 'config.json'} names the task")
    info = {"task": str(task), "version": int(state.get("version", 0)),
            "steps": int(state.get("steps", 0)), "hparams": hparams, "mode": mode,
            "checkpoint": str(path)}
    return policy, info


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The reset seed of each evaluation episode (episode 0 is also the video's)."""
    return [int(s) for s in np.random.default_rng(seed).integers(2**31, size=episodes)]
