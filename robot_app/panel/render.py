"""Drawing one client's page from the session's snapshot, throttled so the page stays live.

    render(panel, view, snap, now)          # status, buttons, log; arm and curves when due

What a browser costs: every update is a message the page must apply, and the page is also
the E-STOP. So the arm is redrawn at most ARM_HZ times a second and only when it moved, the
curves at most every PLOT_PERIOD_S and only when a metrics file grew (thinned to MAX_POINTS
points per curve, robot_app.panel.plots), and text only when it changed (viser itself skips a
property set to its current value).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robot_app.panel.plots import metrics_signature, numbers, update_plots
from robot_app.tasks import load_task

ARM_HZ = 5.0  # arm redraws per second at most, per client
ARM_MOVED_RAD = 1e-4  # a joint change below this is not redrawn
PLOT_PERIOD_S = 2.0  # learning curves: at most every this many s, and only when changed


def light_scene(scene):
    """Light the 3D view cheaply: viser's default is a shadow-casting cascaded directional light
    (3 extra shadow passes a frame) and an HDRI environment map (image-based lighting on every
    pixel). A browser without a GPU draws all of that in software on the page's one thread, the
    thread that must also take the E-STOP click: measured by benchmarks/bench_panel_estop.py,
    click-to-latch p95 0.76-0.87 s with them, 0.21-0.39 s without. Two plain directional lights and a
    hemisphere fill look nearly the same for an arm over a table. Returns the fill light."""
    scene.configure_default_lights(enabled=True, cast_shadow=False)
    scene.configure_environment_map(hdri=None)
    # Sky above, floor bounce below (z up, base frame), in place of the environment map's fill.
    return scene.add_light_hemisphere("/lights/fill", sky_color=(255, 255, 255),
                                      ground_color=(120, 110, 100), intensity=1.2)


def set_content(markdown, content: str) -> None:
    """Send a markdown's content only when it changed (every update is a message per client)."""
    if markdown.content != content:
        markdown.content = content


def render(panel, view, snap: dict, now: float) -> None:
    """One render tick of one client (now: monotonic s)."""
    cid = view.client.client_id
    holder, asker = snap["controller"], snap["control_asked_by"]
    # The buttons first: nothing below (a live block being read, a metrics file being written)
    # may keep a client's controls in a stale state
    mine = holder == cid
    view.gui["control"].disabled = mine
    for key in ("start", "stop", "reset", "replay"):
        view.gui[key].disabled = not mine
    control = "you" if holder == cid else "nobody" if holder is None else f"client {holder}"
    if asker == cid:
        control += " (you asked for it: it is yours when they confirm or stay silent)"
    progress = snap["progress"]
    run_state = progress.get("state", "no run") if snap["run_dir"] else "no run"
    live = view.attached.read() if view.attached is not None else None
    if view.attached is not None:
        arm_state = live.status.label if live is not None else "no tick yet"
        run_line = f"attached: {view.attached.name}"
    else:
        arm_state = snap["arm_state"]
        run_line = (f"run: {run_state}"
                    f"{' (' + Path(snap['run_dir']).name + ')' if snap['run_dir'] else ''}")
    pressed = (f"  \nE-STOP pressed by client {snap['estop_by']}" if snap["estop_latched"]
               else "")
    set_content(view.gui["status"], (
        f"**Arm: {arm_state.upper()}**  \n{run_line}  \ncontrol: {control}{pressed}"
        + (f"  \n*{view.message}*" if view.message else "")
        + (f"  \nrun error: {snap['run_error'].splitlines()[0]}" if snap["run_error"] else "")))
    asked = mine and asker is not None
    view.gui["handover"].visible = view.gui["keep"].visible = asked
    if asked:
        set_content(view.gui["asked"], f"**client {asker} asks for control**")
    view.gui["asked"].visible = asked
    if progress:
        set_content(view.gui["numbers"], numbers(progress))
    set_content(view.gui["log"], "**Operator log**  \n" + "  \n".join(
        f"{e['time'][11:]} client {e['client']}: {e['action']}"
        f"{' — ' + e['detail'] if e['detail'] else ''}" for e in reversed(snap["log"])))
    if view.attached is not None:
        set_content(view.gui["live"], view.attached.describe())
        if live is not None:
            draw_arm(panel, view, now, live.q, live.points, live.targets, view.attached.task)
    else:
        arm = next(iter(snap["arms"].values()), None)
        if arm is not None:
            session, run = panel.session, panel.session.run
            task = (session.replay_task if arm is session.replay_arm  # a replay
                    else run.config.task if run is not None else None)
            draw_arm(panel, view, now, arm["q"], arm["points"], arm["targets"], task)
    folder = view.watched_run or (Path(snap["run_dir"]) if snap["run_dir"] else None)
    if folder is not None and now - view.plotted_at >= PLOT_PERIOD_S:
        key = (folder, metrics_signature(folder))
        if key != view.plotted:  # only when a metrics file grew
            view.plotted, view.plotted_at = key, now
            view.plot_draws += 1
            set_content(view.gui["rates"], update_plots(view.plots, folder))


