"""Gaussian MLP policy: a tanh (or ReLU) MLP for the mean, a learned state-independent log std.

    obs (..., obs_dim) --normalise--> MLP --> mean (..., act_dim)
    a ~ N(mean, diag(exp(log_std))^2), log_std (act_dim,) clamped to [LOG_STD_MIN, LOG_STD_MAX]

A negative std marks a feature scaled logarithmically: z = (obs - mean) / |std|, then
sign(z) * log(1 + |z|) (slope 1/|std| at the mean, a few units at 100 |std|). The
"target_log" normaliser (robot_app.learning.normaliser) centres the object's points on their
targets that way, so that a millimetre near the goal is not 0.01 std of a feature whose std
came from the first, flailing trajectory. Encoded in the std's sign so that the policy's
buffers, flat vector and checkpoints keep their shape.

Actions are *normalised*: torque (N·m) = clip(a, -1, 1) * action_scale (the task's torque
limits). The policy never clips; whoever turns an action into a torque does (see
robot_app.learning). The fixed observation normaliser (per-feature mean and std) is a pair of
buffers: it travels with `state_dict` and with the flat parameter vector, so a pushed policy
carries the normalisation it was trained with.

`distribution(obs, params=...)` evaluates the policy with other parameters (a dict name ->
tensor, as `named_parameters()`) through torch.func.functional_call, keeping autograd: MB-MPO
uses it for the adapted parameters theta' = theta - lr * grad, which are functions of theta.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import Independent, Normal
from torch.func import functional_call

from robot_app.errors import ShapeError
from robot_app.types import N_JOINTS, OBS_DIM

LOG_STD_MIN = -5.0  # std >= 0.0067 of the torque limit: below that exploration has stopped
LOG_STD_MAX = 1.0  # std <= 2.7 torque limits: beyond that nearly every action is clipped
MIN_OBS_STD = 1e-3  # normaliser std floor (rad, rad/s, m): a feature that never moved stays finite
OBS_CLIP = 10.0  # normalised observations are clipped to +-10 std (out-of-distribution guard)

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}
Params = Mapping[str, Tensor]


def _layer(n_in: int, n_out: int, gain: float) -> nn.Linear:
    """A linear layer with orthogonal weights (given gain) and zero bias, as in CleanRL."""
    layer = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class GaussianMLPPolicy(nn.Module):
    """pi(a | obs) = N(mean_net(normalise(obs)), diag(exp(log_std))^2).

    obs_dim, act_dim: sizes (23 and 7 for the PR2 arm). hidden_sizes: widths of the hidden
    layers. activation: "tanh", "relu" or "elu". init_log_std: the initial log std of every
    action dimension (-0.5: std 0.61 of the torque limit). obs_normalizer: None (identity) or
    (mean, std), each (obs_dim,), see `set_obs_normalizer`.

    The output layer starts at 0.01 gain, so the initial mean is close to 0 (zero torque) for
    every observation. Raises ValueError on an unknown activation or bad sizes.
    """

    def __init__(
        self,
        obs_dim: int = OBS_DIM,
        act_dim: int = N_JOINTS,
        hidden_sizes: Sequence[int] = (64, 64),
        activation: str = "tanh",
        init_log_std: float = -0.5,
        obs_normalizer: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}: use one of {list(ACTIVATIONS)}")
        if obs_dim <= 0 or act_dim <= 0 or any(h <= 0 for h in hidden_sizes):
            raise ValueError(f"sizes must be positive, got obs_dim={obs_dim}, act_dim={act_dim}, "
                             f"hidden_sizes={tuple(hidden_sizes)}")
        if not LOG_STD_MIN <= init_log_std <= LOG_STD_MAX:
            raise ValueError(f"init_log_std must lie in [{LOG_STD_MIN}, {LOG_STD_MAX}], "
                             f"got {init_log_std}")
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.hparams = dict(obs_dim=obs_dim, act_dim=act_dim, hidden_sizes=tuple(hidden_sizes),
                            activation=activation, init_log_std=init_log_std)

        layers: list[nn.Module] = []
        sizes = (obs_dim, *hidden_sizes)
        for n_in, n_out in zip(sizes[:-1], sizes[1:]):
            layers += [_layer(n_in, n_out, math.sqrt(2.0)), ACTIVATIONS[activation]()]
        layers.append(_layer(sizes[-1], act_dim, 0.01))
        self.mean_net = nn.Sequential(*layers)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        if obs_normalizer is not None:
            self.set_obs_normalizer(*obs_normalizer)

    # --- evaluation -----------------------------------------------------------------------------

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """obs (..., obs_dim) -> mean (..., act_dim), log_std (act_dim,) (clamped)."""
        if obs.shape[-1:] != (self.obs_dim,):
            raise ShapeError(f"obs must have trailing dimension {self.obs_dim}, "
                             f"got shape {tuple(obs.shape)}")
        return self.mean_net(self.normalise(obs)), self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def normalise(self, obs: Tensor) -> Tensor:
        """The mean network's input for obs (..., obs_dim): (obs - mean) / |std|, log-scaled
        where std < 0 (the module docstring), clipped to +-OBS_CLIP."""
        obs = obs.to(self.obs_mean.dtype)
        scaled = (obs - self.obs_mean) / self.obs_std.abs()
        logarithmic = self.obs_std < 0
        if bool(logarithmic.any()):
            scaled = torch.where(logarithmic, torch.sign(scaled) * torch.log1p(scaled.abs()),
                                 scaled)
        return scaled.clamp(-OBS_CLIP, OBS_CLIP)

    def distribution(self, obs: Tensor, params: Params | None = None) -> Independent:
        """The action distribution at obs (..., obs_dim): batch shape (...), event (act_dim,).

        params: None (the module's own parameters) or a dict name -> tensor (any subset of
        `named_parameters()`), evaluated with torch.func.functional_call, so gradients flow
        into whatever those tensors are functions of. `.log_prob(a)` and `.entropy()` are (...).
        """
        if params is None:
            mean, log_std = self(obs)
        else:
            mean, log_std = functional_call(self, dict(params), (obs,))
        return Independent(Normal(mean, log_std.exp(), validate_args=False), 1,
                           validate_args=False)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False, params: Params | None = None,
            generator: torch.Generator | None = None) -> np.ndarray:
        """Normalised action(s) for obs (obs_dim,) or (N, obs_dim) -> (act_dim,) or (N, act_dim).

        No gradient; float64 numpy out; not clipped (the env clips to [-1, 1] and scales).
        deterministic: the mean instead of a sample. params: as in `distribution` (e.g. MB-MPO's
        adapted parameters for one ensemble member).
        """
        obs_t = torch.as_tensor(np.asarray(obs), dtype=self.obs_mean.dtype,
                                device=self.obs_mean.device)
        dist = self.distribution(obs_t, params)
        if deterministic:
            action = dist.mean
        else:
            noise = torch.randn(dist.mean.shape, generator=generator, dtype=dist.mean.dtype,
                                device=dist.mean.device)
            action = dist.mean + dist.stddev * noise
        return action.cpu().numpy().astype(np.float64)

    # --- state ------------------------------------------------------------------------------------

    def set_obs_normalizer(self, mean: np.ndarray | Tensor, std: np.ndarray | Tensor) -> None:
        """Fix the observation normalisation: obs -> (obs - mean) / std, each (obs_dim,).

        A negative std scales its feature logarithmically (the module docstring). |std| values
        below MIN_OBS_STD are raised to it, keeping the sign. Raises ShapeError on a wrong shape
        and ValueError on non-finite values.
        """
        mean_t = torch.as_tensor(np.asarray(mean, dtype=np.float64))
        std_t = torch.as_tensor(np.asarray(std, dtype=np.float64))
        for name, value in (("mean", mean_t), ("std", std_t)):
            if tuple(value.shape) != (self.obs_dim,):
                raise ShapeError(f"obs normaliser {name} must have shape ({self.obs_dim},), "
                                 f"got {tuple(value.shape)}")
            if not torch.isfinite(value).all():
                raise ValueError(f"obs normaliser {name} must be finite, got {value.tolist()}")
        sign = torch.where(std_t < 0, -1.0, 1.0).to(std_t.dtype)
        with torch.no_grad():
            self.obs_mean.copy_(mean_t)
            self.obs_std.copy_(sign * std_t.abs().clamp_min(MIN_OBS_STD))

    def _flat_state(self) -> list[Tensor]:
        # Trainable parameters first (in named_parameters order), then the normaliser.
        return [*self.parameters(), self.obs_mean, self.obs_std]

    @property
    def num_flat_params(self) -> int:
        """Length of `get_flat_params()`: all parameters plus 2 * obs_dim normaliser values."""
        return sum(t.numel() for t in self._flat_state())

    def get_flat_params(self) -> np.ndarray:
        """Every parameter, then the normaliser mean and std, as one float64 vector."""
        flat = torch.cat([t.detach().reshape(-1) for t in self._flat_state()])
        return flat.cpu().double().numpy()

    def flat_params_with(self, params: Params) -> np.ndarray:
        """`get_flat_params()` with the trainable parameters taken from `params` (e.g. MB-MPO's
        adapted parameters of one member) and this policy's normaliser."""
        missing = [name for name, _ in self.named_parameters() if name not in params]
        if missing:
            raise ShapeError(f"params lack {missing}; give every trainable parameter")
        parts = [torch.as_tensor(params[name]).detach().reshape(-1)
                 for name, _ in self.named_parameters()] + [self.obs_mean, self.obs_std]
        return torch.cat([t.reshape(-1).double() for t in parts]).cpu().numpy()

    def set_flat_params(self, flat: np.ndarray) -> None:
        """Inverse of `get_flat_params`. Raises ShapeError on a wrong length, ValueError on NaN."""
        flat = np.asarray(flat, dtype=np.float64)
        if flat.shape != (self.num_flat_params,):
            raise ShapeError(f"flat parameters must have shape ({self.num_flat_params},) for "
                             f"this policy {self.hparams}, got {flat.shape}")
        if not np.isfinite(flat).all():
            raise ValueError("flat parameters contain NaN or inf; refusing to load them")
        offset = 0
        with torch.no_grad():
            for tensor in self._flat_state():
                chunk = flat[offset:offset + tensor.numel()].reshape(tensor.shape)
                tensor.copy_(torch.as_tensor(chunk, dtype=tensor.dtype))
                offset += tensor.numel()
