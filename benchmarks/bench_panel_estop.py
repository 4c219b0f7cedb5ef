"""The E-STOP as the operator meets it: a mouse click in a real browser, to the panel's latch,
while a run streams to two pages.

    .venv/bin/python benchmarks/bench_panel_estop.py            # 30 clicks, an async reach run
    .venv/bin/python benchmarks/bench_panel_estop.py --quick    # 5 clicks, a sequential run
    .venv/bin/python benchmarks/bench_panel_estop.py --dpr 1    # the pages at full resolution
    .venv/bin/python benchmarks/bench_panel_estop.py --compare  # full resolution, then ours
    .venv/bin/python benchmarks/bench_panel_estop.py --compare-lighting  # viser's, then ours

Headless Chromium (Debian's /usr/bin/chromium, driven by Playwright; never `playwright
install`) opens the panel twice: the operator's page and a watcher's, both rendering the 3D
arm in software WebGL while a reach run streams to them. Then, --clicks times: the page's
event-loop lag (how late a setTimeout(0) fires: what any input waits behind), and a CDP mouse
click (Playwright's page.mouse.click at the E-STOP button's centre: Input.dispatchMouseEvent,
no actionability waits) timed from just before the click to the operator-log entry the
panel's E-STOP thread writes when it latches. The latch is reset between clicks through the
session (not the page); each click comes a random 0-1 s after the lag probe, so clicks fall
anywhere between the page's frames.

The pages draw the 3D view at the panel's choice of resolution (robot_app.panel.page: half
resolution where WebGL has no GPU, as here) unless --dpr sets one (viser's ?fixedDpr=).
--compare first measures full resolution (--dpr 1, what the panel drew before it chose), then
the panel's choice, in the same run; --compare-lighting first measures viser's own lighting.

Click-to-latch is the browser's whole path: the page's event loop, its websocket, viser's
event loop, the E-STOP thread. From the latch to zero torque is one control period, counted
in ticks by tests/sim (not here). Exit status 0 whatever the figures: a benchmark reports.
"""

from __future__ import annotations

import argparse
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _timing import write_json

from robot_app import cpu
from robot_app.panel.app import Panel
from robot_app.panel.session import PanelSession, StartRequest

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
PAGE_SIZES = ((1280, 900), (960, 640))  # the operator's page, a watcher's (CSS pixels)
OPERATOR = -1  # the session's client id for the run this script starts (not a page)
LAG_JS = ("() => new Promise(done => { const t = performance.now(); "
          "setTimeout(() => done(performance.now() - t), 0); })")


def wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise SystemExit(f"error: timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.002)
    return value


def pct(samples: list[float], q: float) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def measure(session: PanelSession, pages: list, clicks: int) -> dict:
    latch, lag, lag_watcher = [], [], []
    operator, watcher = pages
    estop = operator.get_by_role("button", name="E-STOP", exact=True)
    for i in range(clicks):
        time.sleep(random.uniform(0.2, 0.5))
        lag.append(operator.evaluate(LAG_JS) / 1000.0)
        lag_watcher.append(watcher.evaluate(LAG_JS) / 1000.0)
        box = estop.bounding_box()
        # A random pause after the lag probe: a click right after it would be timed to land
        # just after the page finished a frame (the probe waited that frame out), and a page
        # that draws one frame a second would then look fast to every click.
        time.sleep(random.uniform(0.0, 1.0))
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        presses = sum(e["action"] == "E-STOP" for e in session.log)
        clicked = time.time()
        operator.mouse.click(x, y)
        entry = wait(lambda: [e for e in session.log if e["action"] == "E-STOP"][presses:],
                     60, "the latch")[0]
        latch.append(entry["t"] - clicked)
        session.reset(OPERATOR, pressed_by=f"client {session.estop_by}")
    return {"click_to_latch_s": latch, "page_lag_s": lag, "watcher_lag_s": lag_watcher}


def viser_lighting(panel: Panel) -> None:
    """viser's own default lighting (shadow-casting cascaded light, the "city" HDRI), which the
    panel replaces (robot_app.panel.render.light_scene): the baseline of --compare."""
    panel.server.scene.configure_default_lights(enabled=True, cast_shadow=True)
    panel.server.scene.configure_environment_map(hdri="city")
    panel.fill_light.remove()


def bench(mode: str, clicks: int, dpr: float | None, lighting: str, label: str) -> dict:
    """One panel, two pages, one streaming run, `clicks` clicks: the figures."""
    from playwright.sync_api import sync_playwright

    began = time.monotonic()

    def phase(what: str) -> None:
        print(f"  [{label}] {time.monotonic() - began:5.1f} s: {what}", flush=True)

    with tempfile.TemporaryDirectory() as runs:
        session = PanelSession(runs)
        panel = Panel(session, host="127.0.0.1", port=0)
        if lighting == "viser":
            viser_lighting(panel)
        phase("panel up")
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
                pages = []
                for size in PAGE_SIZES:
                    page = browser.new_context(viewport={"width": size[0], "height": size[1]}
                                               ).new_page()
                    page.goto(panel.url + (f"/?fixedDpr={dpr:g}" if dpr else ""))
                    pages.append(page)
                for page in pages:
                    page.get_by_role("button", name="E-STOP", exact=True).wait_for(
                        timeout=120_000)
                phase("two pages built")
                session.take_control(OPERATOR)
                session.start(OPERATOR, StartRequest(task="reach", mode=mode, budget_s=3000,
                                                     eval_episodes=0))
                wait(lambda: session.snapshot()["arm_state"] == "active", 180,
                     "the run's arm")
                pages[0].get_by_text("Arm: ACTIVE").wait_for(timeout=120_000)
                phase("the run streams")
                figures = measure(session, pages, clicks)
                figures["view_dpr"] = pages[0].evaluate(
                    "() => new URLSearchParams(location.search).get('fixedDpr')")
                browser.close()
                session.run.request_stop("benchmark done")
        finally:
            panel.close()
    return figures


def report(label: str, clicks: int, figures: dict) -> None:
    latch, lag = figures["click_to_latch_s"], figures["page_lag_s"] + figures["watcher_lag_s"]
    print(f"{label + ':':30s} click-to-latch over {clicks} CDP clicks: p50 "
          f"{statistics.median(latch):.3f} s, p95 {pct(latch, 0.95):.3f} s, max "
          f"{max(latch):.3f} s (target p95 <= 0.3 s); page event-loop lag (setTimeout(0)): "
          f"p50 {statistics.median(lag) * 1e3:.0f} ms, p95 {pct(lag, 0.95) * 1e3:.0f} ms, "
          f"max {max(lag) * 1e3:.0f} ms; view at fixedDpr={figures['view_dpr']}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5 clicks, a sequential run")
    parser.add_argument("--clicks", type=int, default=None)
    parser.add_argument("--arm-hz", type=float, default=None,
                        help="the panel's arm redraws per second per page (default: the "
                             "panel's, robot_app.panel.render.ARM_HZ)")
    parser.add_argument("--dpr", type=float, default=None,
                        help="the pages' fixed device-pixel ratio (viser's ?fixedDpr=; "
                             "default: the panel's choice, robot_app.panel.page)")
    parser.add_argument("--compare", action="store_true",
                        help="first at full resolution (--dpr 1), then at the panel's choice: "
                             "the baseline in the same run")
    parser.add_argument("--compare-lighting", action="store_true",
                        help="first with viser's default lighting (shadows, HDRI), then the "
                             "panel's")
    parser.add_argument("--json", default=None, help="write the figures to this file")
    args = parser.parse_args()
    if args.arm_hz is not None:
        from robot_app.panel import render

        render.ARM_HZ = args.arm_hz
    clicks = args.clicks or (5 if args.quick else 30)
    mode = "sequential" if args.quick else "async"
    print(cpu.header(), flush=True)
    if not Path(CHROMIUM).exists():
        print(f"error: {CHROMIUM} is missing: run scripts/browser.sh", file=sys.stderr)
        return 2
    # (label, lighting, dpr): the baseline first, then what the panel does by default
    if args.compare:
        configurations = [("full resolution (dpr 1)", "panel", 1.0),
                          ("the panel's resolution", "panel", args.dpr)]
    elif args.compare_lighting:
        configurations = [("viser's lighting", "viser", args.dpr),
                          ("the panel's lighting", "panel", args.dpr)]
    else:
        configurations = [("the panel", "panel", args.dpr)]
    results = {label: bench(mode, clicks, dpr, lighting, label)
               for label, lighting, dpr in configurations}
    sizes = ", ".join(f"{w}x{h}" for w, h in PAGE_SIZES)
    print(f"streaming: a {mode} reach run in real time to two pages ({sizes})")
    for label, figures in results.items():
        report(label, clicks, figures)
    if len(results) == 2:
        (base, base_figures), (ours, our_figures) = results.items()
        ratio = pct(our_figures["click_to_latch_s"], 0.95) / pct(
            base_figures["click_to_latch_s"], 0.95)
        print(f"click-to-latch p95, {ours} / {base}: {ratio:.2f}")
    if args.json:
        write_json(Path(args.json), {"cpu": cpu.header(), "mode": mode, "clicks": clicks,
                                     "dpr": args.dpr, **results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
