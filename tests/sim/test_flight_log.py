"""The CAN flight log and the fault flight log (issue 14, "CAN flight log").

- `robot-app hil --log FILE` and every data worker on the CAN backend record the bus with
  python-can's own writers (BLF, ASC); python-can's reader reads the file back and cantools
  decodes every frame with models/pr2/pr2_arm.dbc, as the README shows.
- On a safety fault the control loop writes its last states and commands beside it: RUN/faults/
  for a run, <log stem>-faults/ next to a HIL session's bus log.

Real components throughout: the CAN driver, the simulated drives on python-can's virtual bus,
MuJoCo, the safety layer; no timing is asserted.
"""

from __future__ import annotations

import json
import multiprocessing as mp
from collections import Counter

import can
import cantools
import numpy as np
import pytest

from robot_app.cli import main
from robot_app.control.operator import ArmWatch
from robot_app.env import PR2Env
from robot_app.errors import FaultLatched
from robot_app.hal.can.simulated import simulated_can_arm
from robot_app.hil import run_hil_session
from robot_app.kinematics import target_points
from robot_app.paths import models_dir
from robot_app.tasks import load_task

pytestmark = pytest.mark.timeout(120)

TASK = load_task("reach")
DBC = cantools.database.load_file(str(models_dir() / "pr2_arm.dbc"))


