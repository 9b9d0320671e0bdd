"""What a run's checkpoint must hold, known from its config.json before any checkpoint file is opened.

``of_run(DIR)`` reads config.json (the settings and the env's spaces), builds the learner it names and
traces its ``init`` with ``jax.eval_shape`` (no array is made), and returns, for every group td3 writes for
that kind of run, each array's name, dtype and shape: the networks' and optimizers' leaves for ``state``
(and the actor's for ``acting``), the replay buffer's arrays with their lengths bounded by ``buffer_size``,
the episode in progress. ``td3.store.checkpoint.load`` checks every npz member's header against it before
reading a byte of data. The vectorized loop's ``vector`` group (its envs and device buffer) has no template
here: its members get the checks every member gets, and the loop checks them against its own once read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np

from td3.agent.config import TD3Config
from td3.agent.her import HerReplay
from td3.agent.lap import PrioritizedReplay
from td3.agent.learners import learner
from td3.agent.replay import ReplayBuffer
from td3.errors import CheckpointError, ConfigError
from td3.store import rundir

# Every group a td3 checkpoint can hold: the learner's state, the classic loop's replay buffer, its episode
# in progress and (update_every > 1) its exploring actor, the vectorized loop's carry.
GROUPS = ("state", "replay", "episode", "acting", "vector")
VECTOR_LOOP = "vector"  # config.json's "loop" of a vectorized run (td3.training.vector.LOOP)


@dataclass(frozen=True)
class Member:
    """One array a group must hold. ``None`` in ``shape``: an axis of any length up to ``longest``.

    ``value``: what a scalar must equal (the replay buffer's capacity is the run's buffer_size), checked
    once read.
    """

    dtype: np.dtype
    shape: tuple[int | None, ...]
    longest: int | None = None
    value: int | None = None

    def fits(self, dtype: np.dtype, shape: tuple[int, ...]) -> bool:
        """Whether an array of ``dtype`` and ``shape`` is this member."""
        if dtype != self.dtype or len(shape) != len(self.shape):
            return False
        for want, got in zip(self.shape, shape, strict=True):
            if want is None:
                if self.longest is not None and got > self.longest:
                    return False
            elif want != got:
                return False
        return True

    def describe(self) -> str:
        dims = ", ".join("N" if d is None else str(d) for d in self.shape)
        bound = f", N <= {self.longest:,}" if self.longest is not None and None in self.shape else ""
        return f"{self.dtype} ({dims}{',' if len(self.shape) == 1 else ''}){bound}"


@dataclass(frozen=True)
class Expected:
    """The groups a run's checkpoint holds, each with its members (None: not known in advance), what the
    errors call each group, the meta.json keys the run's loop reads at resume, and the run's config."""

    groups: dict[str, dict[str, Member] | None]
    labels: dict[str, str] = field(default_factory=dict)
    meta: tuple[str, ...] = ()
    config: TD3Config | None = None
    record: dict[str, Any] = field(default_factory=dict)  # config.json, its config and spaces checked


def tree_members(tree: Any) -> dict[str, Member]:
    """{path: Member} of a pytree of arrays or ShapeDtypeStructs, named as ``checkpoint.tree_to_arrays``."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {
        jax.tree_util.keystr(path): Member(np.dtype(leaf.dtype), tuple(np.shape(leaf)))
        for path, leaf in leaves
    }


def _dim(value: Any, name: str, file: Path) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise CheckpointError(f"{file} has no valid spaces: {name} is {value!r}, not a positive integer")
    return value


def settings(run_dir: Path) -> tuple[dict[str, Any], TD3Config, int, int]:
    """config.json's record, its TD3Config and the observation and action sizes, each checked.

    Raises RunDirError (no run there) or CheckpointError naming what config.json lacks.
    """
    record = rundir.read_config(run_dir)
    file = run_dir / "config.json"
    try:
        config = TD3Config.from_dict(record["config"])
    except ConfigError as err:
        raise CheckpointError(f"{file} has no valid config: {err}") from None
    except (KeyError, TypeError, AttributeError, ValueError) as err:
        raise CheckpointError(f"{file} has no valid config ({type(err).__name__}: {str(err)[:80]})") from None
    spaces = record.get("spaces")
    if not isinstance(spaces, dict):
        raise CheckpointError(f"{file} has no valid spaces (an object with obs_dim and act_dim)")
    obs_dim = _dim(spaces.get("obs_dim"), "obs_dim", file)
    act_dim = _dim(spaces.get("act_dim"), "act_dim", file)
    for key in ("action_low", "action_high"):
        bounds = spaces.get(key)
        if not (
            isinstance(bounds, list)
            and len(bounds) == act_dim
            and all(
                isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b) for b in bounds
            )
        ):
            raise CheckpointError(f"{file} has no valid spaces: {key} is not {act_dim} finite numbers")
    return record, config, obs_dim, act_dim


def of_run(run_dir: Path) -> Expected:
    """What the checkpoint of the run in ``run_dir`` must hold, from its config.json alone."""
    record, config, obs_dim, act_dim = settings(run_dir)
    agent = learner(config, obs_dim, act_dim)
    state = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
    groups: dict[str, dict[str, Member] | None] = {"state": tree_members(state)}
    labels = {"state": "networks", "acting": "networks", "replay": "replay buffer", "episode": "spaces"}
    meta = ("elapsed_s", "episodes_done")
    if record.get("loop") == VECTOR_LOOP:
        groups["vector"] = None
        meta += ("loop",)
    else:
        # The buffer the classic loop makes: td7 with LAP keeps priorities beside the transitions.
        prioritized = config.algorithm == "td7" and config.lap
        buffer = PrioritizedReplay if prioritized else ReplayBuffer
        buffer = HerReplay if config.her_strategy != "none" else buffer  # with its episodes' indices
        layout = buffer.layout(config.buffer_size, obs_dim, act_dim)
        groups["replay"] = {
            name: Member(dtype, shape, longest, config.buffer_size if name == "capacity" else None)
            for name, (dtype, shape, longest) in layout.items()
        }
        groups["episode"] = {
            "actions": Member(np.dtype(np.float32), (None, act_dim)),
            "obs": Member(np.dtype(np.float32), (obs_dim,)),
        }
        groups["acting"] = tree_members(state.actor)  # update_every > 1: the host copy exploration uses
        meta += ("rng", "episode") + (("td7",) if config.algorithm == "td7" else ())
    return Expected(groups, labels, meta, config, record)
