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
from robot_app.runs import (CHECKPOINT_CONSEQUENCE, RunError, damaged_message, load_checkpoint,
                            save_checkpoint)
from robot_app.types import OBS_DIM

POLICY_CHECKPOINT = "policy.pt"  # its name in a run folder's checkpoints/ (or a gym --out)
MODEL_CHECKPOINT = "model.pt"  # the model worker's: ensemble, normalisers, Adam, early stopping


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
    consequence = CHECKPOINT_CONSEQUENCE.get(path.name, "the run's other files are untouched")
    if not isinstance(state, dict) or "theta" not in state:
        raise RunError(damaged_message(path, "it is not a policy checkpoint (it lacks 'theta'; "
                                             "a robot_app policy checkpoint holds theta, "
                                             "hparams, version, steps and task)", consequence))
    hparams = dict(state.get("hparams") or {})
    if "hidden_sizes" in hparams:  # a list after some round trips
        hparams["hidden_sizes"] = tuple(int(h) for h in hparams["hidden_sizes"])
    bad = non_finite(state)
    if bad:
        raise RunError(damaged_message(path, f"{bad} holds NaN or infinite values", consequence))
    try:
        theta = np.asarray(state["theta"], dtype=np.float64)
        deployed = np.asarray(state.get("deployed_theta", state["theta"]), dtype=np.float64)
        if theta.ndim != 1 or deployed.shape != theta.shape:
            raise ValueError(f"theta {theta.shape} and deployed_theta {deployed.shape} must be "
                             f"flat vectors of one length")
        policy = GaussianMLPPolicy(**hparams)
        policy.set_flat_params(deployed)
    except (TypeError, ValueError) as exc:  # ShapeError is a ValueError
        raise RunError(damaged_message(
            path, f"it does not fit a GaussianMLPPolicy({hparams}) ({exc}; or it is from "
                  f"another version of robot_app)", consequence)) from exc
    policy.eval()
    task = state.get("task")
    info = {"theta": theta, "deployed_theta": deployed, "version": int(state.get("version", 0)),
            "steps": int(state.get("steps", 0)), "task": str(task) if task else None,
            "hparams": hparams, "checkpoint": str(path),
            "evaluation": state.get("evaluation")}  # success.pt / best.pt (learning.delivery)
    return policy, info


def check_model_checkpoint(path: str | Path, dynamics) -> None:
    """RunError (naming the file, saying to move it away) unless the model worker's checkpoint
    at path loads into an EnsembleTrainer of `dynamics` (a DynamicsConfig: the run's ensemble
    size and layers) and every value in it is finite. Builds the trainer on the CPU."""
    from robot_app.learning.dynamics import EnsembleTrainer

    path = Path(path)
    state = load_checkpoint(path)
    consequence = CHECKPOINT_CONSEQUENCE[MODEL_CHECKPOINT]
    if not isinstance(state, dict) or not {"trainer", "version", "obs_stats"} <= set(state):
        raise RunError(damaged_message(path, "it is not a model checkpoint (a robot_app model "
                                             "checkpoint holds trainer, version and obs_stats)",
                                       consequence))
    # The weights, normalisers, Adam's moments and obs_stats must be finite; the early-stopping
    # averages and last losses are NaN by design until the first epoch on new data.
    trainer = state["trainer"] if isinstance(state["trainer"], dict) else {}
    bad = non_finite({"trainer.model": trainer.get("model"),
                      "trainer.optimizer": trainer.get("optimizer"),
                      "obs_stats": state["obs_stats"]})
    problem = f"{bad} holds NaN or infinite values" if bad else None
    stats = state["obs_stats"]
    if problem is None and tuple(getattr(stats, "shape", ())) != (2, OBS_DIM):
        problem = (f"obs_stats has shape {tuple(getattr(stats, 'shape', ()))}, not "
                   f"(2, {OBS_DIM}) (the observation mean and std)")
    if problem is None:
        try:
            EnsembleTrainer(dynamics.model_copy(update={"device": "cpu"})).load_state_dict(
                state["trainer"])
        except Exception as exc:  # noqa: BLE001 - any mismatch: a wrong shape, a missing key
            first = (str(exc).strip().splitlines() or [""])[0]
            problem = (f"it does not fit this run's ensemble ({type(exc).__name__}: {first}; or "
                       f"it is from another version of robot_app)")
    if problem:
        raise RunError(damaged_message(path, problem, consequence))


def non_finite(value, where: str = "") -> str | None:
    """The key path (e.g. "trainer.model.w0") of the first floating-point tensor, array or
    number in a checkpoint's nested dicts and lists that holds NaN or infinity; else None."""
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, (list, tuple)):
        items = enumerate(value)
    else:
        if isinstance(value, torch.Tensor):
            bad = value.is_floating_point() and not bool(torch.isfinite(value).all())
        elif isinstance(value, np.ndarray):
            bad = value.dtype.kind in "fc" and not bool(np.isfinite(value).all())
        else:
            bad = isinstance(value, float) and not np.isfinite(value)
        return (where or "a value") if bad else None
    for key, item in items:
        found = non_finite(item, f"{where}.{key}" if where else str(key))
        if found:
            return found
    return None
