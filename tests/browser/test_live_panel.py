"""The panel attaches to a run started from the command line, in a real browser: it shows that
run's live arm, and its E-STOP stops that run at the arm's next control tick.

Headless Chromium (Debian's package) driven by Playwright, against the real panel and a real
`robot-app run reach` in its own processes: the panel reaches the run only through its folder.
"""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from playwright.sync_api import expect, sync_playwright

from robot_app.live import ArmStatus, EstopFlag, LiveReader
from robot_app.panel.app import Panel
from robot_app.panel.session import PanelSession
from support.cli_run import start_cli_run

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ARTIFACTS = Path(__file__).parent / "artifacts"
GUI_TIMEOUT_MS = 60_000  # software WebGL draws its first frames slowly (NOTES.md)
START_TIMEOUT_S = 180.0  # the run's processes import torch, Pinocchio and MuJoCo first


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def text_field(page, label: str):
    """viser's text input by its label (the label is not linked to its input: no for/id)."""
    return page.get_by_text(label, exact=True).locator("xpath=ancestor::*[.//input][1]//input")


def wait_for(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, f"timed out after {timeout_s:g} s waiting for {what}"
        time.sleep(0.01)
    return value


@pytest.fixture
def cli_run(tmp_path):
    """`robot-app run reach` in its own processes, runs folder tmp_path/runs; Ctrl-C after."""
    runs = tmp_path / "runs"
    run = start_cli_run(runs, budget_s=60)
    yield runs, run
    run.send_signal(signal.SIGINT)
    try:
        run.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        run.kill()
        run.communicate()


def test_the_panel_attaches_to_a_cli_run_shows_its_arm_and_its_estop_stops_it(tmp_path, cli_run):
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: install Debian's chromium package "
                    f"(`apt-get install -y chromium`; .ci/run does it)")
    ARTIFACTS.mkdir(exist_ok=True)
    runs, run = cli_run
    runs.mkdir(parents=True, exist_ok=True)
    session = PanelSession(runs)  # a panel of its own: it started nothing
    panel = Panel(session, host="127.0.0.1", port=free_port())

    def running():
        assert run.poll() is None, f"the run exited early:\n{run.stdout.read()}"
        return next(runs.glob("*/live/arm-0.bin"), None)

    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.goto(panel.url)  # the page loads while the run starts
            expect(page.get_by_role("button", name="E-STOP", exact=True)).to_be_visible(
                timeout=GUI_TIMEOUT_MS)
            block = wait_for(running, START_TIMEOUT_S, "the run's live block")
            run_dir, reader = block.parents[1], LiveReader(block)
            wait_for(lambda: running() and (s := reader.read()) and s.ticks >= 3,
                     START_TIMEOUT_S, "the run's first ticks")

            # Pick the CLI-started run under "Live runs" and attach.
            picker = page.get_by_label("Live run")
            expect(picker).to_have_value(run_dir.name, timeout=GUI_TIMEOUT_MS)
            page.get_by_role("button", name="Attach", exact=True).click()
            attached = page.get_by_text(re.compile(rf"Attached: {re.escape(run_dir.name)} \("))
            expect(attached).to_be_visible(timeout=GUI_TIMEOUT_MS)
            expect(page.get_by_text("Arm: ACTIVE")).to_be_visible(timeout=GUI_TIMEOUT_MS)

            # Its arm is live on the page: the robot time and the tick shown advance.
            shown = page.get_by_text(re.compile(r"robot time [0-9.]+ s, tick \d+"))
            expect(shown).to_be_visible(timeout=GUI_TIMEOUT_MS)
            first = shown.inner_text()

            def tick(text: str) -> int:
                return int(re.search(r"tick (\d+)", text).group(1))

            # the robot time also moves during a physical reset, between policy ticks: what
            # must advance is the tick
            wait_for(lambda: tick(shown.inner_text()) > tick(first), 60,
                     "the shown tick to advance")
            page.screenshot(path=str(ARTIFACTS / "panel_live_attached.png"), full_page=True)

            # E-STOP: the run's flag latches; its arm sends zero torque from its next tick.
            page.get_by_role("button", name="E-STOP", exact=True).click()
            stopped = wait_for(lambda: running() and (s := reader.read()).status
                               is ArmStatus.ESTOP and s, 60, "the run's arm to e-stop")
            flag = EstopFlag.open(run_dir).state()
            assert flag.latched and flag.who.startswith("panel client")
            assert stopped.estop_presses == flag.presses
            assert stopped.estop_clear_mono < flag.set_mono  # the last clear check: before
            assert stopped.estop_seen_tick == stopped.estop_clear_tick + 1  # the next tick
            np.testing.assert_array_equal(stopped.torque, np.zeros(7))
            expect(page.get_by_text("Arm: E-STOP")).to_be_visible(timeout=GUI_TIMEOUT_MS)
            expect(page.get_by_text(f"zero torque from tick {stopped.estop_seen_tick}")
                   ).to_be_visible(timeout=GUI_TIMEOUT_MS)
            held = wait_for(lambda: (s := reader.read()).ticks >= stopped.ticks + 3 and s, 60,
                            "ticks while held")
            assert held.status is ArmStatus.ESTOP and not np.any(held.torque)
            assert any(e["action"] == "E-STOP run" for e in session.log)
            page.screenshot(path=str(ARTIFACTS / "panel_live_estop.png"), full_page=True)

            # Reset, from the controlling client: the flag clears and the arm runs again.
            page.get_by_role("button", name="Take control", exact=True).click()
            wait_for(lambda: session.controller is not None, 30, "control")
            failed = [e for e in session.log if e["action"] == "render failed"]
            assert not failed, failed  # a failing render would leave the buttons disabled
            text_field(page, "E-STOP pressed by").fill(flag.who)  # "panel client N"
            # The page applies the server's "enabled" between frames of its software-rendered
            # 3D view (about 1 s each on this machine while the arm streams), behind every
            # queued update: on a loaded fresh clone that took over 30 s once. Wait for it.
            reset = page.get_by_role("button", name="Reset e-stop", exact=True)
            expect(reset).to_be_enabled(timeout=4 * GUI_TIMEOUT_MS)
            reset.click()
            wait_for(lambda: reader.read().status is ArmStatus.ACTIVE, 60, "the run's reset")
            assert not EstopFlag.open(run_dir).state().latched
            expect(page.get_by_text("Arm: ACTIVE")).to_be_visible(timeout=GUI_TIMEOUT_MS)
            browser.close()
    finally:
        panel.close()
