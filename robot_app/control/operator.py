"""The operator's channel to an arm: E-STOP and Reset, and the arm's live state.

    watch = ArmWatch.in_run(loop, target_points(task), run_dir, index=0, emit=emit, arm=signals)
    watch.hold_while_estopped(should_stop)    # between episodes: wait for the operator's reset
    watch.tick()                              # every control tick, before the policy acts

Two ways an E-STOP reaches the arm, both read at every tick:
- `arm` (ArmSignals): events of the process tree that started the run (the panel's own runs);
- the run folder's E-STOP flag (robot_app.live.EstopFlag): set by any process, e.g. a panel
  attached to a run started from the command line.
Either latches the loop's safety e-stop at that tick and sends zero torque at once
(ControlLoop.estop), so it acts within one control period; only the operator's reset clears
it (ArmSignals' reset, or the flag's reset once nothing requests the e-stop any more).

Every tick the arm's state goes to the run folder's live block (robot_app.live.LiveWriter:
q, object points, targets, torque sent, status, robot time) and, for the panel that started
the run, as an "arm" record through `emit`.
"""

from __future__ import annotations

import threading
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from robot_app.control.loop import ControlLoop
from robot_app.errors import RunStopped
from robot_app.live import EstopFlag, LiveFrame, LiveWriter
from robot_app.types import N_JOINTS, POINTS_SLICE


class ArmSignals(Protocol):
    """The operator's channel to the arms of one process tree (the panel's E-STOP and Reset)."""

    def estop_requested(self) -> bool: ...  # true from the E-STOP until the operator's reset
    def reset_requested(self) -> bool: ...  # the operator asked to clear a latched e-stop
    def reset_done(self) -> None: ...


class EventArmSignals:
    """ArmSignals over two events the run's owner sets: `estop` (requested until the
    operator's reset) and `reset` (the operator asked to clear it). threading.Event by default;
    multiprocessing events for worker processes (pass them in)."""

    def __init__(self, estop=None, reset=None) -> None:
        self.estop = estop if estop is not None else threading.Event()
        self.reset = reset if reset is not None else threading.Event()

    def estop_requested(self) -> bool:
        return self.estop.is_set()

    def reset_requested(self) -> bool:
        return self.reset.is_set()

    def reset_done(self) -> None:
        self.reset.clear()

    def set(self, *, estop: bool, reset: bool) -> None:
        """Post the operator's request: (estop, reset) as the events' new states."""
        (self.estop.set if estop else self.estop.clear)()
        (self.reset.set if reset else self.reset.clear)()


