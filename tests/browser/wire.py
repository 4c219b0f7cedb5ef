"""A viser client at the wire: a raw websocket that sends what the panel's page sends (button
clicks, text values, command hotkeys), for tests that must not need a browser. It drains what
the server sends on a thread of its own, as a page would.

    with WireClient(panel.url) as page:           # Origin: the panel's own page
        view = page.view(panel)                   # the panel's ClientView of this connection
        page.click(view.gui["E-STOP"])
"""

from __future__ import annotations

import http.client
import threading
from urllib.parse import urlsplit

import msgspec
import viser
import zstandard
from viser import _messages
from websockets.sync.client import connect

from support.waiting import wait_until


class WireClient:
    def __init__(self, url: str, origin: str | None = "own") -> None:
        """origin: "own" (the panel's page), None (no Origin header: not a browser), or any
        origin to send (http://evil.example). Raises websockets' InvalidStatus when refused."""
        self.url = url
        origin = url if origin == "own" else origin
        self.ws = connect(url.replace("http://", "ws://"), origin=origin,
                          subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                          open_timeout=60, compression=None)
        self.received = 0  # frames
        self.messages: list[dict] = []  # every message the server sent, decoded (type, fields)
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()
        # viser counts a client as connected at its first camera pose, as a page sends it
        self.send(_messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(1.6, 1.2, 1.5), fov=1.0, near=0.01, far=100.0,
            image_height=600, image_width=800, look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, 0.0, 1.0)))

    def _drain(self) -> None:
        try:
            for frame in self.ws:
                self.received += 1
                self.messages.extend(decode_frame(frame))
        except Exception:  # noqa: BLE001 - the connection closed
            pass

    def sent(self, kind: str) -> list[dict]:
        """The messages of one type (viser's class name) the server has sent so far."""
        return [m for m in list(self.messages) if m.get("type") == kind]

    def send(self, message) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def click(self, button) -> None:
        self.send(_messages.GuiUpdateMessage(button._impl.uuid, {"value": True}))

    def set_value(self, handle, value) -> None:
        self.send(_messages.GuiUpdateMessage(handle._impl.uuid, {"value": value}))

    def trigger(self, command) -> None:
        self.send(_messages.CommandTriggerMessage(command._impl.uuid))

    def view(self, panel, timeout_s: float = 60.0):
        """The panel's view of the newest client (built once the page is built)."""
        return wait_until(lambda: panel._views.get(max(panel._views, default=-1)), timeout_s,
                          "the client's page to be built")

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> WireClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def decode_frame(frame: bytes) -> list[dict]:
    """One websocket frame from viser, as its messages. viser's wire layout: 8 bytes (little
    endian) the msgpack's size, 8 bytes its zstd-compressed size, the compressed msgpack
    {"messages": [...], ...}, then raw binary buffers (left as placeholders here)."""
    size = int.from_bytes(frame[0:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + compressed], max_output_size=size)
    return list(msgspec.msgpack.decode(inner)["messages"])


def http_status(url: str, headers: dict[str, str], websocket: bool = False) -> int:
    """The HTTP status of a GET of url with exactly these Host/Origin headers (the raw request
    a DNS-rebinding or cross-site page makes); a websocket upgrade when websocket."""
    parts = urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=60)
    try:
        conn.putrequest("GET", "/", skip_host=True, skip_accept_encoding=True)
        sent = dict(headers)
        if websocket:
            sent.update({"Upgrade": "websocket", "Connection": "Upgrade",
                         "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
                         "Sec-WebSocket-Version": "13",
                         "Sec-WebSocket-Protocol": f"viser-v{viser.__version__}"})
        for name, value in sent.items():
            conn.putheader(name, value)
        conn.endheaders()
        return conn.getresponse().status
    finally:
        conn.close()
