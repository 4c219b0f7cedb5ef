"""The panel's page: viser's prebuilt client, served with one small script in front of it that
chooses the 3D view's resolution before the viewer starts.

    page = PanelPage(view_dpr=None)            # robot-app panel [--view-dpr X]
    guard.page = page.respond                  # RequestGuard hands it the page requests

Why. A browser that draws WebGL without a GPU (SwiftShader or llvmpipe: a VM, a remote
desktop, a laptop with hardware acceleration off, this project's CI machine) spends its frames
shading pixels on the CPU, and an E-STOP click waits behind the frame being drawn. The frame's
cost follows the pixel count: drawing the view at half resolution (a quarter of the pixels)
shortens every frame, so the click waits less (benchmarks/bench_panel_estop.py). viser adapts
its resolution on its own only after tens of seconds of slow frames, and never below 0.75.

What the script does, in the page, before viser's app reads its settings from the URL (viser's
`?fixedDpr=`, device pixels per CSS pixel of the 3D view):
- a page opened with `?fixedDpr=` keeps it (the operator's own choice);
- else, with `view_dpr` set (`robot-app panel --view-dpr X`), every page draws at X;
- else, a page whose WebGL renderer is a software one draws at SOFTWARE_VIEW_DPR, and a page
  with a GPU keeps viser's adaptive resolution.
It writes the choice into the address with history.replaceState (no reload), so a reload keeps
it and the operator can see it. Only the 3D view changes: the controls and curves are HTML,
drawn at full resolution.
"""

from __future__ import annotations

import gzip
import http
import json
from pathlib import Path

from robot_app.panel.security import PanelError

SOFTWARE_VIEW_DPR = 0.35  # device pixels per CSS pixel where WebGL has no GPU (measured: README)
VIEW_DPR_RANGE = (0.1, 4.0)  # what --view-dpr accepts

# The renderer names of software WebGL, as viser's own "Software WebGL rendering detected"
# notice matches them (viser/client/src/BrowserWarning.tsx).
_SCRIPT = """<script>/* robot_app panel: the 3D view's resolution (robot_app/panel/page.py) */
(function () {
  var forced = %(forced)s, software = %(software)s;
  var params = new URLSearchParams(window.location.search);
  if (params.has("fixedDpr")) return;
  var dpr = forced, renderer = "";
  if (dpr === null) {
    try {
      var gl = document.createElement("canvas").getContext("webgl2") ||
               document.createElement("canvas").getContext("webgl");
      if (gl) {
        var info = gl.getExtension("WEBGL_debug_renderer_info");
        renderer = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
        var lose = gl.getExtension("WEBGL_lose_context");
        if (lose) lose.loseContext();
      }
    } catch (e) { renderer = ""; }
    if (/swiftshader|llvmpipe|softpipe|software/i.test(renderer)) dpr = software;
  }
  if (dpr === null) return;
  params.set("fixedDpr", String(dpr));
  window.history.replaceState(window.history.state, "",
                              window.location.pathname + "?" + params + window.location.hash);
})();
</script>"""


def check_view_dpr(view_dpr: float | None) -> None:
    """PanelError unless view_dpr is None or a number in VIEW_DPR_RANGE."""
    if view_dpr is not None and not (
            isinstance(view_dpr, (int, float)) and not isinstance(view_dpr, bool)
            and VIEW_DPR_RANGE[0] <= view_dpr <= VIEW_DPR_RANGE[1]):
        raise PanelError(f"--view-dpr must be a number in {VIEW_DPR_RANGE[0]:g}-"
                         f"{VIEW_DPR_RANGE[1]:g} (device pixels per CSS pixel of the 3D view), "
                         f"got {view_dpr!r}")


def viser_index_html() -> Path:
    import viser

    return Path(viser.__file__).parent / "client" / "build" / "index.html"


class PanelPage:
    """viser's index.html with the resolution script, answered for "/" and "/index.html"."""

    def __init__(self, view_dpr: float | None = None) -> None:
        check_view_dpr(view_dpr)
        self.view_dpr = view_dpr
        path = viser_index_html()
        try:
            html = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise PanelError(f"viser's page {path} cannot be read ({exc}): reinstall viser "
                             f"(scripts/setup.sh)") from None
        if "<head>" not in html:
            raise PanelError(f"viser's page {path} has no <head>: the panel cannot set its "
                             f"view's resolution; install the viser version of pyproject.toml")
        script = _SCRIPT % {"forced": json.dumps(view_dpr),
                            "software": json.dumps(SOFTWARE_VIEW_DPR)}
        self.html = html.replace("<head>", "<head>" + script, 1).encode("utf-8")
        self._gzipped = gzip.compress(self.html)

    def respond(self, connection, request):
        """The page for a GET of "/" or "/index.html" (any query), else None (viser answers)."""
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        path = request.path.partition("?")[0].partition("#")[0]
        if path not in ("/", "/index.html"):
            return None
        gzipped = "gzip" in request.headers.get("Accept-Encoding", "")
        body = self._gzipped if gzipped else self.html
        headers = Headers({"Content-Type": "text/html; charset=utf-8",
                           "Content-Length": str(len(body)),
                           "Content-Encoding": "gzip" if gzipped else "identity",
                           "Cache-Control": "no-store"})
        return Response(http.HTTPStatus.OK, "OK", headers, body)
