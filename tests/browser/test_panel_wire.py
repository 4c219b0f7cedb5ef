"""The panel's server at the wire, without a browser: raw websocket clients speaking viser's
protocol (tests/browser/wire.py) against the real panel, as another site's page, a
DNS-rebinding page, a token guesser, or an operator clicking faster than the panel works."""

from __future__ import annotations

import json
import time

import pytest
from support.waiting import wait_until
from websockets.exceptions import InvalidStatus
from wire import WireClient, http_status

from robot_app.panel.app import Panel
from robot_app.panel.render import ARM_HZ
from robot_app.panel.session import PanelSession

RUN = "20250101-000000-reach-async"


@pytest.fixture
def panel(tmp_path, make_policy_run):
    make_policy_run(tmp_path / "runs" / RUN)
    panel = Panel(PanelSession(tmp_path / "runs"), host="127.0.0.1", port=0)
    yield panel
    panel.close()


def actions(session) -> list[str]:
    return [entry["action"] for entry in session.log]


def test_another_sites_page_and_a_rebinding_page_are_refused_and_the_panels_own_is_served(panel):
    port = panel.port
    own = f"127.0.0.1:{port}"
    for origin in ("http://evil.example", f"http://127.0.0.1:{port + 1}", "null"):
        with pytest.raises(InvalidStatus, match="403"):
            WireClient(panel.url, origin=origin)
    # DNS rebinding: the attacker's name resolves to 127.0.0.1; Host and Origin are its own.
    rebinding = {"Host": f"evil.example:{port}", "Origin": f"http://evil.example:{port}"}
    assert http_status(panel.url, rebinding, websocket=True) == 403
    assert http_status(panel.url, {"Host": f"evil.example:{port}"}) == 403  # the page too
    assert http_status(panel.url, {"Host": own}) == 200
    assert panel._views == {}  # nothing was built for a refused connection
    with WireClient(panel.url) as page:  # Origin http://127.0.0.1:port: the panel's page
        view = page.view(panel)
        page.click(view.gui["control"])
        wait_until(lambda: panel.session.controller == view.client.client_id, 30, "control")
    with WireClient(panel.url.replace("127.0.0.1", "localhost"), origin=None) as script:
        script.view(panel)  # no Origin: not a browser (a local program) passes
    panel.refusals.flush(force=True)
    refused = [e for e in panel.session.log if e["action"].startswith("refused")]
    assert refused and all("refused" in e["detail"] for e in refused)
    assert sum(int(e["detail"].split()[0]) for e in refused) == 5  # 3 origins, 2 rebinding


def test_estop_latches_before_a_burst_of_video_clicks_is_worked_off(panel):
    """40 "Play video" clicks, then E-STOP: counted, not timed. The E-STOP has its own thread,
    and the clicks are coalesced on the client's video worker, so at the latch at most a
    couple of videos have begun (in viser's shared callback pool, the E-STOP would wait for
    at least 9 of the 40 clicks: the pool has 32 threads and takes them in order)."""
    session = panel.session
    with WireClient(panel.url) as page:
        view = page.view(panel)
        for _ in range(40):
            page.click(view.gui["play"])
        page.click(view.gui["estop"])
        wait_until(lambda: "E-STOP" in actions(session), 60, "the E-STOP")
        before = actions(session)[:actions(session).index("E-STOP")]
        assert before.count("play video") <= 3, before
        assert session.estop_latched and session.estop_by == view.client.client_id
        wait_until(lambda: "play video" in actions(session), 120, "the last click's video")
        # the E-STOP thread counts a press once its latch returned, which may be after the
        # session logged it: wait for the count, then it must be exactly the one press
        wait_until(lambda: panel.estop_line.latched, 30, "the E-STOP thread's count")
        assert panel.estop_line.latched == 1


def test_the_escape_key_is_an_estop_too(panel):
    with WireClient(panel.url) as page:
        view = page.view(panel)
        assert view.gui["estop_key"].hotkey == "escape"
        page.trigger(view.gui["estop_key"])  # what the page sends when Esc is pressed
        wait_until(lambda: panel.session.estop_latched, 30, "the E-STOP")


