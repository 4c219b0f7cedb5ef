"""Learned dynamics: an ensemble of K MLPs and its trainer with per-member early stopping.

    trainer = EnsembleTrainer(DynamicsConfig())
    trainer.set_data(buffer)                      # a TransitionBuffer; refits the normalisers
    while not trainer.all_stopped:
        losses = trainer.fit_one_epoch()          # (K,) validation MSE, normalised delta space
    next_obs = trainer.model.predict(obs, actions, members)       # (M, 23), torch

Each member maps the normalised (obs, action) (..., 23 + 7) to the normalised state delta
(next_obs - obs) (..., 23); next_obs = obs + delta. All K members run in one batched pass:
layer weights are (K, in, out) tensors applied with torch.baddbmm, never a loop over members.
Early stopping follows the seed paper: per member, an exponential moving average of its
validation loss; a member stops when the average rises after an epoch, and stays frozen until
new data arrives (`notify_new_data`).

Default hidden sizes (200, 200, 200), not the seed paper's (500, 500, 500). Measured on PR2 reach
data (22k random-torque transitions, benchmarks/bench_dynamics.py, this 2-core CPU, float32): an
epoch costs 4.0x less (0.62 s vs 2.47 s) and an imagined step 3.5x less (390k vs 111k steps/s).
Per epoch the big net learns more (validation MSE 0.126 vs 0.186 after 8 epochs), but per
wall-second the small one leads: in the time of 8 big epochs it runs 32 and reaches 0.111 (12 %
lower). The big net's lower floor pays only after ~15 big epochs (~37 s) on one data set (then
by a few %: 0.076 vs 0.079 at 25 vs 100 epochs; with bf16, epochs ~3.2x apart, after ~10 big
epochs, ~13 s). New data arrive with every 3 s episode, so the small net is the default; use
the big one with bf16 + compile for long fits on a fixed data set, on a CPU with native bf16
(AVX512_BF16 or AMX; robot_app.cpu): elsewhere bf16 is emulated, far slower than float32, and
DynamicsConfig refuses it.
"""

from __future__ import annotations

import copy
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import Field, model_validator
from torch import nn

from robot_app import cpu
from robot_app.config import FrozenModel, PositiveFloat
from robot_app.errors import ConfigError, RobotAppError, ShapeError
from robot_app.learning.buffer import TransitionBuffer
from robot_app.learning.joint_points import points_from_angles
from robot_app.types import N_JOINTS, N_POINTS, OBS_DIM, POINTS_SLICE, Q_SLICE


class DynamicsError(RobotAppError, RuntimeError):
    """The trainer was used before it had data, or was given data it cannot learn from."""


class Normalizer(nn.Module):
    """Per-feature (x - mean) / std with std floored at `min_std`; works on any leading dims.

    Before `fit` it is the identity (mean 0, std 1). mean and std are buffers, so they move
    with `.to(device)` and are saved in `state_dict()`.
    """

    def __init__(self, dim: int, min_std: float = 1e-6) -> None:
        super().__init__()
        self.min_std = float(min_std)
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, data) -> None:
        """Set mean and std from data (N, dim), computed in float64."""
        data = torch.as_tensor(data, dtype=torch.float64)
        if data.ndim != 2 or data.shape[1] != self.mean.numel() or data.shape[0] < 1:
            raise ShapeError(f"Normalizer.fit needs (N >= 1, {self.mean.numel()}), got "
                             f"{tuple(data.shape)}")
        self.mean.copy_(data.mean(0))
        self.std.copy_(data.std(0, correction=0).clamp_min(self.min_std))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.std + self.mean


PositiveInt = Annotated[int, Field(ge=1)]


