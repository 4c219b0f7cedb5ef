"""Advantage estimation for imagined rollouts: the linear feature baseline and GAE.

Time runs along dim 0 and trajectories along dim 1 everywhere here: rewards (H, M), observations
(H, M, D). Imagined trajectories all have length H and end there (as rllab / garage treat a path
of max length), so the value after the last step is 0.
"""

from __future__ import annotations

import torch
from torch import Tensor

from robot_app.errors import ShapeError


def discounted_returns(rewards: Tensor, gamma: float) -> Tensor:
    """Rewards-to-go sum_{t' >= t} gamma^(t'-t) r_t'. rewards (H, M) -> (H, M)."""
    returns = torch.empty_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        running = rewards[t] + gamma * running
        returns[t] = running
    return returns


def gae(rewards: Tensor, values: Tensor, gamma: float, lam: float) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimation (Schulman et al. 2016).

    rewards (H, M); values (H + 1, M), values[H] the value after the last step (0 at the end of
    a trajectory). Returns advantages (H, M), A_t = sum_l (gamma lam)^l delta_{t+l} with
    delta_t = r_t + gamma V_{t+1} - V_t, and the lambda-returns A_t + V_t (H, M). With lam = 1
    and values[H] = 0 the lambda-returns are the discounted returns-to-go.
    """
    if rewards.ndim != 2 or tuple(values.shape) != (rewards.shape[0] + 1, rewards.shape[1]):
        raise ShapeError(f"gae needs rewards (H, M) and values (H + 1, M), got "
                         f"{tuple(rewards.shape)} and {tuple(values.shape)}")
    advantages = torch.empty_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * values[t + 1] - values[t]
        running = delta + gamma * lam * running
        advantages[t] = running
    return advantages, advantages + values[:-1]


class LinearFeatureBaseline:
    """The rllab / garage linear baseline: V(s_t) = phi(s_t, t) . c, refit on every batch.

    phi = [o, o^2, t/100, (t/100)^2, (t/100)^3, 1] with o = clip(obs, -10, 10), so 2 D + 4
    features; c solves the ridge regression (Phi^T Phi + reg I) c = Phi^T returns, the
    regulariser growing x10 (up to 5 times) while the solution is not finite. Computed in float64.
    Before the first fit, and after a fit that found no finite solution, it predicts 0.
    """

    def __init__(self, reg_coeff: float = 1e-5) -> None:
        self.reg_coeff = reg_coeff
        self.coeffs: Tensor | None = None  # (2 D + 4,) float64

    @staticmethod
    def features(obs: Tensor) -> Tensor:
        """obs (H, M, D) -> features (H, M, 2 D + 4), float64; t = 0..H-1 along dim 0."""
        if obs.ndim != 3:
            raise ShapeError(f"the baseline needs obs (H, M, D), got shape {tuple(obs.shape)}")
        o = obs.detach().double().clamp(-10.0, 10.0)
        steps, batch = obs.shape[:2]
        t = (torch.arange(steps, dtype=torch.float64, device=obs.device) / 100.0)
        t = t.reshape(steps, 1, 1).expand(steps, batch, 1)
        return torch.cat([o, o * o, t, t**2, t**3, torch.ones_like(t)], dim=-1)

    def fit(self, obs: Tensor, returns: Tensor) -> LinearFeatureBaseline:
        """Fit to returns (H, M) observed from obs (H, M, D). Returns self."""
        if tuple(returns.shape) != tuple(obs.shape[:2]):
            raise ShapeError(f"returns {tuple(returns.shape)} do not match obs "
                             f"{tuple(obs.shape)} (H, M)")
        phi = self.features(obs).reshape(-1, 2 * obs.shape[-1] + 4)
        target = returns.detach().double().reshape(-1, 1)
        gram, rhs = phi.T @ phi, phi.T @ target
        eye = torch.eye(gram.shape[0], dtype=gram.dtype, device=gram.device)
        reg = self.reg_coeff
        if not (torch.isfinite(gram).all() and torch.isfinite(rhs).all()):
            # Non-finite returns (imagination that diverged): no baseline beats a NaN one, and
            # MKL's gelsd raises on a NaN input ("Parameter 6 was incorrect") instead of
            # returning one, which took the policy worker down.
            self.coeffs = torch.zeros(gram.shape[0], dtype=gram.dtype, device=gram.device)
            return self
        for _ in range(5):
            # gelsd (SVD): the CPU default, gelsy, returned different last digits for the
            # same input from one call to the next, so the same seed gave another run
            coeffs = torch.linalg.lstsq(gram + reg * eye, rhs, driver="gelsd").solution[:, 0]
            if torch.isfinite(coeffs).all():
                break
            reg *= 10.0
        else:
            coeffs = torch.zeros_like(coeffs)  # non-finite returns: no baseline beats a NaN one
        self.coeffs = coeffs
        return self

    def predict(self, obs: Tensor) -> Tensor:
        """obs (H, M, D) -> predicted returns (H, M), in obs's dtype."""
        if self.coeffs is None:
            return torch.zeros(obs.shape[:2], dtype=obs.dtype, device=obs.device)
        return (self.features(obs) @ self.coeffs).to(obs.dtype)
