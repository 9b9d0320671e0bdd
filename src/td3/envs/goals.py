"""What a goal-conditioned env gives HER: its reward for any (achieved goal, desired goal) pair.

Gymnasium-Robotics' convention (the Fetch tasks; panda-gym's Panda tasks follow it too): a Dict
observation with ``observation``, ``achieved_goal`` and ``desired_goal``, and on the unwrapped env a
vectorized ``compute_reward(achieved_goal, desired_goal, info)``. td3.agent.her relabels with it and
knows nothing of the env: ``reward_fn`` hands it a plain function of two arrays of goals.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from td3.errors import EnvError

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def reward_fn(env: gym.Env, spaces: dict[str, Any]) -> RewardFn:
    """``reward(achieved [n, g], desired [n, g]) -> float32 [n]``: the env's compute_reward on a batch.

    ``spaces`` is space_info's (config.json's); EnvError in one line where the env is not a goal env or
    its compute_reward does not take a batch. Infos are not stored, so each row gets an empty info
    dict (as Stable-Baselines3's HerReplayBuffer does by default).
    """
    name = type(env.unwrapped).__name__
    goal = spaces.get("goal")
    if goal is None:
        raise EnvError(
            f"HER needs a goal env: a Dict observation with achieved_goal and desired_goal; {name}'s is "
            f"{spaces['observation_space'][:80]} (or set her_strategy=none)"
        )
    compute = getattr(env.unwrapped, "compute_reward", None)
    if not callable(compute):
        raise EnvError(
            f"HER recomputes rewards with env.unwrapped.compute_reward(achieved_goal, desired_goal, info), "
            f"which {name} lacks; add it (vectorized over a leading batch axis) or set her_strategy=none"
        )
    size = goal["achieved"][1] - goal["achieved"][0]

    def reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
        infos = np.empty(len(achieved), dtype=object)
        infos[:] = [{}] * len(achieved)  # one shared empty dict a row: Fetch and Panda read none
        return np.asarray(compute(achieved, desired, infos), np.float32)

    probe = np.zeros((2, size), np.float32)
    try:
        out = reward(probe, probe)
    except Exception as err:  # noqa: BLE001 - any failure here means the same fix
        raise EnvError(
            f"{name}.compute_reward failed on a batch of 2 goals ({type(err).__name__}: {str(err)[:80]}); "
            "HER needs it vectorized over a leading batch axis"
        ) from None
    if out.shape != (2,) or not np.all(np.isfinite(out)):
        raise EnvError(
            f"{name}.compute_reward on a batch of 2 goals returned shape {out.shape}, not 2 finite rewards; "
            "HER needs it vectorized over a leading batch axis"
        )
    return reward
