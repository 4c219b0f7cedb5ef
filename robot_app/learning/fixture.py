"""The task's fixture as a hard constraint on imagination: the learned ensemble, except that the
object's first point (the peg's tip on shape matching, the brick's on lego stacking) cannot pass
below the fixture's entry height off its target's axis.

Why: on shape matching every check episode the delivered policies missed (a jam on the box's top
face, the tip about 41 mm above the hole's bottom) is one the run's own ensemble, closed-loop on
the same start, puts inside the hole, as deep as the policy's real insertions (docs/results.md
0.24, `benchmarks/diag_policy_end.py --approach-height 45`). One step at the mouth: the arm stops
on the face, the members predict 13-17 mm further down, all five alike. A policy trained in that
imagination gains nothing by lining up better than the reward's lateral weight asks. The
fixture's geometry is known from the task file (where the object's target is, how deep the
hole or how tall the studs are), as the arm's kinematics are: the gate applies it, and the
ensemble still learns everything else.

The rule, per imagined step (M rows at once, in the base frame): if the first point goes from at
or above `entry_height_m` over its target (base z) to below it, and where it crosses that
height (linear between the two states) it is more than `tolerance_m` off the target across base
z, the step is blocked: the next state is the current one with the joint velocities zeroed,
what the arm does when it lands on the face. Everything else passes unchanged: steps that stay
above, that cross on the axis, and steps that start already below the entry height (inside the
hole, or beside the fixture, where the learned model decides).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from robot_app.errors import ConfigError
from robot_app.types import POINTS_SLICE, QD_SLICE

TIP = slice(POINTS_SLICE.start, POINTS_SLICE.start + 3)  # the first object point's x, y, z


class FixtureEntryGate:
    """An Ensemble (robot_app.learning.imagine) that wraps `ensemble` with the rule of the module
    docstring. tip_target (3,): the first point's target (m, base frame); entry_height_m: the
    fixture's entry above it (m, base z); tolerance_m: how far off the axis (m) the point may
    cross it. Everything but predict (import_params, eval, ...) is the wrapped ensemble's."""

    def __init__(self, ensemble, tip_target: np.ndarray, entry_height_m: float,
                 tolerance_m: float) -> None:
        tip_target = np.asarray(tip_target, dtype=float)
        if tip_target.shape != (3,) or not np.isfinite(tip_target).all():
            raise ConfigError(f"tip_target must be 3 finite coordinates (m), got {tip_target}")
        if not (entry_height_m > 0 and tolerance_m > 0):
            raise ConfigError(f"entry_height_m and tolerance_m must be positive (m), got "
                              f"{entry_height_m} and {tolerance_m}")
        self.ensemble = ensemble
        self.tip_target = tip_target
        self.entry_z = float(tip_target[2] + entry_height_m)  # m, base z
        self.tolerance_m = float(tolerance_m)
        self.blocked = 0  # imagined steps blocked so far (for diagnostics)

    @property
    def ensemble_size(self) -> int:
        return self.ensemble.ensemble_size

    def __getattr__(self, name):  # the wrapped ensemble's other methods and attributes
        if name == "ensemble":  # not set yet (during unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.ensemble, name)

    def predict(self, obs: Tensor, actions: Tensor, members: Tensor) -> Tensor:
        predicted = self.ensemble.predict(obs, actions, members)
        return self.gate(obs.to(predicted.dtype), predicted)

    def gate(self, obs: Tensor, predicted: Tensor) -> Tensor:
        """predicted (M, D) with the blocked rows replaced by obs (M, D), joint velocities 0."""
        before, after = obs[:, TIP], predicted[:, TIP]
        crossing = (before[:, 2] >= self.entry_z) & (after[:, 2] < self.entry_z)
        if not bool(crossing.any()):
            return predicted
        drop = (before[:, 2] - after[:, 2]).clamp_min(1e-12)
        fraction = ((before[:, 2] - self.entry_z) / drop).clamp(0.0, 1.0).unsqueeze(1)
        at_entry = before + fraction * (after - before)
        target = torch.as_tensor(self.tip_target[:2], dtype=predicted.dtype,
                                 device=predicted.device)
        off_axis = torch.linalg.vector_norm(at_entry[:, :2] - target, dim=1)
        blocked = crossing & (off_axis > self.tolerance_m)
        if not bool(blocked.any()):
            return predicted
        self.blocked += int(blocked.sum())
        stopped = obs[blocked].clone()
        stopped[:, QD_SLICE] = 0.0
        gated = predicted.clone()
        gated[blocked] = stopped
        return gated


def entry_height_m(task) -> float:
    """How far above the first point's target (m, base z) the task's fixture begins: the hole's
    depth (shape matching), the studs' height (lego stacking). ConfigError for reach."""
    scene = task.scene
    if scene.kind == "shape_matching":
        return float(scene.hole_depth_m)
    if scene.kind == "lego_stacking":
        return float(scene.stud_height_m)
    raise ConfigError(f"task {task.name!r} ({scene.kind}) has no fixture for "
                      f"imagined_entry_tolerance_m; remove it from the task file")


def imagination_model(task, ensemble):
    """What the policy imagines with: the ensemble, gated by the task's fixture when its task
    file sets imagined_entry_tolerance_m (m), else the ensemble itself."""
    tolerance = task.imagined_entry_tolerance_m
    if tolerance is None:
        return ensemble
    from robot_app.kinematics import target_points

    return FixtureEntryGate(ensemble, target_points(task)[0], entry_height_m(task), tolerance)
