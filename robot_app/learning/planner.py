"""An optional planner at act time: MPPI around the policy, on the learned ensemble.

    planner = PolicyMPPI(policy, ensemble, reward_fn, action_scale, PlannerConfig())
    planner.reset()                      # at every episode start (forgets the warm start)
    a = planner.act(obs)                 # obs (23,) -> normalised action (7,) in [-1, 1]

Not part of MB-MPO (issue 16, item 5, "going beyond the paper"). The arm gets the policy's
mean action plus an offset delta (7,), and MPPI searches delta: each control period, `samples`
candidate offsets drawn around the current one (Gaussian, std `noise`), each held constant over
`horizon` imagined steps of the closed loop a_t = clip(pi(s_t) + delta) on every ensemble member.
A candidate's score is its reward (robot_app.rewards, the task's) summed over the horizon and
averaged over the members, so an offset that only one member likes does not win; the new
offset is the softmax-weighted mean of the candidates (temperature in units of the scores'
spread), `iterations` times. The offset carries over from period to period, so it integrates:
what it finds is the steady torque the policy's own feedback leaves out.

Why an offset, and not MPPI's usual per-step perturbations: the learned reach policies stop
25-30 mm from the target in a fixed point of their own feedback (their last actions alternate
in sign around it), and the ensemble predicts that end within a few mm. Perturbations drawn
independently per step average out against that feedback: on a plateaued reach policy the
zero perturbation (the policy alone) scored best among 64 every period, and the episode ended
where the policy does (27.6 mm). A constant offset moves the fixed point itself (11.6 mm on the
same episode). Candidate 0 is the current offset and candidate 1 the policy alone (delta = 0),
so where the models agree that the policy is best, it acts as it would alone.

Actions are normalised (torque = clip(a, -1, 1) x the task's torque limits, N·m), as the
policy's. The reward sees the torques. Everything runs under no_grad, in float32, on the
ensemble's device.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from pydantic import Field

from robot_app.config import FrozenModel
from robot_app.errors import ConfigError
from robot_app.learning.dynamics import DynamicsEnsemble
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.types import OBS_DIM

RewardFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class PlannerConfig(FrozenModel):
    """MPPI's knobs; the defaults fit one 10 Hz period on one core of this project's machine."""

    horizon: int = Field(10, gt=0)  # imagined steps (1 s at 10 Hz)
    samples: int = Field(64, gt=2)  # candidate offsets per period (0: the current, 1: none)
    iterations: int = Field(3, gt=0)  # MPPI refinements per period
    noise: float = Field(0.05, gt=0)  # std of the candidates around the offset (normalised)
    temperature: float = Field(0.1, gt=0)  # softmax temperature, in std of the scores
    # A candidate's score is the members' mean summed reward less this many of their standard
    # deviations: 0 trusts the mean; > 0 shuns offsets the members disagree on (contact).
    pessimism: float = Field(0.0, ge=0)
    seed: int = 0


class PolicyMPPI:
    """MPPI around `policy` (its mean action, closed loop) on `ensemble`; see the module doc.

    reward_fn(obs (..., 23), torque (..., 7) N·m, next_obs (..., 23)) -> (...,) as
    robot_app.rewards.reward with the task bound. action_scale (7,): the torque limits (N·m).
    `policy` acts with its current parameters (set the deployed ones before).
    """

    def __init__(self, policy: GaussianMLPPolicy, ensemble: DynamicsEnsemble, reward_fn: RewardFn,
                 action_scale, config: PlannerConfig | None = None) -> None:
        self.policy, self.ensemble, self.reward_fn = policy, ensemble.eval(), reward_fn
        self.config = config or PlannerConfig()
        self.scale = torch.as_tensor(np.asarray(action_scale, np.float32))
        self.generator = torch.Generator().manual_seed(self.config.seed)
        self.act_dim = int(self.scale.numel())
        self.reset()

    def reset(self) -> None:
        """Forget the offset (call at every episode start)."""
        self.offset = torch.zeros(self.act_dim)

    @torch.no_grad()
    def scores(self, obs: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """obs (23,), offsets (N, A) -> (N,): reward summed over the horizon, mean over the
        members (less `pessimism` times their standard deviation)."""
        k = self.ensemble.ensemble_size
        n = offsets.shape[0]
        members = torch.arange(k).repeat_interleave(n)  # row r: candidate r % n on member r // n
        state = obs.to(torch.float32).expand(k * n, OBS_DIM).clone()
        offset_rows = offsets.repeat(k, 1)
        total = torch.zeros(k * n)
        for _ in range(self.config.horizon):
            mean, _ = self.policy(state)
            action = (mean.to(torch.float32) + offset_rows).clamp(-1.0, 1.0)
            next_state = self.ensemble.predict(state, action, members)
            total += self.reward_fn(state, action * self.scale, next_state).to(torch.float32)
            state = next_state
        per_member = total.view(k, n)
        if self.config.pessimism == 0.0:
            return per_member.mean(0)
        return per_member.mean(0) - self.config.pessimism * per_member.std(0)

    @torch.no_grad()
    def act(self, obs) -> np.ndarray:
        """obs (23,) -> the normalised action (7,) for this period."""
        cfg = self.config
        obs_t = torch.as_tensor(np.asarray(obs, np.float32))
        offset = self.offset
        for _ in range(cfg.iterations):
            candidates = offset + cfg.noise * torch.randn(cfg.samples, self.act_dim,
                                                          generator=self.generator)
            candidates[0], candidates[1] = offset, 0.0  # the current offset; the policy alone
            score = self.scores(obs_t, candidates)
            spread = score.std().clamp_min(1e-6)
            weights = torch.softmax((score - score.max()) / (cfg.temperature * spread), 0)
            offset = (weights[:, None] * candidates).sum(0).clamp(-1.0, 1.0)
        self.offset = offset
        mean, _ = self.policy(obs_t[None])
        return (mean[0].to(torch.float32) + offset).clamp(-1.0, 1.0).double().numpy()


PLANNERS = ("mppi",)  # the names `robot-app eval --planner` takes


def check_planner(planner: str | None) -> None:
    """ConfigError unless planner is None (the policy alone) or a name in PLANNERS."""
    if planner is not None and planner not in PLANNERS:
        raise ConfigError(f"unknown planner {planner!r}: use one of {', '.join(PLANNERS)} "
                          f"(or none, for the policy alone)")


def run_ensemble(run_dir) -> DynamicsEnsemble:
    """The ensemble a run ended with (its checkpoints/model.pt), in eval mode.

    Raises RunError when the run has no model checkpoint (it stopped before the model worker
    saved one) or the file is damaged (robot_app.learning.checkpoints.check_model_checkpoint).
    """
    from pathlib import Path

    from robot_app.learning.checkpoints import check_model_checkpoint
    from robot_app.learning.dynamics import DynamicsConfig, EnsembleTrainer
    from robot_app.runs import RunError, load_checkpoint

    path = Path(run_dir) / "checkpoints" / "model.pt"
    if not path.exists():
        raise RunError(f"{run_dir} has no checkpoints/model.pt, the ensemble the planner plans "
                       f"on: an async run saves it from its first model epoch on, a sequential "
                       f"run keeps none. Evaluate without --planner, or `robot-app resume` an "
                       f"async run that stopped before its model was saved")
    state = load_checkpoint(path)
    trainer_state = state.get("trainer") if isinstance(state, dict) else None
    try:  # the sizes the run trained with; a damaged file is reported by the check below
        dynamics = DynamicsConfig(**trainer_state["config"])
    except Exception:  # noqa: BLE001 - missing, not a dict, or not a DynamicsConfig
        dynamics = DynamicsConfig()
    dynamics = dynamics.model_copy(update={"device": "cpu"})
    check_model_checkpoint(path, dynamics)
    trainer = EnsembleTrainer(dynamics)
    trainer.load_state_dict(state["trainer"])
    return trainer.model.eval()


def planner_for_run(run_dir, policy: GaussianMLPPolicy, task,
                    config: PlannerConfig | None = None) -> PolicyMPPI:
    """MPPI around `policy` (acting with its current parameters) on the run's last ensemble,
    with the task's reward and torque limits (task: a robot_app.tasks.Task)."""
    from robot_app import rewards
    from robot_app.kinematics import task_reward

    bound = task_reward(task)
    return PolicyMPPI(policy, run_ensemble(run_dir),
                      lambda obs, torque, nxt: rewards.reward(obs, torque, nxt, bound),
                      task.torque_limits, config)
