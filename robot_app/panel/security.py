"""The panel's doors: which requests reach viser at all, the access token, and client-chosen
names.

    server = start_guarded_viser(RequestGuard(host), host=host, port=port)   # Origin/Host
    token = resolve_token(host, token, token_file, os.environ)                # never from argv
    gate = TokenGate(token)            # per connection: a wait after each wrong try, lockout
    folder = run_folder(runs_dir, name, "replay")   # a run folder in runs_dir, or PanelError

Origin and Host. A browser sends every web page's websocket to any address it is told to,
loopback included, with that page's Origin; and a DNS-rebinding page reaches loopback under
its own host name. So every request viser would answer is checked before viser sees it:
- Host must be the panel's own: on a loopback bind one of 127.0.0.1, localhost, [::1] with
  the panel's port (a rebinding page's Host is its own name: refused); off loopback any name
  (the machine's names are not known here; the token guards that case).
- A websocket upgrade that carries an Origin must come from the same host and port (a page of
  this panel); one without Origin is no browser (a local program, which could do anything
  anyway) and passes.
A refused request gets 403 and never reaches viser: no client, no callback.

viser has no hook for this. Its server is websockets.asyncio.server.serve(...,
process_request=...) inside viser's server thread; start_guarded_viser wraps that call's
process_request while the ViserServer starts, and fails closed (PanelError) when a viser
version no longer starts its server that way.
"""

from __future__ import annotations

import errno
import http
import os
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from urllib.parse import urlsplit

from robot_app.errors import BadInput

TOKEN_ENV = "ROBOT_APP_PANEL_TOKEN"  # the token from the environment (not in argv)
TOKEN_WAIT_S = 1.0  # after a wrong token, the next try of that connection waits this long
TOKEN_TRIES = 5  # wrong tries per connection before it is locked out (reload for a new one)
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]", "::1")


class PanelError(BadInput):
    """An operator request that cannot be done now (no control, a run already going, a busy
    port, ...): the request is refused and changes nothing (exit code 2 from the CLI)."""


def is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# -- Origin and Host -----------------------------------------------------------------------------
def _split_host(value: str) -> tuple[str, int | None]:
    """'name:port' / '[::1]:port' / 'name' -> (lower-case name, port or None)."""
    parts = urlsplit(f"//{value.strip()}")
    try:
        port = parts.port
    except ValueError:
        port = -1  # not a port: matches nothing
    return (parts.hostname or "").lower(), port


class RequestGuard:
    """Decides which HTTP requests and websocket upgrades may reach viser (see the module)."""

    def __init__(self, host: str) -> None:
        self.host = host
        self.port: int | None = None  # set once the server is bound (port 0 picks one)
        self.on_refused: Callable[[str, str], None] = lambda kind, detail: None
        # The panel's own page (robot_app.panel.page.PanelPage.respond) for the requests that
        # pass: a response, or None for viser's own answer.
        self.page: Callable[[object, object], object | None] | None = None

    def refusal(self, headers: Mapping[str, str], upgrade: bool) -> str | None:
        """Why this request is refused, or None when it may pass."""
        name, port = _split_host(headers.get("Host", ""))
        if self.port is not None and port not in (self.port, None):
            return f"Host {headers.get('Host')!r} is not this panel's port"
        if is_loopback(self.host) and name.strip("[]") not in {n.strip("[]") for n in
                                                             LOOPBACK_NAMES}:
            return f"Host {headers.get('Host')!r} is not a loopback name (DNS rebinding?)"
        origin = headers.get("Origin")
        if upgrade and origin is not None:
            parts = urlsplit(origin)
            try:
                origin_port = parts.port or {"http": 80, "https": 443}.get(parts.scheme)
            except ValueError:
                origin_port = -1
            if (parts.scheme not in ("http", "https") or (parts.hostname or "").lower() != name
                    or origin_port != (port or {"http": 80, "https": 443}.get(parts.scheme))):
                return f"Origin {origin!r} is not this panel's page"
        return None

    def wrap(self, process_request):
        """process_request for websockets' serve: refuse, else hand to viser's own."""

        def guarded(connection, request):
            upgrade = request.headers.get("Upgrade", "").lower() == "websocket"
            why = self.refusal(request.headers, upgrade)
            if why is not None:
                self.on_refused("websocket" if upgrade else "page", why)
                return connection.respond(http.HTTPStatus.FORBIDDEN,
                                          f"robot_app panel: refused: {why}\n")
            if not upgrade and self.page is not None:
                page = self.page(connection, request)
                if page is not None:
                    return page
            return process_request(connection, request) if process_request else None

        return guarded


_SERVE_PATCH_LOCK = threading.Lock()


def start_guarded_viser(guard: RequestGuard, **viser_kwargs):
    """viser.ViserServer(**viser_kwargs) whose every request passes guard first."""
    import viser
    import websockets.asyncio.server as ws_server

    original, wrapped = ws_server.serve, []

    def serve(*args, process_request=None, **kwargs):
        wrapped.append(True)
        return original(*args, process_request=guard.wrap(process_request), **kwargs)

    with _SERVE_PATCH_LOCK:  # the server starts (binds) before ViserServer() returns
        ws_server.serve = serve
        try:
            server = viser.ViserServer(**viser_kwargs)
        finally:
            ws_server.serve = original
    if not wrapped:
        server.stop()
        raise PanelError(f"viser {viser.__version__} no longer starts its server through "
                         f"websockets.asyncio.server.serve, so the panel cannot check Origin "
                         f"and Host; install the viser version of pyproject.toml")
    guard.port = server.get_port()
    return server


