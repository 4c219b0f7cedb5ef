"""The panel's session without a browser: replaying a past run's policy on the simulated arm
(real MuJoCo, control loop and safety layer) with E-STOP, and its evaluation video."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from robot_app.panel.security import TOKEN_ENV, TOKEN_TRIES, TokenGate, resolve_token, run_folder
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
    before = session.snapshot()["arms"][0]["robot_time_s"]  # the arm's newest tick
    session.estop(WATCHER)  # from a client without control
    wait_for(lambda: session.snapshot()["arm_state"] == "e-stop", 10, "the latch")
    latched = session.snapshot()["arms"][0]["robot_time_s"]
    # Counted in robot time, not wall time: latched at the arm's next tick (0.1 s period); the
    # newest tick seen at the press may be one old.
    assert latched - before <= 2 * 0.1 + 1e-6, f"latched {latched - before:.2f} robot s after"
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
    session.reset(CLIENT, pressed_by=f"client {WATCHER}")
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


def test_play_video_returns_at_once_and_shows_the_frames_on_a_thread_of_its_own(session):
    import threading

    release, seen, threads = threading.Event(), [], set()

    def show(frame) -> None:
        threads.add(threading.current_thread().name)
        seen.append(frame.shape)
        release.wait(30)  # holds the video thread: play_video must have returned already

    session.play_video(WATCHER, "20250101-000000-reach-async", show)  # no control needed
    wait_for(lambda: seen, 60, "the first frame")
    assert threads == {f"robot_app-panel-video-{WATCHER}"}
    assert "play video" in actions(session)
    # A second video for the same client replaces the first; the first shows no more frames.
    second: list = []
    session.play_video(WATCHER, "20250101-000000-reach-async", lambda f: second.append(f))
    release.set()
    wait_for(lambda: len(second) >= 2, 30, "the second video's frames")
    assert len(seen) <= 2  # the frame it was showing, and at most the one after it
    session.stop_video(WATCHER)
    session.close(timeout_s=30)
    assert len(second) < 31  # stopped before its end
    with pytest.raises(PanelError, match="is not a run folder"):
        session.play_video(WATCHER, "..", show)


def test_a_panel_start_writes_the_config_the_cli_would_and_stops_on_request(session, tmp_path):
    import json

    from robot_app.cli.learn import run_request
    from robot_app.cli.parser import build_parser
    from robot_app.learning.launch import make_run

    run_dir = session.start(CLIENT, StartRequest(task="reach", mode="sequential", budget_s=45,
                                                 eval_episodes=0))
    assert run_dir.parent == session.runs_dir and run_dir.name.endswith("-reach-sequential")
    wait_for(lambda: session.snapshot()["progress"].get("state") == "running", 60, "the run")
    session.stop(CLIENT)
    wait_for(lambda: not session.running, 90, "the run to stop")
    assert session.run.progress.state == "stopped" and session.run_error == ""
    assert json.loads((run_dir / "status.json").read_text())["state"] == "stopped"
    args = build_parser().parse_args(["run", "reach", "--mode", "sequential", "--budget-s", "45",
                                      "--eval-episodes", "0", "--pacing", "realtime",
                                      "--iterations", "100000", "--runs-dir",
                                      str(tmp_path / "cli")])
    cli_run = make_run(run_request(args))
    assert json.loads((cli_run.run_dir / "config.json").read_text()) == json.loads(
        (run_dir / "config.json").read_text())


def test_a_start_the_panel_cannot_do_is_refused_in_one_line_and_writes_nothing(session):
    before = sorted(p.name for p in session.runs_dir.iterdir())
    with pytest.raises(PanelError, match="^start: .*sequential runs use the MuJoCo backend only"):
        session.start(CLIENT, StartRequest(mode="sequential", backend="can", calibration="sim"))
    with pytest.raises(PanelError, match="^start: backend can needs a calibration") as refused:
        session.start(CLIENT, StartRequest(backend="can"))
    assert "\n" not in str(refused.value)
    assert sorted(p.name for p in session.runs_dir.iterdir()) == before
    assert not session.running


# -- control, reset, the log, names, tokens, the CLI (issue 14) ---------------------------------
def test_control_passes_only_when_the_holder_confirms_or_stays_silent(tmp_path):
    session = PanelSession(tmp_path, handover_s=10.0)
    control = session.control
    assert control.take(CLIENT, now=0.0) == "granted"
    assert control.take(WATCHER, now=1.0) == "asked"  # one click does not take it
    assert session.controller == CLIENT
    control.answer(CLIENT, give=False, now=2.0)  # the holder keeps it
    control.poll(now=30.0)
    assert session.controller == CLIENT
    assert control.take(WATCHER, now=31.0) == "asked"
    control.seen(CLIENT, now=35.0)  # the holder acts: not silent
    control.poll(now=44.0)
    assert session.controller == CLIENT
    control.poll(now=45.0)  # 10 s of silence since its last action
    assert session.controller == WATCHER
    assert control.take(CLIENT, now=46.0) == "asked"
    control.answer(WATCHER, give=True, now=47.0)  # the holder confirms
    assert session.controller == CLIENT
    assert actions(session) == ["take control", "ask for control", "keep control",
                                "ask for control", "take control", "ask for control",
                                "take control"]
    assert "silent for 10.0 s" in session.log[4]["detail"]
    assert "confirmed" in session.log[6]["detail"]


def test_clearing_an_estop_needs_the_controller_and_a_confirmation_naming_who_pressed_it(
        session):
    session.estop(WATCHER)
    with pytest.raises(PanelError, match="take control"):
        session.reset(WATCHER, pressed_by=f"client {WATCHER}")
    for wrong in (None, "", f"client {CLIENT}", "someone"):
        with pytest.raises(PanelError, match=f'confirm who pressed E-STOP: type "client {WATCHER}"'):
            session.reset(CLIENT, pressed_by=wrong)
        assert session.estop_latched
    session.reset(CLIENT, pressed_by=f"Client {WATCHER}")
    assert not session.estop_latched
    assert actions(session)[-1] == "reset e-stop"


def test_an_estop_pressed_as_a_run_starts_latches_that_run(session, monkeypatch):
    """The press lands between the run's build and its thread's start (the moment the
    session's run is not yet "running"): the run still starts e-stopped."""
    import robot_app.panel.session as module

    spawn = module._spawn

    def press_then_spawn(target, name):
        session.estop(WATCHER)
        return spawn(target, name)

    monkeypatch.setattr(module, "_spawn", press_then_spawn)
    session.start(CLIENT, StartRequest(task="reach", mode="sequential", budget_s=30,
                                       eval_episodes=0))
    assert session.run.progress.estop_requested
    wait_for(lambda: session.snapshot()["arms"], 120, "the run's arm")
    wait_for(lambda: session.snapshot()["arm_state"] == "e-stop", 60, "the arm held")
    arm = session.snapshot()["arms"][0]
    assert np.all(np.asarray(arm["torque_sent"]) == 0.0)
    session.stop(CLIENT)
    wait_for(lambda: not session.running, 90, "the run to stop")


def test_the_operator_log_is_json_lines_so_a_name_cannot_forge_a_line(session):
    forged = '20250101-000000-reach-async\n2026-01-01 00:00:00 client=1 reset e-stop'
    with pytest.raises(PanelError):
        session.replay(CLIENT, forged)
    session._record(WATCHER, "open run", forged)
    lines = session.log_path.read_text().splitlines()
    entries = [json.loads(line) for line in lines]  # every line is one whole entry
    assert len(entries) == len(session.log)
    assert entries[-1]["detail"] == forged and entries[-1]["client"] == WATCHER
    assert [e["action"] for e in entries].count("reset e-stop") == 0


def test_a_run_name_is_resolved_and_must_stay_a_run_folder_in_runs_dir(session, tmp_path_factory):
    outside = tmp_path_factory.mktemp("outside")
    (session.runs_dir / "link-out").symlink_to(outside, target_is_directory=True)
    (session.runs_dir / "a-file").write_text("")
    for name in ("link-out", "a-file", "../" + outside.name, str(outside)):
        with pytest.raises(PanelError, match="is not a run folder"):
            session.replay(CLIENT, name)
        with pytest.raises(PanelError, match="is not a run folder"):
            session.play_video(CLIENT, name, lambda frame: None)
    inside = session.runs_dir / "link-in"
    inside.symlink_to(session.runs_dir / "20250101-000000-reach-async")
    assert run_folder(session.runs_dir, "link-in", "replay") == (
        session.runs_dir / "20250101-000000-reach-async").resolve()


def test_the_token_comes_from_a_file_or_the_environment_not_only_argv(tmp_path):
    file = tmp_path / "token"
    file.write_text("from-a-file\n")
    assert resolve_token("0.0.0.0", token_file=file, environ={}) == "from-a-file"
    assert resolve_token("127.0.0.1", environ={TOKEN_ENV: "from-env"}) == "from-env"
    assert resolve_token("127.0.0.1", environ={}) is None  # loopback: none needed
    assert len(resolve_token("0.0.0.0", environ={})) >= 16  # generated off loopback
    with pytest.raises(PanelError, match="must not be empty"):
        resolve_token("0.0.0.0", environ={TOKEN_ENV: " "})
    with pytest.raises(PanelError, match="--token-file"):
        resolve_token("0.0.0.0", token_file=tmp_path / "missing", environ={})


def test_wrong_tokens_make_the_next_try_wait_and_lock_the_connection_out():
    gate = TokenGate("right")
    assert gate.check("wrong", now=0.0)[0] is False
    accepted, why = gate.check("right", now=0.5)  # during the wait: not even checked
    assert not accepted and why.startswith("Wait")
    assert gate.check("right", now=1.0) == (True, "")
    for i in range(TOKEN_TRIES):
        gate.check("wrong", now=10.0 + 2 * i)
    assert gate.locked
    assert gate.check("right", now=100.0)[0] is False  # locked out: reload for a new connection


@pytest.mark.parametrize("argv", [["--port", "99999"], ["--port", "0"], ["--port", "-1"],
                                  ["--host", "no-such-host.invalid"], ["--host", "192.0.2.1"],
                                  ["--view-dpr", "0"], ["--view-dpr", "nan"],
                                  ["--view-dpr", "9"]])
def test_a_bad_panel_port_or_host_is_one_error_line_and_exit_2(argv, tmp_path, capsys):
    import threading

    from robot_app.cli import main

    result = {}
    thread = threading.Thread(target=lambda: result.update(
        code=main(["panel", *argv, "--runs-dir", str(tmp_path)])), daemon=True)
    thread.start()
    thread.join(120)  # it used to hang here
    assert not thread.is_alive(), f"robot-app panel {' '.join(argv)} hangs"
    err = capsys.readouterr().err.strip().splitlines()
    assert result["code"] == 2 and len(err) == 1 and err[0].startswith("error: ")
    assert not any(tmp_path.iterdir())  # refused before anything was written


@pytest.mark.parametrize("mode", ["async", "sequential"])
def test_a_run_started_from_the_panel_passes_on_the_same_evidence_as_robot_app_run(tmp_path, mode):
    """The panel once asked for 5 episodes per evaluation, so its runs 'passed' on 5 (all of
    them, at 90 %) where `robot-app run` needs 18 of 20, and on a 300 s budget against the
    450 s of scripts/run.sh."""
    from robot_app.cli.parser import build_parser
    from robot_app.learning.launch import _async_config, _sequential_config

    config_of = _async_config if mode == "async" else _sequential_config
    panel = config_of(StartRequest(task="reach", mode=mode).run_request(tmp_path), "reach")
    cli = build_parser().parse_args(["run", "reach", "--mode", mode])
    assert cli.eval_episodes is None  # the CLI leaves it to the learner's default too
    assert panel.eval_episodes == 20
    assert panel.robot_time_budget_s == 450.0
    assert panel.success_rate == 0.9
