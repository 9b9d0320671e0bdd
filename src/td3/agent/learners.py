"""The learner a config names: TD3 (td3.agent.update) or TD7 (td3.agent.td7)."""

from __future__ import annotations

from td3.agent.config import TD3Config
from td3.agent.td7 import TD7
from td3.agent.update import TD3

Learner = TD3 | TD7


def learner(config: TD3Config, obs_dim: int, act_dim: int) -> Learner:
    """``config.algorithm``'s learner for these space sizes."""
    return (TD7 if config.algorithm == "td7" else TD3)(config, obs_dim, act_dim)
