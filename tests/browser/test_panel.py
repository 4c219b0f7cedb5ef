"""The operator panel in a real browser: headless Chromium (Debian's package) driven by
Playwright, against the real panel, the real asynchronous runtime and the simulated arm.

Screenshots go to tests/browser/artifacts/ (kept for CI as test artifacts).
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import pytest
from playwright.sync_api import expect, sync_playwright

from robot_app.panel.app import Panel
from robot_app.panel.security import TOKEN_WAIT_S
from robot_app.panel.session import PanelSession
from robot_app.runs import read_metrics

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ARTIFACTS = Path(__file__).parent / "artifacts"
GUI_TIMEOUT_MS = 60_000  # software WebGL draws its first frames slowly (NOTES.md)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: install Debian's chromium package "
                    f"(`apt-get install -y chromium`; .ci/run does it)")
    ARTIFACTS.mkdir(exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield browser
        browser.close()


_OPEN_CONTEXTS: list = []


@pytest.fixture(autouse=True)
def close_pages():
    """Close every page a test opened: a page left open keeps rendering in software WebGL
    and reconnecting to its closed panel, which starves the next test of CPU."""
    yield
    while _OPEN_CONTEXTS:
        _OPEN_CONTEXTS.pop().close()


def new_page(browser, url: str, tmp_path: Path, name: str, size=(1280, 900)):
    """A page of its own (a new context: its own client) at `size` (px; software WebGL's
    cost grows with the pixels drawn)."""
    context = browser.new_context(viewport={"width": size[0], "height": size[1]})
    _OPEN_CONTEXTS.append(context)
    page = context.new_page()
    # every action (a click, a fill) waits as long as an expect: Playwright's default 30 s is
    # too short for software WebGL on a loaded machine (NOTES.md: the first click is slow)
    page.set_default_timeout(GUI_TIMEOUT_MS)
    page.goto(url)
    return page


def button(page, name: str):
    return page.get_by_role("button", name=name, exact=True)


def text_field(page, label: str):
    """viser's text input by its label (the label is not linked to its input: no for/id)."""
    return page.get_by_text(label, exact=True).locator("xpath=ancestor::*[.//input][1]//input")


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.1)