def robot_configuration(panel, q=None) -> np.ndarray:
    """The URDF's actuated joint values (rad, in its actuated_joint_names order): the robot's
    nominal pose, with the left arm at q (7,) when given. A page is sent it as soon as it
    connects: until a configuration is set, every link sits at the origin, piled up."""
    names = panel._urdf_model.actuated_joint_names
    cfg = np.array([panel.nominal.get(n, 0.0) for n in names])
    if q is not None:
        for name, value in zip(panel.arm_joints, q):
            cfg[names.index(name)] = value
    return cfg


def draw_arm(panel, view, now: float, q, points, targets, task: str | None) -> None:
    """q: (7,) rad; points, targets: (9,) m, base frame; task: whose fixture to draw. Skipped
    when drawn less than 1/ARM_HZ s ago or when nothing moved."""
    shown = np.concatenate([np.asarray(q, float), np.asarray(points, float),
                            np.asarray(targets, float)])
    if now - view.arm_drawn_at < 1.0 / ARM_HZ or (
            view.arm_shown is not None and view.arm_shown.shape == shown.shape
            and np.max(np.abs(view.arm_shown - shown)) < ARM_MOVED_RAD):
        return
    view.arm_shown, view.arm_drawn_at = shown, now
    view.arm_draws += 1
    view.urdf.update_cfg(robot_configuration(panel, q))
    for handle, xyz in zip(view.points, np.reshape(points, (3, 3))):
        handle.position = tuple(float(v) for v in xyz)
    for handle, xyz in zip(view.targets, np.reshape(targets, (3, 3))):
        handle.position = tuple(float(v) for v in xyz)
    if task and view.fixture_task != task:
        draw_fixture(view.client, task)
        view.fixture_task = task


def load_pr2_urdf():
    """example-robot-data's PR2 with its meshes, for ViserUrdf (about 3 s, once)."""
    import yourdfpy

    from robot_app.robot.urdf import resolve_package_uri, urdf_path

    return yourdfpy.URDF.load(str(urdf_path()),
                              filename_handler=lambda fname: resolve_package_uri(fname))


def draw_fixture(client, task_name: str) -> None:
    """The task's fixture (box with hole, lego base, table) as boxes, from the MuJoCo scene."""
    import mujoco

    from robot_app.robot.scenes import FIXTURE_BODY, load_scene_model

    model = load_scene_model(load_task(task_name))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    fixture = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, FIXTURE_BODY)
    for geom in range(model.ngeom):
        body = model.geom_bodyid[geom]
        if body != fixture or model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_BOX:
            continue
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, data.geom_xmat[geom])
        client.scene.add_box(f"/fixture/g{geom}", color=(150, 120, 90),
                             dimensions=tuple(2 * model.geom_size[geom]),
                             position=tuple(data.geom_xpos[geom]), wxyz=tuple(quat))