def test_a_run_name_from_the_client_must_be_a_run_folder_of_the_panel(panel, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (panel.session.runs_dir / "link").symlink_to(outside)
    with WireClient(panel.url) as page:
        view = page.view(panel)
        for name in ("../outside", "link", str(outside)):
            view.message = ""
            page.set_value(view.gui["runs"], name)
            page.click(view.gui["open"])
            wait_until(lambda: view.message, 30, "the refusal")
            assert "is not a run folder" in view.message and view.watched_run is None
        page.set_value(view.gui["runs"], RUN)
        page.click(view.gui["open"])
        wait_until(lambda: view.watched_run is not None, 30, "the run's curves")
        assert view.watched_run == (panel.session.runs_dir / RUN).resolve()


def test_wrong_tokens_wait_lock_the_connection_out_and_are_logged_in_aggregate(tmp_path):
    session = PanelSession(tmp_path / "runs")
    panel = Panel(session, host="127.0.0.1", port=0, token="s3cret-token")
    try:
        with WireClient(panel.url) as page:
            gate = wait_until(lambda: next(iter(panel._gates.values()), None), 60, "the prompt")
            tries = 0

            def guess() -> bool:
                nonlocal tries
                tries += 1
                page.set_value(gate.prompt, f"guess-{tries}")
                page.click(gate.enter)
                return gate.gate.locked

            wait_until(guess, 120, "the lockout", poll_s=0.2)
            page.set_value(gate.prompt, "s3cret-token")  # the right one, too late
            page.click(gate.enter)
            wait_until(lambda: "reload" in gate.note.content, 30, "the lockout notice")
            assert panel._views == {} and gate.gate.wrong == 5
            # Clicks are asynchronous: wait until the server has handled every try sent (the
            # guesses and the right token after lockout), else one still in flight when the
            # page closes is never seen, and the log rightly does not count it.
            wait_until(lambda: panel.refusals.total.get("token", 0) >= tries + 1, 30,
                       "every try refused")
        panel.refusals.flush(force=True)
        lines = [json.loads(line) for line in session.log_path.read_text().splitlines()]
        refused = [e for e in lines if e["action"] == "refused token"]
        assert sum(int(e["detail"].split()[0]) for e in refused) == tries + 1
        assert len(refused) < tries  # in aggregate, not a line per try
    finally:
        panel.close()


def test_the_arm_is_redrawn_only_when_it_moved_at_most_every_other_render_tick(panel):
    with WireClient(panel.url) as page:
        view = page.view(panel)
        page.click(view.gui["control"])
        wait_until(lambda: panel.session.controller is not None, 30, "control")
        page.click(view.gui["replay"])  # the arm moves at every 0.1 s control tick
        wait_until(lambda: panel.session.replaying, 60, "the replay")
        wait_until(lambda: view.arm_draws >= 3, 60, "arm draws")
        began, ticks, draws = time.monotonic(), panel.render_ticks, view.arm_draws
        wait_until(lambda: panel.render_ticks >= ticks + 10, 60, "ten render ticks")
        elapsed = time.monotonic() - began
        # An upper bound only (a slow machine draws less, never more): at most ARM_HZ draws
        # a second of wall time, the one at each end of the window besides.
        assert view.arm_draws - draws <= elapsed * ARM_HZ + 2
        assert view.arm_draws - draws < panel.render_ticks - ticks  # fewer than the ticks
        wait_until(lambda: not panel.session.replaying, 120, "the replay's end")
        wait_until(lambda: "replay done" in actions(panel.session), 30, "the replay's log")
        ended = panel.render_ticks  # its last pose may still be drawn once (throttled)
        wait_until(lambda: panel.render_ticks >= ended + 5, 60, "five more ticks")
        settled, drawn = panel.render_ticks, view.arm_draws
        wait_until(lambda: panel.render_ticks >= settled + 10, 60, "ten more ticks")
        assert view.arm_draws == drawn  # an arm that does not move is not redrawn


def test_every_page_starts_with_the_robot_standing_and_the_camera_on_its_left_arm(panel):
    from robot_app.panel.app import CAMERA_LOOK_AT, CAMERA_POSITION

    with WireClient(panel.url) as page:
        page.view(panel)
        # Until a joint configuration is set, every link frame sits at the origin, and a page
        # showed the PR2's meshes piled up there before any run. Each page gets the nominal
        # pose at once: the torso stands on the base (base frame, m), before any arm moved.
        torso = wait_until(lambda: [m for m in page.sent("SetPositionMessage")
                                    if m["name"].endswith("/base_link/torso_lift_link")],
                           30, "the torso's place")
        assert torso[-1]["position"][2] > 0.5
        # The server's initial camera (initial=True: also where viser's "Reset View" goes).
        placed = wait_until(lambda: page.sent("SetCameraPositionMessage"), 30, "the camera")
        aimed = wait_until(lambda: page.sent("SetCameraLookAtMessage"), 30, "its target")
        assert placed[-1]["initial"] is True and aimed[-1]["initial"] is True
        assert tuple(placed[-1]["position"]) == pytest.approx(CAMERA_POSITION)
        assert tuple(aimed[-1]["look_at"]) == pytest.approx(CAMERA_LOOK_AT)


def test_every_page_is_told_to_draw_without_shadows_or_an_environment_map(panel):
    # viser's page, left to its defaults, draws a shadow-casting cascaded light (3 shadow passes
    # a frame) and image-based lighting from an HDRI: without a GPU that is most of a frame, and
    # the E-STOP click waits behind frames (benchmarks/bench_panel_estop.py: p95 0.87 s with
    # them, 0.24 s without, on this machine). What a page is told, at the wire:
    with WireClient(panel.url) as page:
        page.view(panel)
        lights = wait_until(lambda: page.sent("EnableLightsMessage"), 30, "the lights")
        environment = wait_until(lambda: page.sent("EnvironmentMapMessage"), 30, "the map")
        assert lights[-1]["enabled"] is True and lights[-1]["cast_shadow"] is False
        assert environment[-1]["hdri_data"] is None  # no image-based lighting
        assert page.sent("HemisphereLightMessage")  # the fill in its place
