"""A trained policy as a plain callable, and ``load(DIR)`` to get one from a run directory."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from td3.agent.config import TD3Config
from td3.agent.learners import Learner, LearnerState, learner
from td3.agent.normalize import ObsNorm
from td3.errors import CheckpointError
from td3.store import checkpoint, expect

_act = jax.jit(lambda agent, params, obs_norm, obs: agent.policy(params, obs_norm, obs), static_argnums=0)


class Policy:
    """``policy(obs) -> action``: deterministic pi_phi(s), mapped to the env's own action bounds.

    Takes one observation or a batch (leading axis) and returns the same layout. ``obs_norm``: the run's
    running observation statistics, where it trained with normalize_obs (applied before the actor).
    """

    def __init__(
        self, agent: Learner, actor: Any, low: np.ndarray, high: np.ndarray, obs_norm: ObsNorm | None = None
    ) -> None:
        self.agent, self.actor, self.obs_norm = agent, actor, obs_norm
        self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)
        # a * scale + offset: exactly the identity for [-1, 1] bounds (the MuJoCo tasks), as td3 export's.
        self._scale, self._offset = (self.high - self.low) / 2, (self.high + self.low) / 2
        self._act = functools.partial(_act, agent)

    def normalized(self, obs: np.ndarray) -> np.ndarray:
        """The action in [-1, 1], as the learner sees it."""
        obs = np.asarray(obs, np.float32)
        single = obs.ndim == 1
        batch = obs.reshape(1, -1) if single else obs.reshape(obs.shape[0], -1)
        out = np.asarray(self._act(self.actor, self.obs_norm, batch))
        return out[0] if single else out

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        a = self.normalized(obs)
        return a * self._scale + self._offset


@dataclass
class Loaded:
    """What ``load`` returns: the policy, its config and the run's config.json record."""

    policy: Policy
    config: TD3Config
    record: dict[str, Any]
    step: int


def train_state_from(agent: Learner, groups: dict[str, dict[str, np.ndarray]], run_dir: Path) -> LearnerState:
    """The learner's state (TrainState, or TD7State for td7) stored in a checkpoint's ``state`` group,
    checked against ``agent``'s networks."""
    if "state" not in groups:
        raise CheckpointError(f"checkpoint in {run_dir} holds no network state")
    template = jax.eval_shape(agent.init, jax.random.PRNGKey(0))  # shapes and dtypes: no network is built
    state = checkpoint.arrays_to_tree(template, groups["state"], "checkpoint state")
    return jax.tree.map(jnp.asarray, state)


def load(run_dir: str | Path) -> Loaded:
    """The trained policy of a run directory (from its latest checkpoint), without pickle."""
    run_dir = Path(run_dir)
    expected = expect.of_run(run_dir)  # config.json's settings and spaces, checked; what the state must be
    groups, meta = checkpoint.load(run_dir / "checkpoints", only=("state",), expect=expected)  # no replay
    config, record = expected.config, expected.record
    assert config is not None  # expect.of_run gives the run's config
    spaces = record["spaces"]
    agent = learner(config, spaces["obs_dim"], spaces["act_dim"])
    state = train_state_from(agent, groups, run_dir)
    policy = Policy(agent, agent.deployed(state), spaces["action_low"], spaces["action_high"], state.obs_norm)
    return Loaded(policy, config, record, int(meta["step"]))
