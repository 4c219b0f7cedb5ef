"""The points from the joints: the batched torch forward kinematics against Pinocchio's, and the
dynamics ensemble that takes its points from it (DynamicsConfig.points_from_joints)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robot_app.errors import ConfigError, ShapeError
from robot_app.kinematics import ArmKinematics
from robot_app.learning.buffer import TransitionBuffer
from robot_app.learning.dynamics import (
    DynamicsConfig,
    DynamicsEnsemble,
    DynamicsError,
    EnsembleTrainer,
)
from robot_app.learning.joint_points import points_from_angles
from robot_app.tasks import load_task
from robot_app.types import N_JOINTS, OBS_DIM, POINTS_SLICE, Q_SLICE, QD_SLICE

SMALL = {"hidden_sizes": (64, 64), "batch_size": 128}


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py: tiny nets


@pytest.fixture(scope="module")
def lego() -> ArmKinematics:
    return ArmKinematics.from_task(load_task("lego_stacking"))


def random_angles(kin: ArmKinematics, n: int, seed: int = 0) -> np.ndarray:
    """n configurations inside the joint limits (the roll joints, unbounded, over +-pi)."""
    lower, upper = np.clip(kin.lower, -np.pi, np.pi), np.clip(kin.upper, -np.pi, np.pi)
    return np.random.default_rng(seed).uniform(lower, upper, (n, N_JOINTS))


@pytest.mark.parametrize("task", ["reach", "shape_matching", "lego_stacking"])
def test_the_torch_points_are_pinocchio_s_for_every_task(task):
    kin = ArmKinematics.from_task(load_task(task))
    q = random_angles(kin, 200)
    expected = kin.fk_points(q)
    chain = [torch.as_tensor(a) for a in kin.serial_chain()]
    exact = points_from_angles(torch.as_tensor(q), *chain).numpy()
    np.testing.assert_allclose(exact, expected, atol=1e-12, rtol=0)  # float64: the same numbers
    single = points_from_angles(torch.as_tensor(q, dtype=torch.float32),
                                *[a.float() for a in chain]).numpy()
    assert np.abs(single - expected).max() < 2e-6  # float32: under 2 µm at the arm's reach


def test_the_chain_is_seven_revolute_joints_with_unit_axes(lego):
    placements, axes, points = lego.serial_chain()
    assert placements.shape == (N_JOINTS, 4, 4) and axes.shape == (N_JOINTS, 3)
    np.testing.assert_allclose(np.linalg.norm(axes, axis=1), 1.0)
    np.testing.assert_allclose(placements[:, 3], np.tile([0, 0, 0, 1.0], (N_JOINTS, 1)))
    assert points.shape == (3, 3)
    with pytest.raises(ShapeError, match=r"\(M, 7\)"):
        points_from_angles(torch.zeros(4, 6, dtype=torch.float64),
                           *[torch.as_tensor(a) for a in lego.serial_chain()])


def test_the_torch_points_gradient_is_pinocchio_s_jacobian(lego):
    """autograd through the chain (the factored products, the sines) gives d points / d q as
    Pinocchio's frame Jacobians do, per configuration."""
    chain = [torch.as_tensor(a) for a in lego.serial_chain()]
    q = torch.as_tensor(random_angles(lego, 3, seed=1), dtype=torch.float64)
    for row in q:
        jac = torch.autograd.functional.jacobian(
            lambda angles: points_from_angles(angles[None], *chain)[0], row)
        np.testing.assert_allclose(jac.numpy(), lego.jacobian(row.numpy()), atol=1e-10, rtol=0)


def arm_transitions(kin: ArmKinematics, n: int, seed: int = 0):
    """Transitions of the PR2 state whose points are the FK of their angles (as on the arm):
    the angles move by a fixed linear function of the state and the action."""
    rng = np.random.default_rng(seed)
    q = random_angles(kin, n, seed)
    qd = rng.normal(scale=0.3, size=(n, N_JOINTS))
    act = rng.uniform(-1, 1, (n, N_JOINTS))
    obs = np.concatenate([q, qd, kin.fk_points(q)], 1)
    q_next = q + 0.1 * qd + 0.02 * act
    qd_next = 0.9 * qd + 0.2 * act
    nxt = np.concatenate([q_next, qd_next, kin.fk_points(q_next)], 1)
    return obs, act, nxt


