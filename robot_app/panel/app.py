"""The operator panel: a viser web app over a PanelSession.

    robot-app panel                         # http://127.0.0.1:8080, no token needed on loopback
    robot-app panel --host 0.0.0.0          # needs a token: given with --token, or generated

Secure by default. viser binds every interface and has no authentication, so the panel passes
the host itself (loopback by default) and never uses viser's share links. Everything a client
sees lives in that client's own scene and GUI (`client.scene`, `client.gui`), built only once
the client has given the token: a client without it gets the bare page and a token field, no
robot, no run, no control. (The viewer's static files are served to anyone who can reach the
port; they hold nothing of the robot's.)

Shape. viser runs callbacks in a thread pool; every callback here only posts a request to the
session (start, stop, E-STOP, reset, take control) and returns. One render thread draws the
session's snapshot for every client ten times a second (the arm, its state, the run's numbers)
and the learning curves once a second from the run folder's metrics.

Live runs. Every run, of any mode and wherever it was started (`robot-app run`, this panel,
another panel), publishes its arm into its run folder (robot_app.live). "Live runs" lists the
folders whose arm has a live writer; attaching shows that arm in 3D (at most ten updates a
second, only when it ticked) and that run's curves. The E-STOP button also latches the attached
run's E-STOP flag, which its control loop reads every tick (so it acts within one control
period); Reset (controlling client only) resets that flag too.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robot_app.errors import RobotAppError
from robot_app.learning.algorithms import ALGORITHMS
from robot_app.panel.live_view import Attachment, live_runs
from robot_app.panel.plots import add_plots, numbers, update_plots
from robot_app.panel.session import PanelError, PanelSession, StartRequest
from robot_app.paths import calibration_dir
from robot_app.tasks import available_tasks, load_task

RENDER_PERIOD_S = 0.1  # arm and status: ten updates a second
PLOT_PERIOD_S = 1.0  # learning curves
LIVE_LIST_PERIOD_S = 2.0  # the list of live runs (a glob and a few small reads)
NO_LIVE_RUN = "(none)"
RUN_LABEL_SEP = " · "  # between a run folder's name and its state in the Runs list
POINT_COLORS = ((40, 180, 60), (40, 180, 60), (40, 180, 60))  # object points: green
TARGET_COLOR = (220, 40, 40)  # targets: red


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def resolve_token(host: str, token: str | None) -> str | None:
    """None on loopback without a token; otherwise the given token or a new random one."""
    if token is not None and not token.strip():
        raise RobotAppError("--token must not be empty")
    if token is None and is_loopback(host):
        return None
    return token or secrets.token_urlsafe(16)


@dataclass
class ClientView:
    """One authenticated client's handles."""

    client: object
    urdf: object = None
    points: list = field(default_factory=list)
    targets: list = field(default_factory=list)
    gui: dict = field(default_factory=dict)
    plots: dict = field(default_factory=dict)
    watched_run: Path | None = None  # the folder whose curves it shows
    message: str = ""
    fixture_task: str | None = None  # the task whose fixture is drawn
    attached: Attachment | None = None  # the live run it watches instead of the panel's own


