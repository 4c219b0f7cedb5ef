"""The safety layer: limits fail closed, every stage does its one job, and no input escapes."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_app.calibration import load_calibration
from robot_app.errors import SafetyError
from robot_app.robot.urdf import arm_joint_limits
from robot_app.safety import STAGE_NAMES, SafetyLayer, SafetyLimits
from robot_app.tasks import load_task
from robot_app.types import ARM_JOINT_NAMES, N_JOINTS, JointState

LIMITED = [i for i, n in enumerate(ARM_JOINT_NAMES) if not arm_joint_limits()[n].continuous]
CONTINUOUS = [i for i in range(N_JOINTS) if i not in LIMITED]


@functools.cache
def limits(**overrides) -> SafetyLimits:
    return SafetyLimits.from_task(load_task("reach"), load_calibration("sim"), **overrides)


def middle_q() -> np.ndarray:
    lim = limits()
    q = np.zeros(N_JOINTS)
    q[LIMITED] = (lim.position_lower_rad[LIMITED] + lim.position_upper_rad[LIMITED]) / 2
    return q


def state(q=None, qd=None, faults=(), at: float = 0.0) -> JointState:
    """A reading taken at monotonic time `at` (s): pass the `now` of the command built from
    it, so the state is fresh (the layer zeroes commands built from old states)."""
    q = middle_q() if q is None else np.asarray(q, float)
    qd = np.zeros(N_JOINTS) if qd is None else np.asarray(qd, float)
    return JointState(q, qd, np.zeros(N_JOINTS), at, at, tuple(faults))


def ramp_up(layer: SafetyLayer, tau: np.ndarray, steps: int = 20) -> np.ndarray:
    for k in range(steps):
        out = layer.filter(tau, state(at=0.1 * k), now=0.1 * k).torques
    return out


# --- every input gives a command within the limits ---------------------------------------

any_float = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                      st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0]))
finite = st.floats(allow_nan=False, allow_infinity=False)
joint_floats = functools.partial(st.lists, min_size=N_JOINTS, max_size=N_JOINTS)
step_input = st.tuples(joint_floats(any_float), joint_floats(st.one_of(finite, st.floats(-4, 4))),
                       joint_floats(st.one_of(finite, st.floats(-5, 5))))


@settings(max_examples=300, deadline=None)
@given(st.lists(step_input, min_size=1, max_size=12), st.booleans())
def test_any_torques_in_any_finite_state_give_finite_torques_within_the_limits(steps, box):
    lim = limits(**(dict(workspace_lower_m=(-1, -1, 0), workspace_upper_m=(1, 1, 2)) if box else {}))
    layer = SafetyLayer(lim)
    previous = np.zeros(N_JOINTS)
    for k, (tau, q, qd) in enumerate(steps):
        command = layer.filter(np.array(tau), state(q, qd, at=0.1 * k), points=np.full(9, 0.5),
                               now=0.1 * k)
        out = command.torques
        assert command.sealed and out.shape == (N_JOINTS,) and np.isfinite(out).all()
        assert (np.abs(out) <= lim.torque_limit_nm).all()
        if command.zero_reason:
            assert (out == 0.0).all() and not command.enable
            layer.reset()
        else:
            assert (np.abs(out - previous) <= lim.max_step_nm + 1e-12).all()
        previous = out


def test_a_nan_torque_gives_zero_torque_and_a_fault_that_stays_until_reset():
    layer = SafetyLayer(limits())
    ramp_up(layer, np.full(N_JOINTS, 0.5))
    bad = np.full(N_JOINTS, 0.5)
    bad[3] = np.nan
    command = layer.filter(bad, state(at=10.0), now=10.0)
    assert (command.torques == 0).all() and command.stages == ("finite",)
    assert layer.faulted and "not finite" in command.zero_reason
    for k in range(20):
        later = layer.filter(np.full(N_JOINTS, 0.5), state(at=10.1 + 0.1 * k), now=10.1 + 0.1 * k)
        assert (later.torques == 0).all() and later.zero_reason
    assert "not finite" in layer.reset()["fault"] and not layer.faulted
    assert (layer.filter(np.full(N_JOINTS, 0.5), state(at=20.0), now=20.0).torques == 0.5).all()
    assert layer.counters["faults"] == 1 and layer.counters["finite"] == 1


@pytest.mark.parametrize("bad", [np.ones(6), np.ones((7, 1)), [1.0] * 8, "seven", None, object(),
                                 np.ones(7, complex), np.ones(7, bool)],
                         ids=["6", "7x1", "8", "str", "None", "object", "complex", "bool"])
def test_wrong_shaped_or_non_numeric_torques_latch_a_fault_instead_of_raising(bad):
    layer = SafetyLayer(limits())
    command = layer.filter(bad, state(), now=0.0)
    assert (command.torques == 0).all() and layer.faulted and "policy torques" in layer.reason


def test_an_estop_sends_zero_at_once_and_stays_latched_until_reset():
    lim = limits(torque_rate_limit_nm_per_s=5.0)  # 0.5 N·m per period
    layer = SafetyLayer(lim)
    full = ramp_up(layer, lim.torque_limit_nm)
    assert np.allclose(full, lim.torque_limit_nm)  # far more than one rate-limit step from zero
    assert (layer.estop("operator pressed the button", now=5.0).torques == 0).all()
    for k in range(50):
        command = layer.filter(lim.torque_limit_nm, state(at=5.1 + 0.1 * k), now=5.1 + 0.1 * k)
        assert (command.torques == 0).all() and "operator" in command.zero_reason
    assert layer.estopped and layer.reset() == {"estop": "operator pressed the button", "fault": ""}
    after = layer.filter(lim.torque_limit_nm, state(at=20.0), now=20.0).torques
    assert np.allclose(after, lim.max_step_nm)  # ramps up again from zero


# --- the guards -------------------------------------------------------------------------

@pytest.mark.parametrize("joint", LIMITED, ids=[ARM_JOINT_NAMES[i] for i in LIMITED])
@pytest.mark.parametrize("side", ["upper", "lower"])
def test_the_joint_limit_guard_removes_torque_pushing_into_a_limit_but_not_away(joint, side):
    lim = limits()
    q = middle_q()
    sign = 1.0 if side == "upper" else -1.0
    bound = lim.position_upper_rad if side == "upper" else lim.position_lower_rad
    q[joint] = bound[joint] - sign * lim.position_margin_rad[joint] / 2
    tau = np.full(N_JOINTS, 0.5)
    tau[joint] = sign * 0.5
    command = SafetyLayer(lim).filter(tau, state(q), now=0.0)
    assert command.torques[joint] == 0.0 and command.stages == ("joint_limit",)
    assert np.delete(command.torques, joint).tolist() == np.delete(tau, joint).tolist()
    tau[joint] = -sign * 0.5
    assert SafetyLayer(lim).filter(tau, state(q), now=0.0).torques.tolist() == tau.tolist()


@pytest.mark.parametrize("joint", LIMITED, ids=[ARM_JOINT_NAMES[i] for i in LIMITED])
def test_the_joint_limit_guard_damps_motion_towards_a_limit(joint):
    lim = limits()
    q, qd = middle_q(), np.zeros(N_JOINTS)
    q[joint] = lim.position_upper_rad[joint] - 0.01
    qd[joint] = 0.2
    out = SafetyLayer(lim).filter(np.zeros(N_JOINTS), state(q, qd), now=0.0).torques
    assert out[joint] == pytest.approx(-lim.limit_damping_nm_s_per_rad[joint] * 0.2)


@given(joint_floats(st.floats(-0.9, 0.9)))
def test_the_guards_leave_a_command_alone_away_from_the_limits_and_on_continuous_joints(frac):
    lim = limits()
    q = middle_q()
    q[CONTINUOUS] = 1e6  # a continuous joint has no position limit
    tau = np.asarray(frac) * lim.torque_limit_nm * 0.5
    command = SafetyLayer(lim).filter(tau, state(q), now=0.0)
    assert command.stages == () and command.torques.tolist() == tau.tolist()


@pytest.mark.parametrize("joint", range(N_JOINTS), ids=ARM_JOINT_NAMES)
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_the_velocity_guard_opposes_overspeed_and_drops_torque_along_it(joint, direction):
    lim = limits()
    qd, tau = np.zeros(N_JOINTS), np.zeros(N_JOINTS)
    qd[joint] = direction * 1.5 * lim.velocity_limit_rad_s[joint]
    tau[joint] = direction * 0.5  # along the motion: dropped
    damping = -lim.velocity_damping_nm_s_per_rad[joint] * qd[joint]  # within every limit here
    command = SafetyLayer(lim).filter(tau, state(qd=qd), now=0.0)
    assert command.stages == ("velocity",) and command.torques[joint] * direction < 0
    assert command.torques[joint] == pytest.approx(damping)
    braking = SafetyLayer(lim).filter(-tau, state(qd=qd), now=0.0).torques[joint]
    assert braking == pytest.approx(-tau[joint] + damping)  # braking torque kept


def test_the_workspace_box_holds_with_damping_when_a_point_leaves_it_or_is_missing():
    lim = limits(workspace_lower_m=(-1.0, -1.0, 0.0), workspace_upper_m=(1.0, 1.0, 2.0))
    qd = np.full(N_JOINTS, 0.3)
    hold = -lim.velocity_damping_nm_s_per_rad * 0.3
    inside, outside = np.full((3, 3), 0.5), np.full((3, 3), 0.5)
    outside[2, 0] = 1.2
    tau = np.full(N_JOINTS, 0.5)
    assert "workspace" not in SafetyLayer(lim).filter(tau, state(qd=qd), inside, 0.0).stages
    for points in (outside, outside.ravel(), None, np.full(9, np.nan)):
        command = SafetyLayer(lim).filter(tau, state(qd=qd), points, 0.0)
        assert command.stages == ("workspace",) and np.allclose(command.torques, hold)


def test_the_watchdog_holds_with_damping_after_two_periods_without_a_fresh_command():
    lim = limits()
    layer = SafetyLayer(lim)
    tau, qd = np.full(N_JOINTS, 0.5), np.full(N_JOINTS, 0.4)
    assert layer.filter(tau, state(qd=qd), now=0.0, fresh=True).torques.tolist() == tau.tolist()
    stale = layer.filter(tau, state(qd=qd, at=0.1), now=0.1, fresh=False)
    assert stale.torques.tolist() == tau.tolist() and layer.counters["watchdog_trips"] == 0
    tripped = layer.filter(tau, state(qd=qd, at=0.2), now=0.2, fresh=False)
    assert tripped.stages == ("watchdog",) and layer.counters["watchdog_trips"] == 1
    assert np.allclose(tripped.torques, -lim.velocity_damping_nm_s_per_rad * 0.4)
    fresh_again = layer.filter(tau, state(qd=qd, at=0.3), now=0.3, fresh=True)
    assert fresh_again.torques.tolist() == tau.tolist()
    never_fresh = SafetyLayer(lim).filter(tau, state(qd=qd), now=0.0, fresh=False)
    assert never_fresh.stages == ("watchdog",)


def test_hold_is_a_damping_command_within_the_torque_limit():
    lim = limits()
    layer = SafetyLayer(lim)
    fast = np.full(N_JOINTS, 1e6)
    for k in range(10):
        command = layer.hold(state(qd=fast, at=0.1 * k), now=0.1 * k)
    assert command.stages[0] == "hold" and np.allclose(command.torques, -lim.torque_limit_nm)
    assert layer.counters["holds"] == 10 and not command.zero_reason


def test_the_stages_name_what_changed_the_command_in_pipeline_order():
    lim = limits()
    layer = SafetyLayer(lim)
    ramp_up(layer, -lim.torque_limit_nm)
    q = middle_q()
    q[0] = lim.position_upper_rad[0]
    command = layer.filter(np.full(N_JOINTS, 1e300), state(q, at=5.0), now=5.0)
    assert command.stages == ("joint_limit", "clamp", "rate_limit")
    assert list(command.stages) == sorted(command.stages, key=STAGE_NAMES.index)
    expected = np.minimum(lim.max_step_nm - lim.torque_limit_nm, lim.torque_limit_nm)
    assert command.torques[0] == 0.0 and np.allclose(command.torques, expected)
    counters = SafetyLayer(lim).counters
    assert set(STAGE_NAMES) <= set(counters) and not any(counters.values())


# --- bad states ---------------------------------------------------------------------------

INF_AT_2 = np.where(np.arange(N_JOINTS) == 2, np.inf, 0.0)


@pytest.mark.parametrize("bad, why", [
    (dict(faults=("l_wrist_roll_joint stale",)), "wrist_roll_joint stale"),
    (dict(q=INF_AT_2), "not finite"), (dict(qd=INF_AT_2), "not finite")], ids=["faults", "inf q", "inf qd"])
def test_a_faulty_or_non_finite_joint_state_latches_a_fault_with_its_reason(bad, why):
    layer = SafetyLayer(limits())
    command = layer.filter(np.full(N_JOINTS, 0.5), state(**bad), now=0.0)
    assert (command.torques == 0).all() and layer.faulted and why in layer.reason
    assert (layer.filter(np.full(N_JOINTS, 0.5), state(at=0.1), now=0.1).torques == 0).all()


def test_a_wrong_shaped_joint_state_is_a_programming_error_that_raises_and_latches():
    layer = SafetyLayer(limits())
    with pytest.raises(SafetyError, match=r"shape \(7,\)"):
        layer.filter(np.zeros(N_JOINTS), state(q=np.zeros(6)), now=0.0)
    assert layer.faulted


# --- the state's age and the measured torque (issue 14, item 12) ----------------------------

def test_a_command_built_from_a_state_older_than_the_limit_is_zero_torque_named_and_not_latched():
    lim = limits()
    assert lim.max_state_age_s == pytest.approx(3 * lim.control_period_s)  # a few periods
    layer = SafetyLayer(lim)
    ramp_up(layer, np.full(N_JOINTS, 0.5))
    old = state(at=5.0 - 5.0)  # a reading taken 5 s before the command
    for command in (layer.filter(np.full(N_JOINTS, 0.5), old, now=5.0), layer.hold(old, now=5.1)):
        assert (command.torques == 0).all() and command.stages == ("stale_state",)
        assert not command.enable and "stale state: 5" in command.zero_reason
    for bad in (state(at=10.0), state(at=np.nan)):  # stamped in the future, or not at all
        command = layer.filter(np.full(N_JOINTS, 0.5), bad, now=5.2)
        assert (command.torques == 0).all() and command.stages == ("stale_state",)
    assert layer.counters["stale_states"] == 4 and not layer.faulted  # a hold, not a latch
    fresh = layer.filter(np.full(N_JOINTS, 0.5), state(at=5.3), now=5.3 + 0.9 * lim.watchdog_s)
    assert np.allclose(fresh.torques, np.minimum(0.5, lim.max_step_nm))  # ramps up from zero


def test_a_state_stamped_by_the_real_clock_5_s_ago_gets_no_torque():
    import time

    reading = state()
    reading = JointState(reading.q, reading.qd, reading.tau, time.monotonic() - 5.0, 0.0)
    command = SafetyLayer(limits()).filter(np.full(N_JOINTS, 0.5), reading)  # now: the clock
    assert (command.torques == 0).all() and "stale state" in command.zero_reason


class Readings:
    """Readings with a measured torque, each one new (its robot_time advances)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self, tau, new: bool = True) -> JointState:
        self.t += 0.1 if new else 0.0
        reading = state(at=self.t)
        return JointState(reading.q, reading.qd, np.asarray(tau, float), self.t, self.t)


