"""The operator panel: a viser web app over a PanelSession.

    robot-app panel                         # http://127.0.0.1:8080, no token needed on loopback
    robot-app panel --host 0.0.0.0          # needs a token: --token-file, $ROBOT_APP_PANEL_TOKEN,
                                            # --token, or a generated one

Secure by default. viser binds every interface and has no authentication, so the panel passes
the host itself (loopback by default) and never uses viser's share links. Every request is
checked before viser sees it (robot_app.panel.security): a websocket from another site's page
(a foreign Origin) or under a foreign Host name (DNS rebinding) is refused with 403. Everything
a client sees lives in that client's own scene and GUI, built only once the client has given
the token: a client without it gets the bare page and a token field (a wait after each wrong
try, locked out after a few), no robot, no run, no control. Off loopback the panel speaks plain
HTTP and WS: reach it through an SSH tunnel or a TLS proxy.

Shape. viser runs `def` callbacks in a thread pool and `async def` ones on its event loop.
The E-STOP (its button and the Escape key) is an async callback that only queues the press for
the panel's E-STOP thread, which latches it: no other callback can delay it. Every other
callback only posts a request to the session and returns; videos are recorded and played on a
worker thread per client. One render thread draws the session's snapshot for every client ten
times a second, throttled (robot_app.panel.render): the arm at most five times a second and
only when it moved, the curves only when the metrics grew.

Control. One client controls (Start, Stop, Reset, Replay); another one asking for it gets it
when the holder confirms, or after the holder's silence (handover_s, 10 s by default). Reset
needs the controller to name who pressed the E-STOP. Every step goes to the operator log.

Live runs. Every run, of any mode and wherever it was started, publishes its arm into its run
folder (robot_app.live). "Live runs" lists the folders whose arm has a live writer; attaching
shows that arm in 3D and that run's curves. The E-STOP also latches the attached run's E-STOP
flag, which its control loop reads every tick; Reset (controller only) resets that flag too.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robot_app.errors import RobotAppError
from robot_app.learning.algorithms import ALGORITHMS
from robot_app.panel.control import names_presser
from robot_app.panel.live_view import Attachment, live_runs
from robot_app.panel.page import PanelPage
from robot_app.panel.plots import add_plots
from robot_app.panel.render import light_scene, load_pr2_urdf, render, robot_configuration
from robot_app.panel.security import (Refusals, RequestGuard, TokenGate, check_listen,
                                      is_loopback, resolve_token, run_folder,
                                      start_guarded_viser)
from robot_app.panel.session import PanelError, PanelSession, StartRequest
from robot_app.paths import calibration_dir
from robot_app.tasks import available_tasks

__all__ = ["Panel", "is_loopback", "resolve_token", "serve"]

RENDER_PERIOD_S = 0.1  # status and buttons: ten updates a second
LIVE_LIST_PERIOD_S = 2.0  # the list of live runs (a glob and a few small reads)
ESTOP_HOTKEY = "escape"  # the E-STOP key (viser's command hotkeys; ignored while typing)
NO_LIVE_RUN = "(none)"
RUN_LABEL_SEP = " · "  # between a run folder's name and its state in the Runs list
POINT_COLORS = ((40, 180, 60), (40, 180, 60), (40, 180, 60))  # object points: green
TARGET_COLOR = (220, 40, 40)  # targets: red
CAMERA_POSITION = (1.6, 1.2, 1.5)  # m, base frame: front left of the robot, above the arm
CAMERA_LOOK_AT = (0.55, 0.2, 0.75)  # m, base frame: the left arm's workspace


@dataclass
class ClientView:
    """One authenticated client's handles, and what its page shows (for the throttling)."""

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
    arm_shown: np.ndarray | None = None  # q, points, targets as last drawn
    arm_drawn_at: float = -1e9  # monotonic s
    arm_draws: int = 0
    plotted: tuple | None = None  # (folder, metrics signature) last drawn
    plotted_at: float = -1e9
    plot_draws: int = 0


@dataclass
class TokenPrompt:
    """A connection that has not given the token yet: its tries and its token field."""

    gate: TokenGate
    prompt: object
    enter: object
    note: object


