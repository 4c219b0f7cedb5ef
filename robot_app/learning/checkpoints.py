"""The policy checkpoint, written and read in one place.

    save_policy(path, policy, deployed_params, version=7, steps=7, task="reach")
    policy, info = load_policy(path)     # acts with deployed_theta; info["theta"]: to train on

The format (a torch file of tensors and plain values, loaded with weights_only=True, so a
checkpoint can carry no code):
    theta            (P,) float64  the policy's own flat parameters: what a resume trains on
    deployed_theta   (P,) float64  what acts outside training (evaluation, replay): for MB-MPO
                                   the mean of its members' adaptations (learning.steps.deploy)
    hparams          GaussianMLPPolicy's constructor arguments
    version, steps   the policy version and the policy steps taken
    task             the task name or path (or a gymnasium env id)
plus any extra keys a writer adds. Checkpoints older than deployed_theta load with theta.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.runs import RunError, load_checkpoint, save_checkpoint

POLICY_CHECKPOINT = "policy.pt"  # its name in a run folder's checkpoints/ (or a gym --out)


def save_policy(path: str | Path, policy: GaussianMLPPolicy, deployed_params: np.ndarray | None,
                *, version: int, steps: int, task: str, **extra) -> None:
    """Write the checkpoint atomically (whole or absent). deployed_params: flat (P,) (None: the
    policy's own parameters act)."""
    theta = policy.get_flat_params()
    deployed = theta if deployed_params is None else np.asarray(deployed_params, np.float64)
    if deployed.shape != theta.shape:
        raise ValueError(f"deployed_params has shape {deployed.shape}, the policy's flat "
                         f"parameters {theta.shape}")
    save_checkpoint(path, {"theta": torch.as_tensor(theta),
                           "deployed_theta": torch.as_tensor(deployed),
                           "hparams": policy.hparams, "version": int(version),
                           "steps": int(steps), "task": str(task), **extra})


def load_policy(path: str | Path) -> tuple[GaussianMLPPolicy, dict]:
    """(the policy acting with deployed_theta, in eval mode; info) from a policy checkpoint.

    info: {"theta": (P,) float64 (the training parameters), "deployed_theta", "version",
    "steps", "task" (None when the checkpoint names none), "hparams", "checkpoint"}.
    Raises RunError when the file is missing, unreadable, holds pickled objects (refused), is
    not a policy checkpoint, or does not fit a GaussianMLPPolicy.
    """
    path = Path(path)
    state = load_checkpoint(path)
    if not isinstance(state, dict) or "theta" not in state:
        raise RunError(f"{path} is not a policy checkpoint (it lacks 'theta'); a robot_app "
                       f"policy checkpoint holds theta, hparams, version, steps and task")
    hparams = dict(state.get("hparams") or {})
    if "hidden_sizes" in hparams:  # a list after some round trips
        hparams["hidden_sizes"] = tuple(int(h) for h in hparams["hidden_sizes"])
    theta = np.asarray(state["theta"], dtype=np.float64)
    deployed = np.asarray(state.get("deployed_theta", state["theta"]), dtype=np.float64)
    try:
        policy = GaussianMLPPolicy(**hparams)
        policy.set_flat_params(deployed)
    except (TypeError, ValueError) as exc:  # ShapeError is a ValueError
        raise RunError(f"{path} does not fit a GaussianMLPPolicy({hparams}): {exc}; the "
                       f"checkpoint is damaged or from another version of robot_app") from exc
    policy.eval()
    task = state.get("task")
    info = {"theta": theta, "deployed_theta": deployed, "version": int(state.get("version", 0)),
            "steps": int(state.get("steps", 0)), "task": str(task) if task else None,
            "hparams": hparams, "checkpoint": str(path)}
    return policy, info