def test_a_measured_torque_off_the_commands_latches_a_named_fault_after_n_readings():
    lim = limits()
    layer, measured = SafetyLayer(lim), Readings()
    n = lim.torque_mismatch_periods
    sent = [layer.filter(np.full(N_JOINTS, 0.1 + 0.4 * k), state(at=0.1 * k),
                         now=0.1 * k).torques for k in range(3)]
    for _ in range(2 * n):
        assert layer.check_torque(measured(sent[-1]))  # what we commanded
        assert layer.check_torque(measured(sent[-3]))  # late: measured before the last two
    off = sent[-1].copy()
    off[5] += 3 * lim.torque_tolerance_nm[5]  # the wrist-flex drive applies something else
    for _ in range(n - 1):
        assert layer.check_torque(measured(off)) and not layer.faulted
    assert layer.check_torque(measured(sent[-1]))  # agreeing again restarts the count
    for _ in range(n - 1):
        assert layer.check_torque(measured(off))
    for _ in range(3):  # the same measurement again (robot_time unchanged) is not counted
        assert layer.check_torque(measured(off, new=False)) and not layer.faulted
    assert not layer.check_torque(measured(off))
    assert layer.hardware_faulted and layer.fault_kind == "torque_mismatch"
    assert "l_wrist_flex_joint: measured" in layer.reason
    assert (layer.filter(np.full(N_JOINTS, 0.5), state(at=9.0), now=9.0).torques == 0).all()
    assert layer.clear_policy_fault() == "" and layer.faulted  # an episode boundary clears nothing
    layer.reset()
    assert layer.fault_kind == "" and layer.check_torque(measured(np.full(N_JOINTS, np.nan)))


