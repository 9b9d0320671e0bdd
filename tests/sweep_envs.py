"""Envs for the sweep tests, for Ray workers as ``sweep_envs:NanPoint-v0`` (tests/ on PYTHONPATH)."""

from __future__ import annotations

import gymnasium as gym

if "NanPoint-v0" not in gym.registry:
    # A 2-D point whose observation turns NaN at its 300th step: a trial that fails for a reason of its own.
    gym.register(
        "NanPoint-v0",
        entry_point="toy_envs:RecordingEnv",
        kwargs={"low": (-1.0, -1.0), "high": (1.0, 1.0), "nan_at": 300},
    )
