"""Deterministic evaluation: the policy without noise, on env instances separate from training.

Episode i of every evaluation starts from ``reset(seed=seed + i)``, so evaluations are stateless
and comparable across steps (the authors' code also re-seeds its evaluation env each time).
Several env instances run in lockstep so the policy is called once per step for all of them.
A goal env's success is ``info["is_success"]`` at each episode's last step (Plappert et al.'s measure).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple, cast

import gymnasium as gym
import numpy as np

from td3.errors import NonFiniteError

BatchPolicy = Callable[[np.ndarray], np.ndarray]
# Envs run side by side at most, and the rows of every policy call: a fixed batch, so that episode i's
# actions (XLA's rounding can differ between batch shapes) do not depend on how many episodes are asked.
EVAL_BATCH = 10


class Scores(NamedTuple):
    """Per episode: the return, the length, and ``info["is_success"]`` at its last step (NaN where the
    env does not report it)."""

    returns: np.ndarray
    lengths: np.ndarray
    success: np.ndarray


def success_rate(success: np.ndarray | None) -> float:
    """The mean of the reported successes; NaN where none was reported."""
    if success is None:
        return float("nan")
    known = success[np.isfinite(success)]
    return float(known.mean()) if known.size else float("nan")


def evaluate(policy: BatchPolicy, envs: Sequence[gym.Env], episodes: int, seed: int) -> Scores:
    """Returns, lengths and successes of ``episodes`` deterministic episodes.

    ``policy`` maps a (max(len(envs), EVAL_BATCH), obs_dim) batch to actions in the envs' action
    units; rows of finished or absent envs are padding, so the batch shape never changes.
    """
    n = len(envs)
    returns = np.zeros(episodes, np.float64)
    lengths = np.zeros(episodes, np.int64)
    success = np.full(episodes, np.nan)
    obs_space = cast(gym.spaces.Box, envs[0].observation_space)  # make_env's: a Box (gymnasium types a Space)
    obs = np.zeros((max(n, EVAL_BATCH), int(np.prod(obs_space.shape))), np.float32)
    slot_episode = [-1] * n  # which episode each env is running, -1 = idle
    next_episode = 0

    def start(slot: int) -> None:
        nonlocal next_episode
        if next_episode < episodes:
            o, _ = envs[slot].reset(seed=seed + next_episode)
            obs[slot] = o
            slot_episode[slot] = next_episode
            next_episode += 1
        else:
            slot_episode[slot] = -1

    for slot in range(n):
        start(slot)
    while any(e >= 0 for e in slot_episode):
        actions = np.asarray(policy(obs))
        for slot, ep in enumerate(slot_episode):
            if ep < 0:
                continue
            o, r, terminated, truncated, info = envs[slot].step(actions[slot])
            if not (np.all(np.isfinite(o)) and np.isfinite(float(r))):
                raise NonFiniteError(
                    f"evaluation episode {ep} produced a non-finite observation or reward at its "
                    f"step {lengths[ep] + 1}; check the environment"
                )
            obs[slot] = o
            returns[ep] += float(r)
            lengths[ep] += 1
            if terminated or truncated:
                if "is_success" in info:
                    success[ep] = float(info["is_success"])
                start(slot)
    return Scores(returns, lengths, success)


def evaluate_run(run_dir: str | Path, episodes: int = 10, seed: int = 1000) -> tuple[Scores, int]:
    """Deterministic returns, lengths and successes of a run directory's latest checkpoint, and its step."""
    from td3.envs.ids import gym_env_id
    from td3.envs.make import make_env
    from td3.errors import EnvError
    from td3.use.policy import load

    loaded = load(run_dir)
    env_id = loaded.record.get("env_id")
    if env_id is None:
        raise EnvError(f"{run_dir} was trained on a custom env; evaluate it from Python with td3.load")
    # A vectorized run's playground:TASK is evaluated here one env at a time, as playground-gym:TASK.
    envs = [make_env(gym_env_id(env_id)) for _ in range(min(episodes, EVAL_BATCH))]
    return evaluate(loaded.policy.normalized, envs, episodes, seed), loaded.step
