"""Unit tests of robot_app.learning.buffer and robot_app.learning.dynamics (CPU, small nets)."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from robot_app import cpu
from robot_app.errors import ConfigError, ShapeError
from robot_app.learning.buffer import TransitionBuffer, TransitionError
from robot_app.learning.dynamics import (
    DynamicsConfig,
    DynamicsEnsemble,
    DynamicsError,
    EnsembleTrainer,
    Normalizer,
)
from robot_app.types import N_JOINTS, OBS_DIM, POINTS_SLICE

SMALL = dict(hidden_sizes=(64, 64), batch_size=128)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py: tiny nets


def numbered(start: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A trajectory whose transition i carries its id start + i in every number."""
    ids = np.arange(start, start + n, dtype=np.float32)[:, None]
    return (np.repeat(ids, OBS_DIM, 1), np.repeat(ids, N_JOINTS, 1),
            np.repeat(ids + 0.5, OBS_DIM, 1))


def ids(arrays) -> list[int]:
    return arrays[0][:, 0].astype(int).tolist()


class LinearSystem:
    """x' = A x + B u with A a stable rotation-like matrix near identity; u in [-1, 1]^7."""

    def __init__(self, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.a = np.eye(OBS_DIM) + 0.05 * rng.normal(size=(OBS_DIM, OBS_DIM)) / np.sqrt(OBS_DIM)
        self.b = 0.1 * rng.normal(size=(OBS_DIM, N_JOINTS))
        self.rng = rng

    def sample(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        obs = self.rng.normal(size=(n, OBS_DIM))
        act = self.rng.uniform(-1, 1, size=(n, N_JOINTS))
        return obs, act, obs @ self.a.T + act @ self.b.T

    def buffer(self, n: int, seed: int = 0) -> TransitionBuffer:
        buffer = TransitionBuffer(n, seed=seed)
        buffer.add(*self.sample(n))
        return buffer


# --- buffer ------------------------------------------------------------------------------------

def test_buffer_keeps_the_newest_transitions_oldest_first():
    buffer = TransitionBuffer(10, validation_fraction=0.3)
    for start in (0, 4, 8):
        buffer.add(*numbered(start, 4))
    assert len(buffer) == 10 and buffer.total_added == 12
    assert ids(buffer.all_arrays()) == list(range(2, 12))
    train, val = ids(buffer.train_arrays()), ids(buffer.validation_arrays())
    assert sorted(train + val) == list(range(2, 12)) and train == sorted(train)
    np.testing.assert_array_equal(buffer.all_arrays()[2][:, 0], np.arange(2, 12) + 0.5)


def test_a_trajectory_longer_than_the_capacity_keeps_its_newest_rows():
    buffer = TransitionBuffer(5)
    buffer.add(*numbered(0, 3))
    buffer.add(*numbered(3, 12))
    assert ids(buffer.all_arrays()) == list(range(10, 15)) and buffer.total_added == 15


def test_each_transition_keeps_its_split_while_it_lives_whatever_the_trajectory_cuts():
    buffer, other = TransitionBuffer(500, seed=3), TransitionBuffer(5000, seed=3)
    first_seen: dict[int, bool] = {}
    start = 0
    for length in [7, 30, 1, 64, 200, 13] * 8:
        buffer.add(*numbered(start, length))
        start += length
        for i in ids(buffer.validation_arrays()):
            assert first_seen.setdefault(i, True) is True
        for i in ids(buffer.train_arrays()):
            assert first_seen.setdefault(i, False) is False
    other.add(*numbered(0, start))  # the same transitions in one trajectory
    assert set(ids(other.validation_arrays())) == {i for i, v in first_seen.items() if v}
    assert 0.07 < len(ids(other.validation_arrays())) / start < 0.13  # fraction 0.1


def test_non_finite_transitions_are_rejected_and_nothing_of_the_trajectory_is_kept():
    buffer = TransitionBuffer(100)
    buffer.add(*numbered(0, 5))
    for field, value in ((2, np.nan), (1, np.inf), (0, -np.inf)):
        arrays = list(numbered(5, 5))
        arrays[field][3, 4] = value
        with pytest.raises(TransitionError, match="NaN or inf.*rows \\[3\\]"):
            buffer.add(*arrays)
    assert len(buffer) == 5 and buffer.total_added == 5
    with pytest.raises(ShapeError):
        buffer.add(np.zeros((3, OBS_DIM)), np.zeros((4, N_JOINTS)), np.zeros((3, OBS_DIM)))


def test_save_and_load_loses_no_transition_and_continues_identically(tmp_path):
    buffer = TransitionBuffer(50, seed=7)
    for start in range(0, 130, 13):  # wrapped around the ring twice
        buffer.add(*numbered(start, 13))
    np.savez(tmp_path / "buffer.npz", **buffer.state_dict())  # plain numpy arrays
    restored = TransitionBuffer(50)
    restored.load_state_dict(dict(np.load(tmp_path / "buffer.npz")))
    assert len(restored) == 50 and restored.total_added == buffer.total_added == 130
    for before, after in ((buffer.train_arrays(), restored.train_arrays()),
                          (buffer.validation_arrays(), restored.validation_arrays())):
        for x, y in zip(before, after):
            np.testing.assert_array_equal(x, y)
    buffer.add(*numbered(130, 20))
    restored.add(*numbered(130, 20))
    assert ids(buffer.validation_arrays()) == ids(restored.validation_arrays())
    assert ids(buffer.train_arrays()) == ids(restored.train_arrays())
    with pytest.raises(ValueError, match="capacity"):
        TransitionBuffer(10).load_state_dict(buffer.state_dict())


# --- normaliser and config ---------------------------------------------------------------------

def test_normalizer_works_on_any_leading_dims_and_floors_the_std():
    data = np.random.default_rng(0).normal(3.0, 2.0, size=(1000, 4))
    data[:, 2] = 5.0  # constant feature
    norm = Normalizer(4)
    norm.fit(data)
    assert norm.std[2] == pytest.approx(1e-6) and norm.mean[0] == pytest.approx(3.0, abs=0.2)
    x = torch.as_tensor(data[:24], dtype=torch.float32).reshape(2, 3, 4, 4)
    z = norm.normalize(x)
    assert z.shape == x.shape and torch.allclose(norm.denormalize(z), x, atol=1e-5)


@pytest.mark.parametrize("bad", [dict(ensemble_size=0), dict(ema_weight=1.0),
                                 dict(activation="tanh"), dict(hidden_sizes=()),
                                 dict(learning_rate=0.0), dict(device="tpu"), dict(epochs=3)])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValidationError):
        DynamicsConfig(**bad)


def test_cuda_without_a_gpu_is_a_config_error():
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(ConfigError, match="no CUDA"):
        EnsembleTrainer(DynamicsConfig(device="cuda"))


# --- the ensemble ------------------------------------------------------------------------------

@pytest.mark.parametrize("activation", ["relu", "swish"])
def test_batched_forward_equals_a_loop_over_members(activation):
    model = DynamicsEnsemble(5, (32, 48), activation, generator=torch.Generator().manual_seed(1))
    x = torch.randn(5, 17, OBS_DIM + N_JOINTS)
    act = torch.relu if activation == "relu" else torch.nn.functional.silu
    for k in range(5):
        h = x[k]
        for i, (w, b) in enumerate(zip(model.weights, model.biases)):
            h = torch.nn.functional.linear(h, w[k].T, b[k, 0])
            h = act(h) if i < len(model.weights) - 1 else h
        torch.testing.assert_close(model(x)[k], h, atol=1e-5, rtol=0)


def fitted_model(**kw) -> DynamicsEnsemble:
    model = DynamicsEnsemble(5, (32, 32), generator=torch.Generator().manual_seed(2), **kw)
    obs, act, nxt = LinearSystem().sample(300)
    model.input_normalizer.fit(np.concatenate([obs, act], 1))
    model.delta_normalizer.fit(nxt - obs)
    return model


def test_predict_grouped_by_member_equals_predict_all_row_selected():
    model = fitted_model()
    obs, act, _ = (torch.as_tensor(a, dtype=torch.float32) for a in LinearSystem(1).sample(61))
    members = torch.randint(0, 4, (61,), generator=torch.Generator().manual_seed(0))  # 4 unused
    expected = model.predict_all(obs, act)[members, torch.arange(61)]
    torch.testing.assert_close(model.predict(obs, act, members), expected, atol=1e-5, rtol=0)
    for bad in (torch.full((61,), 5), torch.full((61,), -1), members.int(), members[:3]):
        with pytest.raises((ShapeError, RuntimeError)):
            model.predict(obs, act, bad)


@pytest.mark.parametrize("bf16", [False, True])
def test_gradients_reach_obs_and_actions_but_not_the_frozen_ensemble(bf16):
    model = fitted_model()
    model.bf16 = bf16
    frozen = model.frozen_copy()
    obs, act, _ = (torch.as_tensor(a, dtype=torch.float32) for a in LinearSystem(1).sample(20))
    members = torch.arange(20) % 5
    grads = []
    for predict in (lambda o, a: frozen.predict(o, a, members),
                    lambda o, a: frozen.predict_all(o, a)[members, torch.arange(20)]):
        o, a = obs.clone().requires_grad_(), act.clone().requires_grad_()
        predict(o, a).pow(2).sum().backward()
        assert torch.isfinite(o.grad).all() and o.grad.abs().sum() > 0 and a.grad.abs().sum() > 0
        grads.append((o.grad, a.grad))
    assert all(p.grad is None and not p.requires_grad for p in frozen.parameters())
    assert all(p.requires_grad for p in model.parameters())  # the original is untouched
    torch.testing.assert_close(grads[0], grads[1], atol=1e-4, rtol=1e-3)


def test_export_import_params_reproduces_predictions_and_checks_keys():
    model, fresh = fitted_model(), DynamicsEnsemble(5, (32, 32))
    params = model.export_params()
    assert all(isinstance(v, np.ndarray) for v in params.values())
    assert {"input_normalizer.mean", "delta_normalizer.std", "weights.0"} <= set(params)
    fresh.import_params(params)
    obs, act = torch.randn(9, OBS_DIM), torch.randn(9, N_JOINTS)
    assert torch.equal(model.predict_all(obs, act), fresh.predict_all(obs, act))
    with pytest.raises(ShapeError, match="shape"):
        DynamicsEnsemble(5, (16, 32)).import_params(params)
    with pytest.raises(ShapeError, match="missing"):
        fresh.import_params({k: v for k, v in params.items() if k != "weights.0"})


# --- the trainer -------------------------------------------------------------------------------

def relative_error(trainer: EnsembleTrainer, system: LinearSystem, n: int = 2000) -> float:
    """RMS error of the predicted delta over the RMS of the true delta, all members, held out."""
    obs, act, nxt = (torch.as_tensor(a, dtype=torch.float32) for a in system.sample(n))
    with torch.no_grad():
        error = trainer.model.predict_all(obs, act) - nxt
    return float(error.pow(2).mean().sqrt() / (nxt - obs).pow(2).mean().sqrt())


def test_the_ensemble_learns_a_linear_system_to_a_few_percent():
    system = LinearSystem()
    trainer = EnsembleTrainer(DynamicsConfig(hidden_sizes=(64, 64), batch_size=64,
                                             learning_rate=3e-3, max_epochs_per_data=100))
    trainer.set_data(system.buffer(4000))
    for _ in range(25):
        losses = trainer.fit_one_epoch()
    assert losses.shape == (5,) and trainer.epochs == 25
    assert relative_error(trainer, system) < 0.05


@pytest.mark.skipif(not cpu.native_bf16(), reason="this CPU has no native bf16 (robot_app.cpu): "
                    "bf16 would be emulated, hundreds of times slower than float32")
def test_bf16_reaches_the_float32_loss_after_the_same_epochs():
    system = LinearSystem()
    buffer = system.buffer(3000)
    finals = {}
    for bf16 in (False, True):
        trainer = EnsembleTrainer(DynamicsConfig(**SMALL, bf16=bf16, max_epochs_per_data=100))
        trainer.set_data(buffer)
        for _ in range(8):
            losses = trainer.fit_one_epoch()
        finals[bf16] = float(np.mean(losses))
    assert finals[True] <= 1.10 * finals[False], finals


def test_a_member_stops_when_its_smoothed_validation_loss_rises_and_resumes_on_new_data():
    # ~10 training transitions of pure noise, ~190 held out: fitting the noise can only make
    # held-out error grow, so every member must stop, long before the epoch cap.
    rng = np.random.default_rng(0)
    noise = TransitionBuffer(200, validation_fraction=0.95, seed=1)
    obs = rng.normal(size=(200, OBS_DIM))
    noise.add(obs, rng.uniform(-1, 1, (200, N_JOINTS)), obs + rng.normal(size=(200, OBS_DIM)))
    trainer = EnsembleTrainer(DynamicsConfig(**SMALL, learning_rate=3e-3, max_epochs_per_data=99))
    trainer.set_data(noise)
    while not trainer.stopped.any():
        trainer.fit_one_epoch()
        assert trainer.epochs < 60, "no member stopped although validation loss rose"
    k, first_stop = int(np.flatnonzero(trainer.stopped)[0]), trainer.epochs
    weight = trainer.model.weights[0][k].detach().clone()
    moment = trainer.optimizer.state[trainer.model.weights[0]]["exp_avg"][k].clone()
    while not trainer.all_stopped:
        trainer.fit_one_epoch()
        assert trainer.epochs < 60
    assert trainer.epochs > first_stop  # others trained on while member k was stopped
    assert torch.equal(trainer.model.weights[0][k], weight)  # frozen while stopped
    assert torch.equal(trainer.optimizer.state[trainer.model.weights[0]]["exp_avg"][k], moment)
    losses, epochs = trainer.last_losses.copy(), trainer.epochs
    np.testing.assert_array_equal(trainer.fit_one_epoch(), losses)  # nothing left to train
    assert trainer.epochs == epochs

    trainer.notify_new_data(LinearSystem().buffer(1000))
    assert not trainer.stopped.any() and np.isnan(trainer.ema).all()
    losses = trainer.fit_one_epoch()
    np.testing.assert_array_equal(trainer.ema, losses)  # the average restarts from the new loss
    assert not torch.equal(trainer.model.weights[0][k], weight)  # member k trains again


def test_every_member_counts_as_stopped_after_max_epochs_per_data():
    trainer = EnsembleTrainer(DynamicsConfig(**SMALL, max_epochs_per_data=2, bootstrap=True))
    trainer.set_data(LinearSystem().buffer(500))
    trainer.fit_one_epoch()
    assert not trainer.all_stopped
    trainer.fit_one_epoch()
    assert trainer.all_stopped and trainer.epochs == 2


def test_the_trainer_needs_data_with_both_splits():
    trainer = EnsembleTrainer(DynamicsConfig(**SMALL))
    with pytest.raises(DynamicsError, match="set_data"):
        trainer.fit_one_epoch()
    with pytest.raises(DynamicsError, match="validation"):
        trainer.set_data(_no_validation())


def _no_validation() -> TransitionBuffer:
    buffer = TransitionBuffer(10, validation_fraction=0.0)
    buffer.add(*LinearSystem().sample(10))
    return buffer


def test_state_dict_round_trip_reproduces_predictions_and_training_exactly():
    system = LinearSystem()
    buffer = system.buffer(800)
    trainer = EnsembleTrainer(DynamicsConfig(**SMALL, seed=3))
    trainer.set_data(buffer)
    trainer.fit_one_epoch()
    file = io.BytesIO()
    torch.save(trainer.state_dict(), file)
    file.seek(0)
    restored = EnsembleTrainer(DynamicsConfig(**SMALL, seed=99))
    restored.load_state_dict(torch.load(file))  # weights_only=True: tensors and plain values
    obs, act = torch.randn(50, OBS_DIM), torch.randn(50, N_JOINTS)
    assert torch.equal(trainer.model.predict_all(obs, act), restored.model.predict_all(obs, act))
    assert restored.epochs == 1
    for t in (trainer, restored):
        t.set_data(buffer)
    np.testing.assert_array_equal(trainer.fit_one_epoch(), restored.fit_one_epoch())
    with pytest.raises(ConfigError, match="hidden_sizes"):
        EnsembleTrainer(DynamicsConfig(hidden_sizes=(8,))).load_state_dict(trainer.state_dict())


def test_a_diverged_member_is_an_error_not_a_silent_nan():
    trainer = EnsembleTrainer(DynamicsConfig(**SMALL))
    trainer.set_data(LinearSystem().buffer(300))
    with torch.no_grad():
        trainer.model.weights[1][2].fill_(float("nan"))
    with pytest.raises(DynamicsError, match=r"members \[2\].*learning_rate"):
        trainer.fit_one_epoch()


@pytest.mark.slow
def test_the_compiled_training_step_learns_like_the_eager_one(request):
    # The marker's meaning ("not in the default suite") is not enforced by the config, so the
    # test skips itself unless slow tests were asked for: torch.compile costs ~15 s here.
    if "slow" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("compiles for ~15 s: run with -m slow")
    buffer = LinearSystem().buffer(1000)
    losses = {}
    for compiled in (False, True):
        trainer = EnsembleTrainer(DynamicsConfig(**SMALL, compile=compiled))
        trainer.set_data(buffer)
        for _ in range(3):
            losses[compiled] = trainer.fit_one_epoch()
    np.testing.assert_allclose(losses[True], losses[False], rtol=1e-3)


def moving_points(steps_m: np.ndarray, seed: int = 0):
    """Transitions whose object points (the 9 point coordinates) move by steps_m[i] (m) in
    transition i; joints and velocities random."""
    rng = np.random.default_rng(seed)
    n = len(steps_m)
    obs = rng.normal(size=(n, OBS_DIM))
    direction = rng.normal(size=(n, 9))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    nxt = obs + 0.01 * rng.normal(size=(n, OBS_DIM))
    nxt[:, POINTS_SLICE] = obs[:, POINTS_SLICE] + steps_m[:, None] * direction
    return obs, rng.uniform(-1, 1, (n, N_JOINTS)), nxt


def test_motion_weights_favour_the_small_steps_and_average_one():
    steps = np.array([0.001, 0.001, 0.030, 0.030])  # two steps in contact, two in free motion
    buffer = TransitionBuffer(100, validation_fraction=0.5, seed=0)
    for i in range(0, 100, 4):  # enough rows that both splits hold both kinds
        buffer.add(*moving_points(steps, seed=i))
    trainer = EnsembleTrainer(DynamicsConfig(**SMALL, motion_weight_scale_m=0.002))
    trainer.set_data(buffer)
    for weights, (obs, _, nxt) in ((trainer._train_weights, buffer.train_arrays()),
                                   (trainer._val_weights, buffer.validation_arrays())):
        motion = np.linalg.norm(nxt[:, POINTS_SLICE] - obs[:, POINTS_SLICE], axis=1)
        weights = weights.numpy()
        assert weights.mean() == pytest.approx(1.0, rel=1e-5)
        small, large = weights[motion < 0.005], weights[motion > 0.02]
        # 1 / (d^2 + m0^2): (0.030^2 + 0.002^2) / (0.001^2 + 0.002^2) = 180.8
        assert small.min() / large.max() == pytest.approx(180.8, rel=1e-3)
    uniform = EnsembleTrainer(DynamicsConfig(**SMALL))
    uniform.set_data(buffer)
    assert uniform._train_weights is None and uniform._val_weights is None


def test_the_weighted_validation_loss_is_the_weighted_mean_squared_error():
    buffer = TransitionBuffer(400, validation_fraction=0.5, seed=0)
    buffer.add(*moving_points(np.random.default_rng(1).uniform(0.0005, 0.04, 400)))
    trainer = EnsembleTrainer(DynamicsConfig(**SMALL, motion_weight_scale_m=0.002))
    trainer.set_data(buffer)
    x, y = trainer._val
    with torch.no_grad():
        z = trainer.model(x.unsqueeze(0).expand(5, -1, -1))
    per_row = ((z - y) ** 2).mean(dim=2).double()  # (K, rows)
    expected = (per_row * trainer._val_weights.double()).mean(dim=1).numpy()
    np.testing.assert_allclose(trainer.validation_losses(), expected, rtol=1e-5)


def test_motion_weighting_fits_the_small_steps_better_than_uniform_weights():
    # Points that move 1 mm (contact-like: where the first feature is positive) or 30 mm (free)
    # per step, the motion's direction a fixed function of the inputs: at equal epochs the
    # weighted fit predicts the small steps more closely than the uniform one, as on lego's
    # contact steps (docs/results.md 0.15).
    rng = np.random.default_rng(0)
    n = 3000
    obs, act = rng.normal(size=(n, OBS_DIM)), rng.uniform(-1, 1, (n, N_JOINTS))
    a = rng.normal(size=(OBS_DIM + N_JOINTS, 9)) / 5
    direction = np.tanh(np.concatenate([obs, act], 1) @ a)
    steps = np.where(obs[:, 0] > 0, 0.001, 0.030)
    nxt = obs.copy()
    nxt[:, POINTS_SLICE] += steps[:, None] * direction
    buffer = TransitionBuffer(n, validation_fraction=0.2, seed=0)
    buffer.add(obs, act, nxt)
    errors = {}
    for scale in (None, 0.002):
        trainer = EnsembleTrainer(DynamicsConfig(**SMALL, motion_weight_scale_m=scale,
                                                 max_epochs_per_data=100))
        trainer.set_data(buffer)
        for _ in range(30):
            trainer.fit_one_epoch()
        v_obs, v_act, v_nxt = buffer.validation_arrays()
        small = np.linalg.norm(v_nxt[:, POINTS_SLICE] - v_obs[:, POINTS_SLICE], axis=1) < 0.005
        with torch.no_grad():
            guess = trainer.model.predict_all(v_obs, v_act).numpy()[:, :, POINTS_SLICE]
        errors[scale] = float(np.median(np.linalg.norm(guess - v_nxt[:, POINTS_SLICE], axis=2)
                                        .mean(0)[small]))
    assert errors[0.002] < 0.7 * errors[None], errors


def test_motion_weighting_needs_the_pr2_state_layout():
    with pytest.raises(ConfigError, match="motion_weight_scale_m"):
        EnsembleTrainer(DynamicsConfig(**SMALL, motion_weight_scale_m=0.002), obs_dim=11,
                        act_dim=2)
    with pytest.raises(ValidationError):
        DynamicsConfig(motion_weight_scale_m=0.0)