def check_listen(host: str, port: int) -> None:
    """PanelError unless host:port can be listened on (viser itself would retry other ports
    or wait forever on an address it cannot bind)."""
    import socket

    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise PanelError(f"port {port!r} is not a TCP port (0-65535)")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        raise PanelError(f"host {host!r} is not an address of this machine ({exc}); pass "
                         f"--host 127.0.0.1 or one of this machine's addresses") from exc
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            what = (f"is busy on {host}; stop what uses it or pass --port"
                    if exc.errno == errno.EADDRINUSE else
                    f"on {host} cannot be listened on ({exc.strerror}); pass another --host "
                    f"or --port")
            raise PanelError(f"port {port} {what}") from exc


# -- the token -----------------------------------------------------------------------------------
def resolve_token(host: str, token: str | None = None, token_file: str | Path | None = None,
                  environ: Mapping[str, str] | None = None) -> str | None:
    """The panel's token: --token, else --token-file's first line, else $ROBOT_APP_PANEL_TOKEN;
    with none of them, None on loopback and a new random one off loopback."""
    import secrets

    environ = os.environ if environ is None else environ
    if token is not None and token_file is not None:
        raise PanelError("give the token one way: --token or --token-file")
    if token_file is not None:
        try:
            token = (Path(token_file).read_text().splitlines() or [""])[0]
        except OSError as exc:
            raise PanelError(f"--token-file {token_file}: {exc.strerror}") from exc
        where = f"--token-file {token_file}"
    elif token is None and environ.get(TOKEN_ENV) is not None:
        token, where = environ[TOKEN_ENV], f"${TOKEN_ENV}"
    else:
        where = "--token"
    if token is not None and not token.strip():
        raise PanelError(f"{where} must not be empty")
    if token is None and is_loopback(host):
        return None
    return token.strip() if token else secrets.token_urlsafe(16)


class TokenGate:
    """One connection's token tries: a wrong one makes the next wait TOKEN_WAIT_S (refused
    without a check before that), TOKEN_TRIES wrong ones lock the connection out."""

    def __init__(self, token: str) -> None:
        self._token = token.encode()
        self.wrong = 0
        self._next_try = 0.0

    @property
    def locked(self) -> bool:
        return self.wrong >= TOKEN_TRIES

    def check(self, given: str, now: float | None = None) -> tuple[bool, str]:
        """(accepted, what to show). A try during the wait or after lockout is not checked."""
        import hmac

        now = time.monotonic() if now is None else now
        if self.locked:
            return False, "Locked out after too many wrong tokens: reload the page."
        if now < self._next_try:
            return False, f"Wait {self._next_try - now:.1f} s before the next try."
        if hmac.compare_digest(given.encode(), self._token):
            return True, ""
        self.wrong += 1
        self._next_try = now + TOKEN_WAIT_S
        if self.locked:
            return False, "Locked out after too many wrong tokens: reload the page."
        return False, f"Wrong token ({TOKEN_TRIES - self.wrong} tries left)."


class Refusals:
    """Refused requests and tokens, counted and written to the operator log in aggregate: one
    entry per kind at most every period_s (so a flood does not fill the disk)."""

    def __init__(self, record: Callable[[str, str], None], period_s: float = 10.0) -> None:
        self._record, self.period_s = record, period_s
        self._lock = threading.Lock()
        self._pending: dict[str, list] = {}  # kind -> [count, last detail]
        self.total: dict[str, int] = {}
        self._last_flush = 0.0

    def note(self, kind: str, detail: str) -> None:
        with self._lock:
            entry = self._pending.setdefault(kind, [0, ""])
            entry[0] += 1
            entry[1] = detail
            self.total[kind] = self.total.get(kind, 0) + 1
        self.flush()

    def flush(self, force: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            if not self._pending or (not force and now - self._last_flush < self.period_s):
                return
            pending, self._pending, self._last_flush = self._pending, {}, now
        for kind, (count, last) in pending.items():
            self._record(f"refused {kind}", f"{count} refused (last: {last})")


# -- client-chosen names -------------------------------------------------------------------------
def run_folder(runs_dir: str | Path, name: object, action: str) -> Path:
    """runs_dir/name for a run folder directly in runs_dir, symlinks resolved; PanelError for
    anything else ('..', a path, a symlink out of runs_dir, a file, a missing folder)."""
    root = Path(runs_dir).resolve()
    ok = isinstance(name, str) and name not in ("", ".", "..") and Path(name).name == name
    folder = (root / name).resolve() if ok else None
    if folder is None or folder.parent != root or not folder.is_dir():
        raise PanelError(f"{action}: {name!r} is not a run folder in {runs_dir} "
                         f"(refresh the list and pick one)")
    return folder
