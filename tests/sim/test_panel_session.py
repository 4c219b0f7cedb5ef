"""The panel's session without a browser: replaying a past run's policy on the simulated arm
(real MuJoCo, control loop and safety layer) with E-STOP, and its evaluation video."""

from __future__ import annotations

import time

import numpy as np
import pytest

from robot_app.panel.session import PanelError, PanelSession, StartRequest

CLIENT, WATCHER = 1, 2


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def session(tmp_path, make_policy_run) -> PanelSession:
    make_policy_run(tmp_path / "20250101-000000-reach-async")
    (tmp_path / "20250101-000001-reach-async").mkdir()  # a run with no policy yet
    session = PanelSession(tmp_path)
    session.take_control(CLIENT)
    return session


def actions(session: PanelSession) -> list[str]:
    return [entry["action"] for entry in session.log]


def test_replay_runs_the_policy_for_one_episode_and_shows_the_arm(session):
    with pytest.raises(PanelError, match="take control"):
        session.replay(WATCHER, "20250101-000000-reach-async")
    session.replay(CLIENT, "20250101-000000-reach-async")
    wait_for(lambda: session.snapshot()["arm_state"] == "active", 30, "the replay's arm")
    snap = session.snapshot()
    assert len(snap["arms"][0]["q"]) == 7 and len(snap["arms"][0]["points"]) == 9
    with pytest.raises(PanelError, match="replay is going"):
        session.start(CLIENT, StartRequest(task="reach"))
    with pytest.raises(PanelError, match="busy"):
        session.replay(CLIENT, "20250101-000000-reach-async")
    # A reach episode is 30 steps at 10 Hz in real time: about 3 s plus the reset.
    wait_for(lambda: not session.replaying, 60, "the replay's end")
    assert "replay done" in actions(session)
    done = next(e for e in session.log if e["action"] == "replay done")
    assert "final distance" in done["detail"]
    assert session.snapshot()["arm_state"] == "inactive"


def test_estop_during_a_replay_zeroes_the_torques_at_once_and_latches(session):
    session.replay(CLIENT, "20250101-000000-reach-async")
    wait_for(lambda: session.snapshot()["arm_state"] == "active", 30, "the replay's arm")
    pressed = time.monotonic()
    session.estop(WATCHER)  # from a client without control
    wait_for(lambda: session.snapshot()["arm_state"] == "e-stop", 1.0, "the latch")
    latched_after = time.monotonic() - pressed
    assert latched_after <= 0.15, f"latched {latched_after:.3f} s after E-STOP (> 1 period)"
    time.sleep(0.25)  # two more control periods: the arm stays latched with zero torque
    arm = session.snapshot()["arms"][0]
    assert arm["state"] == "e-stop"
    assert np.all(np.asarray(arm["torque_sent"]) == 0.0)
    session.stop(CLIENT)
    wait_for(lambda: not session.replaying, 30, "the replay to stop")
    # The latched e-stop ends the episode; it is not reported as a finished replay.
    assert "replay done" not in actions(session)
    assert "replay ended by E-STOP" in actions(session)
    assert session.snapshot()["estop_latched"]  # still latched until an explicit reset
    session.reset(CLIENT)
    assert not session.snapshot()["estop_latched"]


def test_replay_of_a_run_without_a_policy_is_refused_with_a_reason(session):
    with pytest.raises(PanelError, match="no policy checkpoint"):
        session.replay(CLIENT, "20250101-000001-reach-async")
    assert not session.replaying


@pytest.mark.parametrize("name", ["..", "../elsewhere", "/etc", "", "no-such-run"])
def test_a_name_that_is_not_a_run_folder_of_the_panel_is_refused(session, name):
    with pytest.raises(PanelError, match="is not a run folder"):
        session.replay(CLIENT, name)
    with pytest.raises(PanelError, match="is not a run folder"):
        session.video_frames(name)
    assert not session.replaying


def test_video_frames_record_the_evaluation_episode_when_the_run_has_none(session):
    frames = session.video_frames("20250101-000000-reach-async")
    # One frame per control step plus the start state: 31 for reach's 30-step horizon.
    assert len(frames) == 31
    assert frames[0].shape == (240, 320, 3) and frames[0].dtype == np.uint8
    assert not np.array_equal(frames[0], frames[-1])  # the arm (and the caption) moved
    assert (session.runs_dir / "20250101-000000-reach-async" / "eval" / "episode.gif").exists()
