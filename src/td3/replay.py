"""The replay memory (step 1): a fixed-capacity ring buffer of transitions, on the host.

Sampling is uniform over the stored transitions (step 4) through the caller's seeded numpy
Generator. ``arrays()`` and ``ReplayBuffer.from_arrays`` give and take plain numpy arrays, so the
checkpoint module can store the buffer without pickle.
"""

from __future__ import annotations

import numpy as np

from td3.update import Batch

_FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


class ReplayBuffer:
    """Ring buffer of (s, a, r, s', terminated); the oldest transition is overwritten when full."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros((capacity,), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.terminated = np.zeros((capacity,), np.float32)
        self.pos = 0  # where the next transition goes
        self.size = 0  # transitions stored

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
    ) -> None:
        i = self.pos
        self.obs[i] = obs
        self.action[i] = action
        self.reward[i] = reward
        self.next_obs[i] = next_obs
        self.terminated[i] = float(terminated)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int) -> Batch:
        """Step 4: a mini-batch drawn uniformly, with replacement, from what is stored."""
        idx = rng.integers(0, self.size, size=batch_size)
        return Batch(*(getattr(self, name)[idx] for name in _FIELDS))

    def arrays(self) -> dict[str, np.ndarray]:
        """The stored part of every array, plus the write position, for saving."""
        out = {name: getattr(self, name)[: self.size] for name in _FIELDS}
        out["pos"] = np.asarray(self.pos, np.int64)
        out["capacity"] = np.asarray(self.capacity, np.int64)
        return out

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray]) -> ReplayBuffer:
        """Rebuild a buffer from ``arrays()``'s output; raises ValueError on inconsistent shapes."""
        capacity = int(data["capacity"])
        obs, action = data["obs"], data["action"]
        size = obs.shape[0]
        if obs.ndim != 2 or action.ndim != 2 or size > capacity:
            raise ValueError("replay arrays have inconsistent shapes")
        for name in _FIELDS:
            if data[name].shape[0] != size:
                raise ValueError(f"replay array {name!r} holds {data[name].shape[0]} rows, not {size}")
        buf = cls(capacity, obs.shape[1], action.shape[1])
        for name in _FIELDS:
            getattr(buf, name)[:size] = data[name]
        buf.size = size
        buf.pos = int(data["pos"])
        if not 0 <= buf.pos < capacity:
            raise ValueError(f"replay write position {buf.pos} outside [0, {capacity})")
        return buf