def test_an_operator_learns_reach_watches_it_and_stops_it_with_estop(browser, tmp_path):
    session = PanelSession(tmp_path / "runs")
    panel = Panel(session, host="127.0.0.1", port=free_port())
    try:
        page = new_page(browser, panel.url, tmp_path, "operator")
        expect(button(page, "E-STOP")).to_be_visible(timeout=GUI_TIMEOUT_MS)
        expect(page.get_by_text("Arm: DISCONNECTED")).to_be_visible(timeout=GUI_TIMEOUT_MS)

        button(page, "Take control").click()
        wait_for(lambda: session.controller is not None, 20, "control")
        operator_id = session.controller
        # 5x real time (the arm's pacing is not what this test is about), and a budget that
        # outlasts the test on a loaded machine: 3000 robot s are 10 min of wall time
        page.get_by_label("Budget (robot s)").fill("3000")
        page.get_by_label("Time scale").fill("5")
        button(page, "Start").click()
        wait_for(lambda: session.running, 20, "the run to start")
        expect(page.get_by_text("Arm: ACTIVE")).to_be_visible(timeout=GUI_TIMEOUT_MS)
        # A plot updates: the learning-curve data reaches the client.
        run_dir = Path(session.run_dir)
        wait_for(lambda: len(read_metrics(run_dir, "data")) >= 2, 90, "two trajectories")
        title = page.get_by_text("final distance (m) vs robot time (s)", exact=True)
        expect(title).to_be_visible(timeout=GUI_TIMEOUT_MS)
        canvas = page.locator("div.uplot", has=title).locator("canvas")

        def drawn() -> str:  # the plot's pixels, as the browser drew them
            return canvas.evaluate("c => c.toDataURL()")

        before = drawn()
        count = len(read_metrics(run_dir, "data"))
        wait_for(lambda: len(read_metrics(run_dir, "data")) > count, 60, "another trajectory")
        # the panel redraws the curves once a second: the plot changes with the new trajectory
        wait_for(lambda: drawn() != before, 30, "the plot to change with a new trajectory")
        page.screenshot(path=str(ARTIFACTS / "panel_running.png"), full_page=True)

        # The second browser sees the same state, and cannot start or stop anything. (It opens
        # only now: every open page renders the 3D scene in software, taking CPU from the run.)
        watcher = new_page(browser, panel.url, tmp_path, "watcher", size=(960, 640))
        expect(watcher.get_by_text("Arm: ACTIVE")).to_be_visible(timeout=GUI_TIMEOUT_MS)
        expect(watcher.get_by_text("control: client")).to_be_visible(timeout=GUI_TIMEOUT_MS)
        expect(button(watcher, "Start")).to_be_disabled()

        # E-STOP, pressed from the watcher (every client may): zero torque, state e-stop.
        button(watcher, "E-STOP").click()
        wait_for(lambda: session.snapshot()["arm_state"] == "e-stop", 30, "the e-stop")
        arm = session.snapshot()["arms"][0]
        assert arm["torque_sent"] == [0.0] * 7
        # The panel's callback reached the arm, which latched after it. That it latches within
        # one control period is counted in ticks, not seconds, by tests/sim/test_async_stops
        # (the same runtime.estop the panel calls).
        requested = next(e["t"] for e in session.log if e["action"] == "E-STOP")
        latched = next(r["wall_time"] for r in read_metrics(run_dir, "safety")
                       if r["event"] == "estop")
        assert latched >= requested
        expect(page.get_by_text("Arm: E-STOP")).to_be_visible(timeout=10_000)
        expect(watcher.get_by_text("Arm: E-STOP")).to_be_visible(timeout=10_000)
        time.sleep(1.0)
        later = session.snapshot()["arms"][0]
        assert later["state"] == "e-stop" and later["torque_sent"] == [0.0] * 7
        page.screenshot(path=str(ARTIFACTS / "panel_estop.png"))

        # Reset needs control: the watcher's button is disabled; the operator resets, naming
        # who pressed the E-STOP (the watcher).
        expect(button(watcher, "Reset e-stop")).to_be_disabled()
        expect(page.get_by_text(f"E-STOP pressed by client {session.estop_by}")).to_be_visible(
            timeout=GUI_TIMEOUT_MS)
        text_field(page, "E-STOP pressed by").fill(f"client {session.estop_by}")
        button(page, "Reset e-stop").click()
        expect(page.get_by_text("Arm: ACTIVE")).to_be_visible(timeout=30_000)
        button(page, "Stop").click()
        wait_for(lambda: not session.running, 90, "the run to stop")
        assert session.run.progress.state == "stopped"
        actions = [entry["action"] for entry in session.log]
        assert actions[:1] == ["take control"] and "E-STOP" in actions
        assert actions.index("E-STOP") < actions.index("reset e-stop") < actions.index("stop")
        assert session.controller == operator_id
        log = session.log_path.read_text()
        assert "E-STOP" in log and "reset e-stop" in log
        assert all(json.loads(line)["action"] for line in log.splitlines())  # JSON lines
    finally:
        panel.close()


def _view_resolution(page) -> tuple[str | None, float]:
    """(the page's ?fixedDpr=, the 3D view's drawn pixels per CSS pixel), once it drew."""
    page.wait_for_function("() => { const c = document.querySelector('canvas[data-engine]');"
                           " return c && c.width > 0 && c.clientWidth > 0; }",
                           timeout=GUI_TIMEOUT_MS)
    fixed = page.evaluate("() => new URLSearchParams(location.search).get('fixedDpr')")
    ratio = page.evaluate("() => { const c = document.querySelector('canvas[data-engine]');"
                          " return c.width / c.clientWidth; }")
    return fixed, ratio


