"""``td3.train`` and ``td3.resume``: a run of the classic loop on any Gymnasium env, with TD3's schedule
(td3.training.classic) or TD7's (td3.training.td7) as the config's ``algorithm`` says."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from td3.agent.config import TD3Config, preset
from td3.agent.her import HerReplay
from td3.agent.lap import PrioritizedReplay
from td3.agent.replay import ReplayBuffer
from td3.envs.make import EnvLike, env_name, make_env, space_info
from td3.errors import CheckpointError, ConfigError, EnvError
from td3.store import rundir
from td3.training.classic import ClassicLoop
from td3.training.lifecycle import (
    Hooks,
    TrainResult,
    check_steps_seed,
    new_record,
    read_record,
    resume_run,
    start,
)
from td3.training.memory import check_buffer
from td3.training.td7 import TD7Loop


def _loop_class(config: TD3Config) -> type[ClassicLoop]:
    return TD7Loop if config.algorithm == "td7" else ClassicLoop


def train(
    env: EnvLike,
    config: TD3Config | None = None,
    *,
    steps: int = 1_000_000,
    seed: int = 0,
    preset_name: str = "fujimoto",
    out: str | Path | None = None,
    progress: bool = True,
    hooks: Hooks | None = None,
) -> TrainResult:
    """Train TD3 on ``env`` (a Gymnasium id, an Env instance or a factory) and write a run directory.

    ``config`` defaults to the preset named ``preset_name``. Returns a TrainResult holding the
    final state, the last evaluation's returns and the run directory.
    """
    check_steps_seed(steps, seed)
    name = env_name(env)
    config = config if config is not None else preset(preset_name, name if isinstance(env, str) else None)
    check_classic(config)
    config = config.resolved()  # config.json records the dtype matmul_dtype="auto" chose here
    train_env = make_env(env)
    run_dir = Path(out) if out is not None else rundir.default_run_dir(name, preset_name, seed)
    env_id = env if isinstance(env, str) else None
    record = new_record(env_id, name, preset_name, seed, steps, config, space_info(train_env))
    _check_memory(config, record["spaces"])
    loop = lambda: _loop_class(config)(run_dir, record, config, train_env, env)  # noqa: E731
    return start(run_dir, record, loop, hooks, progress)


def resume(
    run_dir: str | Path,
    *,
    steps: int | None = None,
    env: EnvLike | None = None,
    progress: bool = True,
    hooks: Hooks | None = None,
) -> TrainResult:
    """Continue a run from its latest checkpoint to its configured step count (or ``steps``).

    Runs trained on an env id remake it; runs trained on a custom env need ``env`` again.
    """
    run_dir = Path(run_dir)
    record, config = read_record(run_dir)
    env_like: EnvLike | None = env if env is not None else record.get("env_id")
    if env_like is None:
        raise EnvError(f"{run_dir} was trained on a custom env; resume it from Python: resume(DIR, env=...)")
    _check_memory(config, record["spaces"])

    def make_loop() -> ClassicLoop:
        train_env = make_env(env_like)
        if space_info(train_env) != record["spaces"]:
            raise CheckpointError(
                f"the env's spaces {space_info(train_env)['observation_space']} / "
                f"{space_info(train_env)['action_space']} do not match the run's "
                f"{record['spaces']['observation_space']} / {record['spaces']['action_space']}"
            )
        return _loop_class(config)(run_dir, record, config, train_env, env_like)

    return resume_run(run_dir, record, steps, make_loop, hooks, progress)


# Settings of the vectorized loop (td3.training.vector) that this loop does not implement, and their no-op.
VECTOR_ONLY = {
    "num_envs": 1,
    "updates_per_step": 1,
    "n_step": 1,
    "expl_noise_max": 0.0,
}


def check_classic(config: TD3Config) -> None:
    """Refuse settings that only the vectorized loop implements, instead of ignoring them."""
    used = [f"{k}={getattr(config, k)}" for k, off in VECTOR_ONLY.items() if getattr(config, k) != off]
    if used:
        raise ConfigError(
            f"{', '.join(used)} needs the vectorized loop, which trains on JAX-native envs "
            "(e.g. td3 train playground:CheetahRun); leave it at its default for a Gymnasium env"
        )


def _check_memory(config: TD3Config, spaces: dict[str, Any]) -> None:
    """Refuse a replay buffer that cannot fit in memory, before it (or anything else) is made."""
    obs_dim, act_dim = int(spaces["obs_dim"]), int(spaces["act_dim"])
    buffer = PrioritizedReplay if config.algorithm == "td7" and config.lap else ReplayBuffer
    buffer = HerReplay if config.her_strategy != "none" else buffer
    check_buffer(config.buffer_size, buffer.row_bytes(obs_dim, act_dim))
