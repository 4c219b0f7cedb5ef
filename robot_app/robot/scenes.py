"""Task scenes: the PR2 model of robot_app.robot.assets plus the task's fixture, held object and sites.

Each scene has sites `object_point_0..2` (on the held object) and `target_point_0..2` (their
targets, fixed in the world). For shape_matching and lego_stacking the fixture is placed so that
the held object is seated exactly when its frame reaches the task's goal pose, so the targets
and the fixture cannot disagree. Everything is built in memory; `export_scene` writes MJCF.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import mujoco
import numpy as np

from robot_app.kinematics import se3_from_xyz_rpy, target_points
from robot_app.paths import models_dir
from robot_app.robot.assets import robot_spec
from robot_app.tasks import LegoStackingScene, ShapeMatchingScene, Task

HELD_OBJECT_BODY = "held_object"
FIXTURE_BODY = "fixture"
HELD_OBJECT_MASS_KG = 0.05  # peg or brick; gravity-compensated like the arm it hangs on
TABLE_HALF_SIZE_XY = (0.25, 0.4)  # m
FIXTURE_RGBA = (0.55, 0.4, 0.25, 1.0)
OBJECT_RGBA = (0.1, 0.45, 0.85, 1.0)


def _quat(rotation: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, float).ravel())
    return quat


def _box(body, name, center, half, rgba, **kw):
    return body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=center, size=half,
                         rgba=rgba, **kw)


def _add_plus_peg(body, scene: ShapeMatchingScene) -> None:
    half_len = scene.peg_length_m / 2
    a, b = scene.arm_width_m / 2, scene.arm_span_m / 2
    _box(body, "peg_bar_x", (0, 0, half_len), (b, a, half_len), OBJECT_RGBA)
    _box(body, "peg_bar_y", (0, 0, half_len), (a, b, half_len), OBJECT_RGBA)


def _add_box_with_plus_hole(body, scene: ShapeMatchingScene) -> float:
    """Box whose hole bottom centre is the body origin; returns its depth below the origin (m)."""
    w, d, f = scene.box_width_m / 2, scene.hole_depth_m / 2, scene.box_floor_m
    a = scene.arm_width_m / 2 + scene.clearance_m  # hole bar half width
    b = scene.arm_span_m / 2 + scene.clearance_m  # hole bar half span
    _box(body, "box_floor", (0, 0, -f / 2), (w, w, f / 2), FIXTURE_RGBA)
    corner, end = (w + a) / 2, (w + b) / 2
    for sx in (-1, 1):
        for sy in (-1, 1):
            _box(body, f"box_corner_{sx:+d}{sy:+d}", (sx * corner, sy * corner, d),
                 ((w - a) / 2, (w - a) / 2, d), FIXTURE_RGBA)
    for s in (-1, 1):
        _box(body, f"box_end_x{s:+d}", (s * end, 0, d), ((w - b) / 2, a, d), FIXTURE_RGBA)
        _box(body, f"box_end_y{s:+d}", (0, s * end, d), (a, (w - b) / 2, d), FIXTURE_RGBA)
    return f


def _add_hollow_brick(body, scene: LegoStackingScene) -> None:
    hw, wt, h = scene.brick_half_width_m, scene.wall_thickness_m, scene.brick_height_m
    top = 0.004  # m, top plate thickness; the cavity below it is deeper than the studs
    cavity = h - top
    _box(body, "brick_top", (0, 0, h - top / 2), (hw, hw, top / 2), OBJECT_RGBA)
    for s in (-1, 1):
        _box(body, f"brick_wall_x{s:+d}", (0, s * (hw - wt / 2), cavity / 2),
             (hw, wt / 2, cavity / 2), OBJECT_RGBA)
        _box(body, f"brick_wall_y{s:+d}", (s * (hw - wt / 2), 0, cavity / 2),
             (wt / 2, hw - wt, cavity / 2), OBJECT_RGBA)


def _add_base_brick(body, scene: LegoStackingScene) -> float:
    """Base brick whose top face centre is the body origin; returns its height (m)."""
    hw, h = scene.brick_half_width_m, scene.brick_height_m
    _box(body, "base_brick", (0, 0, -h / 2), (hw, hw, h / 2), FIXTURE_RGBA)
    p = scene.stud_pitch_m / 2
    for sx in (-1, 1):
        for sy in (-1, 1):
            body.add_geom(name=f"stud_{sx:+d}{sy:+d}", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                          pos=(sx * p, sy * p, scene.stud_height_m / 2),
                          size=(scene.stud_radius_m, scene.stud_height_m / 2, 0),
                          rgba=FIXTURE_RGBA)
    return h


def scene_spec(task: Task) -> mujoco.MjSpec:
    """A fresh MjSpec of the task's scene (robot, floor, fixture, held object, sites)."""
    spec = robot_spec()
    spec.modelname = f"pr2_{task.name}"
    world = spec.worldbody
    world.add_light(pos=(0.5, 0, 3.0), dir=(0, 0, -1), diffuse=(0.8, 0.8, 0.8))
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=(3, 3, 0.05),
                   rgba=(0.8, 0.8, 0.8, 1))

    obj = task.object
    offset = se3_from_xyz_rpy(obj.offset_xyz, obj.offset_rpy)
    held = spec.body(obj.parent_frame).add_body(name=HELD_OBJECT_BODY, pos=offset.translation,
                                                 quat=_quat(offset.rotation), gravcomp=1.0)

    if isinstance(task.scene, (ShapeMatchingScene, LegoStackingScene)):
        goal = se3_from_xyz_rpy(task.target.object_xyz, task.target.object_rpy or (0, 0, 0))
        fixture = world.add_body(name=FIXTURE_BODY, pos=goal.translation,
                                 quat=_quat(goal.rotation))
        if isinstance(task.scene, ShapeMatchingScene):
            _add_plus_peg(held, task.scene)
            depth = _add_box_with_plus_hole(fixture, task.scene)
        else:
            _add_hollow_brick(held, task.scene)
            depth = _add_base_brick(fixture, task.scene)
        # The held object's mass is spread over its geoms (inertia then follows their shapes).
        held_geoms = list(held.geoms)
        for geom in held_geoms:
            geom.mass = HELD_OBJECT_MASS_KG / len(held_geoms)
        # A table from the floor up to the bottom of the fixture (assumes an upright fixture).
        top = goal.translation[2] - depth
        hx, hy = TABLE_HALF_SIZE_XY
        _box(world, "table", (goal.translation[0] + 0.1, goal.translation[1], top / 2),
             (hx, hy, top / 2), (0.6, 0.6, 0.6, 1))

    for i, point in enumerate(obj.points):
        held.add_site(name=f"object_point_{i}", pos=point, size=(0.008, 0, 0), rgba=(0, 0.8, 0, 1))
    for i, point in enumerate(target_points(task)):
        world.add_site(name=f"target_point_{i}", pos=point, size=(0.008, 0, 0),
                       rgba=(0.9, 0.1, 0.1, 0.6))
    return spec


_COMPILED: dict[str, mujoco.MjModel] = {}


def load_scene_model(task: Task) -> mujoco.MjModel:
    """Compiled MjModel of the task's scene, built once per distinct task per process.

    The model is shared: callers create their own MjData and must not modify the model.
    """
    key = task.model_dump_json()
    if key not in _COMPILED:
        _COMPILED[key] = scene_spec(task).compile()
    return _COMPILED[key]


def export_scene(task: Task, out_dir: Path | None = None) -> Path:
    """Write the task's scene as MJCF (for viewers) and return its path.

    The file is regenerated when the task or the model inputs change (a content hash names
    it). Note that MJCF export rounds to 6 significant digits; the in-memory model is exact.
    """
    xml = scene_spec(task).to_xml()
    digest = hashlib.sha256(xml.encode()).hexdigest()[:12]
    out_dir = out_dir or models_dir() / "build"
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{task.name}.xml"
    stamp = out_dir / f"{task.name}.sha"
    if not (path.is_file() and stamp.is_file() and stamp.read_text() == digest):
        path.write_text(xml, encoding="utf-8")
        stamp.write_text(digest)
    return path
