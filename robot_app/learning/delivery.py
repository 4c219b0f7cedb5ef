"""The policy a run delivers: the exact deployed parameters of the evaluation that passed.

    keeper = DeliveredPolicy(run_dir / "checkpoints", success_rate=0.9, task="reach")
    saved = keeper.offer(policy, deployed, version=v, steps=s, evaluation=record)
    path = delivered_policy_path(run_dir)      # what eval, replay and resume use by default

Why: the last policy of a run is not the one that was measured. The run stops a few seconds
after an evaluation passes, and the policy worker takes steps meanwhile (a step can undo a
pass); a run that goes on after the pass (--no-stop-on-success) may get worse. So the evaluator
saves the parameters it evaluated, as they were, whenever they are worth keeping:

- checkpoints/success.pt: the first evaluation that met the criterion (at least success_rate of
  its episodes below the pass distance: robot_app.learning.telemetry.evaluation_passes). It is
  never replaced: it is the policy the run's success (and success_robot_time_s) is about.
- checkpoints/best.pt: the best evaluation so far (highest success rate; at equal rates, the
  lower median final distance), pass or not. A run that never passes delivers this one.

Each file is a policy checkpoint (robot_app.learning.checkpoints) with one more entry,
"evaluation": the EvalRecord's fields (success rate, median distance, training robot time,
episodes, policy version) and "reset_seeds", the reset seed of each of its episodes in the
order they ran (the first set, then the confirmation set; saved_evaluation), so that
`robot-app eval RUN --in-run-starts` replays that evaluation exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robot_app.learning.checkpoints import POLICY_CHECKPOINT, load_policy, save_policy
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.telemetry import evaluation_passes

SUCCESS_CHECKPOINT = "success.pt"  # the first passing evaluation's deployed parameters
BEST_CHECKPOINT = "best.pt"  # the best evaluation's, pass or not


def _score(evaluation: dict) -> tuple[float, float]:
    """Higher is better: the success rate, then the negated median final distance (m)."""
    distance = evaluation.get("final_distance_m")
    distance = np.inf if distance is None or not np.isfinite(distance) else float(distance)
    return float(evaluation["success_rate"]), -distance


@dataclass(frozen=True)
class BestPolicy:
    """best.pt's parameters: theta (P,) the training ones, deployed (P,) what acted in its
    evaluation, version the policy version they were."""

    theta: np.ndarray
    deployed: np.ndarray
    version: int


class DeliveredPolicy:
    """Keeps success.pt and best.pt of one run folder's checkpoints/ (see the module doc).

    On a resume it reads what the earlier sessions kept, so a pass is never overwritten and the
    best is the best of the whole run."""

    def __init__(self, checkpoint_dir: str | Path, *, success_rate: float, task: str) -> None:
        self.folder, self.criterion, self.task = Path(checkpoint_dir), success_rate, task
        self.passed = (self.folder / SUCCESS_CHECKPOINT).exists()
        best = self.folder / BEST_CHECKPOINT
        # best.pt's parameters, in memory: what a restart (AsyncConfig.restart_drop) goes back to
        self.best: BestPolicy | None = None
        self.best_score = (-1.0, -np.inf)
        if best.exists():
            info = load_policy(best)[1]
            self.best_score = _score(info["evaluation"] or {"success_rate": -1.0})
            self.best = BestPolicy(theta=info["theta"], deployed=info["deployed_theta"],
                                   version=info["version"])

    def offer(self, policy: GaussianMLPPolicy, deployed: np.ndarray, *, version: int,
              steps: int, evaluation: dict) -> tuple[str, ...]:
        """Save the evaluated parameters where they earn it; the file names saved (may be ()).

        policy: holds the training parameters (theta) of the evaluated version; deployed: the
        flat parameters that acted in the evaluation. evaluation: an EvalRecord's fields.
        """
        saved = []
        # plain numbers (a checkpoint holds no numpy scalars); NaN as None, since a policy
        # checkpoint with a NaN anywhere is refused as damaged
        evaluation = {k: (None if not np.isfinite(v) else float(v))
                      if isinstance(v, (float, np.floating)) else v
                      for k, v in evaluation.items()}
        if not self.passed and evaluation_passes(evaluation, self.criterion):
            self._save(SUCCESS_CHECKPOINT, policy, deployed, version, steps, evaluation)
            self.passed = True
            saved.append(SUCCESS_CHECKPOINT)
        score = _score(evaluation)
        if score > self.best_score:
            self._save(BEST_CHECKPOINT, policy, deployed, version, steps, evaluation)
            self.best_score = score
            self.best = BestPolicy(theta=policy.get_flat_params(),
                                   deployed=np.array(deployed, np.float64), version=version)
            saved.append(BEST_CHECKPOINT)
        return tuple(saved)

    def _save(self, name: str, policy, deployed, version: int, steps: int,
              evaluation: dict) -> None:
        save_policy(self.folder / name, policy, deployed, version=version, steps=steps,
                    task=self.task, evaluation=evaluation)


def saved_evaluation(record, episodes) -> dict:
    """What a checkpoint keeps of the evaluation it is saved for: the EvalRecord's fields and
    "reset_seeds", the reset seed of each of `episodes` (steps.Episode: the first set, then the
    confirmation set, as they ran). Raises ValueError when an episode's seed is not known."""
    seeds = [e.reset_seed for e in episodes]
    if any(s is None for s in seeds):
        raise ValueError("an evaluation episode without its reset seed cannot be replayed")
    return {**record.to_record(), "reset_seeds": [int(s) for s in seeds]}


def delivered_policy_path(run_dir: str | Path) -> Path:
    """The checkpoint a run delivers: success.pt if an evaluation passed, else best.pt (the best
    evaluated), else policy.pt (a run without evaluations: its last policy)."""
    folder = Path(run_dir) / "checkpoints"
    for name in (SUCCESS_CHECKPOINT, BEST_CHECKPOINT):
        if (folder / name).exists():
            return folder / name
    return folder / POLICY_CHECKPOINT