def decoded(path) -> list[tuple[str, int, dict, bool]]:
    """Every frame of a flight log as (message name, drive node id, signals, is_rx), decoded
    the README's way: per-joint frames sit at the DBC's base id + the drive's node id."""
    out = []
    for msg in can.LogReader(str(path)):
        assert not msg.is_error_frame
        ident = msg.arbitration_id
        base = ident if ident < 0x200 else ident & ~0x7F
        message = DBC.get_message_by_frame_id(base)
        out.append((message.name, ident - base, DBC.decode_message(base, msg.data), msg.is_rx))
    return out


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_robot_app_hil_log_records_the_bus_in_a_file_that_cantools_decodes_with_the_dbc(
        tmp_path, suffix, capsys):
    path = tmp_path / "logs" / f"session{suffix}"
    assert main(["hil", "--seconds", "1.5", "--log", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    frames = decoded(path)
    kinds = Counter((name, rx) for name, _, _, rx in frames)
    assert kinds[("JointCommand", False)] >= 7 and kinds[("JointState", True)] >= 7
    assert kinds[("ArmControl", False)] >= 2  # clear_fault and enable at activate
    nodes = {node for name, node, _, _ in frames if name == "JointState"}
    assert nodes == set(range(1, 8))  # calibration "sim": node ids 1..7
    sent = [signals for name, _, signals, rx in frames if name == "JointCommand"]
    assert any(signals["torque"] != 0 for signals in sent)  # the session's sway, as sent
    assert report["flight_log"] == str(path)
    assert report["driver"]["frames_logged"] == len(frames)
    assert report["driver"]["log_errors"] == 0


def test_robot_app_hil_log_refuses_a_file_type_other_than_blf_or_asc(tmp_path, capsys):
    assert main(["hil", "--seconds", "1", "--log", str(tmp_path / "bus.txt")]) == 2
    assert ".blf or .asc" in capsys.readouterr().err
    assert not (tmp_path / "bus.txt").exists()


def test_a_data_worker_on_the_can_backend_records_its_bus_in_the_run_folder(tmp_path):
    from robot_app.learning.async_config import AsyncConfig, Servers, WorkerContext
    from robot_app.learning.payloads import PolicyPayload
    from robot_app.learning.servers import (LocalDataServer, ParamLayout, SharedParamServer,
                                            TrajectoryJournal)
    from robot_app.learning.workers import DataWorker

    config = AsyncConfig(task="reach", backend="can", calibration="sim", total_trajectories=1,
                         eval_episodes=0)
    ctx = mp.get_context("spawn")
    servers = Servers(
        data=LocalDataServer(ctx, TrajectoryJournal(tmp_path / "data")), model=None,
        policy=SharedParamServer(ctx, ParamLayout.of(PolicyPayload.template(config)),
                                 tmp_path / "policy.bin"))
    try:
        DataWorker(config, 0, servers, WorkerContext(tmp_path, lambda: False,
                                                     lambda stream, record: None)).run()
        (trajectory,) = servers.data.pull_all(wait_s=5.0)
    finally:
        servers.data.close()
    (log,) = (tmp_path / "can").glob("arm-0-*.blf")
    frames = decoded(log)
    commands = [signals for name, _, signals, _ in frames if name == "JointCommand"]
    # every step of the episode was sent as one command set of 7 frames (and the reset's moves)
    assert len(commands) >= 7 * len(trajectory.actions)
    assert sum(name == "JointState" for name, _, _, _ in frames) >= 7 * len(trajectory.actions)


def test_a_latched_fault_in_a_run_writes_the_last_states_and_commands_to_the_run_folder(tmp_path):
    joint = 5  # l_wrist_flex_joint's drive applies 0.8 N·m more than commanded
    with simulated_can_arm(TASK, mode="lockstep", state_timeout_s=0.3) as arm:
        env = PR2Env(TASK, backend=arm.backend, reset_mode="physical",
                     calibration=arm.backend.calibration)
        try:
            ArmWatch.in_run(env.loop, target_points(TASK), tmp_path)
            env.reset(seed=0)
            steps = 0
            for _ in range(5):
                env.step(np.zeros(7))
                steps += 1
            arm.node.torque_error_nm[joint] = 0.8
            while not env.step(np.zeros(7))[2]:
                steps += 1
            steps += 1
            with pytest.raises(FaultLatched):
                env.reset(seed=1)
        finally:
            env.close()
    (path,) = (tmp_path / "faults").glob("*-torque_mismatch.json")
    assert env.loop.fault_logs == [path]
    record = json.loads(path.read_text())
    assert record["fault"] == "torque_mismatch" and "l_wrist_flex_joint" in record["reason"]
    entries = record["entries"]
    assert steps <= len(entries) <= env.loop.recorder.entries.maxlen  # every step, the reset's too
    assert all(set(e) >= {"stamp", "q", "qd", "tau_measured", "tau_sent", "safety_stages"}
               for e in entries)
    # the newest entries: each state measured the previous command plus the drive's error
    for before, after in zip(entries[-3:-1], entries[-2:]):
        assert abs(after["tau_measured"][joint] - before["tau_sent"][joint] - 0.8) < 0.05
    newest = record["state"]["tau_measured"][joint]  # the reading that latched the fault
    assert newest == entries[-1]["tau_measured"][joint]
    # and the zero torque sent at once for it, the last command of the log
    assert entries[-1]["tau_sent"] == [0.0] * 7 and entries[-1]["safety_stages"] == ["fault"]
    assert record["backend"]["name"] == "can" and record["safety"]["faults"] == 1
    assert steps >= 5 + env.safety.limits.torque_mismatch_periods


def test_a_hil_session_writes_the_flight_log_of_a_fault_next_to_its_bus_log(tmp_path):
    log = tmp_path / "hil.blf"
    report = run_hil_session(seconds=1.5, inject="silence=l_wrist_flex_joint", log=log,
                             fault_onset_s=0.3)
    assert report["safety"]["faulted"]
    assert report["fault_logs"], report["safety"]
    (path,) = (tmp_path / "hil-faults").glob("*-joint_state.json")
    assert report["fault_logs"] == [str(path)]
    record = json.loads(path.read_text())
    assert "l_wrist_flex_joint" in record["reason"] and record["entries"]
    assert any("l_wrist_flex_joint" in f for f in record["state"]["faults"])
    assert log.exists() and decoded(log)