class Panel:
    """The viser server, its clients and the render thread. `close()` stops everything."""

    def __init__(self, session: PanelSession, host: str = "127.0.0.1", port: int = 8080,
                 token: str | None = None) -> None:
        import viser

        self.session, self.host, self.token = session, host, token
        self._urdf_model = _load_pr2_urdf()
        self._fixtures: dict[str, list[dict]] = {}
        self._views: dict[int, ClientView] = {}
        self._lock = threading.Lock()
        self.server = viser.ViserServer(host=host, port=port, label="robot_app", verbose=False)
        if self.server.get_port() != port and port != 0:
            actual = self.server.get_port()
            self.server.stop()
            raise PanelError(f"port {port} is busy (viser would have moved to {actual}); stop "
                             f"what uses it or pass --port")
        self.port = self.server.get_port()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._running = True
        self._render_thread = threading.Thread(target=self._render_loop, daemon=True,
                                               name="robot_app-panel-render")
        self._render_thread.start()

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}"

    def close(self) -> None:
        self._running = False
        self._render_thread.join(5.0)
        self.session.close()  # every run, replay and video of the session, stopped and joined
        self.server.stop()

    # -- connection and token --------------------------------------------------------------------
    def _on_connect(self, client) -> None:
        if self.token is None:
            self._build(client)
            return
        prompt = client.gui.add_text("Access token", "", hint="printed by `robot-app panel`")
        enter = client.gui.add_button("Enter")
        note = client.gui.add_markdown("This panel needs its access token.")

        def check(_event) -> None:
            if hmac.compare_digest(prompt.value.encode(), self.token.encode()):
                for handle in (prompt, enter, note):
                    handle.remove()
                self.session._record(client.client_id, "connect", "token accepted")
                self._build(client)
            else:
                note.content = "Wrong token."
                self.session._record(client.client_id, "connect refused", "wrong token")

        enter.on_click(check)

    def _on_disconnect(self, client) -> None:
        with self._lock:
            self._views.pop(client.client_id, None)
        self.session.stop_video(client.client_id)
        self.session.release_control(client.client_id)

    # -- one client's page ---------------------------------------------------------------------------
    def _build(self, client) -> None:
        from viser.extras import ViserUrdf

        view = ClientView(client)
        gui, cid = client.gui, client.client_id
        view.gui["status"] = gui.add_markdown("**Arm:** -")
        view.gui["estop"] = gui.add_button("E-STOP", color="red", icon=None,
                                           hint="latch zero torque on every arm, until Reset")
        view.gui["estop"].on_click(lambda _e: self._estop(view))
        view.gui["control"] = gui.add_button("Take control")
        view.gui["control"].on_click(lambda _e: self._act(view, self.session.take_control))
        with gui.add_folder("Live runs"):
            view.gui["live_runs"] = gui.add_dropdown("Live run", self._live_names())
            view.gui["attach"] = gui.add_button("Attach")
            view.gui["attach"].on_click(lambda _e: self._attach(view))
            view.gui["detach"] = gui.add_button("Detach", disabled=True)
            view.gui["detach"].on_click(lambda _e: self._detach(view))
            view.gui["live"] = gui.add_markdown("Not attached: the panel's own run is shown.")
        with gui.add_folder("Run"):
            tasks = tuple(available_tasks())
            view.gui["task"] = gui.add_dropdown("Task", tasks, initial_value="reach")
            view.gui["backend"] = gui.add_dropdown("Backend", ("mujoco", "can"))
            calibrations = tuple(p.stem for p in sorted(calibration_dir().glob("*.toml")))
            view.gui["calibration"] = gui.add_dropdown("Calibration", calibrations,
                                                       initial_value="sim")
            view.gui["mode"] = gui.add_dropdown("Mode", ("async", "sequential"))
            view.gui["algo"] = gui.add_dropdown("Algorithm", ALGORITHMS)
            view.gui["budget"] = gui.add_number("Budget (robot s)", 300.0, min=1.0, step=1.0)
            view.gui["time_scale"] = gui.add_number("Time scale", 1.0, min=0.1, max=20.0,
                                                    step=0.1)
            view.gui["start"] = gui.add_button("Start", color="green")
            view.gui["start"].on_click(lambda _e: self._act(view, self._start))
            view.gui["stop"] = gui.add_button("Stop")
            view.gui["stop"].on_click(lambda _e: self._act(view, self.session.stop))
            view.gui["reset"] = gui.add_button("Reset e-stop")
            view.gui["reset"].on_click(lambda _e: self._act(view, lambda c: self._reset(view, c)))
            view.gui["numbers"] = gui.add_markdown("")
        with gui.add_folder("Learning curves"):
            view.gui["rates"] = gui.add_markdown("")
            view.plots = add_plots(gui)
        with gui.add_folder("Runs", expand_by_default=False):
            view.gui["runs"] = gui.add_dropdown("Run folder", self._run_labels())
            view.gui["open"] = gui.add_button("Show its curves")
            view.gui["open"].on_click(lambda _e: self._open_run(view))
            view.gui["refresh"] = gui.add_button("Refresh list")
            view.gui["refresh"].on_click(lambda _e: self._refresh_runs(view))
            view.gui["replay"] = gui.add_button("Run its policy on the simulated arm")
            view.gui["replay"].on_click(lambda _e: self._act(
                view, lambda c: self.session.replay(c, self._chosen_run(view))))
            view.gui["play"] = gui.add_button("Play its evaluation video")
            view.gui["play"].on_click(lambda _e: self._play_video(view))
            view.gui["video"] = gui.add_image(np.zeros((240, 320, 3), np.uint8), visible=False)
        view.gui["log"] = gui.add_markdown("")
        view.urdf = ViserUrdf(client, self._urdf_model, root_node_name="/pr2")
        # Look at the left arm's workspace (base frame, m) from the front left, above.
        client.camera.position = (1.6, 1.2, 1.5)
        client.camera.look_at = (0.55, 0.2, 0.75)
        for i in range(3):
            view.points.append(client.scene.add_icosphere(f"/object/p{i}", radius=0.012,
                                                          color=POINT_COLORS[i]))
            view.targets.append(client.scene.add_icosphere(f"/target/t{i}", radius=0.012,
                                                           color=TARGET_COLOR, opacity=0.6))
        with self._lock:
            self._views[cid] = view

    def _act(self, view: ClientView, action) -> None:
        """Run an operator request; a refusal is shown to that client (never raised)."""
        try:
            action(view.client.client_id)
            view.message = ""
        except RobotAppError as exc:
            view.message = str(exc).splitlines()[0]

    def _start(self, client_id: int) -> None:
        view = self._views[client_id]
        g = view.gui
        request = StartRequest(task=g["task"].value, backend=g["backend"].value,
                               calibration=g["calibration"].value if g["backend"].value == "can"
                               else None, mode=g["mode"].value, algo=g["algo"].value,
                               budget_s=float(g["budget"].value),
                               time_scale=float(g["time_scale"].value))
        view.watched_run = self.session.start(client_id, request)

    # -- live runs ----------------------------------------------------------------------------------
    def _live_names(self) -> tuple[str, ...]:
        return tuple(run.name for run in live_runs(self.session.runs_dir)) or (NO_LIVE_RUN,)

    def _attach(self, view: ClientView) -> None:
        name = view.gui["live_runs"].value
        folder = self.session.runs_dir / name
        if name == NO_LIVE_RUN or Path(name).name != name or not folder.is_dir():
            view.message = "attach: no live run picked (start one, or wait for the list)"
            return
        view.attached, view.watched_run = Attachment(folder), folder
        view.gui["detach"].disabled = False
        view.message = ""
        self.session._record(view.client.client_id, "attach", name)

    def _detach(self, view: ClientView) -> None:
        if view.attached is not None:
            self.session._record(view.client.client_id, "detach", view.attached.name)
        view.attached, view.watched_run = None, None
        view.gui["detach"].disabled = True
        view.gui["live"].content = "Not attached: the panel's own run is shown."

    def _estop(self, view: ClientView) -> None:
        """Any client, any time: the attached run's flag first (another process's arm), then
        the panel's own runs as before."""
        cid = view.client.client_id
        if view.attached is not None:
            view.attached.estop(who=f"panel client {cid}")
            self.session._record(cid, "E-STOP run", view.attached.name)
        self.session.estop(cid)

    def _reset(self, view: ClientView, client_id: int) -> None:
        self.session.reset(client_id)  # refused without control: the flag stays latched
        if view.attached is not None and view.attached.flag().latched:
            view.attached.reset(who=f"panel client {client_id}")
            self.session._record(client_id, "reset run e-stop", view.attached.name)

    def _refresh_live(self, views: list[ClientView]) -> None:
        names = self._live_names()
        for view in views:
            if tuple(view.gui["live_runs"].options) != names:
                view.gui["live_runs"].options = names

    def _run_labels(self) -> tuple[str, ...]:
        """One label per run folder: its name and state (completed, interrupted, ...)."""
        runs = self.session.past_runs()
        return tuple(f"{r['name']}{RUN_LABEL_SEP}{r['state']}" for r in runs) or ("(none)",)

    @staticmethod
    def _chosen_run(view: ClientView) -> str:
        """The run folder name of the dropdown's label (the session checks the name)."""
        return view.gui["runs"].value.split(RUN_LABEL_SEP)[0]

    def _open_run(self, view: ClientView) -> None:
        name = self._chosen_run(view)
        if name != "(none)":
            view.watched_run = self.session.runs_dir / name
            self.session._record(view.client.client_id, "open run", name)

    def _play_video(self, view: ClientView) -> None:
        """Post: show the run's evaluation episode (recorded first if it has none) at 10
        frames/s. The session plays it on this client's video thread; this callback returns at
        once, so it never holds a callback thread (or delays an E-STOP)."""
        image = view.gui["video"]

        def show(frame: np.ndarray) -> None:
            image.visible = True
            image.image = frame

        try:
            self.session.play_video(view.client.client_id, self._chosen_run(view), show)
        except RobotAppError as exc:
            view.message = str(exc).splitlines()[0]

    def _refresh_runs(self, view: ClientView) -> None:
        view.gui["runs"].options = self._run_labels()

    # -- rendering -----------------------------------------------------------------------------------
    def _render_loop(self) -> None:
        last_plot = last_list = 0.0
        while self._running:
            began = time.monotonic()
            snap = self.session.snapshot()
            plot_now = began - last_plot >= PLOT_PERIOD_S
            with self._lock:
                views = list(self._views.values())
            if began - last_list >= LIVE_LIST_PERIOD_S:
                last_list = began
                try:
                    self._refresh_live(views)
                except Exception:  # noqa: BLE001 - a client that left, a folder being removed
                    pass
            for view in views:
                try:
                    self._render(view, snap, plot_now)
                except Exception:  # noqa: BLE001 - a client that left mid-update
                    continue
            if plot_now:
                last_plot = began
            time.sleep(max(0.0, RENDER_PERIOD_S - (time.monotonic() - began)))

    def _render(self, view: ClientView, snap: dict, plot_now: bool) -> None:
        cid = view.client.client_id
        holder = snap["controller"]
        control = ("you" if holder == cid else "nobody" if holder is None
                   else f"client {holder}")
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
        _set(view.gui["status"], (
            f"**Arm: {arm_state.upper()}**  \n{run_line}  \ncontrol: {control}"
            + (f"  \n*{view.message}*" if view.message else "")
            + (f"  \nrun error: {snap['run_error'].splitlines()[0]}" if snap["run_error"] else "")))
        mine = holder == cid
        view.gui["control"].disabled = mine
        for key in ("start", "stop", "reset", "replay"):
            view.gui[key].disabled = not mine
        if progress:
            view.gui["numbers"].content = numbers(progress)
        view.gui["log"].content = "**Operator log**  \n" + "  \n".join(
            f"{e['time'][11:]} client {e['client']}: {e['action']}"
            f"{' — ' + e['detail'] if e['detail'] else ''}" for e in reversed(snap["log"]))
        if view.attached is not None:
            _set(view.gui["live"], view.attached.describe())
            if live is not None and live.ticks != view.attached.drawn_tick:  # only new ticks
                view.attached.drawn_tick = live.ticks
                self._draw_arm(view, live.q, live.points, live.targets, view.attached.task)
        else:
            arm = next(iter(snap["arms"].values()), None)
            if arm is not None:
                run = self.session.run
                task = (self.session.replay_task if arm is self.session.replay_arm  # a replay
                        else run.config.task if run is not None else None)
                self._draw_arm(view, arm["q"], arm["points"], arm["targets"], task)
        if plot_now:
            folder = view.watched_run or (Path(snap["run_dir"]) if snap["run_dir"] else None)
            if folder is not None:
                view.gui["rates"].content = update_plots(view.plots, folder)

    def _draw_arm(self, view: ClientView, q, points, targets, task: str | None) -> None:
        """q: (7,) rad; points, targets: (9,) m, base frame; task: whose fixture to draw."""
        names = self._urdf_model.actuated_joint_names
        cfg = np.array([self._nominal.get(n, 0.0) for n in names])
        for name, value in zip(self._arm_joints, q):
            cfg[names.index(name)] = value
        view.urdf.update_cfg(cfg)
        for handle, xyz in zip(view.points, np.reshape(points, (3, 3))):
            handle.position = tuple(float(v) for v in xyz)
        for handle, xyz in zip(view.targets, np.reshape(targets, (3, 3))):
            handle.position = tuple(float(v) for v in xyz)
        if task and view.fixture_task != task:
            _draw_fixture(view.client, task)
            view.fixture_task = task

    @property
    def _arm_joints(self) -> tuple[str, ...]:
        from robot_app.types import ARM_JOINT_NAMES

        return tuple(ARM_JOINT_NAMES)

    @property
    def _nominal(self) -> dict[str, float]:
        from robot_app.robot.assets import nominal_pose

        return nominal_pose()


def _set(markdown, content: str) -> None:
    """Send a markdown's content only when it changed (every update is a message per client)."""
    if markdown.content != content:
        markdown.content = content


def _load_pr2_urdf():
    """example-robot-data's PR2 with its meshes, for ViserUrdf (about 3 s, once)."""
    import yourdfpy

    from robot_app.robot.urdf import resolve_package_uri, urdf_path

    return yourdfpy.URDF.load(str(urdf_path()),
                              filename_handler=lambda fname: resolve_package_uri(fname))


def _draw_fixture(client, task_name: str) -> None:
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


def serve(session: PanelSession, host: str, port: int, token: str | None) -> Panel:
    """Start the panel (returns at once; the server runs in its own threads)."""
    return Panel(session, host=host, port=port, token=token)
