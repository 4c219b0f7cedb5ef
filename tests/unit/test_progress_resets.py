"""Progress counts the physical resets that needed the detour and those that ended away from
the start, from the data records' reset_outcome (what status.json and the summary report)."""

from __future__ import annotations

import pytest

from robot_app.control import reset_move
from robot_app.learning.runtime.progress import CARRIED_OVER, Progress


def _data(outcome: str, reset_s: float) -> dict:
    return {"steps": 50, "return": -1.0, "final_distance_m": 0.1, "staleness": 0,
            "wall_end": 100.0, "wall_s": 6.0, "reset_robot_time_s": reset_s,
            "reset_outcome": outcome}


def test_the_reset_outcomes_are_counted_and_carried_over_a_resume():
    progress = Progress()
    for outcome, seconds in ((reset_move.REACHED, 1.2), (reset_move.DETOURED, 7.1),
                             (reset_move.STALLED, 3.1), (reset_move.TIMED_OUT, 10.0),
                             (reset_move.TELEPORTED, 0.0), ("", 0.0)):
        progress.update("data", _data(outcome, seconds))
    snap = progress.snapshot()
    assert snap["resets_detoured"] == 1
    assert snap["resets_away_from_start"] == 2  # stalled, timed out
    assert snap["reset_robot_time_s"] == pytest.approx(21.4)
    assert {"resets_detoured", "resets_away_from_start"} <= set(CARRIED_OVER)


def test_the_run_warns_the_operator_of_every_reset_that_left_the_arm_away_from_its_start():
    from robot_app.cli.learn import reset_warning

    record = {"seq": 7, "worker": 0, "reset_robot_time_s": 6.1}
    stalled = reset_warning({**record, "reset_outcome": reset_move.STALLED})
    assert stalled.startswith("warning: the reset before trajectory 7 of data worker 0 ended "
                              "away from the start after 6.1 s of robot time (stalled: ")
    assert "its push was ended" in stalled and "the episode began where the arm was" in stalled
    assert "still moving" in reset_warning({**record, "reset_outcome": reset_move.TIMED_OUT})
    for fine in (reset_move.REACHED, reset_move.DETOURED, reset_move.TELEPORTED, ""):
        assert reset_warning({**record, "reset_outcome": fine}) is None