class DynamicsConfig(FrozenModel):
    """Ensemble and training settings (validated, frozen).

    hidden_sizes: widths of the hidden layers of every member (see the module docstring for why
    (200, 200, 200) and not (500, 500, 500)). learning_rate, weight_decay: Adam's (L2 on all
    weights and biases). batch_size: transitions per member per step. ema_weight: w of the
    early-stopping average, ema <- w * ema + (1 - w) * loss. max_epochs_per_data: a cap; after
    this many epochs without new data every member counts as stopped. bootstrap: each member
    draws its epoch with replacement instead of a plain shuffle of the training split. bf16:
    bfloat16 autocast for the matmuls of training and prediction (float32 master weights,
    float32 loss); refused on a CPU without native bf16 (robot_app.cpu), where it would be
    emulated and far slower than float32. device: "auto" picks CUDA when present. compile:
    torch.compile the training step (tens of seconds the first time). seed: weights and
    shuffles.

    motion_weight_scale_m (m, None: every transition weighs the same): weight each transition's
    squared error, in training and in the early-stopping validation loss, by 1 / (|dp|^2 + m0^2)
    with dp the 9-vector motion of the three object points over the step (m, base frame) and
    m0 this scale; the weights of each split are rescaled to mean 1. On the insertion tasks a
    step in contact moves the points about 1 mm and one out of it 25-40 mm, and with uniform
    weights a fresh ensemble predicts the contact steps worse than "no motion" (held-out error
    1.11-1.26x the motion on three lego runs); with m0 = 2 mm, 0.74-0.78x, for 30-100 % more
    error out of contact, and lego learned no better with it (docs/results.md 0.15). Needs the
    PR2 state layout (robot_app.types).

    points_from_joints: the members predict only the 14 joint features (angles, velocities) and
    the 9 point coordinates of the next state are the forward kinematics of its predicted angles
    (robot_app.learning.joint_points, the arm's Pinocchio model), as they are on the arm; the
    loss covers the 14 joint features only. Needs the PR2 state layout and the task's kinematics
    (EnsembleTrainer's `kinematics`). The task file's model_points picks it; lego stacking's
    says "joints": its seeds 0-9 then passed 7 of 10 at a median of 232 s of robot time and
    delivered 92-98 % on every pass, against 5 of 10 above 590 s with the points learned
    (docs/results.md 0.16). Reach's says so too (0.17: seeds 0-9 passed at a median of 99 s,
    against 200 s); shape matching keeps the points learned (0.17: 3 of 10 passed, against 5).
    """

    ensemble_size: PositiveInt = 5
    hidden_sizes: tuple[PositiveInt, ...] = Field(default=(200, 200, 200), min_length=1)
    activation: Literal["relu", "swish"] = "relu"
    learning_rate: PositiveFloat = 1e-3
    weight_decay: Annotated[float, Field(ge=0.0)] = 0.0
    batch_size: PositiveInt = 256
    ema_weight: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.99
    max_epochs_per_data: PositiveInt = 50
    bootstrap: bool = False
    bf16: bool = False
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    compile: bool = False
    seed: int = 0
    motion_weight_scale_m: PositiveFloat | None = None
    points_from_joints: bool = False

    @model_validator(mode="after")
    def _bf16_only_where_native(self):
        # Emulated bf16 (no AVX512_BF16 / AMX) runs matmuls hundreds of times slower than
        # float32: a learner asked for it would crawl, so refuse it when the config is read.
        on_cpu = self.device == "cpu" or (self.device == "auto" and not torch.cuda.is_available())
        problem = cpu.bf16_refusal() if self.bf16 and on_cpu else None
        if problem:
            raise ValueError(f"bf16 = true: {problem}; leave bf16 = false (float32), the default")
        return self


