"""Shared fixtures: the shipped tasks, loaded once per session; a past run folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from robot_app.tasks import available_tasks, load_task

TASK_NAMES = ("reach", "shape_matching", "lego_stacking")


@pytest.fixture(scope="session", params=TASK_NAMES)
def task(request):
    return load_task(request.param)


def test_the_shipped_tasks_are_exactly_the_three_of_the_product():
    assert tuple(sorted(available_tasks())) == tuple(sorted(TASK_NAMES))


@pytest.fixture
def make_policy_run():
    """make_policy_run(folder): a completed async reach run folder with a real (untrained,
    seeded) policy checkpoint, as `robot-app run` leaves it; returns the folder."""
    import torch

    from robot_app.learning.policy import GaussianMLPPolicy
    from robot_app.learning.workers import AsyncConfig
    from robot_app.runs import save_checkpoint, write_json

    def make(folder: Path) -> Path:
        folder.mkdir(parents=True)
        write_json(folder / "config.json", {"mode": "async",
                                            "config": AsyncConfig(task="reach").model_dump(mode="json")})
        write_json(folder / "status.json", {"state": "completed", "mode": "async"})
        torch.manual_seed(0)
        policy = GaussianMLPPolicy()
        save_checkpoint(folder / "checkpoints" / "policy.pt", {
            "theta": torch.as_tensor(policy.get_flat_params()),
            "hparams": dict(policy.hparams, hidden_sizes=list(policy.hparams["hidden_sizes"])),
            "version": 3, "steps": 3, "task": "reach"})
        return folder

    return make
