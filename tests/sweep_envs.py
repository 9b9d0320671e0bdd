"""Envs for the sweep tests, for Ray workers as ``sweep_envs:NanPoint-v0`` (tests/ on PYTHONPATH)."""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

if "NanPoint-v0" not in gym.registry:
    # A 2-D point whose observation turns NaN at its 300th step: a trial that fails for a reason of its own.
    gym.register(
        "NanPoint-v0",
        entry_point="toy_envs:RecordingEnv",
        kwargs={"low": (-1.0, -1.0), "high": (1.0, 1.0), "nan_at": 300},
    )


AFTER = "TD3_TEST_RUN_AFTER"  # a status.json that SunkAfter-v0 waits to say complete


class FlatEnv(gym.Env):
    """One step of reward ``reward`` after another, 20 to an episode: every return is 20 * reward.

    ``after``: the first reset waits until the run whose status.json the environment variable AFTER names
    is complete (up to 10 minutes): a trial that comes second whichever order the scheduler starts it in.
    The wait is in reset, not in __init__: the sweep's driver makes each env once to check its spaces.
    """

    def __init__(self, reward: float = 0.0, after: bool = False):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.reward, self.t, self.after = reward, 0, after

    def _wait(self) -> None:
        if self.after:
            self.after = False
            status = Path(os.environ[AFTER])  # a KeyError here: the variable did not reach the Ray worker
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                with contextlib.suppress(OSError, ValueError):
                    if json.loads(status.read_text()).get("status") == "complete":
                        break
                time.sleep(0.2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._wait()
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(1, np.float32), self.reward, False, self.t >= 20, {}


for _name, _kwargs in (
    ("Flat-v0", {"reward": 0.0}),
    ("Sunk-v0", {"reward": -1.0}),
    ("SunkAfter-v0", {"reward": -1.0, "after": True}),
):
    if _name not in gym.registry:
        gym.register(_name, entry_point=FlatEnv, kwargs=_kwargs)
