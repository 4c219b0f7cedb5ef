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
and the learning curves once a second from the run folder's metrics, so a run started headless
(`robot-app run`) is watched the same way, by opening its folder in "Runs".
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
from robot_app.panel.session import PanelError, PanelSession, StartRequest
from robot_app.paths import calibration_dir
from robot_app.runs import read_metrics
from robot_app.tasks import available_tasks, load_task

RENDER_PERIOD_S = 0.1  # arm and status: ten updates a second
PLOT_PERIOD_S = 1.0  # learning curves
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
        if self.session.running:
            self.session.run.request_stop("panel closed")
            self.session._thread.join(60.0)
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
        self.session.release_control(client.client_id)

    # -- one client's page ---------------------------------------------------------------------------
    def _build(self, client) -> None:
        from viser.extras import ViserUrdf

        view = ClientView(client)
        gui, cid = client.gui, client.client_id
        view.gui["status"] = gui.add_markdown("**Arm:** -")
        view.gui["estop"] = gui.add_button("E-STOP", color="red", icon=None,
                                           hint="latch zero torque on every arm, until Reset")
        view.gui["estop"].on_click(lambda _e: self.session.estop(cid))
        view.gui["control"] = gui.add_button("Take control")
        view.gui["control"].on_click(lambda _e: self._act(view, self.session.take_control))
        with gui.add_folder("Run"):
            tasks = tuple(available_tasks())
            view.gui["task"] = gui.add_dropdown("Task", tasks, initial_value="reach")
            view.gui["backend"] = gui.add_dropdown("Backend", ("mujoco", "can"))
            calibrations = tuple(p.stem for p in sorted(calibration_dir().glob("*.toml")))
            view.gui["calibration"] = gui.add_dropdown("Calibration", calibrations,
                                                       initial_value="sim")
            view.gui["mode"] = gui.add_dropdown("Mode", ("async", "sequential"))
            view.gui["algo"] = gui.add_dropdown("Algorithm", ("mbmpo", "metrpo", "meppo"))
            view.gui["budget"] = gui.add_number("Budget (robot s)", 300.0, min=1.0, step=1.0)
            view.gui["time_scale"] = gui.add_number("Time scale", 1.0, min=0.1, max=20.0,
                                                    step=0.1)
            view.gui["start"] = gui.add_button("Start", color="green")
            view.gui["start"].on_click(lambda _e: self._act(view, self._start))
            view.gui["stop"] = gui.add_button("Stop")
            view.gui["stop"].on_click(lambda _e: self._act(view, self.session.stop))
            view.gui["reset"] = gui.add_button("Reset e-stop")
            view.gui["reset"].on_click(lambda _e: self._act(view, self.session.reset))
            view.gui["numbers"] = gui.add_markdown("")
        with gui.add_folder("Learning curves"):
            view.gui["rates"] = gui.add_markdown("")
            view.plots = _add_plots(gui)
        with gui.add_folder("Runs", expand_by_default=False):
            runs = tuple(r["name"] for r in self.session.past_runs()) or ("(none)",)
            view.gui["runs"] = gui.add_dropdown("Run folder", runs)
            view.gui["open"] = gui.add_button("Show its curves")
            view.gui["open"].on_click(lambda _e: self._open_run(view))
            view.gui["refresh"] = gui.add_button("Refresh list")
            view.gui["refresh"].on_click(lambda _e: self._refresh_runs(view))
            view.gui["replay"] = gui.add_button("Run its policy on the simulated arm")
            view.gui["replay"].on_click(lambda _e: self._act(
                view, lambda c: self.session.replay(c, view.gui["runs"].value)))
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

    def _open_run(self, view: ClientView) -> None:
        name = view.gui["runs"].value
        if name != "(none)":
            view.watched_run = self.session.runs_dir / name
            self.session._record(view.client.client_id, "open run", name)

    def _play_video(self, view: ClientView) -> None:
        """Show the run's evaluation episode (recorded first if it has none) at 10 frames/s."""
        name = view.gui["runs"].value
        try:
            frames = self.session.video_frames(name)
        except RobotAppError as exc:
            view.message = str(exc).splitlines()[0]
            return
        self.session._record(view.client.client_id, "play video", name)
        image = view.gui["video"]
        image.visible = True
        for frame in frames:
            image.image = frame
            time.sleep(0.1)

    def _refresh_runs(self, view: ClientView) -> None:
        runs = tuple(r["name"] for r in self.session.past_runs()) or ("(none)",)
        view.gui["runs"].options = runs

    # -- rendering -----------------------------------------------------------------------------------
    def _render_loop(self) -> None:
        last_plot = 0.0
        while self._running:
            began = time.monotonic()
            snap = self.session.snapshot()
            plot_now = began - last_plot >= PLOT_PERIOD_S
            with self._lock:
                views = list(self._views.values())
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
        view.gui["status"].content = (
            f"**Arm: {snap['arm_state'].upper()}**  \nrun: {run_state}"
            f"{' (' + Path(snap['run_dir']).name + ')' if snap['run_dir'] else ''}  \n"
            f"control: {control}"
            + (f"  \n*{view.message}*" if view.message else "")
            + (f"  \nrun error: {snap['run_error'].splitlines()[0]}" if snap["run_error"] else ""))
        mine = holder == cid
        view.gui["control"].disabled = mine
        for key in ("start", "stop", "reset", "replay"):
            view.gui[key].disabled = not mine
        if progress:
            view.gui["numbers"].content = _numbers(progress)
        view.gui["log"].content = "**Operator log**  \n" + "  \n".join(
            f"{e['time'][11:]} client {e['client']}: {e['action']}"
            f"{' — ' + e['detail'] if e['detail'] else ''}" for e in reversed(snap["log"]))
        arm = next(iter(snap["arms"].values()), None)
        if arm is not None:
            self._draw_arm(view, arm, progress)
        if plot_now:
            folder = view.watched_run or (Path(snap["run_dir"]) if snap["run_dir"] else None)
            if folder is not None:
                view.gui["rates"].content = _update_plots(view.plots, folder)

    def _draw_arm(self, view: ClientView, arm: dict, progress: dict) -> None:
        names = self._urdf_model.actuated_joint_names
        cfg = np.array([self._nominal.get(n, 0.0) for n in names])
        for name, value in zip(self._arm_joints, arm["q"]):
            cfg[names.index(name)] = value
        view.urdf.update_cfg(cfg)
        for handle, xyz in zip(view.points, np.reshape(arm["points"], (3, 3))):
            handle.position = tuple(xyz)
        for handle, xyz in zip(view.targets, np.reshape(arm["targets"], (3, 3))):
            handle.position = tuple(xyz)
        run = self.session.run
        if arm is self.session.replay_arm:  # a replayed policy's arm, not a run's
            task = self.session.replay_task
        else:
            task = run.config.task if run is not None else None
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


