"""The PR2 left arm in MuJoCo, derived from example-robot-data's pr2.urdf with mujoco.MjSpec.

The model is built in memory at load time (about 40 ms), so there is one source of truth (the
installed URDF/SRDF plus `models/pr2/nominal_pose.toml`) and no rounding: an MJCF export prints
6 significant digits, which would move the object points by up to ~1e-6 m against Pinocchio.
`robot-app models build` writes the same model as MJCF files (with meshes beside them) for
inspection in a viewer.

Derivation (also in models/pr2/README.md):
 1. resolve `package://` mesh URIs to the installed package and inject the MuJoCo compiler
    options the URDF needs (balanced inertias, visuals kept, static bodies not fused);
 2. lock every joint except the 7 left-arm joints at the nominal pose by folding its
    displacement into the child body's pose, then delete it (and the gripper mimic equalities);
    delete the empty frame-only links;
 3. exclude contacts between the link pairs the SRDF disables (the raw model self-collides at
    q=0), and let the compiler fuse the links that no longer move into their parents;
 4. gravity-compensate every body (the real PR2 arm is passively counterbalanced);
 5. one torque motor per arm joint, named after the joint, ctrlrange = ±URDF effort (N·m);
 6. 2 ms timestep (10 Hz control = 50 physics steps per action).
The world origin is the robot's base_footprint: all coordinates are in that frame.
"""

from __future__ import annotations

import functools
import re
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from robot_app.config import FiniteFloat, FrozenModel, load_toml_model
from robot_app.errors import AssetError
from robot_app.paths import models_dir
from robot_app.robot.urdf import arm_joint_limits, resolve_package_uri, srdf_path, urdf_path
from robot_app.types import ARM_JOINT_NAMES

TIMESTEP_S = 0.002  # physics step (s); 50 steps per 10 Hz control period
MUJOCO_COMPILER_OPTIONS = (
    '<mujoco><compiler balanceinertia="true" discardvisual="false" fusestatic="false"/></mujoco>'
)


class NominalPose(FrozenModel):
    """models/pr2/nominal_pose.toml: positions (m or rad) of the locked non-arm joints."""

    schema_version: int = 1
    joints: dict[str, FiniteFloat]
    contact_excludes: tuple[tuple[str, str], ...] = ()


@functools.cache
def _nominal_pose_file() -> NominalPose:
    return load_toml_model(NominalPose, models_dir() / "nominal_pose.toml")


@functools.cache
def nominal_pose() -> dict[str, float]:
    """Locked joint positions keyed by joint name (joints not listed are locked at 0)."""
    pose = _nominal_pose_file().joints
    arm = set(pose) & set(ARM_JOINT_NAMES)
    if arm:
        raise AssetError(f"nominal_pose.toml must not set the arm joints {sorted(arm)}")
    return dict(pose)


@functools.cache
def srdf_disabled_collision_pairs() -> tuple[tuple[str, str], ...]:
    """(link1, link2) pairs whose contacts the SRDF disables."""
    root = ET.parse(srdf_path()).getroot()
    return tuple((e.get("link1"), e.get("link2")) for e in root.iter("disable_collisions"))


@functools.cache
def _prepared_urdf_text() -> str:
    text = urdf_path().read_text(encoding="utf-8")
    text = re.sub(
        r"package://example-robot-data/robots/pr2_description/[^\"']+",
        lambda match: resolve_package_uri(match.group(0)),
        text,
    )
    text, count = re.subn(r"(<robot\b[^>]*>)", r"\1" + MUJOCO_COMPILER_OPTIONS, text, count=1)
    if count != 1:
        raise AssetError(f"{urdf_path()}: no <robot> element; reinstall example-robot-data")
    return text


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def _lock_joint(spec: mujoco.MjSpec, joint: mujoco.MjsJoint, position: float) -> None:
    """Fold a joint's displacement at `position` into its body's pose, then delete the joint."""
    body = joint.parent
    if np.any(np.asarray(joint.pos) != 0.0):
        raise AssetError(f"joint {joint.name}: expected its anchor at the body origin")
    axis = np.asarray(joint.axis, float) / np.linalg.norm(joint.axis)
    if joint.type == mujoco.mjtJoint.mjJNT_HINGE:
        rotation = np.zeros(4)
        mujoco.mju_axisAngle2Quat(rotation, axis, position)
        body.quat = _quat_mul(body.quat, rotation)
    elif joint.type == mujoco.mjtJoint.mjJNT_SLIDE:
        offset = np.zeros(3)
        mujoco.mju_rotVecQuat(offset, axis * position, np.asarray(body.quat, float))
        body.pos = np.asarray(body.pos, float) + offset
    else:
        raise AssetError(f"joint {joint.name}: cannot lock a joint of type {joint.type}")
    spec.delete(joint)