def test_the_torque_tolerance_allows_the_can_protocols_quantization_with_a_calibration():
    from robot_app.hal.can import frames
    from robot_app.safety import limits as limits_module

    assert limits_module.CAN_TORQUE_STEP_MOTOR_NM == frames.COMMAND_TORQUE_STEP
    assert limits_module.CAN_TORQUE_STEP_MOTOR_NM == frames.STATE_TORQUE_STEP
    example = load_calibration("pr2_left_arm.example")
    task = load_task("reach")
    plain, with_cal = SafetyLimits.from_task(task), SafetyLimits.from_task(task, example)
    assert np.allclose(with_cal.torque_tolerance_nm - 0.1 * with_cal.torque_limit_nm,
                       plain.torque_tolerance_nm - 0.1 * plain.torque_limit_nm
                       + 2 * 0.001 * example.gear_ratios)
    with pytest.raises(SafetyError, match="torque_mismatch_periods"):
        plain.replace(torque_mismatch_periods=0)
    with pytest.raises(SafetyError, match="state_timeout_s"):
        plain.replace(state_timeout_s=np.inf)


# --- limits are validated data --------------------------------------------------------------

PER_JOINT = ["torque_limit_nm", "velocity_limit_rad_s", "position_margin_rad",
             "torque_rate_limit_nm_per_s", "limit_damping_nm_s_per_rad",
             "velocity_damping_nm_s_per_rad"]