def test_the_ensemble_s_points_are_the_forward_kinematics_of_its_predicted_angles(lego):
    buffer = TransitionBuffer(2000, seed=0)
    buffer.add(*arm_transitions(lego, 2000))
    trainer = EnsembleTrainer(DynamicsConfig(**SMALL, points_from_joints=True), kinematics=lego)
    trainer.set_data(buffer)
    losses = [trainer.fit_one_epoch() for _ in range(3)]
    assert trainer.model.out_dim == 2 * N_JOINTS and trainer._train[1].shape[1] == 2 * N_JOINTS
    assert losses[-1].mean() < losses[0].mean()  # it learns the joints
    obs, act, _ = arm_transitions(lego, 50, seed=1)
    with torch.no_grad():
        every = trainer.model.predict_all(obs, act).double().numpy()  # (5, 50, 23)
        some = trainer.model.predict(obs, act, torch.arange(50) % 5).double().numpy()
    for predicted in (every.reshape(-1, OBS_DIM), some):
        fk = lego.fk_points(predicted[:, Q_SLICE])
        assert np.abs(predicted[:, POINTS_SLICE] - fk).max() < 2e-6  # m
    np.testing.assert_allclose(some, every[np.arange(50) % 5, np.arange(50)], atol=1e-5)


def test_a_template_gets_the_chain_with_the_params_and_predicts_the_same(lego):
    buffer = TransitionBuffer(600, seed=0)
    buffer.add(*arm_transitions(lego, 600))
    trainer = EnsembleTrainer(DynamicsConfig(**SMALL, points_from_joints=True), kinematics=lego)
    trainer.set_data(buffer)
    trainer.fit_one_epoch()
    template = DynamicsEnsemble(5, SMALL["hidden_sizes"], points_from_joints=True)
    obs, act, _ = (torch.as_tensor(a, dtype=torch.float32) for a in arm_transitions(lego, 9, 2))
    with pytest.raises(DynamicsError, match="no kinematic chain"):
        template.predict_all(obs, act)  # the policy worker's template before the first model
    template.import_params(trainer.export_params())
    assert torch.equal(template.predict_all(obs, act), trainer.model.predict_all(obs, act))
    whole_state = DynamicsEnsemble(5, SMALL["hidden_sizes"])  # predicts all 23 itself
    with pytest.raises(ShapeError, match="points_from_joints"):
        whole_state.import_params(trainer.export_params())
    saved = trainer.state_dict()
    reloaded = EnsembleTrainer(DynamicsConfig(**SMALL, points_from_joints=True))  # no kinematics
    reloaded.load_state_dict(saved)  # the chain comes with the saved model
    assert torch.equal(reloaded.model.predict_all(obs, act), trainer.model.predict_all(obs, act))
    with pytest.raises(ConfigError, match="points_from_joints=True"):
        EnsembleTrainer(DynamicsConfig(**SMALL)).load_state_dict(saved)


def test_points_from_joints_needs_the_chain_and_the_pr2_state(lego):
    buffer = TransitionBuffer(200, seed=0)
    buffer.add(*arm_transitions(lego, 200))
    with pytest.raises(DynamicsError, match="kinematics=ArmKinematics"):
        EnsembleTrainer(DynamicsConfig(**SMALL, points_from_joints=True)).set_data(buffer)
    with pytest.raises(ConfigError, match="points_from_joints"):
        EnsembleTrainer(DynamicsConfig(**SMALL, points_from_joints=True), obs_dim=11, act_dim=2)
    with pytest.raises(DynamicsError, match="points_from_joints=True"):
        DynamicsEnsemble(5, (8,)).set_kinematics(*lego.serial_chain())
    with pytest.raises(ShapeError, match="kinematic chain"):
        DynamicsEnsemble(5, (8,), points_from_joints=True).set_kinematics(
            *lego.serial_chain()[:2], np.zeros((2, 3)))


def test_the_joints_are_learned_as_well_as_by_the_whole_state_model(lego):
    # The same data and epochs: the model that predicts only the joints predicts them no worse
    # than the one that predicts all 23 features (its loss no longer shares them with 9 more).
    buffer = TransitionBuffer(3000, validation_fraction=0.2, seed=0)
    buffer.add(*arm_transitions(lego, 3000))
    v_obs, v_act, v_nxt = buffer.validation_arrays()
    errors = {}
    for from_joints in (False, True):
        trainer = EnsembleTrainer(DynamicsConfig(**SMALL, points_from_joints=from_joints,
                                                 max_epochs_per_data=100), kinematics=lego)
        trainer.set_data(buffer)
        for _ in range(15):
            trainer.fit_one_epoch()
        with torch.no_grad():
            guess = trainer.model.predict_all(v_obs, v_act).numpy()
        joints = slice(Q_SLICE.start, QD_SLICE.stop)
        errors[from_joints] = float(np.sqrt(((guess[:, :, joints] - v_nxt[:, joints]) ** 2)
                                            .mean()))
    assert errors[True] <= 1.1 * errors[False], errors
