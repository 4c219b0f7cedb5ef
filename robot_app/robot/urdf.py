"""The PR2 description from example-robot-data: where its files are, and the arm's URDF limits.

The URDF, SRDF and meshes are read from the installed `example-robot-data` package, never
vendored into this repository.
"""

from __future__ import annotations

import functools
import math
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from robot_app.errors import AssetError
from robot_app.types import ARM_JOINT_NAMES

PACKAGE_PREFIX = "package://example-robot-data/robots/pr2_description/"


@functools.cache
def pr2_description_dir() -> Path:
    """`.../share/example-robot-data/robots/pr2_description` of the installed package."""
    candidates = []
    for entry in sys.path:
        candidates.append(Path(entry) / "cmeel.prefix" / "share" / "example-robot-data")
    candidates.append(Path(sys.prefix) / "share" / "example-robot-data")
    for share in candidates:
        folder = share / "robots" / "pr2_description"
        if (folder / "urdf" / "pr2.urdf").is_file():
            return folder
    raise AssetError(
        "The PR2 description of example-robot-data is not installed (looked for "
        "cmeel.prefix/share/example-robot-data/robots/pr2_description on sys.path). "
        "Install it with: pip install -c constraints.txt example-robot-data"
    )


def urdf_path() -> Path:
    return pr2_description_dir() / "urdf" / "pr2.urdf"


def srdf_path() -> Path:
    return pr2_description_dir() / "srdf" / "pr2.srdf"


def resolve_package_uri(uri: str) -> str:
    """Map `package://example-robot-data/robots/pr2_description/...` to an absolute path."""
    if uri.startswith(PACKAGE_PREFIX):
        return str(pr2_description_dir() / uri[len(PACKAGE_PREFIX) :])
    return uri


@functools.cache
def link_names() -> frozenset[str]:
    """Every link name of pr2.urdf."""
    return frozenset(link.get("name") for link in ET.parse(urdf_path()).getroot().iter("link"))


@dataclass(frozen=True)
class JointLimits:
    """One joint's URDF limits. Continuous joints have lower = -inf, upper = +inf."""

    lower: float  # rad
    upper: float  # rad
    effort: float  # N·m
    velocity: float  # rad/s
    damping: float  # N·m·s/rad
    continuous: bool


@functools.cache
def arm_joint_limits() -> dict[str, JointLimits]:
    """URDF limits of the 7 left-arm joints, keyed by joint name."""
    root = ET.parse(urdf_path()).getroot()
    joints = {j.get("name"): j for j in root.iter("joint") if j.get("type")}
    limits: dict[str, JointLimits] = {}
    for name in ARM_JOINT_NAMES:
        joint = joints[name]
        limit = joint.find("limit")
        dynamics = joint.find("dynamics")
        continuous = joint.get("type") == "continuous"
        limits[name] = JointLimits(
            lower=-math.inf if continuous else float(limit.get("lower")),
            upper=math.inf if continuous else float(limit.get("upper")),
            effort=float(limit.get("effort")),
            velocity=float(limit.get("velocity")),
            damping=float(dynamics.get("damping", 0.0)) if dynamics is not None else 0.0,
            continuous=continuous,
        )
    return limits
