"""The fixture as a hard constraint on imagination (robot_app.learning.fixture): an imagined step
that carries the object's first point below the fixture's entry off its target's axis is blocked,
every other step is the ensemble's own."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robot_app.errors import ConfigError
from robot_app.kinematics import target_points
from robot_app.learning.dynamics import DynamicsEnsemble
from robot_app.learning.fixture import FixtureEntryGate, entry_height_m, imagination_model
from robot_app.paths import tasks_dir
from robot_app.tasks import load_task
from robot_app.types import OBS_DIM, POINTS_SLICE, QD_SLICE

TIP = POINTS_SLICE.start  # index of the first point's x; y and z follow


class ScriptedEnsemble:
    """Predicts the next states it is given, whatever the input: the rule under test is
    geometry, so the steps it sees must be exact."""

    ensemble_size = 2

    def __init__(self, next_obs: torch.Tensor) -> None:
        self.next_obs = next_obs
        self.imported = None

    def predict(self, obs, actions, members):
        return self.next_obs.clone()

    def import_params(self, params):
        self.imported = params


def states(tip_xyz: list[list[float]]) -> torch.Tensor:
    """Observations whose first point is at each of tip_xyz (m, base frame), joint velocities 1."""
    obs = torch.zeros(len(tip_xyz), OBS_DIM, dtype=torch.float32)
    obs[:, QD_SLICE] = 1.0
    obs[:, TIP:TIP + 3] = torch.tensor(tip_xyz, dtype=torch.float32)
    return obs


TARGET = np.array([0.6, 0.25, 0.70])  # the first point's target (m, base frame)
ENTRY, TOLERANCE = 0.04, 0.004  # the hole's mouth 40 mm above it; 4 mm off its axis


def test_a_step_through_the_face_off_the_axis_is_blocked_and_the_others_pass():
    x, y, z = TARGET
    before = states([
        [x + 0.007, y, z + 0.069],   # 7 mm off, 69 mm up, to 27 mm: through the face: blocked
        [x + 0.002, y, z + 0.069],   # 2 mm off: into the hole
        [x + 0.007, y, z + 0.090],   # 7 mm off, staying above the mouth
        [x + 0.007, y, z + 0.030],   # already below the mouth (learned model decides)
        [x + 0.030, y, z + 0.060],   # 30 mm off at 60 mm, crossing at 5 mm off: blocked
    ])
    after = states([
        [x + 0.007, y, z + 0.027],
        [x + 0.002, y, z + 0.020],
        [x + 0.005, y, z + 0.050],
        [x + 0.007, y, z + 0.010],
        [x - 0.010, y, z + 0.020],   # the crossing point is 5 mm off: x + 0.005
    ])
    after[:, :7] = 0.3  # the model's next joint angles
    gate = FixtureEntryGate(ScriptedEnsemble(after), TARGET, ENTRY, TOLERANCE)
    predicted = gate.predict(before, torch.zeros(5, 7), torch.zeros(5, dtype=torch.long))
    blocked = [0, 4]
    for row in range(5):
        if row in blocked:  # the arm stays where it was, stopped on the face
            assert torch.equal(predicted[row, :7], before[row, :7])
            assert torch.equal(predicted[row, POINTS_SLICE], before[row, POINTS_SLICE])
            assert torch.all(predicted[row, QD_SLICE] == 0.0)
        else:
            assert torch.equal(predicted[row], after[row]), row
    assert gate.blocked == 2


def test_the_crossing_point_not_the_end_point_decides():
    x, y, z = TARGET
    # 10 mm off above, 0 mm off below; it crosses the mouth (40 mm) halfway: 5 mm off -> blocked
    gate = FixtureEntryGate(ScriptedEnsemble(states([[x, y, z + 0.02]])), TARGET, ENTRY,
                            TOLERANCE)
    blocked = gate.predict(states([[x + 0.010, y, z + 0.06]]), torch.zeros(1, 7),
                           torch.zeros(1, dtype=torch.long))
    assert float(blocked[0, TIP + 2]) == pytest.approx(z + 0.06)
    # 6 mm off above, 0 below, crossing 3/4 of the way down: 1.5 mm off -> passes
    passes = FixtureEntryGate(ScriptedEnsemble(states([[x, y, z + 0.032]])), TARGET, ENTRY,
                              TOLERANCE).predict(states([[x + 0.006, y, z + 0.064]]),
                                                 torch.zeros(1, 7), torch.zeros(1, dtype=torch.long))
    assert float(passes[0, TIP + 2]) == pytest.approx(z + 0.032)


def test_the_gate_is_the_ensemble_for_everything_but_predict():
    ensemble = DynamicsEnsemble(3, (8,), "relu")
    gate = FixtureEntryGate(ensemble, TARGET, ENTRY, TOLERANCE)
    assert gate.ensemble_size == 3 and gate.export_params().keys() == ensemble.export_params().keys()
    obs = states([[0.0, 0.0, 2.0]] * 4)  # far above: nothing to gate
    actions, members = torch.zeros(4, 7), torch.tensor([0, 1, 2, 0])
    with torch.no_grad():
        assert torch.equal(gate.predict(obs, actions, members),
                           ensemble.predict(obs, actions, members))


@pytest.mark.parametrize("bad", [dict(entry_height_m=0.0), dict(tolerance_m=-0.001),
                                 dict(tip_target=np.array([0.6, np.nan, 0.7]))])
def test_a_bad_gate_is_refused(bad):
    kwargs = dict(tip_target=TARGET, entry_height_m=ENTRY, tolerance_m=TOLERANCE) | bad
    with pytest.raises(ConfigError):
        FixtureEntryGate(ScriptedEnsemble(states([[0, 0, 0]])), **kwargs)


def test_the_task_file_turns_the_gate_on_with_its_fixture_s_geometry(tmp_path):
    shipped = load_task("shape_matching")
    ensemble = ScriptedEnsemble(states([[0, 0, 0]]))
    assert shipped.imagined_entry_tolerance_m is None
    assert imagination_model(shipped, ensemble) is ensemble  # off by default
    text = (tasks_dir() / "shape_matching.toml").read_text(encoding="utf-8")
    path = tmp_path / "shape_gate.toml"
    path.write_text(text.replace("\npass_rate = 0.95\n",
                                 "\npass_rate = 0.95\nimagined_entry_tolerance_m = 0.004\n"),
                    encoding="utf-8")
    task = load_task(path)
    gate = imagination_model(task, ensemble)
    assert isinstance(gate, FixtureEntryGate) and gate.tolerance_m == 0.004
    np.testing.assert_allclose(gate.tip_target, target_points(task)[0])
    assert gate.entry_z == pytest.approx(target_points(task)[0][2] + task.scene.hole_depth_m)
    assert entry_height_m(load_task("lego_stacking")) == load_task("lego_stacking").scene.stud_height_m
    with pytest.raises(ConfigError, match="has no fixture"):
        entry_height_m(load_task("reach"))