class EstopLine:
    """The E-STOP's own thread. press() only queues (it never blocks: it is called on viser's
    event loop); the thread latches every press in order. Nothing else runs on it."""

    def __init__(self, latch) -> None:
        self._latch, self._queue = latch, queue.SimpleQueue()
        self.latched = 0  # presses latched so far
        self._thread = threading.Thread(target=self._loop, name="robot_app-panel-estop",
                                        daemon=True)
        self._thread.start()

    def press(self, view: ClientView) -> None:
        self._queue.put(view)

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(5.0)

    def _loop(self) -> None:
        while (view := self._queue.get()) is not None:
            try:
                self._latch(view)
            finally:
                self.latched += 1


class Panel:
    """The viser server, its clients, the E-STOP thread and the render thread. `close()`
    stops everything."""

    def __init__(self, session: PanelSession, host: str = "127.0.0.1", port: int = 8080,
                 token: str | None = None, view_dpr: float | None = None) -> None:
        check_listen(host, port)  # PanelError, instead of viser moving port or waiting forever
        # The 3D view's resolution, chosen in each page before viser starts (robot_app.panel.
        # page): half resolution where the browser draws without a GPU, unless view_dpr.
        self.page = PanelPage(view_dpr)
        self.session, self.host, self.token = session, host, token
        self._urdf_model = load_pr2_urdf()
        self._views: dict[int, ClientView] = {}
        self._gates: dict[int, TokenPrompt] = {}
        self._lock = threading.Lock()
        self.refusals = Refusals(lambda action, detail: session._record(None, action, detail))
        self.guard = RequestGuard(host)
        self.guard.on_refused = lambda kind, why: self.refusals.note(f"{kind} request", why)
        self.guard.page = self.page.respond
        self.estop_line = EstopLine(self._estop)
        self.server = start_guarded_viser(self.guard, host=host, port=port, label="robot_app",
                                          verbose=False)
        if self.server.get_port() != port and port != 0:
            actual = self.server.get_port()
            self.server.stop()
            raise PanelError(f"port {port} is busy (viser would have moved to {actual}); stop "
                             f"what uses it or pass --port")
        self.port = self.server.get_port()
        self.fill_light = light_scene(self.server.scene)
        # Every page starts looking at the left arm's workspace from the front left, above
        # (base frame, m), and viser's "Reset View" returns there.
        self.server.initial_camera.position = CAMERA_POSITION
        self.server.initial_camera.look_at = CAMERA_LOOK_AT
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._running = True
        self.render_ticks = 0
        self.render_errors: set[str] = set()  # kinds of render failures logged once each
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
        self.estop_line.close()
        self.session.close()  # every run, replay and video of the session, stopped and joined
        self.refusals.flush(force=True)
        self.server.stop()

    # -- connection and token --------------------------------------------------------------------
    def _on_connect(self, client) -> None:
        if self.token is None:
            self._build(client)
            return
        gate = TokenGate(self.token)
        prompt = client.gui.add_text("Access token", "", hint="printed by `robot-app panel`")
        enter = client.gui.add_button("Enter")
        note = client.gui.add_markdown("This panel needs its access token.")
        self._gates[client.client_id] = TokenPrompt(gate, prompt, enter, note)

        def check(_event) -> None:
            accepted, why = gate.check(prompt.value)
            if accepted:
                for handle in (prompt, enter, note):
                    handle.remove()
                self._gates.pop(client.client_id, None)
                self.session._record(client.client_id, "connect", "token accepted")
                self._build(client)
                return
            note.content = why
            self.refusals.note("token", f"client {client.client_id}: {why}")
            if gate.locked:
                enter.disabled = prompt.disabled = True

        enter.on_click(check)

    def _on_disconnect(self, client) -> None:
        with self._lock:
            self._views.pop(client.client_id, None)
            self._gates.pop(client.client_id, None)
        self.session.forget_client(client.client_id)

    # -- one client's page ---------------------------------------------------------------------------
    def _build(self, client) -> None:
        from viser.extras import ViserUrdf

        view = ClientView(client)
        gui = client.gui

        async def estop_now(_event) -> None:  # on viser's event loop: queue, never block
            self.estop_line.press(view)

        view.gui["status"] = gui.add_markdown("**Arm:** -")
        view.gui["estop"] = gui.add_button("E-STOP", color="red", icon=None,
                                           hint="latch zero torque on every arm, until Reset "
                                                "(key: Esc)")
        view.gui["estop"].on_click(estop_now)
        view.gui["estop_key"] = gui.add_command("E-STOP", description="zero torque, latched",
                                                hotkey=ESTOP_HOTKEY)
        view.gui["estop_key"].on_trigger(estop_now)
        view.gui["control"] = gui.add_button("Take control")
        view.gui["control"].on_click(lambda _e: self._act(view, self._take_control))
        view.gui["asked"] = gui.add_markdown("", visible=False)
        view.gui["handover"] = gui.add_button("Hand over control", visible=False)
        view.gui["handover"].on_click(lambda _e: self.session.answer_handover(
            client.client_id, True))
        view.gui["keep"] = gui.add_button("Keep control", visible=False)
        view.gui["keep"].on_click(lambda _e: self.session.answer_handover(
            client.client_id, False))
        self._build_live_runs(view)
        self._build_run(view)
        with gui.add_folder("Learning curves"):
            view.gui["rates"] = gui.add_markdown("")
            view.plots = add_plots(gui)
        self._build_runs(view)
        view.gui["log"] = gui.add_markdown("")
        view.urdf = ViserUrdf(client, self._urdf_model, root_node_name="/pr2")
        view.urdf.update_cfg(robot_configuration(self))  # the robot standing, not piled up
        for i in range(3):
            view.points.append(client.scene.add_icosphere(f"/object/p{i}", radius=0.012,
                                                          color=POINT_COLORS[i]))
            view.targets.append(client.scene.add_icosphere(f"/target/t{i}", radius=0.012,
                                                           color=TARGET_COLOR, opacity=0.6))
        with self._lock:
            self._views[client.client_id] = view

    def _build_live_runs(self, view: ClientView) -> None:
        gui = view.client.gui
        with gui.add_folder("Live runs"):
            view.gui["live_runs"] = gui.add_dropdown("Live run", self._live_names())
            view.gui["attach"] = gui.add_button("Attach")
            view.gui["attach"].on_click(lambda _e: self._attach(view))
            view.gui["detach"] = gui.add_button("Detach", disabled=True)
            view.gui["detach"].on_click(lambda _e: self._detach(view))
            view.gui["live"] = gui.add_markdown("Not attached: the panel's own run is shown.")

    def _build_run(self, view: ClientView) -> None:
        gui = view.client.gui
        with gui.add_folder("Run"):
            view.gui["task"] = gui.add_dropdown("Task", tuple(available_tasks()),
                                                initial_value="reach")
            view.gui["backend"] = gui.add_dropdown("Backend", ("mujoco", "can"))
            calibrations = tuple(p.stem for p in sorted(calibration_dir().glob("*.toml")))
            view.gui["calibration"] = gui.add_dropdown("Calibration", calibrations,
                                                       initial_value="sim")
            view.gui["mode"] = gui.add_dropdown("Mode", ("async", "sequential"))
            view.gui["algo"] = gui.add_dropdown("Algorithm", ALGORITHMS)
            view.gui["budget"] = gui.add_number("Budget (robot s)", StartRequest.budget_s,
                                                min=1.0, step=1.0)
            view.gui["time_scale"] = gui.add_number("Time scale", 1.0, min=0.1, max=20.0,
                                                    step=0.1)
            view.gui["start"] = gui.add_button("Start", color="green")
            view.gui["start"].on_click(lambda _e: self._act(view, self._start))
            view.gui["stop"] = gui.add_button("Stop")
            view.gui["stop"].on_click(lambda _e: self._act(view, self.session.stop))
            view.gui["pressed_by"] = gui.add_text(
                "E-STOP pressed by", "", hint="to reset, name who pressed it, e.g. client 3")
            view.gui["reset"] = gui.add_button("Reset e-stop")
            view.gui["reset"].on_click(lambda _e: self._act(view, lambda c: self._reset(view, c)))
            view.gui["numbers"] = gui.add_markdown("")

    def _build_runs(self, view: ClientView) -> None:
        gui = view.client.gui

        async def play(_event) -> None:  # posts to the client's video worker: never blocks
            self._play_video(view)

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
            view.gui["play"].on_click(play)
            view.gui["video"] = gui.add_image(np.zeros((240, 320, 3), np.uint8), visible=False)

    def _act(self, view: ClientView, action) -> None:
        """Run an operator request; a refusal is shown to that client (never raised)."""
        try:
            action(view.client.client_id)
            view.message = ""
        except RobotAppError as exc:
            view.message = str(exc).splitlines()[0]

    def _take_control(self, client_id: int) -> None:
        if self.session.take_control(client_id) == "asked":
            holder = self.session.controller
            self._views[client_id].message = (
                f"asked client {holder}: control is yours when it confirms, or after "
                f"{self.session.control.handover_s:g} s of its silence")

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
        try:
            folder = run_folder(self.session.runs_dir, view.gui["live_runs"].value, "attach")
        except PanelError:
            view.message = "attach: no live run picked (start one, or wait for the list)"
            return
        view.attached, view.watched_run = Attachment(folder), folder
        view.gui["detach"].disabled = False
        view.message = ""
        self.session._record(view.client.client_id, "attach", folder.name)

    def _detach(self, view: ClientView) -> None:
        if view.attached is not None:
            self.session._record(view.client.client_id, "detach", view.attached.name)
        view.attached, view.watched_run = None, None
        view.gui["detach"].disabled = True
        view.gui["live"].content = "Not attached: the panel's own run is shown."

    def _estop(self, view: ClientView) -> None:
        """On the E-STOP thread, for any client, any time: the attached run's flag first
        (another process's arm), then the panel's own runs."""
        cid = view.client.client_id
        if view.attached is not None:
            view.attached.estop(who=f"panel client {cid}")
            self.session._record(cid, "E-STOP run", view.attached.name)
        self.session.estop(cid)

    def _reset(self, view: ClientView, client_id: int) -> None:
        pressed_by = view.gui["pressed_by"].value
        self.session.reset(client_id, pressed_by)  # refused without control or confirmation
        flag = view.attached.flag() if view.attached is not None else None
        if flag is not None and flag.latched:
            if not names_presser(pressed_by, flag.who):
                raise PanelError(f"reset: the attached run's E-STOP was pressed by "
                                 f"{flag.who or '?'}: name it to reset")
            view.attached.reset(who=f"panel client {client_id}")
            self.session._record(client_id, "reset run e-stop", view.attached.name)
        view.gui["pressed_by"].value = ""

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
        try:
            view.watched_run = run_folder(self.session.runs_dir, self._chosen_run(view),
                                          "show curves")
        except PanelError as exc:
            view.message = str(exc)
            return
        self.session._record(view.client.client_id, "open run", view.watched_run.name)

    def _play_video(self, view: ClientView) -> None:
        """Post: show the run's evaluation episode (recorded first if it has none) at 10
        frames/s, on this client's video worker; returns at once."""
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
        last_list = 0.0
        while self._running:
            began = time.monotonic()
            snap = self.session.snapshot()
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
                    render(self, view, snap, began)
                except Exception as exc:  # noqa: BLE001 - a client that left mid-update
                    # logged once per kind, never silently: a render that fails every tick
                    # would freeze that client's page
                    self._render_failed(view, exc)
                    continue
            self.refusals.flush()
            self.render_ticks += 1
            time.sleep(max(0.0, RENDER_PERIOD_S - (time.monotonic() - began)))

    def _render_failed(self, view: ClientView, exc: Exception) -> None:
        kind = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        if kind not in self.render_errors:
            self.render_errors.add(kind)
            self.session._record(view.client.client_id, "render failed", kind)

    @property
    def arm_joints(self) -> tuple[str, ...]:
        from robot_app.types import ARM_JOINT_NAMES

        return tuple(ARM_JOINT_NAMES)

    @property
    def nominal(self) -> dict[str, float]:
        from robot_app.robot.assets import nominal_pose

        return nominal_pose()


def serve(session: PanelSession, host: str, port: int, token: str | None,
          view_dpr: float | None = None) -> Panel:
    """Start the panel (returns at once; the server runs in its own threads)."""
    return Panel(session, host=host, port=port, token=token, view_dpr=view_dpr)
