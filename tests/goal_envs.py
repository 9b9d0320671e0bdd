"""A tiny goal env for the HER tests: a point in the plane that must reach a goal, sparse reward.

Gymnasium-Robotics' convention in miniature: a Dict observation (``observation``, ``achieved_goal``,
``desired_goal``), a vectorized ``compute_reward(achieved_goal, desired_goal, info)``, ``info["is_success"]``,
episodes that end by their time limit only. The point starts at the origin and moves by ``0.1 * action``
a step (clipped to the unit square); the goal lies 0.5 to 0.9 from the origin in a uniform direction;
reward -1 until the point is within 0.05 of the goal, then 0. A random walk of 20 steps (about 0.26 from
the origin in each coordinate) almost never gets there: plain TD3 sees next to no reward, while HER's
relabeled goals teach it to steer.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

THRESHOLD = 0.05
LIMIT = 20


class PointGoal(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self) -> None:
        box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict(
            {"observation": box, "achieved_goal": box, "desired_goal": box}
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.pos = np.zeros(2, np.float32)
        self.goal = np.zeros(2, np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": self.pos.copy(),
            "achieved_goal": self.pos.copy(),
            "desired_goal": self.goal.copy(),
        }

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> np.ndarray:
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance >= THRESHOLD).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.pos = np.zeros(2, np.float32)
        radius, angle = self.np_random.uniform(0.5, 0.9), self.np_random.uniform(0.0, 2 * np.pi)
        self.goal = (radius * np.array([np.cos(angle), np.sin(angle)])).astype(np.float32)
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self.pos = np.clip(self.pos + 0.1 * np.asarray(action, np.float32), -1.0, 1.0).astype(np.float32)
        reward = float(self.compute_reward(self.pos, self.goal, {}))
        return self._obs(), reward, False, False, {"is_success": float(reward == 0.0)}


def point_goal() -> gym.Env:
    """The env with its 20-step time limit (a truncation: every step bootstraps)."""
    return gym.wrappers.TimeLimit(PointGoal(), LIMIT)
