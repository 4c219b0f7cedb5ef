"""Runs watched from their run folders: which runs are live, and a client's attachment to one.

    runs = live_runs(runs_dir)               # run folders whose arm block has a live writer
    attached = Attachment(runs_dir / runs[0].name)
    snap = attached.read()                   # the arm's latest tick (LiveSnapshot), or None
    attached.estop("panel client 3")         # the run folder's latched E-STOP flag
    attached.reset("panel client 3")         # only an explicit reset clears it

A run of any mode publishes its arms into RUN/live/ (robot_app.live), wherever it was started:
the panel reads those blocks and never talks to the run's processes. The E-STOP flag is the
one thing that goes back; the run's control loop reads it every tick.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from robot_app.live import EstopFlag, EstopState, LiveReader, LiveSnapshot, read_arms
from robot_app.runs import RunError, read_run


@dataclass(frozen=True)
class LiveRun:
    """A run folder with at least one live arm: its name, task and mode (from config.json)."""

    name: str
    path: Path
    task: str | None
    mode: str | None
    arms: tuple[LiveSnapshot, ...]


def live_runs(runs_dir: str | Path) -> list[LiveRun]:
    """Run folders directly under runs_dir whose arm block's writer runs, newest first."""
    found = []
    for live in sorted(Path(runs_dir).glob("*/live"), reverse=True):
        arms = tuple(s for s in read_arms(live.parent) if s.writer_alive)
        if arms:
            task, mode = _task_and_mode(live.parent)
            found.append(LiveRun(live.parent.name, live.parent, task, mode, arms))
    return found


def _task_and_mode(run_dir: Path) -> tuple[str | None, str | None]:
    try:
        config, _ = read_run(run_dir)
    except RunError:
        return None, None
    return config.get("config", {}).get("task"), config.get("mode")


class Attachment:
    """One client's view of one run folder: reads its arm blocks and owns its E-STOP flag."""

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.name = self.run_dir.name
        self.task, self.mode = _task_and_mode(self.run_dir)
        self._readers: dict[Path, LiveReader] = {}
        self.last: LiveSnapshot | None = None  # the last tick read (kept after the run ends)
        self.drawn_tick = -1  # the tick the client's scene shows (to skip redrawing it)
        self._flag = EstopFlag.open(self.run_dir)

    def read(self) -> LiveSnapshot | None:
        """The first live arm's latest tick (lowest worker); the last one seen once none is."""
        snaps = []
        for path in sorted((self.run_dir / "live").glob("arm-*.bin")):
            reader = self._readers.setdefault(path, LiveReader(path))
            try:
                snap = reader.read()
            except Exception:  # noqa: BLE001 - a file being created or replaced: next time
                continue
            if snap is not None:
                snaps.append(snap)
        live = [s for s in snaps if s.writer_alive]
        pick = min(live or snaps, key=lambda s: s.worker, default=None)
        if pick is not None:
            self.last = pick
        return self.last

    def estop(self, who: str) -> EstopState:
        """Latch the run's E-STOP flag; its arm sends zero torque from its next tick."""
        return self._flag.set("panel E-STOP", who=who)

    def reset(self, who: str) -> EstopState:
        return self._flag.reset(who=who)

    def flag(self) -> EstopState:
        return self._flag.state()

    def describe(self) -> str:
        """One markdown paragraph: the attached arm's state, robot time and heartbeat."""
        snap = self.last
        if snap is None:
            return f"**Attached:** {self.name} (no tick yet)"
        flag = self.flag()
        state = ("run ended" if not snap.writer_alive else
                 f"idle: {snap.why_stale}" if snap.stale else "live")
        return (f"**Attached:** {self.name} ({self.mode or '?'} {self.task or '?'}, arm "
                f"{snap.worker}, {state})  \n"
                f"arm {snap.status.label.upper()}, robot time {snap.robot_time_s:.1f} s, "
                f"tick {snap.ticks}"
                + (f"  \nE-STOP latched by {flag.who or '?'}: "
                   + (f"zero torque from tick {snap.estop_seen_tick}"
                      if snap.estop_presses == flag.presses else "at the arm's next tick")
                   if flag.latched else ""))
