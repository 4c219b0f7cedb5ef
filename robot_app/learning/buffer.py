"""A fixed-size FIFO of real transitions (obs, action, next_obs) with a stable validation split.

    buffer = TransitionBuffer(capacity=100_000)
    buffer.add(obs, actions, next_obs)          # one trajectory: (T, 23), (T, 7), (T, 23)
    train = buffer.train_arrays()               # (obs, actions, next_obs), oldest first
    held_out = buffer.validation_arrays()

Each transition is put in the held-out validation split when it is inserted, and stays there
while it lives: the split is a pure function of (seed, the transition's insertion number), so it
does not depend on how the data was cut into trajectories, and it survives a checkpoint with no
random-generator state to save. When the buffer is full the oldest transitions are dropped first,
whichever split they are in. Arrays are float32; obs in the layout of robot_app.types (rad,
rad/s, m), actions normalised to roughly [-1, 1] (see robot_app.learning).
"""

from __future__ import annotations

import numpy as np

from robot_app.errors import RobotAppError, ShapeError
from robot_app.types import N_JOINTS, OBS_DIM

Arrays = tuple[np.ndarray, np.ndarray, np.ndarray]
_STATE_VERSION = 1


class TransitionError(RobotAppError, ValueError):
    """A trajectory given to the buffer is unusable (NaN/inf values); nothing of it was kept."""


def _uniform_hash(seed: int, index: np.ndarray) -> np.ndarray:
    """SplitMix64 of (seed, index) mapped to [0, 1): a stateless, seeded coin per transition."""
    with np.errstate(over="ignore"):
        z = (index.astype(np.uint64) + np.uint64(seed % (1 << 64)) * np.uint64(0x9E3779B97F4A7C15)
             + np.uint64(0x632BE59BD9B4E019))
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