# Links marked with a site of the same name (bodies may be fused away at compile time; sites
# stay): where the object hangs, and reference points to compare against Pinocchio.
KEPT_FRAMES = frozenset({"base_footprint", "torso_lift_link", "head_tilt_link",
                         "l_gripper_tool_frame", "r_gripper_tool_frame"})


def _prune_empty_bodies(spec: mujoco.MjSpec) -> None:
    """Delete leaf bodies with nothing in them (sensor and camera frames of the URDF).

    They carry no geometry, mass or joint, so physics is unchanged, and each physics step gets
    cheaper (kinematics runs over every body).
    """
    pruned = True
    while pruned:
        pruned = False
        for body in list(spec.bodies)[1:]:
            empty = not (body.bodies or body.geoms or body.sites or body.joints or body.cameras)
            if empty and body.mass == 0.0 and body.name not in KEPT_FRAMES:
                spec.delete(body)
                pruned = True


def _moving_bodies(spec: mujoco.MjSpec) -> list:
    """Bodies with a joint on their path from the world (the left arm and what it carries)."""
    moving, stack = [], [(spec.worldbody, False)]
    while stack:
        body, below_joint = stack.pop()
        below_joint = below_joint or bool(body.joints)
        if below_joint:
            moving.append(body)
        stack.extend((child, below_joint) for child in body.bodies)
    return moving


def _rigid_groups(spec: mujoco.MjSpec) -> dict[str, str]:
    """Body name -> name of the nearest ancestor-or-self with a joint ("world" if none)."""
    groups, stack = {}, [(spec.worldbody, "world")]
    while stack:
        body, group = stack.pop()
        group = body.name if body.joints else group
        groups[body.name] = group
        stack.extend((child, group) for child in body.bodies)
    return groups


def robot_spec() -> mujoco.MjSpec:
    """A fresh MjSpec of the PR2 with only the 7 left-arm joints free and actuated."""
    spec = mujoco.MjSpec.from_string(_prepared_urdf_text())
    spec.modelname = "pr2_left_arm"
    spec.option.timestep = TIMESTEP_S

    pose = nominal_pose()
    known = {joint.name for joint in spec.joints}
    unknown = set(pose) - known
    if unknown:
        raise AssetError(f"nominal_pose.toml names joints not in pr2.urdf: {sorted(unknown)}")
    # Mimic constraints tie gripper joints that are about to be locked: remove them first.
    for equality in list(spec.equalities):
        spec.delete(equality)
    for joint in list(spec.joints):
        if joint.name not in ARM_JOINT_NAMES:
            _lock_joint(spec, joint, pose.get(joint.name, 0.0))

    _prune_empty_bodies(spec)
    for name in sorted(KEPT_FRAMES):  # sites survive fusion; bodies named here may not
        spec.body(name).add_site(name=name, size=(0.005, 0, 0), group=4)

    # Excludes only matter between bodies that can move relative to each other: MuJoCo never
    # collides two bodies of one rigid group. Keeping only those lets the compiler fuse the
    # static links into their parents (fusestatic skips bodies that an exclude names), which
    # makes each physics step about 1.5x faster with identical physics.
    group = _rigid_groups(spec)
    extra = _nominal_pose_file().contact_excludes
    missing = {name for pair in extra for name in pair} - set(group)
    if missing:
        raise AssetError(f"nominal_pose.toml contact_excludes names unknown links {sorted(missing)}")
    for link1, link2 in srdf_disabled_collision_pairs() + extra:
        if link1 in group and link2 in group and group[link1] != group[link2]:
            spec.add_exclude(bodyname1=link1, bodyname2=link2)
    spec.compiler.fusestatic = True
    # Passive counterbalance: zero torque holds the arm. Only the moving bodies need it; on the
    # ~60 bodies welded to the world it would only cost time in every physics step.
    for body in _moving_bodies(spec):
        body.gravcomp = 1.0

    limits = arm_joint_limits()
    for name in ARM_JOINT_NAMES:
        effort = limits[name].effort
        motor = spec.add_actuator(name=name.removesuffix("_joint"), target=name)
        motor.trntype = mujoco.mjtTrn.mjTRN_JOINT
        motor.set_to_motor()
        motor.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        motor.ctrlrange = [-effort, effort]
    return spec