@pytest.mark.parametrize("field", PER_JOINT)
@pytest.mark.parametrize("bad", [np.nan, np.inf, 0.0, -1.0])
def test_a_nan_inf_zero_or_negative_limit_is_refused_naming_the_field_and_joint(field, bad):
    values = np.array(getattr(limits(), field), dtype=float)
    values[5] = bad
    with pytest.raises(SafetyError, match=rf"{field}.*l_wrist_flex_joint"):
        limits().replace(**{field: values})


@pytest.mark.parametrize("field, joint, bad", [
    ("position_lower_rad", 0, np.nan), ("position_upper_rad", 3, np.nan),
    ("position_lower_rad", 1, np.inf), ("position_upper_rad", 1, -np.inf),
    ("position_lower_rad", 2, -np.inf), ("position_upper_rad", 4, 1.0),
    ("position_upper_rad", 0, -0.7)])
def test_position_limits_are_finite_ordered_or_both_infinite_for_a_continuous_joint(field, joint, bad):
    values = np.array(getattr(limits(), field), dtype=float)
    values[joint] = bad
    with pytest.raises(SafetyError, match=rf"position_.*{ARM_JOINT_NAMES[joint]}"):
        limits().replace(**{field: values})


@pytest.mark.parametrize("changes", [{"watchdog_periods": 0}, {"control_period_s": np.nan},
                                     {"control_period_s": -0.1}, {"workspace_lower_m": (0, 0, 0)},
                                     {"workspace_lower_m": (0, 0, 0), "workspace_upper_m": (1, 1, 0)},
                                     {"torque_limit_nm": np.ones(6)}])
