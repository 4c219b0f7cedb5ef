"""Shared fixtures: the shipped tasks, loaded once per session."""

from __future__ import annotations

import pytest

from robot_app.tasks import available_tasks, load_task

TASK_NAMES = ("reach", "shape_matching", "lego_stacking")


@pytest.fixture(scope="session", params=TASK_NAMES)
def task(request):
    return load_task(request.param)


def test_the_shipped_tasks_are_exactly_the_three_of_the_product():
    assert tuple(sorted(available_tasks())) == tuple(sorted(TASK_NAMES))
