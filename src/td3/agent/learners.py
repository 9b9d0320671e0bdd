"""The learner a config names: TD3 (td3.agent.update) or TD7 (td3.agent.td7)."""

from __future__ import annotations

from typing import Any, Protocol

import jax

from td3.agent.config import TD3Config
from td3.agent.normalize import ObsNorm
from td3.agent.td7 import TD7, TD7State
from td3.agent.update import TD3, TrainState

LearnerState = TrainState | TD7State  # a learner's state; fields of the same name mean the same in both


class Learner(Protocol):
    """What the loops, ``td3.load`` and export ask of a learner, TD3 or TD7.

    Each learner's methods take its own state (TD3's a TrainState, TD7's a TD7State) and parameters:
    they are typed Any here, since a Protocol cannot pair those types with the learner. The arguments are
    positional (TD3 calls the parameters of ``act`` and ``policy`` ``actor``).
    """

    @property
    def config(self) -> TD3Config: ...

    @property
    def obs_dim(self) -> int: ...

    @property
    def act_dim(self) -> int: ...

    def init(self, key: jax.Array, /) -> LearnerState: ...

    def act(self, params: Any, obs: jax.Array, /) -> jax.Array: ...

    def policy(self, params: Any, obs_norm: ObsNorm | None, obs: jax.Array, /) -> jax.Array: ...

    def exploring(self, state: Any, /) -> Any: ...

    def deployed(self, state: Any, /) -> Any: ...


def learner(config: TD3Config, obs_dim: int, act_dim: int) -> Learner:
    """``config.algorithm``'s learner for these space sizes."""
    return (TD7 if config.algorithm == "td7" else TD3)(config, obs_dim, act_dim)