class ArmWatch:
    """The operator's side of one arm behind `loop`.

    Args:
        loop: the arm's ControlLoop (the only thing that touches its backend).
        targets: (9,) m, base frame: the task's three target points (shown beside the arm).
        index: the data worker's index (which arm of the run).
        emit: (stream, record) telemetry: "arm" every tick, "safety" on e-stop and reset.
        arm: ArmSignals of the process tree that started the run, or None.
        live: the run folder's live block for this arm, written every tick, or None.
        estop_flag: the run folder's cross-process E-STOP flag, read every tick, or None.
    """

    def __init__(self, loop: ControlLoop, targets, *, index: int = 0,
                 emit: Callable[[str, dict], None] | None = None,
                 arm: ArmSignals | None = None, live: LiveWriter | None = None,
                 estop_flag: EstopFlag | None = None,
                 should_stop: Callable[[], bool] | None = None) -> None:
        self.loop, self.index, self.arm, self.should_stop = loop, index, arm, should_stop
        self.emit = emit or (lambda stream, record: None)
        self.live, self.flag = live, estop_flag
        self._targets = np.asarray(targets, dtype=float).reshape(9)
        self._flag = estop_flag.poll() if estop_flag is not None else (False, 0, 0)
        self._flag_reason = ""
        self._resets_at_latch = self._flag[2]  # a flag reset after the latch may clear it
        self._clear_tick, self._clear_mono = -1, float("nan")
        self._seen_tick, self._seen_presses = -1, 0
        # A run that ends without close() (a crash, a dropped reference) still marks its block
        # closed, so the panel stops listing a run whose process lives on (the panel's own).
        self._finalizer = weakref.finalize(self, live.close) if live is not None else None
        # Every command of the loop passes _guard, so the E-STOP and the run's stop act on
        # physical resets and replays too, not only between the policy's steps.
        loop.add_guard(self._guard)

    @classmethod
    def in_run(cls, loop: ControlLoop, targets, run_dir: str | Path | None, *, index: int = 0,
               emit: Callable[[str, dict], None] | None = None,
               arm: ArmSignals | None = None,
               should_stop: Callable[[], bool] | None = None) -> ArmWatch:
        """An ArmWatch publishing to RUN/live/arm-<index>.bin and reading RUN/live/estop.bin
        (neither when run_dir is None: an arm outside any run folder). The loop's flight log
        goes to RUN/faults/ on every safety fault (unless the loop has a fault_dir already)."""
        if run_dir is not None and loop.fault_dir is None:
            loop.fault_dir = Path(run_dir) / "faults"
        if run_dir is None:
            return cls(loop, targets, index=index, emit=emit, arm=arm, should_stop=should_stop)
        return cls(loop, targets, index=index, emit=emit, arm=arm, should_stop=should_stop,
                   live=LiveWriter.open(run_dir, index, loop.wall_period_s),
                   estop_flag=EstopFlag.open(run_dir))

    def close(self) -> None:
        """Mark the live block closed (the arm is done)."""
        if self._finalizer is not None:
            self._finalizer()

    # -- every command -------------------------------------------------------------------------
    def _guard(self) -> None:
        """Before every command of the loop: the run's stop abandons the move at zero torque;
        an operator E-STOP latches the safety layer, so this very command is zero torque."""
        if self.should_stop is not None and self.should_stop():
            self.loop.stop()  # zero torque and disable now
            raise RunStopped("the run was stopped during a move; the arm holds zero torque")
        requested = self._estop_requested()
        if requested and not self.loop.estopped:
            self.loop.latch_estop(requested)  # this very command is zero torque
            self._resets_at_latch = self._flag[2]
            self._emit_safety("estop", requested)

    # -- every tick ---------------------------------------------------------------------------
    def tick(self) -> None:
        """Read both E-STOP channels and latch the e-stop now if either asks; publish."""
        loop = self.loop
        checked = time.monotonic()
        requested = self._estop_requested()
        if requested and not loop.estopped:
            loop.estop(requested)
            self._resets_at_latch = self._flag[2]
            self._emit_safety("estop", requested)
        state = loop.last_state
        if state is None:
            return  # nothing read yet: nothing to show
        self._note_flag(checked)
        status = loop.arm_status()
        command = loop.last_command
        torque = np.asarray(command.torques if command is not None else np.zeros(N_JOINTS))
        points = loop.last_observation[POINTS_SLICE]
        if self.live is not None:
            self.live.publish(LiveFrame(
                q=state.q, points=points, targets=self._targets, torque=torque, status=status,
                robot_time_s=float(state.robot_time), estop_clear_tick=self._clear_tick,
                estop_clear_mono=self._clear_mono, estop_seen_tick=self._seen_tick,
                estop_presses=self._seen_presses))
        self.emit("arm", {
            "worker": self.index, "state": status.label, "q": [float(v) for v in state.q],
            "points": [float(v) for v in points], "targets": [float(v) for v in self._targets],
            "torque_sent": [float(v) for v in torque], "robot_time_s": float(state.robot_time)})

    def _emit_safety(self, event: str, reason: str) -> None:
        """A "safety" record, keys in the order of robot_app.learning.telemetry.SafetyRecord
        (the CSV's columns): tick is the live block's tick this event is published at."""
        state = self.loop.last_state
        self.emit("safety", {"worker": self.index, "event": event,
                             "robot_time_s": float(state.robot_time) if state is not None
                             else float("nan"), "reason": reason,
                             "tick": self.live.ticks + 1 if self.live is not None else -1})

    def _estop_requested(self) -> str:
        """Why the operator wants the e-stop ("" when nobody does); reads the flag once."""
        if self.flag is not None:
            self._flag = self.flag.poll()
            if self._flag[0] and not self._flag_reason:
                got = self.flag.state()
                self._flag_reason = f"operator E-STOP ({got.who or 'another process'}: " \
                                    f"{got.reason})"
            elif not self._flag[0]:
                self._flag_reason = ""
        if self._flag_reason:
            return self._flag_reason
        if self.arm is not None and self.arm.estop_requested():
            return "operator E-STOP"
        return ""

    def _note_flag(self, checked: float) -> None:
        """The flag's bookkeeping for the tick about to be published (its latency, in ticks)."""
        if self.live is None or self.flag is None:
            return
        latched, presses, _ = self._flag
        tick = self.live.ticks + 1
        if not latched:
            self._clear_tick, self._clear_mono = tick, checked
        elif presses != self._seen_presses:
            self._seen_tick, self._seen_presses = tick, presses

    # -- between episodes ---------------------------------------------------------------------
    def hold_while_estopped(self, should_stop: Callable[[], bool]) -> bool:
        """Between episodes: while the e-stop or a fault of the arm is latched, collect nothing
        and hold zero torque until the operator's reset (an episode boundary clears neither).
        Returns True when the run was stopped meanwhile."""
        loop = self.loop
        if self.arm is None and self.flag is None:
            return False
        requested = self._estop_requested()
        if requested and not loop.estopped and loop.last_state is None:
            loop.estop(requested)  # before the first episode: latch, nothing to send yet
            self._resets_at_latch = self._flag[2]
            loop.start()  # connects (the latch holds: the arm starts at zero torque)
        self.tick()
        if loop.fault_latched and not loop.estopped:
            self._flag = self.flag.poll() if self.flag is not None else self._flag
            self._resets_at_latch = self._flag[2]  # only a reset from now on clears it
            self._emit_safety("fault", loop.safety.reason or "backend fault")
        while loop.estopped or loop.fault_latched:
            if should_stop():
                return True
            if self._reset_given() and not self._estop_requested():
                loop.clear_estop()
                if self.arm is not None and self.arm.reset_requested():
                    self.arm.reset_done()
                self._emit_safety("reset", "")
                self.tick()  # the watchers see the reset now, not at the next episode
                break
            loop.sense()
            self.tick()
            time.sleep(loop.period_s)
        return False

    def _reset_given(self) -> bool:
        if self.arm is not None and self.arm.reset_requested():
            return True
        return self.flag is not None and self._flag[2] > self._resets_at_latch