def _numbers(p: dict) -> str:
    def shown(value, spec):
        return "-" if value != value else format(value, spec)

    return (f"robot time {p['robot_time_s']:.1f} s, {p['trajectories']} trajectories  \n"
            f"last final distance {shown(p['last_final_distance_m'], '.4f')} m, "
            f"return {shown(p['last_return'], '.1f')}  \n"
            f"model v{p['model_version']} (loss {shown(p['model_val_loss'], '.3f')}), "
            f"policy v{p['policy_version']}  \n"
            f"staleness: data {shown(p['data_staleness'], '.0f')}, "
            f"policy {shown(p['policy_staleness'], '.0f')}  \n"
            f"eval: {shown(p['eval_success_rate'], '.0%')} success, "
            f"{shown(p['eval_final_distance_m'], '.4f')} m")


PLOTS = {  # name: (title, x key, [y keys], stream)
    "distance": ("final distance (m) vs robot time (s)", "total_robot_time_s",
                 ["final_distance_m"], "data"),
    "return": ("return vs robot time (s)", "total_robot_time_s", ["return"], "data"),
    "eval": ("evaluation: final distance (m) vs robot time (s)", "robot_time_s",
             ["final_distance_m", "success_rate"], "eval"),
    "model": ("model validation loss vs model version", "version", ["val_loss"], "model"),
    "policy": ("policy: staleness (model versions) vs policy version", "version",
               ["staleness", "step_s"], "policy"),
    "safety": ("safety per trajectory: steps changed / zeroed", "total_robot_time_s",
               ["safety_events", "safety_zeroed"], "data"),
}


def _add_plots(gui) -> dict:
    from viser import uplot

    plots = {}
    for name, (title, x, ys, _) in PLOTS.items():
        data = tuple(np.zeros(1) for _ in range(1 + len(ys)))
        series = (uplot.Series(label=x),) + tuple(
            uplot.Series(label=y, stroke=color, width=2)
            for y, color in zip(ys, ("#1f77b4", "#d62728")))
        plots[name] = gui.add_uplot(data, series, title=title, aspect=2.0,
                                    scales={"x": {"time": False}, "y": {"auto": True}})
    return plots


RATE_WINDOW_S = 30.0  # worker rates over the last half minute of records


def _update_plots(plots: dict, folder: Path) -> str:
    """Redraw the curves from the run folder's metrics; returns the worker-rates line."""
    cache: dict[str, list[dict]] = {}
    for name, (_, x, ys, stream) in PLOTS.items():
        rows = cache.setdefault(stream, read_metrics(folder, stream))
        rows = [r for r in rows if isinstance(r.get(x), float)]
        if not rows:
            continue
        arrays = [np.array([r[x] for r in rows])] + [
            np.array([r.get(y, np.nan) if isinstance(r.get(y), float) else np.nan for r in rows])
            for y in ys]
        plots[name].data = tuple(arrays)
    now = time.time()

    def rate(stream: str) -> float:
        recent = [r for r in cache.get(stream) or read_metrics(folder, stream)
                  if isinstance(r.get("wall_time"), float) and now - r["wall_time"] <= RATE_WINDOW_S]
        return len(recent) / RATE_WINDOW_S

    return (f"rates (last {RATE_WINDOW_S:.0f} s): data {60 * rate('data'):.1f} trajectories/min, "
            f"model {rate('model'):.1f} epochs/s, policy {rate('policy'):.2f} steps/s")


def serve(session: PanelSession, host: str, port: int, token: str | None) -> Panel:
    """Start the panel (returns at once; the server runs in its own threads)."""
    return Panel(session, host=host, port=port, token=token)