def test_scalar_and_workspace_limits_are_validated_naming_the_field(changes):
    with pytest.raises(SafetyError, match=list(changes)[-1]):
        limits().replace(**changes)


def test_from_task_takes_the_minimum_of_task_calibration_and_urdf():
    task = load_task("reach")
    urdf = arm_joint_limits()
    effort = np.array([urdf[n].effort for n in ARM_JOINT_NAMES])
    velocity = np.array([urdf[n].velocity for n in ARM_JOINT_NAMES])
    strong = dict.fromkeys(ARM_JOINT_NAMES, 25.0) | {"l_shoulder_pan_joint": 5.0}
    strong_task = task.model_copy(update={"control": task.control.model_copy(
        update={"torque_limits_nm": strong})})
    example = load_calibration("pr2_left_arm.example")
    only_urdf = SafetyLimits.from_task(strong_task)
    assert only_urdf.torque_limit_nm.tolist() == [5, 25, 25, 25, 25, 10, 10]  # URDF wrist 10
    assert only_urdf.velocity_limit_rad_s.tolist() == velocity.tolist()
    with_cal = SafetyLimits.from_task(strong_task, example)
    assert with_cal.torque_limit_nm.tolist() == [5, 20, 15, 15, 10, 6, 6]
    assert with_cal.velocity_limit_rad_s.tolist() == np.minimum(example.velocity_limits,
                                                                velocity).tolist()
    reach = SafetyLimits.from_task(task, load_calibration("sim"))
    assert reach.torque_limit_nm.tolist() == np.minimum(task.torque_limits, effort).tolist()
    assert reach.control_period_s == task.control_period_s
    assert reach.position_upper_rad[3] == urdf["l_elbow_flex_joint"].upper
    assert np.isinf(reach.position_lower_rad[CONTINUOUS]).all()


def test_from_task_overrides_only_tighten_limits_and_unknown_names_are_refused():
    tight = SafetyLimits.from_task(load_task("reach"), torque_limit_nm=[50, 2, 50, 50, 50, 50, 50])
    assert tight.torque_limit_nm.tolist() == [10, 2, 3, 3, 1, 1, 1]
    with pytest.raises(SafetyError, match="torque_limit"):
        SafetyLimits.from_task(load_task("reach"), torque_limits=1.0)
    with pytest.raises(SafetyError, match="velocity_limit_rad_s.*l_shoulder_pan_joint"):
        SafetyLimits.from_task(load_task("reach"), velocity_limit_rad_s=np.nan)
