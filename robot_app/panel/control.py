"""Who drives the arm: one controlling client, handed over only with the holder's consent (or
its silence), and a per-client worker for the slow requests (videos).

    control = Control(handover_s=10.0, record=session._record)
    control.take(3)            # "granted" when nobody holds it; else "asked" (client 3 waits)
    control.answer(1, give=True)   # the holder hands over (or give=False: keeps it)
    control.poll()             # grants a request the holder left unanswered handover_s s
    names_presser("client 3", 3)   # a reset's confirmation names who pressed the E-STOP

A request is granted at once when nobody holds control; otherwise the holder is asked and the
requester gets control when the holder confirms, or when the holder has been silent (no
request of any kind, no answer) for handover_s seconds since the request. Every step is logged.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

HANDOVER_S = 10.0  # the holder's silence after which a request for control is granted


class Control:
    """The controlling client and a pending request for control; thread-safe."""

    def __init__(self, handover_s: float = HANDOVER_S,
                 record: Callable[..., None] = lambda *a, **k: None) -> None:
        if not handover_s > 0:
            raise ValueError(f"handover_s must be > 0 s, got {handover_s!r}")
        self.handover_s, self._record = float(handover_s), record
        self._lock = threading.Lock()
        self.holder: int | None = None
        self.pending: int | None = None  # the client asking for control
        self._asked_at = 0.0  # monotonic s
        self._holder_seen = 0.0  # monotonic s of the holder's last request

    def take(self, client: int, now: float | None = None) -> str:
        """"granted" (the client holds control now) or "asked" (the holder is asked)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if self.holder in (None, client):
                self._grant(client, now, "")
                return "granted"
            if self.pending != client:
                self.pending, self._asked_at = client, now
                self._record(client, "ask for control", f"client {self.holder} holds it; "
                             f"granted when it confirms or after {self.handover_s:g} s of "
                             f"its silence")
            return "asked"

    def answer(self, holder: int, give: bool, now: float | None = None) -> None:
        """The holder's answer to the pending request (ignored from anyone else)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if holder != self.holder or self.pending is None:
                return
            asker, self.pending = self.pending, None
            if give:
                self._grant(asker, now, f"from client {holder}, who confirmed")
            else:
                self._holder_seen = now
                self._record(holder, "keep control", f"refused client {asker}'s request")

    def poll(self, now: float | None = None) -> None:
        """Grant a pending request whose holder stayed silent handover_s s since it."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if self.pending is None:
                return
            silent_since = max(self._asked_at, self._holder_seen)
            if now - silent_since >= self.handover_s:
                asker, holder = self.pending, self.holder
                self.pending = None
                self._grant(asker, now, f"from client {holder}, silent for "
                                        f"{now - silent_since:.1f} s")

    def seen(self, client: int, now: float | None = None) -> None:
        """The client did something: a holder is not silent."""
        with self._lock:
            if client == self.holder:
                self._holder_seen = time.monotonic() if now is None else now

    def release(self, client: int, now: float | None = None) -> None:
        """The client leaves (or lets go): a pending request is granted at once."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if self.pending == client:
                self.pending = None
            if self.holder != client:
                return
            self.holder = None
            self._record(client, "release control")
            if self.pending is not None:
                asker, self.pending = self.pending, None
                self._grant(asker, now, f"from client {client}, who left")

    def _grant(self, client: int, now: float, detail: str) -> None:
        before, self.holder, self._holder_seen = self.holder, client, now
        if self.pending == client:
            self.pending = None
        if before != client:
            self._record(client, "take control", detail or (f"from client {before}"
                                                             if before is not None else ""))


def names_presser(given: object, presser: object) -> bool:
    """True when the operator's confirmation names who pressed the E-STOP: "3", "client 3" or
    "panel client 3" for client 3 (case and spaces ignored); any text equal to the presser's
    name otherwise (a flag latched by "robot-app run" is confirmed with that name)."""
    def norm(value: object) -> str:
        text = " ".join(str(value).lower().split())
        for prefix in ("panel ", "client "):
            text = text.removeprefix(prefix)
        return text

    return given is not None and presser is not None and norm(given) != "" and \
        norm(given) == norm(presser)


class ClientWorker:
    """A thread of one client's slow requests (a video recorded and played), one at a time.
    post(job) replaces a job not yet begun and stops the running one (cancel(): its way to
    stop), so a burst of clicks costs one job, never a queue of them."""

    def __init__(self, name: str) -> None:
        self._cv = threading.Condition()
        self._job: Callable[[], None] | None = None
        self._cancel: Callable[[], None] | None = None  # stops the running job
        self._closed = False
        self.thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self.thread.start()

    def post(self, job: Callable[[], None]) -> None:
        with self._cv:
            self._job = job
            cancel = self._cancel
            self._cv.notify()
        if cancel is not None:
            cancel()

    def running(self, cancel: Callable[[], None]) -> bool:
        """A job says how to stop it once it can be stopped; False when a newer job is
        already posted (the job should not begin)."""
        with self._cv:
            self._cancel = cancel
            superseded = self._job is not None or self._closed
        if superseded:
            cancel()
        return not superseded

    def stop(self) -> None:
        """Drop the job not yet begun and stop the running one."""
        with self._cv:
            self._job, cancel = None, self._cancel
        if cancel is not None:
            cancel()

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()
        self.stop()

    def _loop(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                job, self._job = self._job, None
            try:
                job()
            finally:
                with self._cv:
                    self._cancel = None
