"""Small hand-made environments for tests: odd spaces, asymmetric bounds, NaN observations."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class RecordingEnv(gym.Env):
    """A 2-D point pushed by a 2-D action with asymmetric bounds; records every action it receives."""

    def __init__(
        self,
        low=(-1.0, 0.0),
        high=(3.0, 0.5),
        nan_at: int | None = None,
        horizon: int = 20,
        inf_reward_at=None,
    ):
        self.action_space = gym.spaces.Box(np.asarray(low, np.float32), np.asarray(high, np.float32))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.received: list[np.ndarray] = []
        self.seen: list[np.ndarray] = []  # the observation each action was taken at
        self.nan_at, self.horizon, self.t, self.total = nan_at, horizon, 0, 0
        self.inf_reward_at = inf_reward_at
        self.pos = np.zeros(2, np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.pos = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.pos.copy(), {}

    def step(self, action):
        self.received.append(np.asarray(action, np.float64).copy())
        self.seen.append(self.pos.copy())
        self.t += 1
        self.total += 1
        self.pos = (self.pos + 0.1 * np.asarray(action, np.float32)).astype(np.float32)
        obs = self.pos.copy()
        if self.nan_at is not None and self.total >= self.nan_at:
            obs[0] = np.nan
        reward = np.inf if self.inf_reward_at is not None and self.total >= self.inf_reward_at else 0.0
        return obs, float(reward - np.sum(self.pos**2)), False, self.t >= self.horizon, {}


class SpaceEnv(gym.Env):
    """An env with whatever spaces the test gives it."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}