class DynamicsEnsemble(nn.Module):
    """K MLPs in one batched pass, with their input and output normalisers.

    Parameters: weights[i] (K, in_i, out_i), biases[i] (K, 1, out_i). input_normalizer covers
    the concatenated (obs, action) (obs_dim + act_dim); delta_normalizer the delta (obs_dim).
    obs in robot_app.types' layout (rad, rad/s, m), actions normalised (see robot_app.learning);
    predictions are float32 on the model's device. `bf16` (set by the trainer from the config)
    runs predict's matmuls in bfloat16.

    points_from_joints (DynamicsConfig's): the members output the delta of the 14 joint
    features only (delta_normalizer (14,)), and the next points are the forward kinematics of
    the next angles, through the chain in the buffers fk_placements (7, 4, 4), fk_axes (7, 3)
    and fk_points (3, 3) (ArmKinematics.serial_chain; set_kinematics, or import_params and
    load_state_dict, which carry them). Until they are set, predict raises DynamicsError.
    """

    def __init__(self, ensemble_size: int = 5, hidden_sizes=(200, 200, 200),
                 activation: str = "relu", obs_dim: int = OBS_DIM, act_dim: int = N_JOINTS,
                 generator: torch.Generator | None = None,
                 points_from_joints: bool = False) -> None:
        super().__init__()
        if points_from_joints and obs_dim != OBS_DIM:
            raise ConfigError(f"points_from_joints takes the PR2 state's points from its joints; "
                              f"this model's state has {obs_dim} features, not {OBS_DIM}: leave "
                              f"points_from_joints unset")
        self.ensemble_size, self.obs_dim, self.act_dim = ensemble_size, obs_dim, act_dim
        self.points_from_joints = bool(points_from_joints)
        # what the members output: the whole state's delta, or the joints' only
        self.out_dim = 2 * N_JOINTS if points_from_joints else obs_dim
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.activation = {"relu": nn.ReLU(), "swish": nn.SiLU()}[activation]
        self.bf16 = False
        sizes = (obs_dim + act_dim, *self.hidden_sizes, self.out_dim)
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        def uniform(*shape: int, bound: float) -> nn.Parameter:
            return nn.Parameter((torch.rand(*shape, generator=generator) * 2 - 1) * bound)

        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):  # nn.Linear's init, for each member
            self.weights.append(uniform(ensemble_size, fan_in, fan_out, bound=fan_in ** -0.5))
            self.biases.append(uniform(ensemble_size, 1, fan_out, bound=fan_in ** -0.5))
        self.input_normalizer = Normalizer(obs_dim + act_dim)
        self.delta_normalizer = Normalizer(self.out_dim)
        if points_from_joints:  # zeros until set: predict refuses an unset chain
            self.register_buffer("fk_placements", torch.zeros(N_JOINTS, 4, 4))
            self.register_buffer("fk_axes", torch.zeros(N_JOINTS, 3))
            self.register_buffer("fk_points", torch.zeros(N_POINTS, 3))

    def set_kinematics(self, placements, axes, points) -> None:
        """The arm's chain for points_from_joints (ArmKinematics.serial_chain's arrays)."""
        if not self.points_from_joints:
            raise DynamicsError("set_kinematics on a model that predicts its points itself: "
                                "build it with points_from_joints=True")
        for buffer, value in ((self.fk_placements, placements), (self.fk_axes, axes),
                              (self.fk_points, points)):
            value = torch.as_tensor(np.asarray(value), dtype=buffer.dtype)
            if value.shape != buffer.shape:
                raise ShapeError(f"kinematic chain array of shape {tuple(value.shape)}, this "
                                 f"model needs {tuple(buffer.shape)}")
            buffer.copy_(value)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (K, B, obs_dim + act_dim) normalised inputs -> (K, B, out_dim) normalised deltas."""
        width = self.weights[0].shape[1]
        if x.ndim != 3 or x.shape[0] != self.ensemble_size or x.shape[2] != width:
            raise ShapeError(f"forward needs (K={self.ensemble_size}, B, {width}), got "
                             f"{tuple(x.shape)}")
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(bias, x, weight)
            if i < last:
                x = self.activation(x)
        return x

    def predict_all(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Every member on every row: obs (M, obs_dim), actions (M, act_dim) -> (K, M, obs_dim).

        Differentiable with respect to obs and actions; needs no grad (use under no_grad too).
        """
        obs, x = self._inputs(obs, actions)
        z = self._run(x.unsqueeze(0).expand(self.ensemble_size, -1, -1))
        return self._next_obs(obs, z)

    def predict(self, obs: torch.Tensor, actions: torch.Tensor,
                members: torch.Tensor) -> torch.Tensor:
        """Row i on member members[i]: obs (M, obs_dim), actions (M, act_dim), members (M,) long
        in [0, K) -> next_obs (M, obs_dim).

        Rows are packed by member into a (K, L, in) block, L the largest group, and run as one
        batched pass (no per-row copy of weights). Balanced members waste nothing on padding.
        """
        obs, x = self._inputs(obs, actions)
        members = torch.as_tensor(members, device=x.device)
        if members.shape != (x.shape[0],) or members.dtype != torch.long:
            raise ShapeError(f"members must be a long tensor of shape ({x.shape[0]},), got "
                             f"{members.dtype} {tuple(members.shape)}")
        counts = torch.bincount(members, minlength=self.ensemble_size)  # raises on negatives
        if counts.numel() > self.ensemble_size:
            raise ShapeError(f"members must lie in [0, {self.ensemble_size}), got "
                             f"{int(members.max())}")
        one_hot = nn.functional.one_hot(members, self.ensemble_size)
        slot = one_hot.cumsum(0).gather(1, members[:, None]).squeeze(1) - 1  # rank within group
        packed = x.new_zeros(self.ensemble_size, int(counts.max()), x.shape[1])
        packed = packed.index_put((members, slot), x)
        z = self._run(packed)[members, slot]
        return self._next_obs(obs, z)

    def frozen_copy(self) -> DynamicsEnsemble:
        """A deep copy in eval mode with every parameter's requires_grad off (for the policy's
        imagined rollouts: gradients reach obs and actions, never the model)."""
        twin = copy.deepcopy(self).eval()
        twin.requires_grad_(False)
        return twin

    def export_params(self) -> dict[str, np.ndarray]:
        """Weights, biases and normaliser statistics as flat numpy arrays (for a param server)."""
        return {name: t.detach().cpu().numpy().copy() for name, t in self.state_dict().items()}

    def import_params(self, params: dict[str, np.ndarray]) -> None:
        """Load export_params() output; raises ShapeError on a missing, extra or mis-shaped key."""
        own = self.state_dict()
        if set(params) != set(own):
            chain = any(key.startswith("fk_") for key in set(params) ^ set(own))
            why = ("; the fk_* keys are the chain of a model built with points_from_joints: "
                   "build both with the same DynamicsConfig") if chain else ""
            raise ShapeError(f"params keys differ: missing {sorted(set(own) - set(params))}, "
                             f"unexpected {sorted(set(params) - set(own))}{why}")
        for name, tensor in own.items():
            if tuple(np.shape(params[name])) != tuple(tensor.shape):
                raise ShapeError(f"param {name} has shape {np.shape(params[name])}, this model "
                                 f"needs {tuple(tensor.shape)} (another hidden_sizes or "
                                 f"points_from_joints?)")
        self.load_state_dict({n: torch.as_tensor(np.asarray(v)) for n, v in params.items()})

    def _next_obs(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """obs (M, obs_dim) and normalised deltas z (..., M, out_dim) -> next_obs (..., M,
        obs_dim): obs + delta, or (points_from_joints) the joints' and their points."""
        delta = self.delta_normalizer.denormalize(z)
        if not self.points_from_joints:
            return obs + delta
        if not bool(self.fk_axes.any()):
            raise DynamicsError("this model takes its points from the joints but has no "
                                "kinematic chain: set_kinematics(*ArmKinematics.serial_chain()) "
                                "or import a trained model's params")
        joints = obs[:, :self.out_dim] + delta
        flat = joints.reshape(-1, self.out_dim)
        points = points_from_angles(flat[:, Q_SLICE], self.fk_placements, self.fk_axes,
                                    self.fk_points).reshape(*joints.shape[:-1], 3 * N_POINTS)
        return torch.cat([joints, points], dim=-1)

    def _inputs(self, obs, actions) -> tuple[torch.Tensor, torch.Tensor]:
        dtype, device = self.weights[0].dtype, self.weights[0].device
        obs = torch.as_tensor(obs, dtype=dtype, device=device)
        actions = torch.as_tensor(actions, dtype=dtype, device=device)
        if (obs.ndim != 2 or obs.shape[1] != self.obs_dim
                or actions.shape != (obs.shape[0], self.act_dim)):
            raise ShapeError(f"predict needs obs (M, {self.obs_dim}) and actions (M, "
                             f"{self.act_dim}), got {tuple(obs.shape)}, {tuple(actions.shape)}")
        return obs, self.input_normalizer.normalize(torch.cat([obs, actions], dim=1))

    def _run(self, x: torch.Tensor) -> torch.Tensor:
        """forward at predict's precision, float32 out. In bf16 on a frozen model (no param
        requires grad: frozen_copy), reuse one bfloat16 copy of the weights (autocast recasts
        ~2.6M weights per call at (500, 500, 500), a third of an imagined step); same numbers
        as autocast. Trainable models always take autocast: fused Adam updates weights without
        bumping their version counter, so a cache keyed on it could go stale."""
        if not self.bf16:
            return self(x)
        if any(p.requires_grad for p in self.parameters()):
            with torch.autocast(x.device.type, dtype=torch.bfloat16):
                return self(x).float()
        key = tuple((p.data_ptr(), p._version) for p in self.parameters())
        if getattr(self, "_bf16_cache", (None,))[0] != key:  # weights changed since cached
            self._bf16_cache = (key, [(w.detach().bfloat16(), b.detach().bfloat16())
                                      for w, b in zip(self.weights, self.biases)])
        h, last = x.to(torch.bfloat16), len(self.weights) - 1
        for i, (weight, bias) in enumerate(self._bf16_cache[1]):
            h = torch.baddbmm(bias, h, weight)
            h = self.activation(h) if i < last else h
        return h.float()


def _resolve_device(name: str) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("dynamics.device = 'cuda' but torch sees no CUDA GPU: use 'cpu' or "
                          "'auto', or install a CUDA build of torch")
    return torch.device(name)


class EnsembleTrainer:
    """Owns a DynamicsEnsemble (with its normalisers) and its Adam; trains it epoch by epoch.

    `model` is the ensemble; `epochs` counts the epochs run; `ema` (K,) and `stopped` (K,) are
    the early-stopping state; `last_losses` (K,) the latest validation MSE per member.
    """

    def __init__(self, config: DynamicsConfig | None = None, obs_dim: int = OBS_DIM,
                 act_dim: int = N_JOINTS, kinematics=None) -> None:
        """kinematics: the task's robot_app.kinematics.ArmKinematics, for points_from_joints
        (without it, only a saved state's chain: load_state_dict or import_params)."""
        self.config = config = config or DynamicsConfig()
        self.device = _resolve_device(config.device)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.model = DynamicsEnsemble(config.ensemble_size, config.hidden_sizes,
                                      config.activation, obs_dim, act_dim, self.generator,
                                      config.points_from_joints).to(self.device)
        if kinematics is not None and config.points_from_joints:
            self.model.set_kinematics(*kinematics.serial_chain())
        self.model.bf16 = config.bf16
        params = list(self.model.parameters())
        try:  # one fused kernel for the whole update: Adam is memory-bound at these sizes
            self.optimizer = torch.optim.Adam(params, config.learning_rate,
                                              weight_decay=config.weight_decay, fused=True)
        except (RuntimeError, ValueError):
            self.optimizer = torch.optim.Adam(params, config.learning_rate,
                                              weight_decay=config.weight_decay)
        if config.motion_weight_scale_m is not None and obs_dim != OBS_DIM:
            raise ConfigError(f"motion_weight_scale_m weighs transitions by the motion of the PR2 "
                              f"state's object points; this model's state has {obs_dim} "
                              f"features, not {OBS_DIM}: leave motion_weight_scale_m unset")
        self._loss = torch.compile(self._batch_loss) if config.compile else self._batch_loss
        k = config.ensemble_size
        self.ema = np.full(k, np.nan)
        self.stopped = np.zeros(k, bool)
        self.last_losses = np.full(k, np.nan)
        self.epochs = 0
        self._epochs_on_data = 0
        self._train: tuple[torch.Tensor, torch.Tensor] | None = None
        self._val: tuple[torch.Tensor, torch.Tensor] | None = None
        # per-transition loss weights (N,), mean 1, of each split; None: uniform
        self._train_weights: torch.Tensor | None = None
        self._val_weights: torch.Tensor | None = None

    @property
    def all_stopped(self) -> bool:
        return bool(self.stopped.all())

    def set_data(self, buffer: TransitionBuffer) -> None:
        """Take the buffer's splits, refit the normalisers on the training split, reset the
        early-stopping averages and resume every member.

        Raises DynamicsError when the training or the validation split is empty.
        """
        train, val = buffer.train_arrays(), buffer.validation_arrays()
        if len(train[0]) == 0 or len(val[0]) == 0:
            raise DynamicsError(f"the buffer has {len(train[0])} training and {len(val[0])} "
                                f"validation transitions; both must be non-empty: add more data "
                                f"or raise validation_fraction")
        if self.model.points_from_joints and not bool(self.model.fk_axes.any()):
            raise DynamicsError("points_from_joints needs the arm's kinematic chain: build the "
                                "trainer with kinematics=ArmKinematics.from_task(task)")
        obs, act, nxt = (torch.as_tensor(a, device=self.device) for a in train)
        self.model.input_normalizer.fit(torch.cat([obs, act], 1))
        self.model.delta_normalizer.fit((nxt - obs)[:, :self.model.out_dim])
        self._train = self._normalised(obs, act, nxt)
        self._val = self._normalised(*(torch.as_tensor(a, device=self.device) for a in val))
        self._train_weights, self._val_weights = self._weights(train), self._weights(val)
        self.ema[:] = np.nan
        self.stopped[:] = False
        self._epochs_on_data = 0

    notify_new_data = set_data  # the same: new data refits, resets the EMAs, resumes members

    def fit_one_epoch(self) -> np.ndarray:
        """One pass of each active member over its own shuffle (or bootstrap) of the training
        split; returns the (K,) validation MSE (normalised delta space, float64).

        Stopped members are not updated (their loss is masked and their weights and Adam
        moments restored after the epoch). When all are stopped nothing is trained.
        """
        if self._train is None:
            raise DynamicsError("fit_one_epoch before set_data: give the trainer a buffer first")
        if self.all_stopped:
            return self.last_losses.copy()
        frozen = self._snapshot_stopped()
        mask = torch.as_tensor(~self.stopped, dtype=torch.float32, device=self.device)
        x_all, y_all = self._train
        self.model.train()
        weights = self._train_weights
        for rows in self._epoch_rows(x_all.shape[0]):
            self.optimizer.zero_grad(set_to_none=True)
            row_weights = None if weights is None else weights[rows]
            self._loss(x_all[rows], y_all[rows], mask, row_weights).backward()
            self.optimizer.step()
        self._restore_stopped(frozen)
        losses = self.validation_losses()
        self._update_early_stopping(losses)
        self.epochs += 1
        self._epochs_on_data += 1
        if self._epochs_on_data >= self.config.max_epochs_per_data:
            self.stopped[:] = True
        return losses

    @torch.no_grad()
    def validation_losses(self, chunk: int = 8192) -> np.ndarray:
        """(K,) MSE of each member on the validation split, normalised delta space, computed at
        the precision predict uses (bf16 autocast when configured); weighted as in training
        when motion_weight_scale_m is set."""
        x_val, y_val = self._val
        weights = self._val_weights
        self.model.eval()
        total = torch.zeros(self.config.ensemble_size, dtype=torch.float64, device=self.device)
        for start in range(0, x_val.shape[0], chunk):
            x, y = x_val[start:start + chunk], y_val[start:start + chunk]
            z = self.model._run(x.unsqueeze(0).expand(self.config.ensemble_size, -1, -1))
            squared = ((z - y) ** 2).sum(dim=2, dtype=torch.float64)  # (K, rows)
            if weights is not None:
                squared = squared * weights[start:start + chunk].double()
            total += squared.sum(dim=1)
        losses = (total / y_val.numel()).cpu().numpy()
        if not np.isfinite(losses).all():
            raise DynamicsError(f"validation loss is not finite for members "
                                f"{np.flatnonzero(~np.isfinite(losses)).tolist()}: training "
                                f"diverged; lower learning_rate or check the data")
        self.last_losses = losses
        return losses.copy()

    def state_dict(self) -> dict:
        """Model (with normalisers), Adam, early-stopping state, counters and the RNG; tensors
        and plain values only, so torch.load's default weights_only=True reads it back."""
        return {"config": self.config.model_dump(), "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(), "ema": torch.tensor(self.ema),
                "stopped": torch.tensor(self.stopped),
                "last_losses": torch.tensor(self.last_losses), "epochs": self.epochs,
                "epochs_on_data": self._epochs_on_data, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        """Restore state_dict(); training data is not saved: call set_data before training."""
        saved = DynamicsConfig(**state["config"])
        shape = ("ensemble_size", "hidden_sizes", "points_from_joints")  # what the weights fit

        def sizes(config: DynamicsConfig) -> str:
            return ", ".join(f"{name}={getattr(config, name)}" for name in shape)

        if sizes(saved) != sizes(self.config):
            raise ConfigError(f"checkpoint has {sizes(saved)}; this trainer has "
                              f"{sizes(self.config)}: build it with the saved config")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.ema, self.stopped = state["ema"].numpy().copy(), state["stopped"].numpy().copy()
        self.last_losses = state["last_losses"].numpy().copy()
        self.epochs, self._epochs_on_data = state["epochs"], state["epochs_on_data"]
        self.generator.set_state(state["generator"])

    def export_params(self) -> dict[str, np.ndarray]:
        return self.model.export_params()

    def import_params(self, params: dict[str, np.ndarray]) -> None:
        self.model.import_params(params)

    # --- helpers ---------------------------------------------------------------------------------

    def _normalised(self, obs, act, nxt) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.model.input_normalizer.normalize(torch.cat([obs, act], 1))
        delta = (nxt - obs)[:, :self.model.out_dim]  # points_from_joints: the joints' only
        return x.contiguous(), self.model.delta_normalizer.normalize(delta).contiguous()

    def _weights(self, arrays) -> torch.Tensor | None:
        """The split's loss weights (N,), mean 1 (DynamicsConfig.motion_weight_scale_m), or None
        for uniform weights."""
        scale = self.config.motion_weight_scale_m
        if scale is None:
            return None
        obs, _, nxt = arrays
        motion = np.linalg.norm(nxt[:, POINTS_SLICE] - obs[:, POINTS_SLICE], axis=1)  # m
        weights = 1.0 / (motion ** 2 + scale ** 2)
        return torch.as_tensor(weights / weights.mean(), dtype=torch.float32, device=self.device)

    def _batch_loss(self, x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor,
                    weights: torch.Tensor | None = None) -> torch.Tensor:
        """Sum over members of mask_k * MSE_k (each row's squared error times its weight when
        weights (K, B) are given); members share no weights, so each one's gradient comes from
        its own term only. x (K, B, in), y (K, B, out), mask (K,)."""
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.config.bf16):
            z = self.model(x)
        squared = ((z.float() - y) ** 2).mean(dim=2)  # (K, B)
        if weights is not None:
            squared = squared * weights
        return (squared.mean(dim=1) * mask).sum()

    def _epoch_rows(self, n: int):
        """Per step, the (K, B) training rows of every member: each member its own permutation
        (or bootstrap draw), padded by wrapping so that every step has the same B (one compiled
        shape) and every row is seen at least once per epoch."""
        k, batch = self.config.ensemble_size, min(self.config.batch_size, n)
        if self.config.bootstrap:
            order = torch.randint(n, (k, n), generator=self.generator)
        else:
            order = torch.argsort(torch.rand(k, n, generator=self.generator), dim=1)
        steps = -(-n // batch)
        order = torch.cat([order, order[:, :steps * batch - n]], 1).to(self.device)
        for step in range(steps):
            yield order[:, step * batch:(step + 1) * batch]

    def _snapshot_stopped(self):
        if not self.stopped.any():
            return None
        which = torch.as_tensor(self.stopped, device=self.device)
        saved = []
        for p in self.model.parameters():
            moments = {key: v[which].clone() for key, v in self.optimizer.state.get(p, {}).items()
                       if torch.is_tensor(v) and v.shape == p.shape}
            saved.append((p, p.detach()[which].clone(), moments))
        return which, saved

    @torch.no_grad()
    def _restore_stopped(self, frozen) -> None:
        if frozen is None:
            return
        which, saved = frozen
        for p, value, moments in saved:
            p[which] = value
            for key, v in self.optimizer.state.get(p, {}).items():
                if torch.is_tensor(v) and v.shape == p.shape:
                    v[which] = moments[key] if key in moments else 0.0

    def _update_early_stopping(self, losses: np.ndarray) -> None:
        w = self.config.ema_weight
        for k in np.flatnonzero(~self.stopped):
            if np.isnan(self.ema[k]):
                self.ema[k] = losses[k]
                continue
            average = w * self.ema[k] + (1.0 - w) * losses[k]
            if average > self.ema[k]:  # the smoothed validation loss went up: stop member k
                self.stopped[k] = True
            self.ema[k] = average
