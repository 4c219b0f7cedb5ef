"""Shared fixtures: the shipped tasks, loaded once per session; a past run folder.

Hardware tests (marker `hardware`, tests/hardware/) need a real arm: they are deselected unless
the -m expression names them (`pytest -m hardware`), and then they fail, never skip, when the
arm is not there. Helpers shared by the tiers live in support/ (this folder is on sys.path).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from robot_app.tasks import load_task

# Property tests judge values, never speed: no per-example deadline (Hypothesis's default
# 200 ms fails a loaded machine) and no "too slow to generate" health check, for every test.
settings.register_profile("robot_app", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("robot_app")

TASK_NAMES = ("reach", "shape_matching", "lego_stacking")  # tests/unit/test_tasks.py checks them


@pytest.fixture
def one_torch_thread():
    """One intra-op torch thread for the test (then the previous count again). Small nets on a
    shared 2-core machine: with a second OpenMP thread every op waits on the busy core, which
    made the learning tests ~10x slower under load; one thread does not. Modules with small
    nets take it with `pytestmark = pytest.mark.usefixtures("one_torch_thread")`."""
    import torch  # here, not at the top: most test modules never touch torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session", params=TASK_NAMES)
def task(request):
    return load_task(request.param)


def pytest_collection_modifyitems(config, items):
    """Deselect hardware tests unless -m names the marker: a plain `pytest` on a machine with
    no arm stays green, and `pytest -m hardware` runs them for real."""
    if "hardware" in (config.getoption("markexpr") or ""):
        return
    hardware = [item for item in items if item.get_closest_marker("hardware")]
    if hardware:
        config.hook.pytest_deselected(items=hardware)
        items[:] = [item for item in items if not item.get_closest_marker("hardware")]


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
