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