def test_a_page_without_a_gpu_draws_its_3d_view_at_reduced_resolution(browser, tmp_path):
    """Headless Chromium draws WebGL in software (SwiftShader), as a VM or a remote desktop
    does: the panel's page detects it and draws the view at SOFTWARE_VIEW_DPR, so the E-STOP
    click waits less behind each frame (benchmarks/bench_panel_estop.py). A page opened with
    its own ?fixedDpr= keeps it, and --view-dpr sets every page's."""
    from robot_app.panel.page import SOFTWARE_VIEW_DPR

    panel = Panel(PanelSession(tmp_path / "runs"), host="127.0.0.1", port=free_port())
    try:
        page = new_page(browser, panel.url, tmp_path, "software")
        expect(button(page, "E-STOP")).to_be_visible(timeout=GUI_TIMEOUT_MS)
        fixed, ratio = _view_resolution(page)
        assert fixed == f"{SOFTWARE_VIEW_DPR:g}"
        assert ratio == pytest.approx(SOFTWARE_VIEW_DPR, abs=0.01)
        assert "fixedDpr" in page.url  # a reload keeps it, and the operator can see it

        own = new_page(browser, panel.url + "/?fixedDpr=1", tmp_path, "own choice")
        expect(button(own, "E-STOP")).to_be_visible(timeout=GUI_TIMEOUT_MS)
        assert _view_resolution(own) == ("1", pytest.approx(1.0, abs=0.01))
    finally:
        panel.close()
    forced = Panel(PanelSession(tmp_path / "runs2"), host="127.0.0.1", port=free_port(),
                   view_dpr=0.8)
    try:
        page = new_page(browser, forced.url, tmp_path, "forced")
        expect(button(page, "E-STOP")).to_be_visible(timeout=GUI_TIMEOUT_MS)
        assert _view_resolution(page) == ("0.8", pytest.approx(0.8, abs=0.01))
    finally:
        forced.close()


def test_without_the_token_a_client_sees_nothing_and_can_do_nothing(browser, tmp_path):
    session = PanelSession(tmp_path / "runs")
    panel = Panel(session, host="0.0.0.0", port=free_port(), token="s3cret-token")
    try:
        page = new_page(browser, panel.url, tmp_path, "stranger")
        expect(page.get_by_text("This panel needs its access token.")).to_be_visible(
            timeout=GUI_TIMEOUT_MS)
        token_box = page.get_by_role("textbox")  # the page's only text field
        expect(token_box).to_have_count(1)
        assert button(page, "E-STOP").count() == 0
        assert button(page, "Start").count() == 0
        token_box.fill("wrong")
        button(page, "Enter").click()
        expect(page.get_by_text("Wrong token (4 tries left).")).to_be_visible(
            timeout=GUI_TIMEOUT_MS)
        assert button(page, "E-STOP").count() == 0
        assert panel._views == {}  # nothing was built for this client
        page.screenshot(path=str(ARTIFACTS / "panel_token.png"))

        time.sleep(TOKEN_WAIT_S)  # a try after a wrong one waits (by design, not a speed)
        token_box.fill("s3cret-token")
        button(page, "Enter").click()
        expect(button(page, "E-STOP")).to_be_visible(timeout=GUI_TIMEOUT_MS)
        wait_for(lambda: len(panel._views) == 1, 30, "the client's page to be built")
        assert any(e["action"] == "refused token" for e in session.log)
    finally:
        panel.close()


def test_an_operator_replays_a_past_runs_policy_and_its_video(browser, tmp_path,
                                                              make_policy_run):
    runs = tmp_path / "runs"
    run = make_policy_run(runs / "20250101-000000-reach-async")
    session = PanelSession(runs)
    panel = Panel(session, host="127.0.0.1", port=free_port())
    try:
        page = new_page(browser, panel.url, tmp_path, "operator")
        expect(button(page, "E-STOP")).to_be_visible(timeout=GUI_TIMEOUT_MS)
        button(page, "Take control").click()
        wait_for(lambda: session.controller is not None, 20, "control")
        page.get_by_text("Runs", exact=True).click()  # the folder starts collapsed
        button(page, "Run its policy on the simulated arm").click()
        expect(page.get_by_text("Arm: ACTIVE")).to_be_visible(timeout=GUI_TIMEOUT_MS)
        wait_for(lambda: any(e["action"] == "replay done" for e in session.log), 60,
                 "the replayed episode to end")
        expect(page.get_by_text("Arm: INACTIVE")).to_be_visible(timeout=GUI_TIMEOUT_MS)

        button(page, "Play its evaluation video").click()
        wait_for(lambda: any(e["action"] == "play video" for e in session.log), 120,
                 "the video to be recorded and played")
        image = page.locator("img[src^='data:image'], img[src^='blob:']").last
        expect(image).to_be_visible(timeout=GUI_TIMEOUT_MS)
        page.screenshot(path=str(ARTIFACTS / "panel_replay.png"), full_page=True)
        assert (run / "eval" / "episode.gif").exists()
    finally:
        panel.close()
