"""Waiting for a condition instead of sleeping for a time: a slow or loaded machine only makes
a wait longer, never makes a test fail, as long as the deadline is generous."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_until(predicate: Callable[[], T], timeout_s: float = 10.0, what: str = "condition",
               poll_s: float = 0.005) -> T:
    """Poll `predicate` every `poll_s` s until it returns something truthy and return that
    value; raise AssertionError naming `what` after `timeout_s` s (wall clock)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)