class TransitionBuffer:
    """Fixed-capacity FIFO of transitions, each assigned once to the train or validation split.

    Args:
        capacity: most transitions kept; adding more drops the oldest first.
        obs_dim, act_dim: widths of an observation (23) and an action (7).
        validation_fraction: probability, in [0, 1), that an inserted transition is held out.
        seed: picks which transitions are held out (same seed, same split).
    Raises:
        ValueError: on a non-positive capacity or dimension or a fraction outside [0, 1).
    """

    def __init__(self, capacity: int, obs_dim: int = OBS_DIM, act_dim: int = N_JOINTS,
                 validation_fraction: float = 0.1, seed: int = 0) -> None:
        if int(capacity) < 1 or int(obs_dim) < 1 or int(act_dim) < 1:
            raise ValueError(f"capacity, obs_dim and act_dim must be >= 1, got "
                             f"{capacity}, {obs_dim}, {act_dim}")
        if not 0.0 <= float(validation_fraction) < 1.0:
            raise ValueError(f"validation_fraction must be in [0, 1), got {validation_fraction}")
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        self.validation_fraction, self.seed = float(validation_fraction), int(seed)
        self._obs = np.zeros((self.capacity, self.obs_dim), np.float32)
        self._act = np.zeros((self.capacity, self.act_dim), np.float32)
        self._next = np.zeros((self.capacity, self.obs_dim), np.float32)
        self._held_out = np.zeros(self.capacity, bool)
        self._size = 0
        self._total = 0  # transitions ever added; the next one gets this insertion number

    def __len__(self) -> int:
        return self._size

    @property
    def total_added(self) -> int:
        """Transitions ever accepted, including those since dropped by the FIFO."""
        return self._total

    @property
    def n_validation(self) -> int:
        return int(self._held_out[self._order()].sum())

    def add(self, obs, actions, next_obs) -> None:
        """Append one trajectory: obs (T, obs_dim), actions (T, act_dim), next_obs (T, obs_dim).

        Raises ShapeError on wrong shapes and TransitionError if any value is NaN or inf; in
        both cases nothing of the trajectory is kept.
        """
        obs = np.asarray(obs, np.float32)
        actions = np.asarray(actions, np.float32)
        next_obs = np.asarray(next_obs, np.float32)
        t = obs.shape[0] if obs.ndim == 2 else -1
        if (obs.shape != (t, self.obs_dim) or next_obs.shape != (t, self.obs_dim)
                or actions.shape != (t, self.act_dim)):
            raise ShapeError(f"add() needs obs (T, {self.obs_dim}), actions (T, {self.act_dim})"
                             f" and next_obs (T, {self.obs_dim}) with the same T; got "
                             f"{obs.shape}, {actions.shape}, {next_obs.shape}")
        bad = ~(np.isfinite(obs).all(1) & np.isfinite(actions).all(1)
                & np.isfinite(next_obs).all(1))
        if bad.any():
            rows = np.flatnonzero(bad)
            raise TransitionError(f"{rows.size} of {t} transitions contain NaN or inf (rows "
                                  f"{rows[:10].tolist()}{' ...' if rows.size > 10 else ''}); "
                                  f"the whole trajectory was rejected: check the sensor readings "
                                  f"and the policy's actions before adding")
        held_out = self._assign(np.arange(self._total, self._total + t))
        if t > self.capacity:  # only the newest `capacity` rows can survive
            obs, actions, next_obs, held_out = (a[-self.capacity:] for a in
                                                (obs, actions, next_obs, held_out))
        slots = (self._total + (t - obs.shape[0]) + np.arange(obs.shape[0])) % self.capacity
        self._obs[slots], self._act[slots], self._next[slots] = obs, actions, next_obs
        self._held_out[slots] = held_out
        self._total += t
        self._size = min(self._size + t, self.capacity)

    def train_arrays(self) -> Arrays:
        """(obs, actions, next_obs) of the training split, oldest first (copies)."""
        return self._select(False)

    def validation_arrays(self) -> Arrays:
        """(obs, actions, next_obs) of the held-out split, oldest first (copies)."""
        return self._select(True)

    def all_arrays(self) -> Arrays:
        """(obs, actions, next_obs) of every stored transition, oldest first (copies)."""
        order = self._order()
        return self._obs[order], self._act[order], self._next[order]

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything needed to rebuild the buffer, as numpy arrays (oldest transition first)."""
        order = self._order()
        return {
            "version": np.array(_STATE_VERSION),
            "capacity": np.array(self.capacity), "seed": np.array(self.seed),
            "validation_fraction": np.array(self.validation_fraction),
            "total_added": np.array(self._total),
            "obs": self._obs[order], "actions": self._act[order],
            "next_obs": self._next[order], "held_out": self._held_out[order],
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore from state_dict(); the split of every stored transition is kept as saved.

        Raises ValueError if the saved data does not fit this buffer (dimensions, capacity).
        """
        if int(state["version"]) != _STATE_VERSION:
            raise ValueError(f"buffer state version {int(state['version'])} is not "
                             f"{_STATE_VERSION}: it was saved by another robot_app version")
        obs, act = np.asarray(state["obs"], np.float32), np.asarray(state["actions"], np.float32)
        nxt, held = np.asarray(state["next_obs"], np.float32), np.asarray(state["held_out"], bool)
        n = obs.shape[0]
        if (obs.shape[1:] != (self.obs_dim,) or nxt.shape != obs.shape
                or act.shape != (n, self.act_dim) or held.shape != (n,)):
            raise ValueError(f"saved buffer arrays {obs.shape}, {act.shape}, {nxt.shape} do not "
                             f"match obs_dim={self.obs_dim}, act_dim={self.act_dim}")
        if n > self.capacity:
            raise ValueError(f"saved buffer holds {n} transitions, more than this buffer's "
                             f"capacity {self.capacity}: build it with capacity >= {n}")
        total = int(state["total_added"])
        self.seed = int(state["seed"])
        self.validation_fraction = float(state["validation_fraction"])
        # Lay the rows out exactly as if they had been added one by one up to `total`.
        slots = (total - n + np.arange(n)) % self.capacity
        self._obs[slots], self._act[slots], self._next[slots] = obs, act, nxt
        self._held_out[slots] = held
        self._total, self._size = total, n

    # --- helpers ---------------------------------------------------------------------------------

    def _assign(self, index: np.ndarray) -> np.ndarray:
        return _uniform_hash(self.seed, index) < self.validation_fraction

    def _order(self) -> np.ndarray:
        """Storage slots of the live transitions, oldest first."""
        return (self._total - self._size + np.arange(self._size)) % self.capacity

    def _select(self, held_out: bool) -> Arrays:
        order = self._order()
        order = order[self._held_out[order] == held_out]
        return self._obs[order], self._act[order], self._next[order]
