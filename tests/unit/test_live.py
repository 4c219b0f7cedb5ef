"""The live arm block and the E-STOP flag, across real processes (multiprocessing spawn)."""

from __future__ import annotations

import multiprocessing as mp
import os
import time

import numpy as np
import pytest

from robot_app.live import (ArmStatus, EstopFlag, LiveError, LiveFrame, LiveReader, LiveWriter,
                            arm_block_path, process_alive, process_start, read_arms)

CTX = mp.get_context("spawn")
TIMEOUT_S = 60.0  # a spawned child imports numpy first: generous, never a measured duration


def _frame(k: float, status: ArmStatus = ArmStatus.ACTIVE) -> LiveFrame:
    """A frame whose every number is k: a torn copy would mix two values of k."""
    return LiveFrame(q=np.full(7, k), points=np.full(9, k), targets=np.full(9, k),
                     torque=np.full(7, k), status=status, robot_time_s=k)


def _write_then_wait(run_dir: str, frames: int, done, release) -> None:
    writer = LiveWriter.open(run_dir, worker=2, period_s=0.1)
    for k in range(1, frames + 1):
        writer.publish(_frame(0.5 * k))
    done.set()
    release.wait(TIMEOUT_S)
    writer.close()


def _write_fast(run_dir: str, started, stop) -> None:
    writer = LiveWriter.open(run_dir, worker=0, period_s=0.1)
    k = 0
    while not stop.is_set():
        k += 1
        writer.publish(_frame(float(k)))
        if k == 100:
            started.set()


def _wait(predicate, what: str) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_a_frame_written_in_one_process_is_read_whole_in_another(tmp_path):
    done, release = CTX.Event(), CTX.Event()
    child = CTX.Process(target=_write_then_wait, args=(str(tmp_path), 5, done, release))
    child.start()
    try:
        assert done.wait(TIMEOUT_S)
        snap = LiveReader(arm_block_path(tmp_path, 2)).read()
        assert snap.pid == child.pid and snap.worker == 2 and snap.writer_alive
        assert snap.ticks == 5 and snap.robot_time_s == 2.5
        assert snap.status is ArmStatus.ACTIVE and snap.status.label == "active"
        np.testing.assert_array_equal(snap.q, np.full(7, 2.5))
        np.testing.assert_array_equal(snap.points, np.full(9, 2.5))
        np.testing.assert_array_equal(snap.torque, np.full(7, 2.5))
        assert not snap.stale, snap.why_stale
        assert [s.worker for s in read_arms(tmp_path)] == [2]
    finally:
        release.set()
        child.join(TIMEOUT_S)
    closed = LiveReader(arm_block_path(tmp_path, 2)).read()
    assert closed.stale and not closed.writer_alive and closed.why_stale == "closed by its run"


def test_a_reader_never_sees_a_torn_frame_from_a_writer_writing_as_fast_as_it_can(tmp_path):
    started, stop = CTX.Event(), CTX.Event()
    child = CTX.Process(target=_write_fast, args=(str(tmp_path), started, stop))
    child.start()
    try:
        assert started.wait(TIMEOUT_S)
        reader = LiveReader(arm_block_path(tmp_path, 0))
        last = 0
        for _ in range(3000):
            snap = reader.read()
            k = snap.robot_time_s
            assert snap.ticks == k, "heartbeat and frame from different ticks"
            for name in ("q", "points", "targets", "torque"):
                assert np.all(getattr(snap, name) == k), f"torn {name}: {getattr(snap, name)}"
            assert snap.ticks >= last  # never an older frame after a newer one
            last = snap.ticks
        assert last > 100
    finally:
        stop.set()
        child.join(TIMEOUT_S)


def test_a_killed_writer_leaves_a_stale_block(tmp_path):
    started, stop = CTX.Event(), CTX.Event()
    child = CTX.Process(target=_write_fast, args=(str(tmp_path), started, stop))
    child.start()
    assert started.wait(TIMEOUT_S)
    reader = LiveReader(arm_block_path(tmp_path, 0))
    assert reader.read().writer_alive
    child.kill()  # SIGKILL: no close(), no clean exit, most likely in the middle of a write
    child.join(TIMEOUT_S)
    snap = reader.read()
    assert snap.stale and not snap.writer_alive
    assert snap.why_stale.startswith(f"writer process {child.pid} ")
    assert read_arms(tmp_path)[0].stale


def _die_mid_write(run_dir: str, ready) -> None:
    writer = LiveWriter.open(run_dir, worker=0, period_s=0.1)
    writer.publish(_frame(1.0))
    writer._block["seq"][0] += 1  # the first half of a write: a SIGKILL comes next
    ready.set()
    time.sleep(TIMEOUT_S)


def test_a_writer_killed_between_the_two_halves_of_a_write_reads_as_gone_not_as_a_hang(tmp_path):
    ready = CTX.Event()
    child = CTX.Process(target=_die_mid_write, args=(str(tmp_path), ready))
    child.start()
    assert ready.wait(TIMEOUT_S)
    child.kill()
    child.join(TIMEOUT_S)
    snap = LiveReader(arm_block_path(tmp_path, 0)).read()
    assert not snap.writer_alive and "died mid-write" in snap.why_stale
    LiveWriter.open(tmp_path, worker=0, period_s=0.1).publish(_frame(2.0))  # a resume mends it
    snap = LiveReader(arm_block_path(tmp_path, 0)).read()
    assert snap.writer_alive and snap.ticks == 1 and snap.robot_time_s == 2.0


