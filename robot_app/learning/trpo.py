"""The trust-region step of ME-TRPO and of MB-MPO's outer update (rllab / meta_mb's
ConjugateGradientOptimizer): natural gradient by conjugate gradient on Fisher-vector products of
the mean KL, then a backtracking line search inside the trust region.

    stats = trpo_step(policy, objective, cfg)   # cfg: a TRPOConfig (robot_app.learning.improvers)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from robot_app.learning.policy import GaussianMLPPolicy

if TYPE_CHECKING:  # improvers imports this module: the config class only for the annotation
    from robot_app.learning.improvers import TRPOConfig


def conjugate_gradient(fvp: Callable[[Tensor], Tensor], b: Tensor, iters: int,
                       residual_tol: float = 1e-10) -> Tensor:
    """Approximately solve F x = b with `iters` CG iterations; b (P,) -> x (P,)."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    r_dot_r = r @ r
    for _ in range(iters):
        if r_dot_r < residual_tol:
            break
        fp = fvp(p)
        alpha = r_dot_r / (p @ fp)
        x, r = x + alpha * p, r - alpha * fp
        new_r_dot_r = r @ r
        p = r + (new_r_dot_r / r_dot_r) * p
        r_dot_r = new_r_dot_r
    return x


def _flat_grad(output: Tensor, params: list[Tensor], **kwargs) -> Tensor:
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(output, params, **kwargs)])


def _set_flat(params: list[Tensor], flat: Tensor) -> None:
    with torch.no_grad():  # in place: optimizers and callers keep their references
        for p, chunk in zip(params, flat.split([p.numel() for p in params])):
            p.copy_(chunk.view_as(p))


def trpo_step(policy: GaussianMLPPolicy, objective: Callable[[bool], tuple[Tensor, Tensor]],
              cfg: TRPOConfig) -> dict[str, float]:
    """One TRPO step on the policy's parameters, in place.

    objective(create_graph) -> (surrogate to maximise, mean KL to the sampling policy), both
    scalars computed at the current parameters (create_graph: whether the caller's own inner
    gradients must keep their graph). Natural gradient by CG with Fisher-vector products of the
    mean KL, then a backtracking line search that accepts the first step with KL <= max_kl and
    a better surrogate; if none does (a NaN anywhere fails both tests), the parameters are
    restored and the stats say accepted = 0.
    """
    params = list(policy.parameters())
    surr, kl = objective(True)
    g = _flat_grad(surr, params, retain_graph=True)  # policy (meta-)gradient
    grad_kl = _flat_grad(kl, params, create_graph=True)

    def fvp(v: Tensor) -> Tensor:  # (Hessian of the mean KL) v + damping v
        return _flat_grad(grad_kl @ v, params, retain_graph=True) + cfg.cg_damping * v

    direction = conjugate_gradient(fvp, g, cfg.cg_iters)
    # The largest step along `direction` whose quadratic KL model equals max_kl:
    full_step = math.sqrt(2.0 * cfg.max_kl / (float(direction @ fvp(direction)) + 1e-8)) * direction
    old = torch.nn.utils.parameters_to_vector(params).detach().clone()
    surr_before = float(surr.detach())
    del grad_kl, surr, kl  # free the second-order graph before the line search

    for backtracks in range(cfg.backtrack_iters):
        _set_flat(params, old + cfg.backtrack_ratio**backtracks * full_step)
        new_surr, new_kl = (float(x.detach()) for x in objective(False))
        if new_kl <= cfg.max_kl and new_surr > surr_before:
            return {"loss_before": -surr_before, "loss_after": -new_surr, "kl": new_kl,
                    "accepted": 1.0, "backtracks": float(backtracks)}
    _set_flat(params, old)
    return {"loss_before": -surr_before, "loss_after": -surr_before, "kl": 0.0,
            "accepted": 0.0, "backtracks": float(cfg.backtrack_iters)}
