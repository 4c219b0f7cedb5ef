"""A run's arm, live from its run folder: published every tick, stopped by the folder's E-STOP
flag at the very next tick (counted in ticks, never in seconds), held until the reset.

The first test drives ArmWatch over a real ControlLoop and MuJoCo in this process; the second
starts a real asynchronous run from the command line (`robot-app run reach`: its arm lives in a
data-worker process) and presses the E-STOP from this process, as a panel does.
"""

from __future__ import annotations

import signal
import subprocess
import threading
import time

import numpy as np

from robot_app.control.operator import ArmWatch
from robot_app.env import PR2Env
from robot_app.kinematics import target_points
from robot_app.learning.sequential import collect_rollout
from robot_app.live import ArmStatus, EstopFlag, LiveReader, LiveSnapshot, arm_block_path
from robot_app.runs import read_metrics
from support.cli_run import start_cli_run

START_TIMEOUT_S = 180.0  # a fresh process imports torch, Pinocchio and MuJoCo: generous


def wait_for(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, f"timed out after {timeout_s:g} s waiting for {what}"
        time.sleep(0.002)
    return value


def assert_stopped_at_the_next_tick(snap: LiveSnapshot, flag: EstopFlag) -> None:
    """The E-STOP's latency in ticks: the last tick that found the flag clear checked it before
    the press, and the tick right after it already sent zero torque (e-stop latched)."""
    state = flag.state()
    assert snap.estop_presses == state.presses
    assert snap.estop_clear_mono < state.set_mono  # that check came before the press
    assert snap.estop_seen_tick == snap.estop_clear_tick + 1, (
        f"E-STOP pressed after tick {snap.estop_clear_tick} acted at tick {snap.estop_seen_tick}")
    assert snap.ticks >= snap.estop_seen_tick
    assert snap.status is ArmStatus.ESTOP
    np.testing.assert_array_equal(snap.torque, np.zeros(7))


def test_the_flag_latches_the_loops_estop_at_the_next_tick_and_holds_it_until_reset(tmp_path):
    env = PR2Env("reach", pacing="fast")
    records = []
    watch = ArmWatch.in_run(env.loop, target_points(env.task), tmp_path,
                            emit=lambda stream, record: records.append((stream, record)))
    flag = EstopFlag.open(tmp_path)
    reader = LiveReader(arm_block_path(tmp_path, 0))
    ticks = []

    def act(obs):
        watch.tick()
        ticks.append(reader.read())
        if len(ticks) == 10:
            flag.set("test", who="test process")  # between tick 10 and tick 11
        return np.full(7, 0.5)

    try:
        episode = collect_rollout(env, act, seed=0)
        assert [s.ticks for s in ticks] == list(range(1, len(ticks) + 1))  # one per tick
        assert ticks[9].status is ArmStatus.ACTIVE and np.any(ticks[9].torque != 0)
        # The loop's guard reads the flag before every command: the press came before tick
        # 10's command was filtered, so that very command was zero torque and ended the episode.
        assert len(episode["obs"]) == 10 < env.task.control.horizon_steps
        assert env.loop.estopped and not np.any(env.loop.last_command.torques)
        safety = [r for s, r in records if s == "safety"]
        assert safety[0]["event"] == "estop" and safety[0]["tick"] == 11
        assert "test process" in safety[0]["reason"]

        # Held between episodes, ticking at zero torque, until the flag's explicit reset.
        stopped = []
        holder = threading.Thread(target=lambda: stopped.append(
            watch.hold_while_estopped(lambda: False)))
        holder.start()
        first = wait_for(lambda: (s := reader.read()).ticks >= 11 and s, 30, "a held tick")
        assert_stopped_at_the_next_tick(first, flag)  # published: clear at 10, stopped at 11
        held = wait_for(lambda: (s := reader.read()).ticks >= 14 and s, 30, "held ticks")
        assert held.status is ArmStatus.ESTOP and not np.any(held.torque)
        assert holder.is_alive() and env.loop.estopped
        flag.reset(who="test process")
        holder.join(30)
        assert stopped == [False] and not env.loop.estopped
        assert reader.read().status is ArmStatus.ACTIVE
        assert [r["event"] for s, r in records if s == "safety"] == ["estop", "reset"]
    finally:
        watch.close()
        env.close()
    assert reader.read().why_stale == "closed by its run"


def test_a_cli_run_publishes_its_arm_and_the_flag_stops_it_at_the_next_tick(tmp_path):
    runs = tmp_path / "runs"
    run = start_cli_run(runs, budget_s=30)

    def running(predicate):
        def check():
            assert run.poll() is None, f"the run exited early:\n{run.stdout.read()}"
            return predicate()
        return check

    try:
        block = wait_for(running(lambda: next(runs.glob("*/live/arm-0.bin"), None)),
                         START_TIMEOUT_S, "the run's live block")
        run_dir, reader = block.parents[1], LiveReader(block)
        first = wait_for(running(lambda: (s := reader.read()) and s.ticks >= 3 and s),
                         START_TIMEOUT_S, "three ticks")
        assert first.pid != run.pid and first.writer_alive and not first.stale  # a data worker
        assert first.status is ArmStatus.ACTIVE and first.period_s == 0.1
        wait_for(running(lambda: reader.read().ticks >= first.ticks + 3), 60, "more ticks")

        flag = EstopFlag.open(run_dir)
        flag.set("test E-STOP", who="test process")
        stopped = wait_for(running(lambda: (s := reader.read()).status is ArmStatus.ESTOP and s),
                           60, "the run's arm to e-stop")
        assert_stopped_at_the_next_tick(stopped, flag)
        # The run's safety telemetry names the same tick.
        estops = wait_for(lambda: [r for r in read_metrics(run_dir, "safety")
                                   if r["event"] == "estop"], 60, "the safety record")
        assert int(estops[0]["tick"]) == stopped.estop_seen_tick

        # It holds, as an e-stopped run does: ticking at zero torque until the reset.
        held = wait_for(running(lambda: (s := reader.read()).ticks >= stopped.ticks + 3 and s),
                        60, "ticks while held")
        assert held.status is ArmStatus.ESTOP and not np.any(held.torque)
        flag.reset(who="test process")
        wait_for(running(lambda: reader.read().status is ArmStatus.ACTIVE), 60, "the reset")
    finally:
        run.send_signal(signal.SIGINT)  # Ctrl-C: the supervisor stops every worker cleanly
        try:
            output, _ = run.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            run.kill()
            output, _ = run.communicate()
    assert "stopped" in output, output
    # A headless run says why its arm stopped and what brings it back, or it just looks stuck.
    assert "arm 0: estop latched (" in output and "until the operator's reset" in output, output
    assert not reader.read().writer_alive