def test_a_live_writer_that_stops_ticking_goes_stale_after_its_periods(tmp_path):
    writer = LiveWriter.open(tmp_path, worker=0, period_s=0.01)
    reader = LiveReader(arm_block_path(tmp_path, 0), stale_periods=5)
    writer.publish(_frame(1.0))
    _wait(lambda: reader.read().stale, "the block to go stale")
    snap = reader.read()
    assert snap.writer_alive and snap.why_stale.startswith("no tick for")
    writer.publish(_frame(2.0))
    assert not reader.read().stale


def test_a_reused_pid_is_not_taken_for_the_writer():
    me = os.getpid()
    assert process_alive(me, process_start(me))
    assert not process_alive(me, process_start(me) + 1)  # same pid, another process start
    assert not process_alive(0)


def test_a_block_of_another_layout_is_refused_with_what_to_do(tmp_path):
    path = arm_block_path(tmp_path, 0)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"NOTALIVE" + bytes(4096))
    with pytest.raises(LiveError, match="delete it"):
        LiveReader(path).read()
    assert read_arms(tmp_path) == []
    with pytest.raises(LiveError, match="period_s"):
        LiveWriter.open(tmp_path, worker=1, period_s=0.0)


# --- the E-STOP flag ------------------------------------------------------------------------------


def _press(run_dir: str, times: int, who: str) -> None:
    flag = EstopFlag.open(run_dir)
    for _ in range(times):
        flag.set("test press", who=who)


def _reset(run_dir: str) -> None:
    EstopFlag.open(run_dir).reset(who="child")


def test_a_flag_set_in_one_process_is_seen_in_another_and_holds_until_reset(tmp_path):
    flag = EstopFlag.open(tmp_path)  # the run's side opens it first
    assert flag.poll() == (False, 0, 0)
    child = CTX.Process(target=_press, args=(str(tmp_path), 1, "panel client 7"))
    child.start()
    child.join(TIMEOUT_S)
    assert child.exitcode == 0
    assert flag.poll() == (True, 1, 0)
    state = flag.state()
    assert state.latched and state.who == "panel client 7" and state.reason == "test press"
    assert state.set_mono <= time.monotonic()  # one clock for every process of the machine
    # Latched: reopening (a restarted run, another panel) does not clear it; only reset does.
    assert EstopFlag.open(tmp_path).poll()[0]
    time.sleep(0.05)
    assert flag.poll()[0]
    child = CTX.Process(target=_reset, args=(str(tmp_path),))
    child.start()
    child.join(TIMEOUT_S)
    assert flag.poll() == (False, 1, 1)
    assert flag.state().reset_by == "child"


def test_presses_from_two_processes_at_once_are_all_counted(tmp_path):
    children = [CTX.Process(target=_press, args=(str(tmp_path), 300, f"panel {i}"))
                for i in range(2)]
    for child in children:
        child.start()
    for child in children:
        child.join(TIMEOUT_S)
    assert [c.exitcode for c in children] == [0, 0]
    assert EstopFlag.open(tmp_path).poll() == (True, 600, 0)


def test_a_flag_file_created_by_the_panel_before_the_run_is_the_same_flag(tmp_path):
    EstopFlag.open(tmp_path).set("early", who="panel")  # the run has not opened it yet
    run_side = EstopFlag.open(tmp_path)
    assert run_side.poll() == (True, 1, 0) and run_side.state().reason == "early"


# --- what the panel reads -------------------------------------------------------------------------


def test_the_panel_lists_only_runs_whose_arm_has_a_live_writer_and_latches_their_flag(tmp_path):
    import subprocess
    import sys

    from robot_app.panel.live_view import Attachment, live_runs

    live, ended = tmp_path / "20260101-000002-reach-async", tmp_path / "20260101-000001-reach-async"
    (tmp_path / "20260101-000000-reach-async").mkdir()  # a run folder without a live arm
    writer = LiveWriter.open(live, worker=0, period_s=0.1)
    writer.publish(_frame(1.0))
    closed = LiveWriter.open(ended, worker=0, period_s=0.1)
    closed.publish(_frame(1.0))
    closed.close()
    assert [run.name for run in live_runs(tmp_path)] == [live.name]

    attached = Attachment(live)
    assert attached.read().ticks == 1 and "robot time 1.0 s, tick 1" in attached.describe()
    attached.estop("panel client 1")
    assert EstopFlag.open(live).poll() == (True, 1, 0)
    assert "at the arm's next tick" in attached.describe()
    attached.reset("panel client 1")
    assert EstopFlag.open(live).poll() == (False, 1, 1)
    writer.close()
    assert live_runs(tmp_path) == []
    assert attached.read().ticks == 1 and "run ended" in attached.describe()  # the last pose
    # The panel reads the blocks without the hardware layer or the control loop.
    probe = ("import sys, robot_app.panel.live_view; "
             "print([m for m in sys.modules if m.startswith(('robot_app.hal', 'robot_app.control'))])")
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          check=True).stdout.strip() == "[]"


def test_a_flag_torn_by_a_setter_that_died_mid_write_reads_as_latched_until_rewritten(tmp_path):
    flag = EstopFlag.open(tmp_path)
    flag.set("first", who="panel")
    flag.reset(who="panel")
    flag._map()["seq"][0] += 1  # a setter's first half, then its death (its file lock is gone)
    assert flag.poll()[0] and flag.state().latched  # fail closed: the arm stops
    flag.reset(who="panel")  # any explicit set or reset rewrites it whole
    assert flag.poll() == (False, 1, 2)

