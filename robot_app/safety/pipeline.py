"""The safety pipeline: small pure stages, each (torques, context) -> torques, in a fixed order.

    1 finite      any NaN/inf in the policy torques -> zero torque (the layer latches a fault)
    2 joint_limit inside position_margin of a limit: drop the torque pushing further into it,
                  add damping -limit_damping * qd while moving towards it
    3 velocity    |qd| above the limit: drop the torque accelerating further, add damping
                  -velocity_damping * qd opposing the motion
    4 workspace   (only with a box) an object point outside the box, or no finite points to
                  check: replace the command by a damping hold, -velocity_damping * qd, which
                  brings the arm to rest without guessing a direction (the layer has no
                  kinematics); bringing it back inside is the job of a reset
    5 clamp       |tau| <= torque_limit
    6 rate_limit  |tau - tau_last| <= torque_rate_limit * control_period

Clamp and rate limit come last so nothing an earlier stage adds can leave the limits; the rate
limit keeps the clamp's bounds because tau_last, an earlier output, is within them. A stage
that does not act returns its input object itself, so `out is not tau` tells that it acted.
Stages never modify their input, keep no state and do no I/O. Damping torques saturate at the
torque limit before they are added (by clipping qd), so no product can overflow.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from robot_app.safety.limits import SafetyLimits
from robot_app.types import N_JOINTS


@dataclass(frozen=True, slots=True)
class StageContext:
    """What the stages may look at. q: (7,) rad, qd: (7,) rad/s, both finite. points: (3, 3) m,
    base frame, or None. tau_last: (7,) N·m, the last command sent (within the limits)."""

    q: np.ndarray
    qd: np.ndarray
    points: np.ndarray | None
    tau_last: np.ndarray
    limits: SafetyLimits


Stage = Callable[[np.ndarray, StageContext], np.ndarray]
_ZERO = np.zeros(N_JOINTS)
_ZERO.flags.writeable = False


def _damping(gain: np.ndarray, saturation: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """-gain * qd (N·m), with qd clipped so that the result stays within the torque limit."""
    return -gain * np.clip(qd, -saturation, saturation)


def check_finite(tau: np.ndarray, ctx: StageContext) -> np.ndarray:
    """Zero torque if any policy torque is NaN or inf (the layer then latches a fault)."""
    if np.isfinite(tau).all():
        return tau
    return _ZERO.copy()


def guard_joint_limits(tau: np.ndarray, ctx: StageContext) -> np.ndarray:
    """Within position_margin of a limit (or past it): no torque pushing further into it, and
    damping -limit_damping * qd on the joints moving towards it."""
    lim = ctx.limits
    upper = ctx.q >= lim.upper_guard_rad
    lower = ctx.q <= lim.lower_guard_rad
    if not (upper | lower).any():
        return tau
    pushing = (upper & (tau > 0.0)) | (lower & (tau < 0.0))
    towards = (upper & (ctx.qd > 0.0)) | (lower & (ctx.qd < 0.0))
    if not (pushing.any() or towards.any()):
        return tau
    damping = _damping(lim.limit_damping_nm_s_per_rad, lim.limit_damping_saturation_rad_s, ctx.qd)
    return np.where(pushing, 0.0, tau) + np.where(towards, damping, 0.0)


def guard_velocity(tau: np.ndarray, ctx: StageContext) -> np.ndarray:
    """Where |qd| > velocity_limit: no torque along the motion, and damping opposing it."""
    lim = ctx.limits
    qd = ctx.qd
    over = np.abs(qd) > lim.velocity_limit_rad_s
    if not over.any():
        return tau
    # Sign tests, not tau * qd: the product of two huge finite values overflows.
    along = over & (((tau > 0.0) & (qd > 0.0)) | ((tau < 0.0) & (qd < 0.0)))
    damping = _damping(lim.velocity_damping_nm_s_per_rad, lim.velocity_damping_saturation_rad_s, qd)
    return np.where(along, 0.0, tau) + np.where(over, damping, 0.0)


def damping_hold(ctx: StageContext) -> np.ndarray:
    """The hold command: -velocity_damping * qd (N·m), within the torque limit."""
    lim = ctx.limits
    return _damping(lim.velocity_damping_nm_s_per_rad, lim.velocity_damping_saturation_rad_s, ctx.qd)


def guard_workspace(tau: np.ndarray, ctx: StageContext) -> np.ndarray:
    """With a workspace box: a damping hold unless every object point is finite and inside it
    (missing points fail closed). Without a box: does nothing."""
    lim = ctx.limits
    if lim.workspace_lower_m is None:
        return tau
    points = ctx.points
    if points is not None and ((points >= lim.workspace_lower_m)
                               & (points <= lim.workspace_upper_m)).all():
        return tau  # NaN compares False, so a NaN point counts as outside
    return damping_hold(ctx)


def clamp(tau: np.ndarray, ctx: StageContext) -> np.ndarray:
    """|tau| <= torque_limit, per joint."""
    limit = ctx.limits.torque_limit_nm
    if (np.abs(tau) <= limit).all():
        return tau
    return np.clip(tau, -limit, limit)


def rate_limit(tau: np.ndarray, ctx: StageContext) -> np.ndarray:
    """|tau - tau_last| <= torque_rate_limit * control_period, per joint."""
    step = ctx.limits.max_step_nm
    if (np.abs(tau - ctx.tau_last) <= step).all():
        return tau
    return np.clip(tau, ctx.tau_last - step, ctx.tau_last + step)


# The fixed order of the pipeline. Nothing but this tuple decides it.
STAGES: tuple[tuple[str, Stage], ...] = (
    ("finite", check_finite),
    ("joint_limit", guard_joint_limits),
    ("velocity", guard_velocity),
    ("workspace", guard_workspace),
    ("clamp", clamp),
    ("rate_limit", rate_limit),
)
STAGE_NAMES: tuple[str, ...] = tuple(name for name, _ in STAGES)
# A hold (watchdog or explicit) replaces the command, then goes through the last two stages.
HOLD_STAGES: tuple[tuple[str, Stage], ...] = STAGES[-2:]


def run(tau: np.ndarray, ctx: StageContext,
        stages: tuple[tuple[str, Stage], ...] = STAGES) -> tuple[np.ndarray, tuple[str, ...]]:
    """Apply `stages` in order to tau ((7,) float64, N·m). Returns the command and the names of
    the stages that changed it. A non-finite command stops the pipeline at once with zero
    torque: it is not rate-limited, and ("finite",) names the cause."""
    acted: list[str] = []
    for name, stage in stages:
        out = stage(tau, ctx)
        if out is not tau:
            acted.append(name)
            if name == "finite":
                return out, ("finite",)
            tau = out
    return tau, tuple(acted)
